"""``nonprehensile train``: flags, the device, the run folder (new or resumed, locked), the env, ranks, and the
run's ``config.json``; then ``Runner.learn``."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import subprocess
import sys
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

import torch
from rich.console import Console

from nonprehensile import __version__
from nonprehensile.config import (
    TEACHERS,
    TRAINING_MID_TASK_SHARE,
    ConfigError,
    DistillConfig,
    EnvConfig,
    ExpertConfig,
    NetworkSpec,
    PPOConfig,
    RunnerConfig,
    apply_overrides,
    config_from_dict,
    parse_overrides,
    training_config,
)
from nonprehensile.inputs import (
    CPU_DISTILL_ENVS,
    TRAIN_GPU_ENVS,
    InputError,
    check_device_name,
    check_folder_writable,
    cuda_missing,
    default_envs,
    latest_checkpoint,
    resolve_device,
)
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, OBS_DIM
from nonprehensile.policies import (
    EXPERT,
    CheckpointError,
    Teacher,
    check_compatible,
    checkpoint_robot,
    file_sha256,
    read_checkpoint,
    trained_env_config,
    trained_ppo_config,
)
from nonprehensile.sim.memory import OutOfMemoryError, check_worlds_fit, rollout_bytes_per_world
from nonprehensile.startup import announce_compile
from nonprehensile.train.checkpoint import portable, seed_everything, write_json_atomic
from nonprehensile.train.distributed import RANK_SEED_STRIDE, Distributed, QuietExit
from nonprehensile.train.lock import RunFolderBusyError, RunLock
from nonprehensile.train.runner import Runner, TrainResult
from nonprehensile.train.signals import sigterm_interrupts


class TrainSetupError(InputError):
    """Bad input found before anything is written (a flag, a device, a run name); the CLI prints one line."""


def create_env(num_envs: int, device: str, seed: int, cfg: EnvConfig):
    """The task env of ``cfg`` (the plan's: ``training_config`` with the run's robot, curriculum and γ and its
    ``--set env.…`` overrides, or a resumed checkpoint's), after saying so where its kernels compile first (rank 0);
    tests replace this function."""
    from nonprehensile.task.env import make_env

    if Distributed.from_environment().is_main:
        announce_compile(device)
    return make_env(num_envs, device, seed, cfg)


def resolve_resume(resume: str, log_root: str | Path, flag: str = "--resume") -> Path:
    """``--resume``: a checkpoint file, a run folder, or the name of a run in ``log_root``; the checkpoint path."""
    p = Path(resume)
    if p.is_file():
        return p
    run_dir = p if p.is_dir() else Path(log_root) / resume
    if not run_dir.is_dir():
        raise TrainSetupError(f"{flag} {resume!r}: no such checkpoint, run folder, or run in {Path(log_root)}/")
    ckpt = latest_checkpoint(run_dir)
    if ckpt is None:
        raise TrainSetupError(f"{flag} {resume!r}: {run_dir} holds no checkpoint (checkpoints/model_*.pt)")
    return ckpt


def resolve_teacher(
    teacher: str, log_root: str | Path, robot: str, recorded_sha256: list[str] | tuple[str, ...] | None = None
) -> Teacher:
    """``--teacher``, the one parser of the flag: ``expert``, or students whose mean action teaches
    (``policies.StudentEnsemble``), given as comma-separated checkpoint files, run folders or run names in
    ``log_root``. Every student must be a checkpoint of this code's observation layout and network trained for
    ``robot``; a resumed run's students (``recorded_sha256``) must be the files it learnt from."""
    if teacher in TEACHERS:
        return EXPERT
    items = [item.strip() for item in teacher.split(",")]
    if not all(items):
        raise TrainSetupError(f"--teacher {teacher!r}: an empty name in the list of students")
    scripted = [item for item in items if item in TEACHERS]
    if scripted:
        raise TrainSetupError(
            f"--teacher {teacher!r}: {scripted[0]!r} is a scripted teacher and stands alone; a list names students "
            "(checkpoint files, run folders or run names)"
        )
    return _students(teacher, items, log_root, robot, recorded_sha256)


def _students(flag: str, items: list[str], log_root: str | Path, robot: str, recorded_sha256) -> Teacher:
    paths = []
    for item in items:
        path = resolve_resume(item, log_root, "--teacher")
        ckpt = read_checkpoint(path)
        check_compatible(ckpt, source=str(path))
        if checkpoint_robot(ckpt) != robot:
            trained = checkpoint_robot(ckpt)
            raise TrainSetupError(f"--teacher {item!r}: {path} was trained on the {trained}, not the {robot}")
        paths.append(path.resolve())
    sha256 = tuple(file_sha256(p) for p in paths)
    if recorded_sha256 is not None and list(sha256) != list(recorded_sha256):
        raise TrainSetupError(
            f"--teacher {flag}: not the students the run learnt from (their SHA-256 differs from the run's record)"
        )
    return Teacher(tuple(paths), sha256)


def _resumed_teacher(teacher: str | None, ckpt: dict, ckpt_path: Path, log_root: Path, robot: str) -> Teacher | None:
    """A resumed run's teacher: its own (``--teacher`` may only name the same one). Students may be named where they
    are now (e.g. the shipped policy's, in docs/checkpoints/teachers/): the run's record of their hashes decides
    whether they are the same ones."""
    record = ckpt.get("distill") or {}
    recorded = Teacher.from_record(record, _run_folder_of(ckpt_path))  # found from the run folder that wrote it
    students = recorded is not None and not recorded.scripted
    same_scripted = recorded is not None and recorded.scripted and teacher in TEACHERS
    if teacher is not None and not same_scripted and not (students and teacher not in TEACHERS):
        was = f"with the teacher {record['teacher']}" if recorded is not None else "without a teacher (pure PPO)"
        raise TrainSetupError(f"--teacher {teacher}: {ckpt_path} was trained {was}, and a resumed run keeps it")
    if not students:
        return recorded
    try:
        if teacher is None:
            return _students(record["teacher"], [str(p) for p in recorded.files], log_root, robot, recorded.sha256)
        return resolve_teacher(teacher, log_root, robot, recorded.sha256)
    except (TrainSetupError, CheckpointError) as e:
        hint = f"the teacher of {ckpt_path}; --teacher may name its students' files where they are now"
        raise TrainSetupError(f"{e} ({hint})") from None


# The legacy global NumPy generator is saved and restored on purpose: it is the one that code without a
# Generator of its own draws from.


def _check_run_name(name: str) -> None:
    if not name or name in (".", "..") or not re.fullmatch(r"[A-Za-z0-9._+=@-]+", name):
        raise TrainSetupError(f"--run-name {name!r}: use letters, digits and . _ - + = @ only (no spaces or /)")


@dataclass(frozen=True, kw_only=True)
class _RunPlan:
    """What rank 0 makes of the flags and the file system, the same for every rank."""

    run_dir: Path
    new_folder: bool
    """The run folder is made by this run (not a resumed run's own)."""
    ppo_cfg: PPOConfig
    runner_cfg: RunnerConfig
    env_cfg: EnvConfig
    """The env the run trains on: noise, curriculum, γ and every ``--set env.…`` included."""
    seed: int
    envs: int | None
    """Worlds per rank: the flag's, else a resumed run's; None: the device's default."""
    done_iterations: int
    target: int | None
    ckpt: dict | None
    ckpt_path: Path | None
    overrides: tuple[str, ...] = ()
    """Every ``--set`` of the run: a resumed run's own, then this launch's."""
    teacher: Teacher | None = None
    """``--teacher``: the teacher distilled into the actor before PPO (a resumed run's own)."""
    distill_cfg: DistillConfig | None = None

    @property
    def robot(self) -> str:
        return self.env_cfg.sim.robot


@dataclass(frozen=True, kw_only=True)
class TrainOptions:
    """What ``nonprehensile train`` is asked for, one field per flag; None where the flag is left out (the default,
    or a resumed run's own)."""

    envs: int | None = None
    """Worlds per rank (``--envs``)."""
    device: str | None = None
    iterations: int | None = None
    """The total the run should reach (a resumed run keeps its target unless given)."""
    seed: int | None = None
    run_name: str | None = None
    resume: str | None = None
    """A checkpoint file, a run folder or the name of a run in ``log_root``."""
    robot: str | None = None
    log_root: str | Path = "runs"
    """``--log-dir``: the folder of the run folders."""
    save_interval: int | None = None
    mid_task_share: float | None = None
    overrides: tuple[str, ...] = ()
    """``--set section.field=value`` strings for the sections ppo, runner, env, distill and expert."""
    ppo_cfg: PPOConfig | None = None
    """A new run's PPO config before the ``--set ppo.…`` (default ``PPOConfig()``); not a flag: tests shrink it."""
    teacher: str | None = None


def train(
    options: TrainOptions,
    *,
    console: Console | None = None,
    err_console: Console | None = None,
    env_factory=None,
) -> TrainResult:
    """``nonprehensile train``: check every input (TrainSetupError / CheckpointError, nothing written yet), take the
    run folder (its lock, ``nonprehensile.train.lock``), build the env, train. A resumed run goes on as it was
    configured, from its checkpoint: robot, env (every ``--set env.…``), PPO and runner configs, worlds, seed,
    curriculum; a flag that changes what the policy learns on (``--robot``, ``--set env.sim.robot``, a network size)
    is refused, and the flags and ``--set`` that may change are applied and printed, and recorded in ``config.json``.
    The env seed is offset by the iterations done so the resumed run does not replay its first throws.
    ``env_factory`` (default ``create_env``) makes the env from ``(num_envs, device, seed, env config)``.

    Under torchrun (WORLD_SIZE > 1) every rank calls this with the same options: ``envs`` worlds per rank on
    ``cuda:LOCAL_RANK`` (or the CPU), seeds offset by ``RANK_SEED_STRIDE * rank``; rank 0 reads the checkpoint,
    decides, takes the lock and writes the run folder, the other ranks get its decisions and print nothing (an error
    there is ``QuietExit``; rank 0 reports it). SIGTERM before the training loop stops like one inside it
    (``Terminated``), so that the lock is released either way."""
    dist = Distributed.from_environment()
    if not dist.is_main:
        console, err_console = Console(quiet=True), Console(stderr=True, quiet=True)
    console = console or Console()
    err_console = err_console or Console(stderr=True)
    locks: list[RunLock] = []
    try:
        with sigterm_interrupts():
            _check_flags(options, dist)
            device = options.device
            if dist.enabled:
                device = resolve_device(device, dist.local_rank)
                dist.init_process_group(device)
            plan = dist.run_on_main(lambda: _plan_run(options))
            asked = device  # Warp starts only now, after the checks that need none
            device = resolve_device(device, dist.local_rank)
            envs = plan.envs
            if envs is None:
                envs = default_envs(device, TRAIN_GPU_ENVS)
                if not device.startswith("cuda"):
                    why = "" if asked is not None else f"no CUDA device ({cuda_missing()}); "
                    if plan.teacher is not None:
                        envs = CPU_DISTILL_ENVS
                        console.print(f"note: {why}distilling on the CPU with {envs} worlds (pass --envs to change)",
                                      highlight=False, soft_wrap=True)  # fmt: skip
                    else:
                        err_console.print(f"warning: {why}training on the CPU with {envs} worlds (a smoke run; pass "
                                          "--envs to change)", highlight=False, soft_wrap=True)  # fmt: skip
            check_worlds_fit(envs, device, extra_bytes_per_world=rollout_bytes_per_world(plan.ppo_cfg.steps_per_env))
            run_info = {"name": plan.run_dir.name, "seed": plan.seed, "num_envs": envs, "device": device,
                        "robot": plan.robot, "ranks": dist.world_size, "mid_task_share": plan.env_cfg.mid_task_share,
                        "overrides": list(plan.overrides),
                        "teacher": plan.teacher.record(plan.run_dir)["teacher"] if plan.teacher else None}  # fmt: skip
            changes = _resume_changes(plan, run_info) if plan.ckpt is not None else {}
            dist.run_on_main(lambda: locks.append(_take_folder(plan, console)))
            if plan.ckpt is not None and dist.is_main:
                _print_resume(console, plan, changes)
            rank_seed = plan.seed + RANK_SEED_STRIDE * dist.rank
            seed_everything(rank_seed + plan.done_iterations)  # rank 0 of a resumed run then restores its RNG state
            make_env = env_factory or create_env
            env = make_env(envs, device, rank_seed + plan.done_iterations, plan.env_cfg)
            try:
                return _learn(env, plan, run_info, changes, options.overrides, console, dist)
            finally:
                close = getattr(env, "close", None)
                if callable(close):
                    close()
    except (InputError, CheckpointError, ConfigError, RunFolderBusyError, OutOfMemoryError):
        if dist.is_main:
            raise
        raise QuietExit(2) from None
    finally:
        for lock in locks:
            lock.release()
        dist.close()


def _take_folder(plan: _RunPlan, console: Console) -> RunLock:
    lock = RunLock.acquire(plan.run_dir, create=plan.new_folder)
    if lock.stale:
        console.print(f"note: {plan.run_dir} was locked by a run that is gone "
                      f"(PID {lock.stale.get('pid')} on {lock.stale.get('host')}); taking it over",
                      highlight=False, soft_wrap=True)  # fmt: skip
    return lock


def _learn(env, plan: _RunPlan, run_info: dict, changes: dict, new_overrides, console: Console, dist) -> TrainResult:
    runner = Runner(env, plan.ppo_cfg, plan.runner_cfg, plan.run_dir, run_info=run_info, env_config=plan.env_cfg,
                    console=console, dist=dist, teacher=plan.teacher, distill_cfg=plan.distill_cfg)  # fmt: skip
    if plan.ckpt is not None:
        runner.load(plan.ckpt, restore_rng=dist.is_main)
        runner.target_iterations = plan.target
    elif plan.teacher is None and runner.device.type != "cuda" and dist.is_main:
        console.print(
            "note: pure PPO on a CPU is a smoke run (at a CPU's speed it learns little of the task); on a CPU the "
            "task is learned by distillation from the scripted expert (--teacher expert): the README's \"Reproduce "
            'the shipped policy" has the commands',
            highlight=False, soft_wrap=True,
        )  # fmt: skip
    if dist.is_main:
        _write_run_config(runner, plan.ckpt_path, changes, new_overrides)
    where = f"{run_info['num_envs']} worlds on {run_info['device']}" + (
        f", the same on each of {dist.world_size} ranks" if dist.enabled else ""
    )
    console.print(f"run folder {plan.run_dir} ({where})", highlight=False, soft_wrap=True)
    return runner.learn(runner.target_iterations)


def check_train(options: TrainOptions) -> None:
    """The checks of ``train`` that need neither Warp nor the other ranks, writing nothing: ``--gpus`` runs them
    before it starts torchrun, so that a bad flag is one line rather than a failure report of every process."""
    _check_flags(options, Distributed())
    _plan_run(options)


def _check_flags(options: TrainOptions, dist: Distributed) -> None:
    """The checks that need neither the file system nor Warp."""
    from nonprehensile.sim.robots import get_robot

    for flag, value in (("--envs", options.envs), ("--iterations", options.iterations),
                        ("--save-interval", options.save_interval)):  # fmt: skip
        if value is not None and value < 1:
            raise TrainSetupError(f"{flag} must be at least 1, got {value}")
    if options.robot is not None:
        try:
            get_robot(options.robot)
        except ValueError as e:
            raise TrainSetupError(str(e)) from None
    d = check_device_name(options.device)
    if dist.enabled and d is not None and d not in ("cpu", "cuda"):
        raise TrainSetupError(
            f"--device {options.device!r} under torchrun: each rank takes cuda:LOCAL_RANK; pass cuda or cpu"
        )
    if options.run_name is not None:
        _check_run_name(options.run_name)


def _plan_run(options: TrainOptions) -> _RunPlan:
    """The run folder, the checkpoint to resume and the configs; raises before anything is written. A new run: the
    defaults (``training_config`` for ``robot``) with the flags. A resumed run: the checkpoint's configs with the
    flags given now (``--robot`` only if it is the run's). ``overrides``: ``--set section.field=value`` strings for
    the sections ``ppo``, ``runner``, ``env``, ``distill`` and ``expert``, applied last (a resumed run's on its
    recorded configs, the expert's gains on the recorded teacher's)."""
    iterations, seed, run_name, resume = options.iterations, options.seed, options.run_name, options.resume
    robot, envs, teacher, overrides = options.robot, options.envs, options.teacher, options.overrides
    save_interval, ppo_cfg, mid_task_share = options.save_interval, options.ppo_cfg, options.mid_task_share
    log_root = Path(options.log_root)
    if log_root.exists() and not log_root.is_dir():
        raise TrainSetupError(f"--log-dir {log_root}: is a file, not a folder")
    ckpt, ckpt_path, run = None, None, {}
    if resume is not None:
        ckpt_path = resolve_resume(resume, log_root)
        ckpt = read_checkpoint(ckpt_path)
        run = ckpt.get("run") or {}
        done_iterations = int(ckpt["iteration"])
        target = iterations if iterations is not None else int(ckpt.get("target_iterations", 0))
        if target <= done_iterations:
            raise TrainSetupError(
                f"{ckpt_path} has already completed {done_iterations} iterations; pass --iterations above that"
            )
        trained_robot = checkpoint_robot(ckpt)
        if robot is not None and robot != trained_robot:
            raise TrainSetupError(
                f"--robot {robot}: {ckpt_path} was trained on the {trained_robot}, and a resumed run keeps its robot "
                f"(leave --robot out, or start a new run for the {robot})"
            )
        robot = trained_robot
        seed = seed if seed is not None else int(run.get("seed", 1))
        envs = envs if envs is not None else (int(run["num_envs"]) if run.get("num_envs") else None)
        teacher = _resumed_teacher(teacher, ckpt, ckpt_path, log_root, robot)
    else:
        done_iterations, target = 0, iterations
    if teacher is not None and ckpt is None:
        teacher = resolve_teacher(teacher, log_root, robot or "iiwa7")
    try:
        sets = parse_overrides(overrides, ("ppo", "runner", "env", "distill", "expert"))
        if sets.get("distill") and teacher is None:
            raise ConfigError("--set distill.…: only a run with --teacher distills")
        if sets.get("expert"):
            if teacher is None or not teacher.scripted:
                raise ConfigError("--set expert.…: only a run with --teacher expert has the expert's gains")
            if ckpt is not None:
                raise ConfigError("--set expert.…: a resumed run keeps its teacher's gains (its checkpoint records "
                                  "them); a new run may set others")  # fmt: skip
            teacher = dataclasses.replace(teacher, expert=apply_overrides(ExpertConfig(), "expert", sets["expert"]))
        distill_base = config_from_dict(DistillConfig, ((ckpt or {}).get("distill") or {}).get("config") or {})
        distill_cfg = apply_overrides(distill_base, "distill", sets.get("distill", [])) if teacher else None
        if ckpt is None:
            ppo_cfg = apply_overrides(ppo_cfg or PPOConfig(), "ppo", sets.get("ppo", []))
            runner_base = RunnerConfig()
            share = TRAINING_MID_TASK_SHARE if mid_task_share is None else mid_task_share
            env_cfg = training_config(robot or "iiwa7", mid_task_share=share, gamma=ppo_cfg.gamma)
        else:
            trained_ppo = trained_ppo_config(ckpt)
            ppo_cfg = apply_overrides(trained_ppo, "ppo", sets.get("ppo", []))
            runner_base = config_from_dict(RunnerConfig, ckpt.get("runner_config") or {})
            env_cfg = trained_env_config(ckpt, str(ckpt_path))
            if mid_task_share is not None:
                env_cfg = dataclasses.replace(env_cfg, mid_task_share=mid_task_share)
            if ppo_cfg.gamma != trained_ppo.gamma:  # the shaping's γ follows the learner's, as in a new run
                env_cfg = dataclasses.replace(env_cfg, reward=dataclasses.replace(env_cfg.reward, gamma=ppo_cfg.gamma))
        runner_cfg = dataclasses.replace(
            runner_base,
            num_iterations=target or runner_base.num_iterations,
            save_interval=save_interval or runner_base.save_interval,
            log_root=str(log_root),
        )
        runner_cfg = apply_overrides(runner_cfg, "runner", sets.get("runner", []))
        env_cfg = apply_overrides(env_cfg, "env", sets.get("env", []))
    except ConfigError as e:
        raise TrainSetupError(str(e)) from None
    if robot is not None and env_cfg.sim.robot != robot:
        why = "a resumed run keeps its robot" if ckpt is not None else f"--robot says {robot}"
        raise TrainSetupError(f"--set env.sim.robot={env_cfg.sim.robot}: {why}")
    if ckpt is not None:
        check_compatible(ckpt, NetworkSpec.from_config(ppo_cfg), source=str(ckpt_path), new_critic=True)

    run_dir, new_folder = _run_folder(ckpt_path, run_name, log_root)
    return _RunPlan(
        run_dir=run_dir,
        new_folder=new_folder,
        ppo_cfg=ppo_cfg,
        runner_cfg=runner_cfg,
        env_cfg=env_cfg,
        seed=1 if seed is None else seed,
        envs=envs,
        done_iterations=done_iterations,
        target=target,
        ckpt=ckpt,
        ckpt_path=ckpt_path,
        overrides=(*(run.get("overrides") or ()), *overrides),
        teacher=teacher,
        distill_cfg=distill_cfg,
    )


def _run_folder_of(ckpt_path: Path) -> Path:
    """The run folder a checkpoint was saved in (``<run>/checkpoints/model_*.pt``), else the checkpoint's folder."""
    return ckpt_path.parent.parent if ckpt_path.parent.name == "checkpoints" else ckpt_path.parent


def _run_folder(ckpt_path: Path | None, run_name: str | None, log_root: Path) -> tuple[Path, bool]:
    """(the run folder, whether this run makes it). Resuming a run's own checkpoint continues in its folder;
    otherwise a new folder that must not exist yet."""
    if ckpt_path is not None and run_name is None and ckpt_path.parent.name == "checkpoints":
        run_dir = _run_folder_of(ckpt_path)
        check_folder_writable(run_dir, "--resume")
        return run_dir, False
    run_dir = log_root / (run_name or datetime.now().strftime("%Y-%m-%d_%H-%M-%S"))
    if run_dir.exists():
        raise TrainSetupError(f"run folder {run_dir} already exists; pick another --run-name or --resume it")
    check_folder_writable(log_root, "--log-dir")
    return run_dir, True


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = json.loads(json.dumps(v, default=str))  # tuples and lists compare alike
    return out


_WHERE_NOT_HOW = ("num_iterations", "log_root")
"""Runner fields a resume's changes leave out: the target is printed on its own, and the runs' folder is where the
run lives (its record keeps a portable form of it), not how it trains."""


def _resume_changes(plan: _RunPlan, run_info: dict) -> dict[str, dict]:
    """What this launch changes in the resumed run: ``{name: {"from": value, "to": value}}`` over the worlds, the
    device, the ranks, the target and every field of the env, PPO, runner and distillation configs
    (``env.reward.gamma``, ``runner.save_interval``, ``distill.bc_coef``, …); fields the checkpoint does not record are
    left out."""
    ckpt = plan.ckpt
    run = ckpt.get("run") or {}
    before = _flat({
        "num_envs": run.get("num_envs"), "device": run.get("device"), "ranks": run.get("ranks"),
        "target_iterations": ckpt.get("target_iterations"),
        "env": asdict(trained_env_config(ckpt)),
        "ppo": {**(ckpt.get("ppo_config") or {}), "critic_obs": trained_ppo_config(ckpt).critic_obs},
        "runner": {k: v for k, v in (ckpt.get("runner_config") or {}).items() if k not in _WHERE_NOT_HOW},
        "distill": (ckpt.get("distill") or {}).get("config") or {},
    })  # fmt: skip
    after = _flat({
        "num_envs": run_info["num_envs"], "device": run_info["device"], "ranks": run_info["ranks"],
        "target_iterations": plan.target, "env": asdict(plan.env_cfg), "ppo": asdict(plan.ppo_cfg),
        "runner": {k: v for k, v in asdict(plan.runner_cfg).items() if k not in _WHERE_NOT_HOW},
        "distill": asdict(plan.distill_cfg) if plan.distill_cfg is not None else {},
    })  # fmt: skip
    return {
        k: {"from": before[k], "to": v}
        for k, v in after.items()
        if k in before and before[k] is not None and before[k] != v
    }


def _print_resume(console: Console, plan: _RunPlan, changes: dict) -> None:
    head = f"resuming {plan.ckpt_path} at iteration {plan.done_iterations} ({plan.robot})"
    if changes:
        said = ", ".join(f"{k} {v['from']} → {v['to']}" for k, v in changes.items())
        console.print(f"{head}; changed: {said}", highlight=False, soft_wrap=True)
    else:
        console.print(f"{head}, configured as it was", highlight=False, soft_wrap=True)


SOURCE_ROOT = Path(__file__).resolve().parents[2]
"""Where the package's source tree would be checked out (the folder above ``nonprehensile/``)."""


def source_commit(root: Path = SOURCE_ROOT) -> str | None:
    """The git commit the source tree at ``root`` is checked out at, with ``+dirty`` where its tracked files differ
    from it; None where ``root`` is not the top of a git checkout (an installed wheel) or git is missing. Recorded with
    every start of a run: the same command and seed make a different policy at another commit."""

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    top = git("rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != Path(root).resolve():
        return None
    head, changed = git("rev-parse", "HEAD"), git("status", "--porcelain", "--untracked-files=no")
    if head is None or changed is None:
        return None
    return head + ("+dirty" if changed else "")


def _write_run_config(runner: Runner, resumed_from: Path | None, changes: dict, new_overrides) -> None:
    runner.run_dir.mkdir(parents=True, exist_ok=True)
    path = runner.run_dir / "config.json"
    # the checkpoint resumed, from the run folder (the folder may move; config.json names no folder of this machine)
    resumed = None if resumed_from is None else os.path.relpath(resumed_from.resolve(), runner.run_dir.resolve())
    session = {
        **runner.run_info,
        "started": datetime.now().isoformat(timespec="seconds"),
        "command": [portable(arg) for arg in sys.argv],
        "commit": source_commit(),
        "from_iteration": runner.iteration,
        "target_iterations": runner.target_iterations,
    }
    env_cfg = runner.env_config
    if resumed_from is not None and path.is_file():
        try:
            config = json.loads(path.read_text())
        except (OSError, ValueError):
            config = {}
        config.setdefault("resumed", []).append(
            {**session, "checkpoint": resumed, "overrides_added": list(new_overrides), "changes": changes}
        )
    else:
        config = {
            "run": session,
            "resumed_from": resumed,
            "changes": changes,
            "layout_version": LAYOUT_VERSION,
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "network": runner.algo.spec.to_dict(),
            "ppo": asdict(runner.ppo_cfg),
            "runner": {**asdict(runner.cfg), "log_root": portable(runner.cfg.log_root)},
            "distill": asdict(runner.distill_cfg) if runner.teacher else None,
            "env": asdict(env_cfg) if dataclasses.is_dataclass(env_cfg) else None,
            "versions": {"nonprehensile": __version__, "torch": torch.__version__, "python": sys.version.split()[0]},
        }
    write_json_atomic(config, path)
