"""``nonprehensile train``: flags, the device, the run folder (new or resumed), the env, ranks, and the run's
``config.json``; then ``Runner.learn``."""

from __future__ import annotations

import dataclasses
import json
import re
import sys
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

import torch
from rich.console import Console

from nonprehensile import __version__
from nonprehensile.config import (
    TRAINING_MID_TASK_SHARE,
    ConfigError,
    NetworkSpec,
    NonprehensileError,
    PPOConfig,
    RunnerConfig,
    apply_overrides,
    parse_overrides,
    training_config,
)
from nonprehensile.distributed import RANK_SEED_STRIDE, Distributed, QuietExit
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, OBS_DIM
from nonprehensile.train.checkpoint import (
    CheckpointError,
    check_compatible,
    config_from_dict,
    latest_checkpoint,
    read_checkpoint,
    seed_everything,
    write_json_atomic,
)
from nonprehensile.train.runner import Runner, TrainResult

CPU_DEFAULT_ENVS = 16
"""Worlds trained on the CPU when ``--envs`` is not given (the CPU is for smoke runs, not for learning)."""
GPU_DEFAULT_ENVS = 4096


class TrainSetupError(NonprehensileError):
    """Bad input found before anything is written (a flag, a device, a run name); the CLI prints one line."""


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
    """The task env for ``robot`` as training runs it (``config.training_config``: noise on, the curriculum, the
    shaping discount ``gamma`` = the learner's), with ``--set env.…`` overrides; tests replace this function."""
    from nonprehensile.env import make_env

    cfg = training_config(robot, mid_task_share=mid_task_share, gamma=gamma)
    cfg = apply_overrides(cfg, "env", list(env_overrides))
    return make_env(num_envs, device, seed, cfg)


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
    mid_task_share: float
    """The env's curriculum share: the flag's, else a resumed run's, else TRAINING_MID_TASK_SHARE; then --set."""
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
                       mid_task_share=plan.mid_task_share, gamma=plan.ppo_cfg.gamma, **extra)  # fmt: skip
        try:
            run_info = {"name": plan.run_dir.name, "seed": plan.seed, "num_envs": envs, "device": device,
                        "robot": robot, "ranks": dist.world_size, "mid_task_share": plan.mid_task_share}  # fmt: skip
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
        ppo_cfg = config_from_dict(PPOConfig, ckpt.get("ppo_config", {}))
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
            # a resumed run keeps its curriculum (checkpoints before session 5 kept it in runner_config)
            resumed = (ckpt or {}).get("run", {}).get("mid_task_share")
            if resumed is None:
                resumed = (ckpt or {}).get("runner_config", {}).get("mid_task_share", TRAINING_MID_TASK_SHARE)
            mid_task_share = float(resumed)
        runner_cfg = RunnerConfig(
            num_iterations=target or defaults.num_iterations,
            save_interval=save_interval or defaults.save_interval,
            log_root=str(log_root),
        )
        sets = parse_overrides(overrides, ("ppo", "runner", "env"))
        ppo_cfg = apply_overrides(ppo_cfg, "ppo", sets.get("ppo", []))
        runner_cfg = apply_overrides(runner_cfg, "runner", sets.get("runner", []))
        env_overrides = tuple(sets.get("env", []))
        # checked now against the training config, so that a typo or a bad share fails before anything runs
        env_cfg = apply_overrides(training_config(mid_task_share=mid_task_share), "env", list(env_overrides))
        mid_task_share = env_cfg.mid_task_share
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
        mid_task_share=mid_task_share,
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
    write_json_atomic(config, path)
