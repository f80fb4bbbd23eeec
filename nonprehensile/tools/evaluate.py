"""``nonprehensile eval``: deterministic policy episodes on evaluation seeds, per-stage success rates with 95%
Wilson intervals, episode ends by cause and the throw-back accuracy.

Every episode starts with a throw (the env's reset throws), or with ``--start-stage`` in a later stage as the
training curriculum starts it, so that each skill can be measured alone. ``episodes`` are counted exactly and
without a bias towards short episodes: world w contributes its first ``episodes // N`` (+1 for the first
``episodes % N`` worlds) episodes and whatever it plays after its quota is ignored; taking the first episodes
to end over all worlds would favour early failures. The env seed is ``seed + EVAL_SEED_OFFSET``, far from the
training seeds (the run's seed plus the iterations done).

The JSON file (``--json``) holds::

    checkpoint        str    the checkpoint evaluated (null for a scripted policy)
    policy            str    checkpoint, expert or scripted (``--policy``)
    robot             str    the robot it was trained for (the checkpoint's run record)
    layout_version    str    observation layout of the checkpoint
    episodes          int    episodes counted (= --episodes)
    worlds            int    simulated worlds
    seed, env_seed    int    --seed, and the env seed it gives (seed + 1_000_000)
    device            str
    start_stage       str    the stage every episode started in (C: a throw; S, MT, HT, TB: the ball at rest on
                             the tray, as the training curriculum starts them)
    noise             bool   training's observation and action noise was on (``--noise``)
    control_steps     int    control steps simulated (per world)
    wall_time_s       float
    stages            {label: {reached: int, rate: float, ci95: [lo, hi]}} for C, S, H, MT, HT, TB: the share of
                      episodes that reached the stage (the start stage and those before it: all of them)
    success           {count: int, rate: float, ci95: [lo, hi]}: the whole sequence, throw back included
    ends              {label: {count: int, rate: float}}: how the episodes ended, one of each Termination cause
                      (non_finite … throw_failed), success or time_out; the counts add up to ``episodes``
    throw_back        {throws: int, successes: int, distance_m, short_m: {median, p90: float | null},
                      landing_median_m: [x, y] | null}: over the episodes whose ball was released in TB, where its
                      free flight lands on the floor (median of x and y), how far that is from the release point
                      towards the thrower, and how far short of the thrower (the launch point) it lands; null
                      without throws
    episode_length_s  {mean: float, median: float}
Rates are shares in [0, 1].
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from nonprehensile.inputs import (
    EVAL_GPU_ENVS,
    InputError,
    check_writable,
    default_envs,
    resolve_checkpoint,
    resolve_device,
    write_results,
)
from nonprehensile.kernels.terminations import Termination
from nonprehensile.layout import LAYOUT_VERSION, NUM_STAGES, STAGE_LABELS, Stage
from nonprehensile.policies import (
    POLICIES,
    StudentEnsemble,
    Teacher,
    checkpoint_robot,
    load_policy,
    read_checkpoint,
    scripted_actor,
    trained_env_config,
)

EVAL_SEED_OFFSET = 10**6
"""Added to ``--seed`` for the env: training seeds are small (the run's seed plus its iterations)."""
EPISODE_RECORD_BYTES = 108
"""What ``run_episodes`` keeps of one episode: three int64, five float32 (the throw's landing, distance and shortfall)
and three flags (47 bytes), and as much again when the records are copied out at the end."""


class EvalError(InputError):
    """Bad input to ``eval`` (a flag, a path); the CLI prints one line."""


# --- the env a policy runs in -------------------------------------------------------------------------------------


def env_config(trained, start_stage: Stage = Stage.CATCH, noise: bool = False):
    """The env config play and eval run a policy in: ``trained`` (the EnvConfig it was trained with, every
    ``--set env.…`` of the run included) without training's observation and action noise unless ``noise``, and
    with every episode a throw, or with ``start_stage`` every episode starting there as the training curriculum
    starts it (the ball at rest on the tray). Tests replace it to shorten episodes."""
    cfg = trained
    if not noise:
        cfg = dataclasses.replace(cfg, observation=dataclasses.replace(cfg.observation, noise_scale=0.0),
                                  action_noise_std=0.0)  # fmt: skip
    if start_stage == Stage.CATCH:
        return dataclasses.replace(cfg, mid_task_share=0.0)
    return dataclasses.replace(cfg, mid_task_share=1.0, mid_task_stages=(int(start_stage),))


def checkpoint_env_config(ckpt: dict, start_stage: Stage = Stage.CATCH, noise: bool = False, source: str = ""):
    """The env config of a checkpoint for play, eval, export and deploy-sim: what it was trained with
    (``trained_env_config``; a checkpoint from before that record: ``training_config`` for its robot) made an
    evaluation by ``env_config``."""

    return env_config(trained_env_config(ckpt, source or "checkpoint"), start_stage, noise)


START_STAGES = tuple(label for label in STAGE_LABELS if label != STAGE_LABELS[Stage.HOVER])
"""What ``--start-stage`` takes: H is not one (its hover point is where S ends)."""


def parse_stage(label: str) -> Stage:
    """A stage an episode can start in from its label (C, S, MT, HT, TB; any case); EvalError naming them
    otherwise."""
    key = label.strip().upper()
    if key == STAGE_LABELS[Stage.HOVER]:
        # the curriculum has no H start: H needs the hover point where S ended
        raise EvalError(
            f"--start-stage H: episodes cannot start in H (its hover point is where S ends); use S, or one of "
            f"{', '.join(START_STAGES)}"
        )
    if key not in START_STAGES:
        raise EvalError(f"--start-stage {label!r}: use one of {', '.join(START_STAGES)}")
    return Stage(STAGE_LABELS.index(key))


# --- statistics ----------------------------------------------------------------------------------------------------


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial share (95% for the default z); (0, 1) without trials."""
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    z2 = z * z
    denom = 1.0 + z2 / trials
    centre = (p + z2 / (2.0 * trials)) / denom
    half = z * math.sqrt(p * (1.0 - p) / trials + z2 / (4.0 * trials * trials)) / denom
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)
    hi = 1.0 if successes >= trials else min(1.0, centre + half)
    return lo, hi


class EpisodeTracker:
    """Per-world values of the episodes that end at each step, on the env's device without a host sync.

    The env resets finished worlds inside ``step``; this reads what survives the reset:
    ``cause`` and ``success`` (written by the termination kernel, not touched by the reset), the step's
    ``stage_prev`` and ``completed`` (the highest stage reached = max over the episode's steps of the stage
    after the update), and the throw back of the episode that ended (``env.views.last_threw`` and the landing,
    distance and shortfall beside it)."""

    def __init__(self, env):
        self.env = env
        n, dev = env.num_envs, env.device
        self._stage_prev = env.views.stage_prev
        self._completed = env.views.completed
        self._throw_result = env.views.throw_result
        self.max_reached = torch.zeros(n, dtype=torch.int64, device=dev)
        self.length = torch.zeros(n, dtype=torch.int64, device=dev)

    def update(self, done: torch.Tensor, time_out: torch.Tensor) -> dict[str, torch.Tensor]:
        """Call right after each ``env.step``; (N,) tensors of the episode that ended, valid where ``done``:
        ``reached`` (highest stage id), ``cause`` (Termination id), ``success``, ``time_out``, ``threw`` (bool),
        ``throw_landing`` (N, 3), ``throw_distance``, ``throw_short`` (m; 0 without a throw) and ``length``
        (control steps)."""
        env = self.env
        completed = self._completed.long()
        reached_now = torch.maximum(
            self._stage_prev.long(), torch.where(completed >= 0, (completed + 1).clamp(max=NUM_STAGES - 1), 0)
        )
        self.max_reached = torch.maximum(self.max_reached, reached_now)
        self.length += 1

        threw = done & (self._throw_result != 0)
        out = {
            "reached": self.max_reached.clone(),
            "cause": env.views.cause.long(),
            "success": env.views.success != 0,
            "time_out": time_out.clone(),
            "threw": threw,
            "throw_landing": torch.where(threw[:, None], env.views.last_throw_landing, 0.0).float(),
            "throw_distance": torch.where(threw, env.views.last_throw_distance, 0.0).float(),
            "throw_short": torch.where(threw, env.views.last_throw_short, 0.0).float(),
            "length": self.length.clone(),
        }
        self.max_reached = torch.where(done, 0, self.max_reached)
        self.length = torch.where(done, 0, self.length)
        return out


# --- the evaluation ------------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class EpisodeRecords:
    """One entry per counted episode (NumPy, host)."""

    reached: np.ndarray
    cause: np.ndarray
    success: np.ndarray
    time_out: np.ndarray
    threw: np.ndarray
    throw_landing: np.ndarray
    throw_distance: np.ndarray
    throw_short: np.ndarray
    length: np.ndarray


PROGRESS_LINE_S = 5.0
"""Without a terminal (a log file, a pipe), ``run_episodes`` prints its count this often."""


def run_episodes(
    env, actor, episodes: int, max_steps: int | None = None, progress: Console | None = None
) -> tuple[EpisodeRecords, int]:
    """Deterministic episodes (the actor's mean action) until every world has played its quota; returns the
    records and the control steps simulated. ``progress``: a console to show a progress bar of the episodes
    counted on (at the host sync every 32 steps; not on a terminal, a line every ``PROGRESS_LINE_S`` seconds)."""
    n, dev = env.num_envs, env.device
    quota = torch.full((n,), episodes // n, dtype=torch.int64, device=dev)
    quota[: episodes % n] += 1
    q_max = int(quota.max())
    if max_steps is None:
        max_steps = q_max * int(env.cfg.termination.time_out_steps) + 1
    rows = torch.arange(n, device=dev)
    count = torch.zeros(n, dtype=torch.int64, device=dev)
    keys = ("reached", "cause", "success", "time_out", "threw", "throw_landing", "throw_distance", "throw_short",
            "length")  # fmt: skip
    store = {
        "reached": torch.zeros((n, q_max), dtype=torch.int64, device=dev),
        "cause": torch.zeros((n, q_max), dtype=torch.int64, device=dev),
        "success": torch.zeros((n, q_max), dtype=torch.bool, device=dev),
        "time_out": torch.zeros((n, q_max), dtype=torch.bool, device=dev),
        "threw": torch.zeros((n, q_max), dtype=torch.bool, device=dev),
        "throw_landing": torch.zeros((n, q_max, 3), device=dev),
        "throw_distance": torch.zeros((n, q_max), device=dev),
        "throw_short": torch.zeros((n, q_max), device=dev),
        "length": torch.zeros((n, q_max), dtype=torch.int64, device=dev),
    }
    tracker = EpisodeTracker(env)
    obs = env.reset()
    steps = 0
    bar, t0 = None, time.perf_counter()
    last_line = t0
    if progress is not None and progress.is_terminal:
        bar = Progress(TextColumn("episodes"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                       TimeRemainingColumn(), console=progress, transient=True)  # fmt: skip
        task = bar.add_task("episodes", total=episodes)
        bar.start()
    with torch.inference_mode():
        while steps < max_steps:
            obs, _, done, time_out, _ = env.step(actor(obs))
            steps += 1
            ended = tracker.update(done, time_out)
            keep = done & (count < quota)
            col = count.clamp(max=q_max - 1)
            for k in keys:
                mask = keep if store[k].dim() == 2 else keep[:, None]
                store[k][rows, col] = torch.where(mask, ended[k].to(store[k].dtype), store[k][rows, col])
            count += keep.long()
            if steps % 32 == 0:  # one host sync every 32 steps
                if bar is not None:
                    bar.update(task, completed=int(count.sum()))
                elif progress is not None and time.perf_counter() - last_line >= PROGRESS_LINE_S:
                    last_line = time.perf_counter()
                    progress.print(f"episodes {int(count.sum()):,}/{episodes:,} after {last_line - t0:.0f} s",
                                   highlight=False)  # fmt: skip
                if bool((count >= quota).all()):
                    break
    if bar is not None:
        bar.stop()
    counted = count.cpu().numpy()
    if (counted < quota.cpu().numpy()).any():
        raise EvalError(f"the episodes did not end within {max_steps} control steps ({int(counted.sum())} counted)")
    mask = np.arange(q_max)[None, :] < counted[:, None]
    host = {k: store[k].cpu().numpy()[mask] for k in keys}
    return EpisodeRecords(**host), steps


def summarize(records: EpisodeRecords, control_dt: float) -> dict:
    """The statistics of the JSON file (module docstring) from the per-episode records."""
    n = int(records.reached.shape[0])
    stages = {}
    for stage in Stage:
        k = int((records.reached >= stage).sum())
        stages[STAGE_LABELS[stage]] = {"reached": k, "rate": k / n, "ci95": list(wilson_interval(k, n))}
    wins = int(records.success.sum())
    ends = {}
    for cause in list(Termination)[1:]:
        c = int((records.cause == cause).sum())
        ends[cause.name.lower()] = {"count": c, "rate": c / n}
    t_out = int(records.time_out.sum())
    ends["success"] = {"count": wins, "rate": wins / n}
    ends["time_out"] = {"count": t_out, "rate": t_out / n}
    threw = records.threw.astype(bool)
    throw = {"throws": int(threw.sum()), "successes": int((records.success & threw).sum())}
    for key, values in (("distance_m", records.throw_distance), ("short_m", records.throw_short)):
        v = values[threw].astype(np.float64)
        throw[key] = (
            {"median": float(np.median(v)), "p90": float(np.percentile(v, 90))}
            if v.size
            else {"median": None, "p90": None}
        )
    landing = records.throw_landing[threw].astype(np.float64)
    throw["landing_median_m"] = np.median(landing[:, :2], axis=0).tolist() if landing.size else None
    lengths = records.length.astype(np.float64) * control_dt
    return {
        "stages": stages,
        "success": {"count": wins, "rate": wins / n, "ci95": list(wilson_interval(wins, n))},
        "ends": ends,
        "throw_back": throw,
        "episode_length_s": {"mean": float(lengths.mean()), "median": float(np.median(lengths))},
    }


_SET_WHY = " (eval and play run an env and a policy: the checkpoint's, or the expert with its gains)"


def with_env_overrides(cfg, overrides: tuple[str, ...] | list[str] = ()):
    """``cfg`` (an EnvConfig) with ``--set env.…=value`` overrides applied and checked (ConfigError, one line);
    eval and play run an env, so ``env`` is their section (and ``expert``, read by ``expert_overrides``)."""
    from nonprehensile.config import ConfigError, apply_overrides, parse_overrides

    sets = parse_overrides(list(overrides), ("env", "expert"), _SET_WHY)
    if any(path == "sim.robot" for path, _ in sets.get("env", [])):
        raise ConfigError("--set env.sim.robot: the robot is the checkpoint's (a policy runs on the robot it learned)")
    return apply_overrides(cfg, "env", sets["env"]) if sets.get("env") else cfg


def expert_overrides(overrides: tuple[str, ...] | list[str], policy: str):
    """The expert's gains with ``--set expert.…=value`` applied (an ``ExpertConfig``), None without them;
    ConfigError for them with another ``--policy`` than ``expert``."""
    from nonprehensile.config import ConfigError, ExpertConfig, apply_overrides, parse_overrides

    sets = parse_overrides(list(overrides), ("env", "expert"), _SET_WHY)
    if not sets.get("expert"):
        return None
    if policy != "expert":
        raise ConfigError(f"--set expert.…: the expert's gains; this runs --policy {policy}, not --policy expert")
    return apply_overrides(ExpertConfig(), "expert", sets["expert"])


def evaluate(
    *,
    checkpoint: str | Path | None = None,
    policy: str = "checkpoint",
    robot: str = "iiwa7",
    episodes: int = 1000,
    seed: int = 0,
    envs: int | None = None,
    device: str | None = None,
    json_out: str | Path | None = None,
    start_stage: str = "C",
    noise: bool = False,
    overrides: tuple[str, ...] = (),
    config=None,
    console: Console | None = None,
) -> dict:
    """``nonprehensile eval``: check the inputs (EvalError / CheckpointError / TrainSetupError / ConfigError, nothing
    run yet), run ``episodes`` deterministic episodes of ``policy`` (a checkpoint's actor in the env it trained in, or
    a scripted policy on ``robot``) from ``start_stage`` (C: a throw) with ``overrides`` (``env.field=value``
    strings) applied, print a table, write ``json_out``; returns the JSON's dict."""
    console = console or Console()
    stage = parse_stage(start_stage)
    if episodes < 1:
        raise EvalError(f"--episodes must be at least 1, got {episodes}")
    if envs is not None and envs < 1:
        raise EvalError(f"--envs must be at least 1, got {envs}")
    if json_out is not None:
        check_writable(json_out, "--json")
    if policy not in POLICIES:
        raise EvalError(f"--policy {policy!r}: use {' or '.join(POLICIES)}")
    if policy != "checkpoint" and checkpoint is not None:
        raise EvalError(f"--policy {policy} takes no --checkpoint")
    students = []  # --checkpoint A,B,…: the mean of their actors, a teacher of train --teacher A,B,…
    if policy == "checkpoint":
        path, *students = [resolve_checkpoint(c) for c in (str(checkpoint).split(",") if checkpoint else [None])]
        ckpt = read_checkpoint(path)
        cfg = config if config is not None else checkpoint_env_config(ckpt, stage, noise, str(path))
        layout = ckpt["layout_version"]
        for other in students:
            if checkpoint_robot(read_checkpoint(other)) != checkpoint_robot(ckpt):
                raise EvalError(f"--checkpoint {other}: trained on another robot than {path}")
    else:
        from nonprehensile.config import training_config

        path, layout, ckpt = None, LAYOUT_VERSION, {}
        cfg = config if config is not None else env_config(training_config(robot), stage, noise)
    cfg = with_env_overrides(cfg, overrides)
    expert = expert_overrides(overrides, policy)
    robot = cfg.sim.robot
    device = resolve_device(device)
    actor = None
    if students:
        actor = StudentEnsemble.from_files([path, *students], device)
    elif path is not None:
        actor = load_policy(path, device)
    num_envs = min(envs or default_envs(device, EVAL_GPU_ENVS), episodes)
    if envs is not None and envs > episodes:
        console.print(f"note: --envs {envs:,} is more than --episodes {episodes:,}: {num_envs:,} worlds run",
                      highlight=False)  # fmt: skip

    from nonprehensile.sim.memory import check_fits, check_worlds_fit
    from nonprehensile.startup import announce_compile
    from nonprehensile.task.env import make_env

    check_worlds_fit(num_envs, device)
    check_fits(episodes * EPISODE_RECORD_BYTES, device, f"--episodes {episodes:,}: the records of that many episodes")
    env_seed = seed + EVAL_SEED_OFFSET
    announce_compile(device)
    env = make_env(num_envs, device, env_seed, cfg)
    if actor is None:
        actor = scripted_actor(policy, env, expert)
    t0 = time.perf_counter()
    records, steps = run_episodes(env, actor, episodes, progress=console)
    wall = time.perf_counter() - t0
    result = {
        "checkpoint": ",".join(str(p) for p in [path, *students]) if path is not None else None,
        "policy": policy,
        "robot": robot,
        "layout_version": layout,
        "episodes": episodes,
        "worlds": num_envs,
        "seed": seed,
        "env_seed": env_seed,
        "device": device,
        "start_stage": STAGE_LABELS[stage],
        "noise": noise,
        "overrides": list(overrides),
        "control_steps": steps,
        "wall_time_s": wall,
        "trained": ckpt.get("record"),
        **summarize(records, env.control_dt),
    }
    print_report(result, console)
    if json_out is not None:
        write_results(result, json_out)
    return result


def print_report(r: dict, console: Console, run: str | None = None) -> None:
    """The stage table, the episode ends and the throw of one eval; ``run`` names which run it was (deploy-sim
    prints two)."""
    start = r.get("start_stage", "C")
    start = "from a throw" if start == "C" else f"from {start} starts"
    noise = ", noise on" if r.get("noise") else ""
    names = [Path(c).name for c in (r.get("checkpoint") or "").split(",") if c]
    who = f"the {r.get('policy', 'checkpoint')} policy" if not names else names[0]
    if len(names) > 1:
        who = f"the mean of {len(names)} checkpoints' actors"
    title = f"{r['episodes']} episodes {start} of {who} ({r['robot']}, {r['worlds']} worlds{noise})"
    if run is not None:
        title = f"{run}: {title}"
    table = Table(title=title, title_justify="left")
    table.add_column("stage reached")
    table.add_column("episodes", justify="right")
    table.add_column("rate", justify="right")
    table.add_column("95% CI", justify="right")
    for label, s in r["stages"].items():
        lo, hi = s["ci95"]
        table.add_row(label, str(s["reached"]), f"{s['rate']:.3f}", f"[{lo:.3f}, {hi:.3f}]")
    s = r["success"]
    table.add_row("success", str(s["count"]), f"{s['rate']:.3f}", f"[{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}]")
    console.print(table)
    trained = r.get("trained")
    if trained:  # the shipped policy says how it was made
        teacher = Teacher.from_record(trained)
        distilled = ""
        if teacher is not None:
            distilled = f" ({trained['distill_iterations']} of them distilling {teacher.describe()})"
        console.print(
            f"trained: {trained['iterations']} iterations{distilled}, {trained['env_steps']:,} env steps, "
            f"{trained['wall_time_s'] / 60:.0f} min on {trained['machine']}"
        )
    ends = Table(title="episode ends", title_justify="left")
    ends.add_column("end")
    ends.add_column("episodes", justify="right")
    ends.add_column("rate", justify="right")
    for label, e in r["ends"].items():
        if e["count"]:
            ends.add_row(label, str(e["count"]), f"{e['rate']:.3f}")
    console.print(ends)
    tb = r["throw_back"]
    if tb["throws"]:
        d, short = tb["distance_m"], tb["short_m"]
        console.print(
            f"throw back: {tb['throws']} throws, {tb['successes']} successes; thrown towards the thrower median "
            f"{d['median']:.2f} m (90th percentile {d['p90']:.2f} m), landing short of the thrower median "
            f"{short['median']:.2f} m (90th percentile {short['p90']:.2f} m)",
            highlight=False,
        )
    else:
        console.print("throw back: no episode reached the throw", highlight=False)
    console.print(
        f"mean episode {r['episode_length_s']['mean']:.2f} s; {r['control_steps']} control steps in "
        f"{r['wall_time_s']:.1f} s (seed {r['seed']}, env seed {r['env_seed']})",
        highlight=False,
    )
