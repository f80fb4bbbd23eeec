"""What a run reports: episode statistics gathered on the device during the rollout, the env's cumulative
counters, and the live console view (a table on a terminal, one line every few iterations in a log)."""

from __future__ import annotations

import math

import torch
from rich.console import Console
from rich.live import Live
from rich.table import Table

from nonprehensile.layout import STAGE_LABELS
from nonprehensile.train.distill import PHASES
from nonprehensile.train.metrics import EPISODES_FINISHED, is_count, is_episode_share


class EpisodeStats:
    """Per-iteration statistics accumulated on the device (no host sync per step) and read with one sync.

    Env info keys (0-dim tensors or numbers; others are ignored) are reduced by their prefix (``metrics``): counts
    summed over the iteration, shares of the episodes that finished at that step averaged weighted by how many
    finished, anything else (``reward/*``) averaged over the steps."""

    def __init__(self, num_envs: int, device: torch.device, vector_names: dict[str, tuple[str, ...]] | None = None):
        self.device = device
        self.vector_names = dict(vector_names or {})
        self.ep_return = torch.zeros(num_envs, device=device)
        self.ep_length = torch.zeros(num_envs, device=device)
        self.totals = torch.zeros(4, device=device)  # finished episodes, their return, their length, step reward
        # One accumulator per set of info keys (the set is the same at every step unless the env's info is
        # partial), so a step costs a handful of kernel launches whatever the number of keys.
        self.info: dict[tuple[str, ...], list[torch.Tensor]] = {}  # keys -> [weighted sums, weights, by-episode]
        self.steps = 0

    def step(self, reward: torch.Tensor, done: torch.Tensor, info: dict) -> None:
        d = done.float()
        finished = d.sum()
        self.ep_return += reward
        self.ep_length += 1.0
        self.totals += torch.stack((finished, (self.ep_return * d).sum(), (self.ep_length * d).sum(), reward.mean()))
        self.ep_return *= 1.0 - d
        self.ep_length *= 1.0 - d
        self.steps += 1

        keys, tensors, numbers = [], [], []
        for key, value in info.items():
            if isinstance(value, torch.Tensor) and value.numel() == 1:
                keys.append(key)
                tensors.append(value.reshape(()).to(device=self.device, dtype=torch.float32))
            elif isinstance(value, torch.Tensor) and key in self.vector_names:
                # a vector of per-term values, named by the env (one tensor, one launch, whatever its length)
                keys.extend(self.vector_names[key])
                tensors.append(value.reshape(-1).to(device=self.device, dtype=torch.float32))
        for key, value in info.items():
            if isinstance(value, (int, float)):
                keys.append(key)
                numbers.append(float(value))
        if not keys:
            return
        if numbers:
            tensors.append(torch.tensor(numbers, device=self.device))
        values = torch.cat([t.reshape(-1) for t in tensors]) if len(tensors) > 1 else tensors[0].reshape(-1)
        values = torch.nan_to_num(values, nan=0.0, posinf=0.0, neginf=0.0)
        key_set = tuple(keys)
        acc = self.info.get(key_set)
        if acc is None:
            by_episode = torch.tensor([is_episode_share(k) for k in keys], device=self.device)
            acc = self.info[key_set] = [torch.zeros_like(values), torch.zeros_like(values), by_episode]
        weight = torch.where(acc[2], finished, 1.0)
        acc[0] += values * weight
        acc[1] += weight

    def read(self) -> dict[str, float]:
        """This iteration's statistics as floats (one device sync); resets the per-iteration sums."""
        groups = list(self.info.items())
        flat = torch.cat([self.totals, *[torch.cat(acc[:2]) for _, acc in groups]]).tolist()
        finished, ret, length, step_reward = flat[:4]
        out = {
            EPISODES_FINISHED: finished,
            "train/mean_step_reward": step_reward / max(self.steps, 1),
        }
        if finished > 0:
            out["episode/return"] = ret / finished
            out["episode/length"] = length / finished
        sums: dict[str, list[float]] = {}
        pos = 4
        for keys, _ in groups:
            n = len(keys)
            for i, key in enumerate(keys):
                total = sums.setdefault(key, [0.0, 0.0])
                total[0] += flat[pos + i]
                total[1] += flat[pos + n + i]
            pos += 2 * n
        for key, (total, weight) in sums.items():
            if is_count(key):
                out[key] = total
            elif weight > 0:
                out[key] = total / weight
        self.totals.zero_()
        self.info.clear()
        self.steps = 0
        return out


class EnvCounters:
    """Per-iteration episode statistics from an env's cumulative device counters (``env.episode_counters()``:
    episode ends by cause, stages reached, throw-back closest approach), read with the same single sync."""

    def __init__(self, env):
        self.env = env
        self.last: dict[str, torch.Tensor] | None = None
        if hasattr(env, "episode_counters"):
            self.last = {k: v.clone() for k, v in env.episode_counters().items()}

    def read(self) -> dict[str, float]:
        if self.last is None:
            return {}
        now = {k: v.clone() for k, v in self.env.episode_counters().items()}
        delta = {k: (now[k] - self.last[k]).double().cpu().tolist() for k in now}
        self.last = now
        ends = delta["end_count"]
        labels = self.env.end_count_labels
        episodes = ends[labels.index("episodes")]
        out: dict[str, float] = {}
        for label, count in zip(labels, ends, strict=True):
            if label not in ("episodes", "success", "time_out"):
                out[f"termination/{label}"] = count
        out["termination/time_out"] = ends[labels.index("time_out")]
        if episodes > 0:
            out["success"] = ends[labels.index("success")] / episodes
            for label, count in zip(STAGE_LABELS, delta["reached"], strict=True):
                out[f"stage_reached/{label}"] = count / episodes
        if delta["throw_count"][0] > 0:
            out["throw/distance_m"] = delta["throw_distance_sum"][0] / delta["throw_count"][0]
        pools = getattr(self.env, "solver_pools", None)
        if "solver_peak" in now and pools:
            # peaks since the start, as shares of the room: 1.0 means MuJoCo Warp dropped contacts or rows
            contacts, rows = now["solver_peak"].double().cpu().tolist()
            out["perf/contact_pool_peak"] = contacts / pools[0]
            out["perf/constraint_rows_peak"] = rows / pools[1]
        return out


class IterationClock:
    """The ETA of a run: the mean time of an iteration of each kind (``PHASES``, and ``"fit"``: the student's fit at
    a distillation round's end), times how many of each are left. Each kind's first iteration after a start is left
    out while there are others: it holds the kernels' compile and the graphs' capture (a first CPU run compiled for
    two minutes before its first iteration, and its ETA read 4:53:41 for a run of 16 minutes)."""

    def __init__(self) -> None:
        self.seconds: dict[str, list[float]] = {}
        self.last_kind: str | None = None

    def add(self, kind: str, seconds: float) -> None:
        self.seconds.setdefault(kind, []).append(seconds)
        if kind != "fit":
            self.last_kind = kind

    def mean(self, kind: str) -> float | None:
        """The mean of ``kind``'s iterations (its first left out while there are others), None if none ran."""
        times = self.seconds.get(kind)
        if not times:
            return None
        times = times[1:] or times
        return sum(times) / len(times)

    def eta(self, left: dict[str, int], fit_estimate: float | None = None) -> float:
        """Seconds for ``left`` ({kind: iterations}); a kind not timed yet costs the last kind's mean (a fit: the
        ``fit_estimate``); inf when nothing is known."""
        fallback = self.mean(self.last_kind) if self.last_kind is not None else None
        total = 0.0
        for kind, count in left.items():
            if count <= 0:
                continue
            mean = self.mean(kind)
            if mean is None:
                mean = fit_estimate if kind == "fit" else fallback
            if mean is None:
                return math.inf
            total += mean * count
        return total


# --- the live view --------------------------------------------------------------------------------------------------


def _fmt_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _fmt(stats: dict, key: str, fmt: str) -> str:
    return format(stats[key], fmt) if key in stats else "–"


class LiveView:
    """A live table on a terminal; one line every ``print_interval`` iterations otherwise (a log file)."""

    def __init__(self, console: Console | None, print_interval: int):
        self.console, self.print_interval = console, print_interval
        self.live: Live | None = None

    def __enter__(self) -> LiveView | None:
        if self.console is None:  # a rank other than 0
            return None
        if self.console.is_terminal:
            self.live = Live(Table(), console=self.console, refresh_per_second=4)
            self.live.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        if self.live is not None:
            self.live.__exit__(*exc)

    def show(self, s: dict, final: bool = False) -> None:
        stages = " ".join(f"{label} {_fmt(s, f'stage_reached/{label}', '.2f')}" for label in STAGE_LABELS)
        rows = [
            ("iteration", f"{s['iteration']}/{s['target_iterations']}"),
            ("env steps/s", f"{s['perf/steps_per_s']:,.0f}"),
            (
                "mean reward",
                f"{s['train/mean_step_reward']:.4f} per step, {_fmt(s, 'episode/return', '.2f')} per episode",
            ),
            ("stage reached", stages),
            ("success", _fmt(s, "success", ".3f")),
        ]
        if "distill/imitation_loss" in s:  # train --teacher, distilling
            rows += [
                (
                    "imitation loss",
                    (
                        "– (the student is fit at the end of each round)"
                        if math.isnan(s["distill/imitation_loss"])
                        else f"{s['distill/imitation_loss']:.5f}"
                    )
                    + f" (round {int(s.get('distill/round', 0)) + 1}, the teacher's share β {s['distill/beta']:.2f})",
                ),
            ]
        else:
            rows += [
                ("entropy coef", _fmt(s, "policy/entropy_coef", ".5f")),
                ("mean std", _fmt(s, "policy/mean_std", ".3f")),
                ("learning rate", _fmt(s, "policy/learning_rate", ".2e")),
                ("critic's explained variance", _fmt(s, "loss/explained_variance", ".3f")),
            ]
            if s.get("policy/bc_coef", 0.0) > 0.0:
                rows.append(("behaviour cloning", f"{s['loss/behaviour_cloning']:.5f} × {s['policy/bc_coef']:.3f}"))
            if s.get("train/phase") == PHASES.index("critic"):
                rows.append(("phase", "critic warm-up (the actor held)"))
        rows.append(("ETA", _fmt_eta(s["perf/eta_s"])))
        if s.get("robustness/skipped_updates", 0) or s.get("robustness/nonfinite_obs", 0):
            rows.append(
                (
                    "non-finite",
                    f"{s['robustness/skipped_updates']:.0f} updates skipped, "
                    f"{s['robustness/nonfinite_obs']:.0f} obs zeroed",
                )
            )
        if self.live is not None:
            table = Table(show_header=False, box=None, padding=(0, 2))
            table.add_column(style="bold")
            table.add_column()
            for row in rows:
                table.add_row(*row)
            self.live.update(table)
        elif final or s["iteration"] % self.print_interval == 0:
            self.console.print(" | ".join(f"{k} {v}" for k, v in rows), highlight=False, soft_wrap=True)
