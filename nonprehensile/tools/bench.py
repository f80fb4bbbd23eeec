"""``nonprehensile bench``: steps per second, measured as ratios inside one run on one device.

Every physics and env row starts from the same state (``rest_state``: arm at home, ball at rest on the tray).

- ``physics``: the bare solver step (2 physics steps per control step, no impacts, no control law,
  no state read-out) — the baseline every other number is divided by;
- ``world``: + ball–tray impact law + computed-torque impedance law + state read-out (issue 2);
- ``env``: the full task step (``Env.step``: + action noise/clip, stage machine, terminations, rewards,
  reset of finished worlds, observations), one graph, driven from PyTorch with zero actions;
- ``train``: one PPO iteration as ``train`` runs it (24 steps of policy + env + episode statistics per world,
  then the update) at each given world count, from throws and curriculum starts; reported as env steps per
  second end to end, the share of the iteration spent in the update and the device memory; ``--compare-graphs``
  adds each row without PPO's CUDA graphs (the same work launched op by op);
- ``teacher``: the rollout of ``train --teacher`` (the teacher labelling, the student and the teacher acting, the
  labels stored, then the env step) at the given world count, in the training env after a warm-up: env steps per
  second and the share that is not the env step; for the scripted expert and for a mean of students;
- ``--profile``: the env step's kernels one by one under Warp's activity timing, GPU time per step each.
Every module is compiled (or loaded from Warp's kernel cache) first, on a few worlds, and that time is reported
apart. Each physics and env row is a graph (CUDA, or Warp's CPU graph on the CPU) replayed ``steps`` times after a
warm-up.
"""

from __future__ import annotations

import json
import time

import numpy as np
import warp as wp
from rich.console import Console
from rich.table import Table

from nonprehensile.config import NetworkSpec, NonprehensileError, PPOConfig, SimConfig
from nonprehensile.inputs import check_writable, resolve_device
from nonprehensile.layout import ACTION_DIM, Stage
from nonprehensile.policies import EXPERT, Teacher
from nonprehensile.sim.memory import check_worlds_fit, rollout_bytes_per_world
from nonprehensile.sim.robots import get_robot
from nonprehensile.sim.scene import Scene, warp_device
from nonprehensile.train.launch import create_env


def rest_state(scene: Scene) -> None:
    """The state every row is timed from: the arm at home, the ball at rest on the tray's centre in every world,
    and joint torques that hold the pose (the bare physics row keeps them, as it runs no control law)."""
    n = scene.num_worlds
    home = np.tile(np.asarray(scene.robot.home, np.float64), (n, 1))
    scene.set_joint_state(home, np.zeros((n, 3)), np.zeros((n, 3)))
    tray = scene.views.tray_pos.cpu().numpy().astype(np.float64)
    q = scene.views.tray_quat.cpu().numpy().astype(np.float64)  # (x, y, z, w)
    u, w = q[:, :3], q[:, 3:]
    t = 2.0 * np.cross(u, np.array([0.0, 0.0, 1.0]))
    normal = np.array([0.0, 0.0, 1.0]) + w * t + np.cross(u, t)
    scene.set_joint_state(home, tray + (scene.ball_radius + 1e-4) * normal, np.zeros((n, 3)))
    scene.views.action.zero_()
    scene.graph = None
    scene.simulate(with_control=True)


def _time_scene(scene: Scene, with_control: bool, steps: int) -> float:
    """Control steps per second (all worlds together) of ``scene`` with or without the control law, from
    ``rest_state``."""
    rest_state(scene)
    scene.capture(with_control=with_control)
    dev = scene.device

    def one() -> None:
        if scene.graph is not None:
            wp.capture_launch(scene.graph)
        else:
            scene.simulate(with_control=with_control)

    with wp.ScopedDevice(dev):
        for _ in range(10):
            one()
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        for _ in range(steps):
            one()
        wp.synchronize_device(dev)
        dt = time.perf_counter() - t0
    return steps * scene.num_worlds / dt


def _time_env(n: int, dev, robot: str, steps: int) -> float:
    """Env steps per second from the rows' state: every world starts in S with the ball at rest on the tray (as the
    curriculum starts them), under the training config (noise on)."""
    import dataclasses

    import torch

    from nonprehensile.config import training_config
    from nonprehensile.task.env import make_env

    cfg = training_config(robot)
    cfg = dataclasses.replace(cfg, mid_task_share=1.0, mid_task_stages=(int(Stage.STABILIZE),))
    env = make_env(n, str(dev), 0, cfg)
    env.reset()
    actions = torch.zeros((n, ACTION_DIM), device=env.device)
    for _ in range(10):
        env.step(actions)
    _sync(env.device)
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(actions)
    _sync(env.device)
    return steps * n / (time.perf_counter() - t0)


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _training_env(n: int, dev, robot: str):
    """The env ``train`` steps: the training config, with its share of curriculum starts."""
    from nonprehensile.config import TRAINING_MID_TASK_SHARE, training_config

    return create_env(n, str(dev), 0, training_config(robot, mid_task_share=TRAINING_MID_TASK_SHARE))


def time_training_iteration(
    n: int, dev, robot: str, iterations: int = 3, ppo: PPOConfig | None = None, variant: str = ""
) -> dict:
    """Env steps per second of whole PPO iterations as ``train`` runs them (training env with its curriculum;
    rollout with the runner's per-step episode statistics, then the update and the per-iteration read-out), the
    update's share of the time and, on a GPU, the device memory the row used at its peak (PyTorch's allocations and
    the whole process's). ``ppo``: the PPO config (default PPOConfig()), ``variant`` how it differs, for the row."""
    import torch

    from nonprehensile.train.logger import EnvCounters, EpisodeStats
    from nonprehensile.train.ppo import PPO

    cuda = torch.device(str(dev)).type == "cuda"
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    env = _training_env(n, dev, robot)
    cfg = ppo or PPOConfig()
    algo = PPO(cfg, n, env.device)
    episode = EpisodeStats(n, env.device, getattr(env, "info_vector_names", None))
    counters = EnvCounters(env)
    obs = env.reset()
    rollout_s = update_s = 0.0
    for it in range(iterations + 1):  # the first iteration warms up (graph capture, kernel loads)
        t0 = time.perf_counter()
        with torch.inference_mode():
            for step in range(cfg.steps_per_env):
                actions = algo.act(obs, env.critic_obs)
                obs, reward, done, time_out, info = env.step(actions)
                algo.record(reward, done, time_out)
                episode.step(algo.storage.rewards[step], done, info)
            algo.compute_returns(obs, env.critic_obs)
        _sync(env.device)
        t1 = time.perf_counter()
        algo.update(it)
        episode.read()
        counters.read()
        _sync(env.device)
        t2 = time.perf_counter()
        if it > 0:
            rollout_s += t1 - t0
            update_s += t2 - t1
    total = rollout_s + update_s
    row = {
        "worlds": n,
        "variant": variant or None,
        "steps_per_s": iterations * cfg.steps_per_env * n / total,
        "update_share": update_s / total,
        "rollout_s_per_iteration": rollout_s / iterations,
        "update_s_per_iteration": update_s / iterations,
        "rollout_steps_per_s": iterations * cfg.steps_per_env * n / rollout_s,
    }
    if cuda:
        free, total_mem = torch.cuda.mem_get_info(env.device)
        row["torch_peak_gb"] = torch.cuda.max_memory_allocated(env.device) / 1e9
        row["device_used_gb"] = (total_mem - free) / 1e9
    del algo, env
    _release_memory()
    return row


def _release_memory() -> None:
    import gc

    import torch

    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def time_teacher_steps(n: int, dev, robot: str, steps: int, teacher: Teacher = EXPERT, warmup: int = 100) -> dict:
    """Env steps per second of ``train --teacher``'s rollout (``Distiller.act``: the teacher labels, the student acts
    with the teacher's share β = 1/2, the labelled observation is stored; then the env step) in the training env after
    ``warmup`` steps, and the share of the time that is not the env step (measured against the env stepping alone).
    ``teacher``: the expert or students (their mean, ``StudentEnsemble``)."""
    import torch

    from nonprehensile.config import DistillConfig
    from nonprehensile.policies import make_teacher
    from nonprehensile.policies.network import ActorCritic
    from nonprehensile.train.distill import Distiller

    env = _training_env(n, dev, robot)
    cfg = DistillConfig()
    student = ActorCritic(NetworkSpec.from_config(PPOConfig())).actor.to(env.device)
    distiller = Distiller(cfg, make_teacher(teacher, env), student, n, env.device)
    obs = env.reset()
    distiller.iteration = cfg.round_iterations  # round 1: β = 1/2, both kinds of action executed

    def rollout(k: int, with_teacher: bool) -> float:
        nonlocal obs
        fixed = torch.zeros((n, ACTION_DIM), device=env.device)
        _sync(env.device)
        t0 = time.perf_counter()
        with torch.inference_mode():
            for _ in range(k):
                obs = env.step(distiller.act(obs) if with_teacher else fixed)[0]
        _sync(env.device)
        return time.perf_counter() - t0

    rollout(warmup, True)
    total_s = rollout(steps, True)
    env_s = rollout(steps, False)
    return {"worlds": n, "teacher": teacher.names(), "steps_per_s": steps * n / total_s,
            "teacher_share": max(0.0, 1.0 - env_s / total_s)}  # fmt: skip


def profile_env_kernels(n: int, dev, robot: str, steps: int = 20) -> dict:
    """GPU time per control step of every kernel of the env step (the training env, every world in S at rest as the
    env row starts them), launched one by one under Warp's activity timing (a graph's kernels are not reported
    apart), grouped by kernel: the solver's and the task's. Returns {"step_ms", "kernels": [{name, ms, launches}]},
    costliest first."""
    import torch

    from nonprehensile.config import training_config
    from nonprehensile.task.env import make_env

    cfg = training_config(robot)
    import dataclasses

    cfg = dataclasses.replace(cfg, mid_task_share=1.0, mid_task_stages=(int(Stage.STABILIZE),))
    env = make_env(n, str(dev), 0, cfg)
    env.reset()
    env.graph = None  # launch by launch, so that each kernel is timed
    actions = torch.zeros((n, ACTION_DIM), device=env.device)
    for _ in range(5):
        env.step(actions)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_MEMCPY | wp.TIMING_MEMSET)
    for _ in range(steps):
        env.step(actions)
    results = wp.timing_end()
    by_name: dict[str, list[float]] = {}
    for r in results:
        entry = by_name.setdefault(r.name, [0.0, 0])
        entry[0] += r.elapsed
        entry[1] += 1
    kernels = sorted(
        ({"name": k, "ms": v[0] / steps, "launches": v[1] / steps} for k, v in by_name.items()),
        key=lambda row: -row["ms"],
    )
    del env
    _release_memory()
    return {"worlds": n, "step_ms": sum(k["ms"] for k in kernels), "kernels": kernels}


def time_deploy_cycle(cycles: int = 5000) -> dict:
    """One deployment-runner cycle (state estimation + ONNX inference) on one CPU core, of an untrained
    policy of the shipped shape (the weights do not change the time)."""
    import tempfile
    from pathlib import Path

    from nonprehensile import deploy
    from nonprehensile.tools import export

    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = export.export_untrained_policy(Path(tmp) / "policy.onnx")
        return deploy.time_runner_cycle(onnx_path, cycles=cycles)


def compile_kernels(dev, robot: str) -> float:
    """Compile (or load from Warp's cache) every module the rows run, on a few worlds: the rows then time stepping,
    not compiling. Returns the seconds it took (minutes on a cold machine, seconds from the cache)."""
    t0 = time.perf_counter()
    scene = Scene(8, device=str(dev), sim=SimConfig(robot=robot))
    _time_scene(scene, with_control=False, steps=2)
    _time_scene(scene, with_control=True, steps=2)
    del scene
    _time_env(8, dev, robot, 2)
    time_training_iteration(8, dev, robot, iterations=1)
    return time.perf_counter() - t0


def _int_list(values: list[int] | None) -> list[int]:
    return [int(v) for v in (values or []) if int(v) != 0]


def run(
    counts: list[int],
    device: str | None,
    robot: str,
    steps: int,
    json_out: str | None,
    train_worlds: list[int] | int | None = (4096,),
    teacher_worlds: int | None = 0,
    teachers: list[Teacher] | tuple[Teacher, ...] = (EXPERT,),
    compare: list[str] | tuple[str, ...] = (),
    profile: bool = False,
) -> list[dict]:
    """The bench as ``nonprehensile bench`` runs it: the compile first (its time apart), then the physics and env rows
    at each of ``counts``, a training row at each of ``train_worlds`` (and again with each PPO setting of ``compare``,
    e.g. "ppo.cuda_graphs=false"), a row per teacher at ``teacher_worlds`` and (``profile``, GPU) the env step's
    kernels at the largest count. The JSON is rewritten after every row."""
    train_list = [train_worlds] if isinstance(train_worlds, int) else list(train_worlds or [])
    if not counts or any(n < 1 for n in counts):
        raise NonprehensileError(f"--envs needs world counts of at least 1, got {counts}")
    if any(n < 0 for n in train_list):
        raise NonprehensileError(f"--train-envs needs world counts of at least 1 (0 skips the row), got {train_list}")
    if teacher_worlds is not None and teacher_worlds < 0:
        raise NonprehensileError(f"--teacher-envs needs a world count of at least 1 (0 skips it), got {teacher_worlds}")
    if steps < 1:
        raise NonprehensileError(f"--steps must be at least 1, got {steps}")
    train_list = _int_list(train_list)
    variants = [("", PPOConfig())] + [(text, _ppo_variant(text)) for text in compare]
    get_robot(robot)  # an unknown name fails here, before anything is printed
    if json_out:
        check_writable(json_out, "--json")
    dev = warp_device(resolve_device(device))  # the same device rules and messages as train/eval
    check_worlds_fit(max(counts), str(dev))
    rollout = rollout_bytes_per_world(PPOConfig().steps_per_env)
    for n in train_list:
        check_worlds_fit(n, str(dev), extra_bytes_per_world=rollout, flag="--train-envs")
    if teacher_worlds:
        check_worlds_fit(teacher_worlds, str(dev), flag="--teacher-envs")
    console = Console()
    name = wp.get_device(dev).name if dev.is_cuda else "CPU"
    console.print(f"[bold]nonprehensile bench[/] on {dev} ({name}), robot {robot}, {steps} timed control steps each")
    out: dict = {"device": str(dev), "card": name, "robot": robot, "steps": steps, "rows": [], "train": [],
                 "teacher": [], "env_kernels": None}  # fmt: skip

    def write_json() -> None:
        # after every row, so a run cut off by a time limit keeps what it measured
        if json_out:
            with open(json_out, "w") as f:
                json.dump(out, f, indent=2)

    console.print("compiling the kernels first (Warp's cache makes this seconds after the first run) …")
    out["compile_s"] = compile_kernels(dev, robot)
    console.print(f"  compiled and loaded in {out['compile_s']:.1f} s (not part of any row)")
    write_json()
    rows = out["rows"]
    for n in counts:
        scene = Scene(n, device=str(dev), sim=SimConfig(robot=robot))
        physics = _time_scene(scene, with_control=False, steps=steps)
        world = _time_scene(scene, with_control=True, steps=steps)
        del scene
        env = _time_env(n, dev, robot, steps)
        rows.append({"worlds": n, "physics_sps": physics, "world_sps": world, "env_sps": env,
                     "world_over_physics": physics / world, "env_over_physics": physics / env})  # fmt: skip
        console.print(f"  {n:>6} worlds: physics {physics:,.0f}, world {world:,.0f}, env {env:,.0f} steps/s")
        write_json()
    _print_rows(console, rows, name)
    for n in train_list:
        for variant, ppo in variants:
            row = time_training_iteration(n, dev, robot, ppo=ppo, variant=variant)
            out["train"].append(row)
            console.print(_train_line(row))
            write_json()
    if teacher_worlds:
        for teacher in teachers:
            row = time_teacher_steps(teacher_worlds, dev, robot, steps, teacher=teacher)
            _release_memory()
            out["teacher"].append(row)
            console.print(
                f"train --teacher {teacher.short()} rollout at {teacher_worlds} worlds: {row['steps_per_s']:,.0f} env "
                f"steps/s, the teacher and the student {100 * row['teacher_share']:.1f}% of the time"
            )
            write_json()
    if profile and dev.is_cuda:
        out["env_kernels"] = prof = profile_env_kernels(max(counts), dev, robot)
        console.print(f"env step's kernels at {prof['worlds']} worlds, one by one: {prof['step_ms']:.3f} ms per step")
        for k in prof["kernels"][:20]:
            console.print(f"  {k['ms']:8.4f} ms  {k['launches']:5.1f}×  {k['name']}", highlight=False)
        write_json()
    return rows


def _ppo_variant(text: str) -> PPOConfig:
    """PPOConfig() with one ``ppo.FIELD=VALUE`` setting (``--compare``); NonprehensileError for a bad one."""
    from nonprehensile.config.overrides import apply_overrides

    path, sep, value = text.partition("=")
    if not sep or not path.startswith("ppo."):
        raise NonprehensileError(f"--compare needs ppo.FIELD=VALUE, got {text!r}")
    return apply_overrides(PPOConfig(), "ppo", [(path.removeprefix("ppo."), value)])


def _train_line(row: dict) -> str:
    mem = f", device memory {row['device_used_gb']:.1f} GB" if "device_used_gb" in row else ""
    variant = f" with {row['variant']}" if row.get("variant") else ""
    return (
        f"training iteration at {row['worlds']} worlds{variant}: {row['steps_per_s']:,.0f} env steps/s end to end, "
        f"update {100 * row['update_share']:.1f}% of the iteration (rollout {row['rollout_s_per_iteration']:.3f} s, "
        f"update {row['update_s_per_iteration']:.3f} s){mem}"
    )


def _print_rows(console: Console, rows: list[dict], name: str) -> None:
    table = Table(title=f"control steps per second (all worlds) on {name}")
    for col in ("worlds", "bare physics", "+ impacts + control law", "full env step", "world / physics",
                "env / physics"):  # fmt: skip
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(str(r["worlds"]), f"{r['physics_sps']:,.0f}", f"{r['world_sps']:,.0f}", f"{r['env_sps']:,.0f}",
                      f"{r['world_over_physics']:.3f}×", f"{r['env_over_physics']:.3f}×")  # fmt: skip
    console.print(table)
    console.print("(ratios are time per step relative to the bare physics step)")
