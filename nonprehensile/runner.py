"""Training runs: the rollout loop around ``PPO``, run folders, checkpoints, resume, TensorBoard and the live
progress view; ``train`` is what ``nonprehensile train`` calls, ``load_policy`` what play / eval / export use.

The env contract (``nonprehensile.env.make_env(num_envs, device, seed, config)``; the tests' ``ToyReachEnv``)::

    env.num_envs, env.device                   int, torch.device
    env.reset() -> obs                         (N, 52) float32
    env.step(actions (N, 7)) -> obs, reward (N,), done (N,) bool, time_out (N,) bool, info
        done = terminated | time_out | success; done worlds are already reset and obs is their new first
        observation; the tensors are views overwritten by the next step. info: 0-dim tensors or numbers
        ("reward/<term>", "stage_reached/<stage>", "success", "termination/<cause>"), all optional; an
        optional info["final_obs"] (N, 52) bootstraps the time-outs from where they were cut off.
    env.close()                                optional

A run lives in ``<log_root>/<run-name>/``: ``config.json`` (everything the run was started with), the
TensorBoard event files, and ``checkpoints/model_<iteration>.pt`` (``iteration`` = iterations completed).
Checkpoint format (a dict, ``torch.save``; loads with ``weights_only=True``)::

    format "nonprehensile-ppo", format_version 1
    layout_version, obs_dim, action_dim, stage_labels      the observation layout it was trained on
    network            NetworkSpec as a dict (sizes, activation, actor output)
    model, optimizer   state dicts of ActorCritic and Adam
    learning_rate, entropy_coef, skipped_updates           schedule and robustness state
    iteration, target_iterations, env_steps             env_steps: the worlds of all ranks
    ppo_config, runner_config                              the dataclasses as dicts
    run                {name, seed, num_envs (per rank), device (rank 0's), robot, ranks}
    rng                {torch, cuda (list), numpy (tuple, keys as a tensor), python}
    saved_at           ISO time
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import random
import re
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, fields
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console
from rich.live import Live
from rich.table import Table

from nonprehensile import __version__
from nonprehensile.config import (
    ConfigError,
    NonprehensileError,
    PPOConfig,
    RunnerConfig,
    apply_overrides,
    parse_overrides,
)
from nonprehensile.distributed import RANK_SEED_STRIDE, Distributed, QuietExit, merge_rank_stats
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, OBS_DIM, STAGE_LABELS
from nonprehensile.ppo import PPO, ActorCritic, NetworkSpec, StageMLP

CHECKPOINT_FORMAT = "nonprehensile-ppo"
CHECKPOINT_VERSION = 1
CPU_DEFAULT_ENVS = 16
"""Worlds trained on the CPU when ``--envs`` is not given (the CPU is for smoke runs, not for learning)."""
GPU_DEFAULT_ENVS = 4096


class TrainSetupError(NonprehensileError):
    """Bad input found before anything is written (a flag, a device, a run name); the CLI prints one line."""


class CheckpointError(NonprehensileError):
    """A checkpoint that is missing, unreadable or not ours."""


class IncompatibleCheckpointError(CheckpointError):
    """A checkpoint made for another observation layout or another network."""


# --- checkpoints -------------------------------------------------------------------------------------------------


def save_atomic(obj: Any, path: Path) -> None:
    """``torch.save`` to a temporary file next to ``path``, then rename: a crash leaves the old file or the new
    one, never half of one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            torch.save(obj, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _write_json_atomic(obj: Any, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2, default=str) + "\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _describe(spec: NetworkSpec) -> str:
    return f"stage embedding {spec.stage_embedding_size}, hidden {list(spec.hidden_sizes)}, {spec.activation}"


def check_compatible(ckpt: dict, expected: NetworkSpec | None = None, source: str = "checkpoint") -> NetworkSpec:
    """The checkpoint's network spec, after refusing another format, layout or (if given) network."""
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{source} is not a nonprehensile training checkpoint")
    if int(ckpt.get("format_version", 0)) > CHECKPOINT_VERSION:
        raise IncompatibleCheckpointError(
            f"{source} has checkpoint format {ckpt.get('format_version')}; this code reads up to {CHECKPOINT_VERSION}"
        )
    layout = (ckpt.get("layout_version"), ckpt.get("obs_dim"), ckpt.get("action_dim"))
    if layout != (LAYOUT_VERSION, OBS_DIM, ACTION_DIM):
        raise IncompatibleCheckpointError(
            f"{source} was made for observation layout {layout[0]} ({layout[1]} observations, {layout[2]} actions);"
            f" this code uses layout {LAYOUT_VERSION} ({OBS_DIM} observations, {ACTION_DIM} actions)"
        )
    try:
        spec = NetworkSpec.from_dict(ckpt["network"])
    except (KeyError, TypeError) as e:
        raise IncompatibleCheckpointError(f"{source} has no readable network record ({e})") from None
    built = NetworkSpec(stage_embedding_size=spec.stage_embedding_size, hidden_sizes=spec.hidden_sizes)
    if spec != built:
        raise IncompatibleCheckpointError(f"{source} holds a network this code cannot build: {spec}")
    if expected is not None and spec != expected:
        raise IncompatibleCheckpointError(
            f"{source} was made for another network ({_describe(spec)}); this run builds {_describe(expected)}"
        )
    return spec


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint on the CPU and check its format and layout; CheckpointError with one line otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch.load raises many kinds (pickle, zip, EOF, runtime) for a damaged file
        # the kind of failure only: PyTorch's messages run to paragraphs (weights-only unpickling advice)
        raise CheckpointError(
            f"{path} is not a readable checkpoint (damaged or not ours: {type(e).__name__})"
        ) from None
    check_compatible(ckpt, source=str(path))
    return ckpt


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> StageMLP:
    """The actor of a checkpoint, in eval mode without gradients: ``actor(obs (N, 52)) -> mean action (N, 7)``
    in (-1, 1), the deterministic policy for play, eval and export. IncompatibleCheckpointError for another
    layout."""
    ckpt = read_checkpoint(path)
    spec = check_compatible(ckpt, source=str(path))
    policy = ActorCritic(spec)
    try:
        policy.load_state_dict(ckpt["model"])
    except (KeyError, RuntimeError) as e:
        first = (str(e).strip().splitlines() or [""])[0][:160]
        raise IncompatibleCheckpointError(f"{path}: weights do not fit the network ({first})") from None
    actor = policy.actor.to(device).eval()
    actor.requires_grad_(False)
    return actor


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint with the highest iteration in ``run_dir/checkpoints`` (or ``run_dir`` itself)."""
    best, best_it = None, -1
    for folder in (run_dir / "checkpoints", run_dir):
        for p in folder.glob("model_*.pt") if folder.is_dir() else ():
            m = re.fullmatch(r"model_(\d+)\.pt", p.name)
            if m and int(m.group(1)) > best_it:
                best, best_it = p, int(m.group(1))
    return best


def resolve_resume(resume: str, log_root: str | Path) -> Path:
    """``--resume``: a checkpoint file, a run folder, or the name of a run in ``log_root``; the checkpoint path."""
    p = Path(resume)
    if p.is_file():
        return p
    run_dir = p if p.is_dir() else Path(log_root) / resume
    if not run_dir.is_dir():
        raise TrainSetupError(f"--resume {resume!r}: no such checkpoint, run folder, or run in {Path(log_root)}/")
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise TrainSetupError(f"--resume {resume!r}: {run_dir} holds no checkpoint (checkpoints/model_*.pt)")
    return ckpt


# The legacy global NumPy generator is saved and restored on purpose: it is the one that code without a
# Generator of its own draws from.
def _rng_state() -> dict:
    name, keys, pos, has_gauss, cached = np.random.get_state()  # noqa: NPY002
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() and torch.cuda.is_initialized() else [],
        "numpy": (name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(cached)),
        "python": random.getstate(),
    }


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    cuda = list(state.get("cuda", []))
    if cuda and torch.cuda.is_available():
        for i, s in enumerate(cuda[: torch.cuda.device_count()]):
            torch.cuda.set_rng_state(s, i)
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))  # noqa: NPY002
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002
    torch.manual_seed(seed)


def _config_from_dict(cls, d: dict):
    """A config dataclass from a checkpoint's dict; tuples come back as tuples, unknown keys are dropped."""
    kwargs = {}
    for f in fields(cls):
        if f.name in d:
            v = d[f.name]
            kwargs[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**kwargs)


# --- statistics gathered on the device during the rollout ---------------------------------------------------------


class EpisodeStats:
    """Per-iteration statistics accumulated on the device (no host sync per step) and read with one sync.

    Env info keys (0-dim tensors or numbers; others are ignored) are reduced by their prefix:
    ``termination/*`` are counts, summed over the iteration; ``stage_reached/*`` and ``success`` are shares of the
    episodes that finished at that step, averaged weighted by how many finished; anything else (``reward/*``) is
    averaged over the steps."""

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
            by_episode = torch.tensor([_by_episode(k) for k in keys], device=self.device)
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
            "episode/finished": finished,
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
            if key.startswith("termination/"):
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
            out["throw/closest_approach_m"] = delta["throw_miss_sum"][0] / delta["throw_count"][0]
        pools = getattr(self.env, "solver_pools", None)
        if "solver_peak" in now and pools:
            # peaks since the start, as shares of the room: 1.0 means MuJoCo Warp dropped contacts or rows
            contacts, rows = now["solver_peak"].double().cpu().tolist()
            out["perf/contact_pool_peak"] = contacts / pools[0]
            out["perf/constraint_rows_peak"] = rows / pools[1]
        return out


def _by_episode(key: str) -> bool:
    """Info keys that are shares of the episodes finished at that step (averaged weighted by their number)."""
    return key.startswith("stage_reached/") or key == "success"


# --- the live view --------------------------------------------------------------------------------------------------


def _fmt_eta(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"


def _fmt(stats: dict, key: str, fmt: str) -> str:
    return format(stats[key], fmt) if key in stats else "–"


class _Display:
    """A live table on a terminal; one line every ``print_interval`` iterations otherwise (a log file)."""

    def __init__(self, console: Console | None, print_interval: int):
        self.console, self.print_interval = console, print_interval
        self.live: Live | None = None

    def __enter__(self) -> _Display | None:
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
            ("entropy coef", f"{s['policy/entropy_coef']:.5f}"),
            ("mean std", f"{s['policy/mean_std']:.3f}"),
            ("learning rate", f"{s['policy/learning_rate']:.2e}"),
            ("ETA", _fmt_eta(s["perf/eta_s"])),
        ]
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


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def _sigint_sets_flag():
    """Ctrl-C (or SIGTERM) sets ``flag[0]`` instead of raising (several ranks: read at the end of the iteration,
    so that every rank stops at the same one; one stopping alone would leave the others waiting in a
    collective)."""
    flag = [False]
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = {sig: signal.signal(sig, lambda signum, frame: flag.__setitem__(0, True)) for sig in _STOP_SIGNALS}
    try:
        yield flag
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM (``kill``, a scheduler's preemption) stops training like Ctrl-C: with a checkpoint."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def _defer_sigint():
    """Hold Ctrl-C and SIGTERM back until the block ends, so a checkpoint never holds a half-done update. A
    signal whose handler is not the interrupting one (ignored, say, or the several-rank flag) is left alone."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    interrupting = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: _raise_interrupt}
    deferred = [sig for sig, handler in interrupting.items() if signal.getsignal(sig) is handler]
    received: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: received.append(signum)) for sig in deferred}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if received:
        raise KeyboardInterrupt


# --- the runner -----------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class TrainResult:
    run_dir: Path
    checkpoint: Path
    """The last checkpoint written."""
    iteration: int
    """Iterations completed."""
    interrupted: bool
    stats: dict
    """The statistics of the last iteration."""


class Runner:
    """Runs PPO on an env that follows the contract in this module's docstring: rollouts, updates, logging and
    checkpoints for one run folder. With several ranks (``dist``), each runs one on its own env; rank 0 alone
    writes and prints, and ``env_steps`` counts the worlds of all ranks."""

    def __init__(
        self,
        env,
        ppo_cfg: PPOConfig,
        runner_cfg: RunnerConfig,
        run_dir: str | Path,
        *,
        run_info: dict | None = None,
        console: Console | None = None,
        dist: Distributed | None = None,
    ):
        runner_cfg.validate()
        self.env = env
        self.device = torch.device(env.device)
        self.ppo_cfg, self.cfg = ppo_cfg, runner_cfg
        self.run_dir = Path(run_dir)
        self.run_info = dict(run_info or {})
        self.dist = dist or Distributed()
        self.console = console or Console(quiet=not self.dist.is_main)
        self.algo = PPO(ppo_cfg, env.num_envs, self.device, self.dist)
        self.iteration = 0
        """Iterations completed."""
        self.target_iterations = runner_cfg.num_iterations
        self.env_steps = 0
        self.resumed = False

    @property
    def checkpoint_dir(self) -> Path:
        return self.run_dir / "checkpoints"

    def checkpoint(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "layout_version": LAYOUT_VERSION,
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "stage_labels": STAGE_LABELS,
            "network": self.algo.spec.to_dict(),
            **self.algo.state_dict(),
            "iteration": self.iteration,
            "target_iterations": self.target_iterations,
            "env_steps": self.env_steps,
            "ppo_config": asdict(self.ppo_cfg),
            "runner_config": asdict(self.cfg),
            "run": self.run_info,
            "rng": _rng_state(),
            "saved_at": datetime.now().isoformat(timespec="seconds"),
            "nonprehensile_version": __version__,
        }

    def save(self, path: str | Path | None = None) -> Path:
        """Write a checkpoint (rank 0 only; every rank holds the same state) and return its path."""
        path = Path(path) if path is not None else self.checkpoint_dir / f"model_{self.iteration:06d}.pt"
        if self.dist.is_main:
            save_atomic(self.checkpoint(), path)
        return path

    def load(self, ckpt: dict | str | Path, *, restore_rng: bool = True) -> None:
        """Restore model, optimizer, schedules, counters and (by default) the RNG states from a checkpoint;
        IncompatibleCheckpointError if it was made for another layout or network."""
        source = str(ckpt) if not isinstance(ckpt, dict) else "checkpoint"
        if not isinstance(ckpt, dict):
            ckpt = read_checkpoint(ckpt)
        check_compatible(ckpt, self.algo.spec, source=source)
        try:
            self.algo.load_state_dict(ckpt)
        except (KeyError, RuntimeError, ValueError) as e:
            first = (str(e).strip().splitlines() or [""])[0][:160]
            raise IncompatibleCheckpointError(f"{source}: state does not fit this network ({first})") from None
        self.iteration = int(ckpt["iteration"])
        self.target_iterations = int(ckpt.get("target_iterations", self.target_iterations))
        self.env_steps = int(ckpt.get("env_steps", 0))
        self.resumed = True
        if restore_rng:
            _set_rng_state(ckpt["rng"])

    def learn(self, num_iterations: int | None = None) -> TrainResult:
        """Train until ``num_iterations`` iterations are completed in total (default: the config's, or the
        resumed checkpoint's target). Ctrl-C or SIGTERM writes a checkpoint and returns with
        ``interrupted=True`` (several ranks: at the end of the iteration it came in)."""
        from torch.utils.tensorboard import SummaryWriter

        if num_iterations is not None:
            self.target_iterations = num_iterations
        start = self.iteration
        env, algo, steps, dist = self.env, self.algo, self.ppo_cfg.steps_per_env, self.dist
        dist.broadcast_module_(algo.policy)  # a no-op after a resume (every rank loaded the same checkpoint)
        total_envs = sum(dist.all_gather(env.num_envs))
        writer = None
        if dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            writer = SummaryWriter(log_dir=str(self.run_dir), purge_step=start if self.resumed else None)
        episode = EpisodeStats(env.num_envs, self.device, getattr(env, "info_vector_names", None))
        counters = EnvCounters(env)
        interrupted, last_saved, stats = False, None, {}
        t_start = time.perf_counter()
        sigint = _sigint_sets_flag() if dist.enabled else contextlib.nullcontext([False])
        try:
            with (
                _sigterm_interrupts(),
                sigint as stop,
                _Display(self.console if dist.is_main else None, self.cfg.print_interval) as display,
            ):
                obs = env.reset()
                for it in range(start, self.target_iterations):
                    t0 = time.perf_counter()
                    algo.storage.step = 0  # a rollout cut short by Ctrl-C must not leave the next one offset
                    with torch.inference_mode():
                        for step in range(steps):
                            actions = algo.act(obs)
                            obs, reward, done, time_out, info = env.step(actions)
                            algo.record(reward, done, time_out, info.get("final_obs"))
                            episode.step(algo.storage.rewards[step], done, info)
                        algo.compute_returns(obs)
                    if self.device.type == "cuda":
                        torch.cuda.synchronize(self.device)  # once per iteration, for honest timings
                    t1 = time.perf_counter()
                    with _defer_sigint():  # an interrupt here saves after the update and its count
                        losses = algo.update(it)
                        self.iteration = it + 1
                        self.env_steps += steps * total_envs
                    t2 = time.perf_counter()
                    done_here = self.iteration - start
                    per_iteration = (time.perf_counter() - t_start) / done_here
                    stats = {
                        **episode.read(),
                        **counters.read(),
                        **losses,
                        "perf/steps_per_s": steps * env.num_envs / max(t2 - t0, 1e-9),
                        "perf/collection_s": t1 - t0,
                        "perf/learn_s": t2 - t1,
                        "perf/eta_s": per_iteration * (self.target_iterations - self.iteration),
                        "perf/env_steps": float(self.env_steps),
                    }
                    if dist.enabled:
                        gathered = dist.all_gather((stats, stop[0]))
                        stats = merge_rank_stats([s for s, _ in gathered])
                        interrupted = any(flag for _, flag in gathered)
                    if writer is not None:
                        for key, value in stats.items():
                            if math.isfinite(value):
                                writer.add_scalar(key, value, it)
                    stats.update(iteration=self.iteration, target_iterations=self.target_iterations)
                    if display is not None:
                        display.show(stats, final=self.iteration == self.target_iterations)
                    if (
                        interrupted
                        or self.iteration % self.cfg.save_interval == 0
                        or self.iteration == self.target_iterations
                    ):
                        last_saved = self.save()
                    if interrupted:
                        break
        except KeyboardInterrupt:
            interrupted = True
            last_saved = self.save()
        finally:
            if writer is not None:
                writer.close()
        if interrupted:
            self.console.print(
                f"interrupted at iteration {self.iteration}; checkpoint {last_saved}; "
                f"resume with: nonprehensile train --resume {self.run_dir}",
                highlight=False,
                soft_wrap=True,
            )
        if last_saved is None:  # nothing to do (already at the target)
            last_saved = self.save()
        return TrainResult(
            run_dir=self.run_dir, checkpoint=last_saved, iteration=self.iteration, interrupted=interrupted, stats=stats
        )


# --- `nonprehensile train` -----------------------------------------------------------------------------------------


_DEVICE_RE = re.compile(r"cuda(?::(\d+))?")


def resolve_device(device: str | None, local_rank: int = 0) -> str:
    """``cpu`` or ``cuda:N``; None picks ``cuda:<local_rank>`` where Warp and PyTorch both see a CUDA device, else
    the CPU, and ``cuda`` alone means ``cuda:<local_rank>`` (the GPU torchrun gives the rank; 0 without it)."""
    import warp as wp

    cuda_ok = wp.is_cuda_available() and torch.cuda.is_available()
    if device is None:
        device = "cuda" if cuda_ok else "cpu"
    d = device.strip().lower()
    if d == "cpu":
        return "cpu"
    m = _DEVICE_RE.fullmatch(d)
    if m is None:
        raise TrainSetupError(f"unknown device {device!r}; use cpu, cuda or cuda:N")
    if not cuda_ok:
        why = "Warp finds no CUDA driver" if not wp.is_cuda_available() else "this PyTorch build has no CUDA"
        raise TrainSetupError(f"device {device!r} is not available here ({why}); use --device cpu")
    index = int(m.group(1)) if m.group(1) is not None else local_rank
    count = min(wp.get_cuda_device_count(), torch.cuda.device_count())
    if index >= count:
        raise TrainSetupError(f"device {device!r} is not available: this machine has {count} CUDA device(s)")
    return f"cuda:{index}"


def create_env(
    num_envs: int,
    device: str,
    seed: int,
    robot: str,
    mid_task_share: float = 0.0,
    gamma: float = 0.995,
    env_overrides: tuple[tuple[str, str], ...] = (),
):
    """The task env for ``robot`` as training runs it (``env.training_config``: noise on, the curriculum, the
    shaping discount ``gamma`` = the learner's), with ``--set env.…`` overrides; tests replace this function."""
    from nonprehensile.env import make_env, training_config

    cfg = training_config(robot, mid_task_share=mid_task_share, gamma=gamma)
    cfg = apply_overrides(cfg, "env", list(env_overrides))
    return make_env(num_envs, device, seed, cfg)


def _check_run_name(name: str) -> None:
    if not name or name in (".", "..") or not re.fullmatch(r"[A-Za-z0-9._+=@-]+", name):
        raise TrainSetupError(f"--run-name {name!r}: use letters, digits and . _ - + = @ only (no spaces or /)")


@dataclass(frozen=True, kw_only=True)
class _RunPlan:
    """What rank 0 makes of the flags and the file system, the same for every rank."""

    run_dir: Path
    ppo_cfg: PPOConfig
    runner_cfg: RunnerConfig
    seed: int
    done_iterations: int
    target: int | None
    ckpt: dict | None
    ckpt_path: Path | None
    env_overrides: tuple[tuple[str, str], ...] = ()


def train(
    *,
    envs: int | None = None,
    device: str | None = None,
    iterations: int | None = None,
    seed: int | None = None,
    run_name: str | None = None,
    resume: str | None = None,
    robot: str = "iiwa7",
    log_root: str | Path = "runs",
    save_interval: int | None = None,
    mid_task_share: float | None = None,
    overrides: tuple[str, ...] = (),
    ppo_cfg: PPOConfig | None = None,
    console: Console | None = None,
    err_console: Console | None = None,
    env_factory=None,
) -> TrainResult:
    """``nonprehensile train``: check every input (TrainSetupError / CheckpointError, nothing written yet), make
    or reuse the run folder, train. ``iterations`` is the total the run should reach (a resumed run keeps its
    target unless given). On resume the PPO config is the checkpoint's; the env seed is offset by the
    iterations done so the resumed run does not replay its first throws. ``env_factory`` (default
    ``create_env``) makes the env.

    Under torchrun (WORLD_SIZE > 1) every rank calls this with the same arguments: ``envs`` worlds per rank on
    ``cuda:LOCAL_RANK`` (or the CPU), seeds offset by ``RANK_SEED_STRIDE * rank``; rank 0 reads the checkpoint,
    decides and writes the run folder, the other ranks get its decisions and print nothing (an error there is
    ``QuietExit``; rank 0 reports it)."""
    dist = Distributed.from_environment()
    if not dist.is_main:
        console, err_console = Console(quiet=True), Console(stderr=True, quiet=True)
    console = console or Console()
    err_console = err_console or Console(stderr=True)
    try:
        _check_flags(envs, iterations, save_interval, robot, device, run_name, dist)
        if dist.enabled:
            device = resolve_device(device, dist.local_rank)
            dist.init_process_group(device)
        plan = dist.run_on_main(
            lambda: _plan_run(iterations, seed, run_name, resume, log_root, save_interval, ppo_cfg, mid_task_share,
                              overrides)
        )  # fmt: skip
        device = resolve_device(device, dist.local_rank)  # after the checks that need no Warp (it prints a banner)

        if envs is None:
            envs = GPU_DEFAULT_ENVS if device.startswith("cuda") else CPU_DEFAULT_ENVS
            if not device.startswith("cuda"):
                err_console.print(
                    f"warning: no CUDA device; training on the CPU with {envs} worlds (a smoke run; pass --envs to "
                    "change)",
                    highlight=False,
                    soft_wrap=True,
                )

        rank_seed = plan.seed + RANK_SEED_STRIDE * dist.rank
        seed_everything(rank_seed + plan.done_iterations)  # rank 0 of a resumed run then restores its RNG state
        make_env = env_factory or create_env
        extra = {"env_overrides": plan.env_overrides} if plan.env_overrides else {}
        env = make_env(envs, device, rank_seed + plan.done_iterations, robot,
                       mid_task_share=plan.runner_cfg.mid_task_share, gamma=plan.ppo_cfg.gamma, **extra)  # fmt: skip
        try:
            run_info = {"name": plan.run_dir.name, "seed": plan.seed, "num_envs": envs, "device": device,
                        "robot": robot, "ranks": dist.world_size}  # fmt: skip
            runner = Runner(env, plan.ppo_cfg, plan.runner_cfg, plan.run_dir, run_info=run_info, console=console,
                            dist=dist)  # fmt: skip
            if plan.ckpt is not None:
                runner.load(plan.ckpt, restore_rng=dist.is_main)
                runner.target_iterations = plan.target
            if dist.is_main:
                _write_run_config(runner, plan.ckpt_path)
            where = f"{envs} worlds on {device}" + (
                f", the same on each of {dist.world_size} ranks" if dist.enabled else ""
            )
            console.print(f"run folder {plan.run_dir} ({where})", highlight=False, soft_wrap=True)
            return runner.learn(runner.target_iterations)
        finally:
            close = getattr(env, "close", None)
            if callable(close):
                close()
    except (TrainSetupError, CheckpointError):
        if dist.is_main:
            raise
        raise QuietExit(2) from None
    finally:
        dist.close()


def check_train(
    *,
    envs: int | None = None,
    device: str | None = None,
    iterations: int | None = None,
    seed: int | None = None,
    run_name: str | None = None,
    resume: str | None = None,
    robot: str = "iiwa7",
    log_root: str | Path = "runs",
    save_interval: int | None = None,
    mid_task_share: float | None = None,
    overrides: tuple[str, ...] = (),
    ppo_cfg: PPOConfig | None = None,
) -> None:
    """The checks of ``train`` that need neither Warp nor the other ranks, writing nothing: ``--gpus`` runs them
    before it starts torchrun, so that a bad flag is one line rather than a failure report of every process."""
    _check_flags(envs, iterations, save_interval, robot, device, run_name, Distributed())
    _plan_run(iterations, seed, run_name, resume, log_root, save_interval, ppo_cfg, mid_task_share, overrides)


def _check_flags(envs, iterations, save_interval, robot, device, run_name, dist: Distributed) -> None:
    """The checks that need neither the file system nor Warp."""
    from nonprehensile.robots import get_robot

    if envs is not None and envs < 1:
        raise TrainSetupError(f"--envs must be at least 1, got {envs}")
    if iterations is not None and iterations < 1:
        raise TrainSetupError(f"--iterations must be at least 1, got {iterations}")
    if save_interval is not None and save_interval < 1:
        raise TrainSetupError(f"--save-interval must be at least 1, got {save_interval}")
    try:
        get_robot(robot)
    except ValueError as e:
        raise TrainSetupError(str(e)) from None
    d = None if device is None else device.strip().lower()
    if d is not None and d != "cpu" and not _DEVICE_RE.fullmatch(d):
        raise TrainSetupError(f"unknown device {device!r}; use cpu, cuda or cuda:N")
    if dist.enabled and d is not None and d not in ("cpu", "cuda"):
        raise TrainSetupError(f"--device {device!r} under torchrun: each rank takes cuda:LOCAL_RANK; pass cuda or cpu")
    if run_name is not None:
        _check_run_name(run_name)


def _plan_run(
    iterations, seed, run_name, resume, log_root, save_interval, ppo_cfg, mid_task_share=None, overrides=()
) -> _RunPlan:
    """The run folder, the checkpoint to resume and the configs; raises before anything is written. A resumed run
    keeps its curriculum share unless given. ``overrides``: ``--set section.field=value`` strings for the sections
    ``ppo``, ``runner`` and ``env`` (the env's, applied by the env factory), applied last."""
    log_root = Path(log_root)
    ckpt, ckpt_path = None, None
    if resume is not None:
        ckpt_path = resolve_resume(resume, log_root)
        ckpt = read_checkpoint(ckpt_path)
        ppo_cfg = _config_from_dict(PPOConfig, ckpt.get("ppo_config", {}))
        check_compatible(ckpt, NetworkSpec.from_config(ppo_cfg), source=str(ckpt_path))
        done_iterations = int(ckpt["iteration"])
        target = iterations if iterations is not None else int(ckpt.get("target_iterations", 0))
        if target <= done_iterations:
            raise TrainSetupError(
                f"{ckpt_path} has already completed {done_iterations} iterations; pass --iterations above that"
            )
        if seed is None:
            seed = int(ckpt.get("run", {}).get("seed", 1))
    else:
        done_iterations = 0
        target = iterations
    ppo_cfg = ppo_cfg or PPOConfig()
    try:
        defaults = RunnerConfig()
        if mid_task_share is None:
            resumed = (ckpt or {}).get("runner_config", {})
            mid_task_share = float(resumed.get("mid_task_share", defaults.mid_task_share))
        runner_cfg = RunnerConfig(
            num_iterations=target or defaults.num_iterations,
            save_interval=save_interval or defaults.save_interval,
            log_root=str(log_root),
            mid_task_share=mid_task_share,
        )
        runner_cfg.validate()
        ppo_cfg.validate()
        sets = parse_overrides(overrides)
        unknown = sorted(set(sets) - {"ppo", "runner", "env"})
        if unknown:
            raise ConfigError(f"--set {unknown[0]}.…: unknown section; use ppo, runner or env")
        ppo_cfg = apply_overrides(ppo_cfg, "ppo", sets.get("ppo", []))
        runner_cfg = apply_overrides(runner_cfg, "runner", sets.get("runner", []))
        env_overrides = tuple(sets.get("env", []))
        if env_overrides:  # checked now against the training config, so that a typo fails before anything runs
            from nonprehensile.env import training_config

            apply_overrides(training_config(), "env", list(env_overrides))
    except ConfigError as e:
        raise TrainSetupError(str(e)) from None

    # Resuming a run's own checkpoint continues in its folder; otherwise a new folder that must not exist yet.
    if ckpt_path is not None and run_name is None and ckpt_path.parent.name == "checkpoints":
        run_dir = ckpt_path.parent.parent
    else:
        run_name = run_name or datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
        run_dir = log_root / run_name
        if run_dir.exists():
            raise TrainSetupError(f"run folder {run_dir} already exists; pick another --run-name or --resume it")
    return _RunPlan(
        run_dir=run_dir,
        ppo_cfg=ppo_cfg,
        runner_cfg=runner_cfg,
        seed=1 if seed is None else seed,
        done_iterations=done_iterations,
        target=target,
        ckpt=ckpt,
        ckpt_path=ckpt_path,
        env_overrides=env_overrides,
    )


def _write_run_config(runner: Runner, resumed_from: Path | None) -> None:
    runner.run_dir.mkdir(parents=True, exist_ok=True)
    path = runner.run_dir / "config.json"
    session = {
        **runner.run_info,
        "started": datetime.now().isoformat(timespec="seconds"),
        "command": sys.argv,
        "from_iteration": runner.iteration,
        "target_iterations": runner.target_iterations,
    }
    if resumed_from is not None and path.is_file():
        try:
            config = json.loads(path.read_text())
        except (OSError, ValueError):
            config = {}
        config.setdefault("resumed", []).append({**session, "checkpoint": str(resumed_from)})
    else:
        env_cfg = getattr(runner.env, "cfg", None)  # Env.cfg; a test env may have none
        config = {
            "run": session,
            "resumed_from": None if resumed_from is None else str(resumed_from),
            "layout_version": LAYOUT_VERSION,
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "network": runner.algo.spec.to_dict(),
            "ppo": asdict(runner.ppo_cfg),
            "runner": asdict(runner.cfg),
            "env": asdict(env_cfg) if dataclasses.is_dataclass(env_cfg) else None,
            "versions": {"nonprehensile": __version__, "torch": torch.__version__, "python": sys.version.split()[0]},
        }
    _write_json_atomic(config, path)
