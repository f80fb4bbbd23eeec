"""``nonprehensile play``: a policy's deterministic episodes (or a scripted policy's), shown in Rerun (a spawned viewer
or an ``.rrd`` file), written as a USD stage with time samples, and/or rendered offscreen into an MP4 or GIF (the
worlds side by side, no display needed). Every input is checked before anything is built; then the episodes run
and each control step's frame of the selected worlds goes to every output (``viz.py``: Rerun and USD;
``video.py``: the video)."""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from rich.console import Console

from nonprehensile.config import training_config
from nonprehensile.inputs import InputError, check_writable, resolve_checkpoint, resolve_device
from nonprehensile.policies import POLICIES, load_policy, read_checkpoint, scripted_actor
from nonprehensile.sim.throwback import release_reference
from nonprehensile.tools import evaluate
from nonprehensile.tools import video as video_mod
from nonprehensile.tools.viz import (
    USD_SUFFIXES,
    FrameGrabber,
    RerunLogger,
    UsdRecorder,
    episode_end,
    viewer_available,
    world_bodies,
)

DEFAULT_RRD = "play.rrd"
"""Written by ``--log-rerun`` where no viewer can open and no ``--rrd`` was given."""


class PlayError(InputError):
    """Bad input to ``play`` (a flag, a path); the CLI prints one line."""


@dataclass(frozen=True, kw_only=True)
class PlayResult:
    steps: int
    """Control steps simulated."""
    episodes: dict[int, int]
    """Episodes finished per selected world."""
    rrd: Path | None
    usd: Path | None
    spawned: bool
    """Whether a Rerun viewer was spawned."""
    video: Path | None = None
    frames: int = 0
    """Video frames written."""


@dataclass(kw_only=True)
class _Outputs:
    """Where the episodes go, checked: a viewer to spawn, files to write."""

    spawn: bool
    rrd: Path | None
    usd: Path | None
    video: Path | None = None


def play(
    *,
    checkpoint: str | Path | None = None,
    policy: str = "checkpoint",
    envs: int | None = None,
    worlds: list[int] | tuple[int, ...] = (0,),
    log_rerun: bool = False,
    rrd: str | Path | None = None,
    usd: str | Path | None = None,
    video: str | Path | None = None,
    fps: float | None = None,
    video_size: tuple[int, int] | None = None,
    episodes: int = 1,
    device: str | None = None,
    seed: int = 0,
    max_steps: int | None = None,
    overrides: tuple[str, ...] = (),
    config=None,
    console: Console | None = None,
) -> PlayResult:
    """``nonprehensile play``: check the inputs (PlayError / VideoError / CheckpointError / InputError, nothing
    written yet), then run the policy (a checkpoint's deterministic actor, or with ``policy="scripted"`` the scripted
    catcher on the iiwa 7) until each selected world has finished ``episodes`` episodes (or ``max_steps`` control
    steps), logging them to Rerun, USD and/or a video file. Throws come from ``seed`` + EVAL_SEED_OFFSET (never seen
    in training)."""
    from nonprehensile.sim.memory import check_worlds_fit
    from nonprehensile.sim.robots import get_robot
    from nonprehensile.startup import announce_compile
    from nonprehensile.task.env import make_env

    console = console or Console()
    worlds = list(dict.fromkeys(int(w) for w in worlds))
    num_envs = _check_flags(policy, checkpoint, worlds, episodes, envs, max_steps)
    out = _check_outputs(log_rerun, rrd, usd, console)
    path, cfg = None, config
    if policy == "checkpoint":
        path = resolve_checkpoint(checkpoint)
        ckpt = read_checkpoint(path)
        cfg = cfg or evaluate.checkpoint_env_config(ckpt, source=str(path))
    cfg = evaluate.with_env_overrides(cfg or evaluate.env_config(training_config("iiwa7")), overrides)
    expert = evaluate.expert_overrides(overrides, policy)
    fps = video_mod.DEFAULT_FPS if fps is None else float(fps)
    if video is not None:
        out.video = video_mod.check_video(video, fps, cfg.sim.control_dt)
    device = resolve_device(device)
    check_worlds_fit(num_envs, device)
    actor = load_policy(path, device) if path is not None else None

    # the renderer first: no OpenGL here is one line before the simulation is built
    filmer = None
    if out.video is not None:
        filmer = video_mod.VideoRecorder(out.video, worlds, get_robot(cfg.sim.robot).mjcf_path, cfg.sim.control_dt,
                                         release_reference(cfg.sim.robot).point, fps=fps,
                                         size=video_size or video_mod.DEFAULT_SIZE)  # fmt: skip
    announce_compile(device)
    try:
        env = make_env(num_envs, device, seed + evaluate.EVAL_SEED_OFFSET, cfg)
    except BaseException:
        if filmer is not None:
            filmer.close()
        raise
    if actor is None:
        actor = scripted_actor(policy, env, expert)
    if max_steps is None:
        max_steps = episodes * int(cfg.termination.time_out_steps) + 1
    sinks = [*_open_rerun_and_usd(env, worlds, out, console), *([filmer] if filmer is not None else [])]
    step, finished = _run(env, actor, worlds, sinks, filmer, episodes, max_steps, console)
    if min(finished.values()) < episodes:
        console.print(f"stopped at the step cap ({max_steps} control steps)", highlight=False)
    for what, p in (("Rerun recording", out.rrd), ("USD stage", out.usd)):
        if p is not None:
            console.print(f"{what}: {p}", highlight=False, soft_wrap=True)
    if filmer is not None:
        console.print(f"video: {out.video} ({filmer.frames} frames at {fps:g} fps)", highlight=False, soft_wrap=True)
    return PlayResult(steps=step, episodes=finished, rrd=out.rrd, usd=out.usd, spawned=out.spawn, video=out.video,
                      frames=filmer.frames if filmer is not None else 0)  # fmt: skip


def _check_flags(policy, checkpoint, worlds: list[int], episodes: int, envs, max_steps) -> int:
    """The flags that need no file and no device; the number of worlds to simulate."""
    if policy not in POLICIES:
        raise PlayError(f"--policy {policy!r}: use {' or '.join(POLICIES)}")
    if policy != "checkpoint" and checkpoint is not None:
        raise PlayError(f"--policy {policy} takes no --checkpoint (it plans each throw itself)")
    if not worlds:
        raise PlayError("--worlds needs at least one world index")
    if episodes < 1:
        raise PlayError(f"--episodes must be at least 1, got {episodes}")
    if envs is not None and envs < 1:
        raise PlayError(f"--envs must be at least 1, got {envs}")
    if max_steps is not None and max_steps < 1:
        raise PlayError(f"--max-steps must be at least 1, got {max_steps}")
    negative = [w for w in worlds if w < 0]
    if negative:
        raise PlayError(f"--worlds {','.join(map(str, negative))}: world indices count from 0")
    num_envs = envs if envs is not None else max(worlds) + 1
    bad = [w for w in worlds if not 0 <= w < num_envs]
    if bad:
        raise PlayError(
            f"--worlds {','.join(map(str, bad))}: outside the {num_envs} simulated worlds (0–{num_envs - 1}); "
            "pass --envs to simulate more"
        )
    return num_envs


def _check_outputs(log_rerun: bool, rrd, usd, console: Console) -> _Outputs:
    """The Rerun and USD outputs: their packages installed, their files writable; a viewer only where one opens."""
    if log_rerun or rrd is not None:
        _require("rerun", "rerun-sdk", "--log-rerun" if log_rerun else "--rrd")
    if usd is not None:
        _require("pxr", "usd-core", "--usd")
    spawn = bool(log_rerun) and viewer_available()
    rrd_path = Path(rrd) if rrd is not None else None
    if log_rerun and not spawn and rrd_path is None:
        rrd_path = Path(DEFAULT_RRD)
        console.print(
            f"no display for a Rerun viewer here: writing {rrd_path} (open it with `rerun {rrd_path}`)",
            highlight=False,
            soft_wrap=True,
        )
    if rrd_path is not None:
        check_writable(rrd_path, "--rrd")
    usd_path = Path(usd) if usd is not None else None
    if usd_path is not None:
        if usd_path.suffix.lower() not in USD_SUFFIXES:
            raise PlayError(f"--usd {usd_path}: the file name must end in {', '.join(USD_SUFFIXES)}")
        check_writable(usd_path, "--usd")
    return _Outputs(spawn=spawn, rrd=rrd_path, usd=usd_path)


def _require(module: str, package: str, flag: str) -> None:
    """The package behind a viewer flag (the extra ``viewer``), found before anything is built."""
    if importlib.util.find_spec(module) is None:
        raise PlayError(f"{flag} needs {package}, which is not installed: pip install 'nonprehensile[viewer]'")


def _open_rerun_and_usd(env, worlds: list[int], out: _Outputs, console: Console) -> list:
    """The Rerun logger and the USD recorder that ``out`` asks for; a viewer that does not start falls back to an
    ``.rrd`` file (``out`` says which)."""
    bodies = world_bodies(env.scene)
    release = env.release.point
    logger = None
    if out.spawn:
        try:
            logger = RerunLogger(worlds, bodies, env.term_names, env.control_dt, release, rrd=out.rrd, spawn=True)
        except Exception as e:  # the viewer did not start (rerun raises several kinds): fall back to a file
            out.spawn = False
            out.rrd = out.rrd or Path(DEFAULT_RRD)
            check_writable(out.rrd, "--rrd")
            console.print(f"the Rerun viewer did not start ({e}): writing {out.rrd}", highlight=False, soft_wrap=True)
    if logger is None and out.rrd is not None:
        logger = RerunLogger(worlds, bodies, env.term_names, env.control_dt, release, rrd=out.rrd, spawn=False)
    recorder = UsdRecorder(out.usd, worlds, bodies, env.control_dt, release) if out.usd is not None else None
    if logger is None and recorder is None and out.video is None:
        console.print(
            "showing nothing: pass --log-rerun, --rrd FILE, --usd FILE or --video FILE to see the episodes",
            highlight=False,
        )
    return [s for s in (logger, recorder) if s is not None]


def _run(env, actor, worlds: list[int], sinks: list, filmer, episodes: int, max_steps: int, console: Console):
    """The episodes, each control step's frame of the selected worlds to every sink; (steps, episodes finished per
    world). The sinks are closed at the end, whatever happens."""
    grabber = FrameGrabber(env, worlds) if sinks else None

    def show(step: int, done: torch.Tensor | None) -> None:
        if grabber is not None:
            frame = grabber.grab(step, done)
            for sink in sinks:
                sink.add(frame)

    tracker = evaluate.EpisodeTracker(env)
    finished = dict.fromkeys(worlds, 0)
    sel = torch.tensor(worlds, device=env.device)
    step = 0
    bar = _progress(console, max_steps) if sinks else None
    try:
        obs = env.reset()
        show(0, None)
        with torch.inference_mode():
            while step < max_steps and min(finished.values()) < episodes:
                obs, _, done, time_out, _ = env.step(actor(obs))
                step += 1
                ended = tracker.update(done, time_out)
                done_sel = done[sel].cpu().numpy()
                if done_sel.any():
                    host = {k: v[sel].cpu().numpy() for k, v in ended.items()}
                    for j in np.flatnonzero(done_sel):
                        k = worlds[j]
                        finished[k] += 1
                        end = episode_end(host, j, env.control_dt)
                        console.print(f"world {k} episode {finished[k]}: {end.text}", highlight=False, soft_wrap=True)
                        for sink in sinks:
                            sink.episode_end(j, step, end)
                show(step, done)
                if bar is not None:
                    bar.update(step, filmer.frames if filmer is not None else None)
    finally:
        if bar is not None:
            bar.stop()
        for sink in sinks:
            sink.close()
    return step, finished


class _PlayProgress:
    """The control steps simulated against the step cap (where the episodes end first, the bar stops short of it)
    and the frames written: a terminal only, redrawn by rich a few times a second."""

    def __init__(self, console: Console, total: int):
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.bar = Progress(TextColumn("control steps"), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[frames]}"), TimeElapsedColumn(), console=console,
                            transient=True)  # fmt: skip
        self.task = self.bar.add_task("play", total=total, frames="")
        self.bar.start()

    def update(self, step: int, frames: int | None) -> None:
        self.bar.update(self.task, completed=step, frames="" if frames is None else f"{frames} frames")

    def stop(self) -> None:
        self.bar.stop()


def _progress(console: Console, total: int) -> _PlayProgress | None:
    return _PlayProgress(console, total) if console.is_terminal else None
