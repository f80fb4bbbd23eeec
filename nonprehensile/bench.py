"""``nonprehensile bench``: steps per second, measured as ratios inside one run on one device.

Every physics and env row starts from the same state (``rest_state``: arm at home, ball at rest on the tray).

- ``physics``: the bare solver step (2 physics steps per control step, no impacts, no control law,
  no state read-out) — the baseline every other number is divided by;
- ``world``: + ball–tray impact law + computed-torque impedance law + state read-out (issue 2);
- ``env``: the full task step (``Env.step``: + action noise/clip, stage machine, terminations, rewards,
  reset of finished worlds, observations), one graph, driven from PyTorch with zero actions;
- ``train``: one PPO iteration as ``train`` runs it (24 steps of policy + env + episode statistics per world,
  then the update) at the given world count, from throws and curriculum starts; reported as env steps per
  second end to end and the share of the iteration spent in the update;
- ``teacher``: the rollout of ``train --teacher expert`` (the scripted expert labelling and acting, then the env
  step) at the given world count, in the training env after a warm-up: env steps per second and the expert's
  share (its plans run once a world begins an episode or TB, so the first steps after a reset are not typical).
Each row is a graph (CUDA, or Warp's CPU graph on the CPU) replayed ``steps`` times after a warm-up.
"""

from __future__ import annotations

import json
import time

import numpy as np
import warp as wp
from rich.console import Console
from rich.table import Table

from nonprehensile.config import NonprehensileError, PPOConfig, SimConfig
from nonprehensile.inputs import check_writable, resolve_device
from nonprehensile.layout import ACTION_DIM, Stage
from nonprehensile.memory import check_worlds_fit, rollout_bytes_per_world
from nonprehensile.robots import get_robot
from nonprehensile.scene import Scene, warp_device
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
    from nonprehensile.env import make_env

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


def time_training_iteration(n: int, dev, robot: str, iterations: int = 3) -> dict:
    """Env steps per second of whole PPO iterations as ``train`` runs them (training env with its curriculum;
    rollout with the runner's per-step episode statistics, then the update and the per-iteration read-out) and the
    update's share of the time."""
    import torch

    from nonprehensile.ppo import PPO
    from nonprehensile.train.logger import EnvCounters, EpisodeStats

    env = _training_env(n, dev, robot)
    cfg = PPOConfig()
    algo = PPO(cfg, n, env.device)
    episode = EpisodeStats(n, env.device, getattr(env, "info_vector_names", None))
    counters = EnvCounters(env)
    obs = env.reset()
    rollout_s = update_s = 0.0
    for it in range(iterations + 1):  # the first iteration warms up (graph capture, kernel loads)
        t0 = time.perf_counter()
        with torch.inference_mode():
            for step in range(cfg.steps_per_env):
                actions = algo.act(obs)
                obs, reward, done, time_out, info = env.step(actions)
                algo.record(reward, done, time_out)
                episode.step(algo.storage.rewards[step], done, info)
            algo.compute_returns(obs)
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
    return {
        "worlds": n,
        "steps_per_s": iterations * cfg.steps_per_env * n / total,
        "update_share": update_s / total,
        "rollout_s_per_iteration": rollout_s / iterations,
        "update_s_per_iteration": update_s / iterations,
    }


def time_teacher_steps(n: int, dev, robot: str, steps: int, warmup: int = 100) -> dict:
    """Env steps per second of the scripted expert acting in the training env (its labels are what the
    distillation's rollout computes each step) and the expert's share of the time, after ``warmup`` steps."""
    import torch

    from nonprehensile.expert import Expert

    env = _training_env(n, dev, robot)
    expert = Expert(env)
    obs = env.reset()
    expert_s = total_s = 0.0
    with torch.inference_mode():
        for step in range(warmup + steps):
            t0 = time.perf_counter()
            actions = expert(obs)
            _sync(env.device)
            t1 = time.perf_counter()
            obs = env.step(actions)[0]
            _sync(env.device)
            if step >= warmup:
                expert_s += t1 - t0
                total_s += time.perf_counter() - t0
    return {"worlds": n, "steps_per_s": steps * n / total_s, "expert_share": expert_s / total_s}


def time_deploy_cycle(cycles: int = 5000) -> dict:
    """One deployment-runner cycle (state estimation + ONNX inference) on one CPU core, of an untrained
    policy of the shipped shape (the weights do not change the time)."""
    import tempfile
    from pathlib import Path

    from nonprehensile import deploy, export

    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = export.export_untrained_policy(Path(tmp) / "policy.onnx")
        return deploy.time_runner_cycle(onnx_path, cycles=cycles)


def run(
    counts: list[int],
    device: str | None,
    robot: str,
    steps: int,
    json_out: str | None,
    train_worlds: int | None = 4096,
    teacher_worlds: int | None = 0,
) -> list[dict]:
    if not counts or any(n < 1 for n in counts):
        raise NonprehensileError(f"--envs needs world counts of at least 1, got {counts}")
    if steps < 1:
        raise NonprehensileError(f"--steps must be at least 1, got {steps}")
    get_robot(robot)  # an unknown name fails here, before anything is printed
    if json_out:
        check_writable(json_out, "--json")
    dev = warp_device(resolve_device(device))  # the same device rules and messages as train/eval
    check_worlds_fit(max(counts), str(dev))
    if train_worlds:
        rollout = rollout_bytes_per_world(PPOConfig().steps_per_env)
        check_worlds_fit(train_worlds, str(dev), extra_bytes_per_world=rollout, flag="--train-envs")
    if teacher_worlds:
        check_worlds_fit(teacher_worlds, str(dev), flag="--teacher-envs")
    console = Console()
    name = wp.get_device(dev).name if dev.is_cuda else "CPU"
    console.print(f"[bold]nonprehensile bench[/] on {dev} ({name}), robot {robot}, {steps} timed control steps each")
    rows = []
    train = teacher = None

    def write_json() -> None:
        # after every row, so a run cut off by a time limit keeps what it measured
        if json_out:
            out = {"device": str(dev), "card": name, "robot": robot, "steps": steps, "rows": rows, "train": train,
                   "teacher": teacher}  # fmt: skip
            with open(json_out, "w") as f:
                json.dump(out, f, indent=2)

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
    table = Table(title=f"control steps per second (all worlds) on {name}")
    for col in ("worlds", "bare physics", "+ impacts + control law", "full env step", "world / physics",
                "env / physics"):  # fmt: skip
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(str(r["worlds"]), f"{r['physics_sps']:,.0f}", f"{r['world_sps']:,.0f}", f"{r['env_sps']:,.0f}",
                      f"{r['world_over_physics']:.3f}×", f"{r['env_over_physics']:.3f}×")  # fmt: skip
    console.print(table)
    console.print("(ratios are time per step relative to the bare physics step)")
    if train_worlds:
        train = time_training_iteration(train_worlds, dev, robot)
        console.print(
            f"training iteration at {train_worlds} worlds: {train['steps_per_s']:,.0f} env steps/s end to end, "
            f"update {100 * train['update_share']:.1f}% of the iteration "
            f"(rollout {train['rollout_s_per_iteration']:.3f} s, update {train['update_s_per_iteration']:.3f} s)"
        )
        write_json()
    if teacher_worlds:
        teacher = time_teacher_steps(teacher_worlds, dev, robot, steps)
        console.print(
            f"the expert acting (train --teacher expert's rollout) at {teacher_worlds} worlds: "
            f"{teacher['steps_per_s']:,.0f} env steps/s, the expert {100 * teacher['expert_share']:.1f}% of the time"
        )
        write_json()
    return rows
