"""Deploy-sim: the deployment runners closed in a loop against the simulator (``eval --deploy-sim``). One
``PolicyRunner`` per world is fed with the simulator's joint positions (+ encoder noise) and its ball sampled
like a tracker, against the same throws run with the simulator's own observations, so the drop in success is
what sensing and estimation cost."""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from pathlib import Path

import numpy as np

from nonprehensile.config import DEFAULT_GRAVITY, SensingConfig
from nonprehensile.deploy import ArmModel, DeployError, OnnxPolicy, PolicyRunner
from nonprehensile.layout import LAYOUT_VERSION, OBS_DIM, STAGE_LABELS


class TrackerSim:
    """A ball tracker on the simulator, one per world: samples at ``tracker_rate_hz`` (a random phase per
    episode; positions interpolated linearly between the two control steps around the sample time, exact to
    ~g Δt²/8 = 20 µm), Gaussian noise, delivered ``tracker_latency_s`` after the sample through a delay line."""

    def __init__(self, num_worlds: int, sensing: SensingConfig, rng: np.random.Generator):
        self.cfg = sensing
        self.rng = rng
        self.period = 1.0 / sensing.tracker_rate_hz
        self.prev_t = np.zeros(num_worlds)
        self.prev_pos = np.zeros((num_worlds, 3))
        self.next_sample = np.zeros(num_worlds)
        self.queues: list[deque] = [deque() for _ in range(num_worlds)]

    def reset(self, w: int, pos, t: float = 0.0) -> None:
        self.prev_t[w] = t
        self.prev_pos[w] = pos
        self.next_sample[w] = t + self.rng.uniform(0.0, self.period)
        self.queues[w].clear()

    def advance(self, w: int, t: float, pos) -> list[tuple[float, np.ndarray]]:
        """Move world ``w`` to time ``t`` with the true ball position ``pos``; the (sample time, position)
        samples that arrive by ``t``."""
        eps = 1e-9
        p0, t0 = self.prev_pos[w], self.prev_t[w]
        q = self.queues[w]
        while self.next_sample[w] <= t + eps:
            ts = self.next_sample[w]
            u = 1.0 if t - t0 <= eps else min(max((ts - t0) / (t - t0), 0.0), 1.0)
            p = p0 + u * (np.asarray(pos) - p0) + self.rng.normal(0.0, self.cfg.tracker_noise_m, 3)
            q.append((ts + self.cfg.tracker_latency_s, ts, p))
            self.next_sample[w] += self.period
        self.prev_t[w], self.prev_pos[w] = t, pos
        out = []
        while q and q[0][0] <= t + eps:
            _, ts, p = q.popleft()
            out.append((ts, p))
        return out


class DeploySimActor:
    """An ``actor(obs) -> actions`` for ``evaluate.run_episodes`` that ignores the simulator's observation: it
    reads the simulator's joint positions and ball, feeds one ``PolicyRunner`` per world through the sensors of
    ``sensing`` (a world whose ``episode_step`` is 0 has just been reset: its runner restarts with the world's
    new draws), runs the policy on all worlds in one batch and returns the actions that reproduce the runners'
    joint targets from the true q: a = (q_target - q_true) / (Δt k_a), so encoder noise reaches the commands as
    it would on the robot. Also accumulates estimation errors against the truth (``estimation``)."""

    def __init__(self, env, policy: OnnxPolicy, sensing: SensingConfig, seed: int, gravity=DEFAULT_GRAVITY):
        import torch

        self.torch = torch
        self.env, self.policy, self.sensing = env, policy, sensing
        self.n = n = env.num_envs
        self.dt = env.control_dt
        self.rng = np.random.default_rng(seed)
        cfg = env.cfg
        arm = ArmModel(policy.robot)
        self.runners = [
            PolicyRunner(policy, target=np.zeros(3), launch_point=np.zeros(3), v_req=np.zeros(3), sensing=sensing,
                         task=cfg.task, control=cfg.control, gravity=gravity, arm=arm)
            for _ in range(n)
        ]  # fmt: skip
        self.tracker = TrackerSim(n, sensing, self.rng)
        self.obs = np.zeros((n, OBS_DIM), dtype=np.float32)
        self.runner_time_s = 0.0
        self.runner_steps = 0
        self._err = {k: [] for k in ("ball_pos", "ball_vel", "joint_vel", "tray_vel")}
        self._stage_agree = 0
        self._stage_count = 0

    def __call__(self, obs_unused):
        torch, env, n = self.torch, self.env, self.n
        v = env.scene.views
        q_true = v.arm_q.cpu().numpy().astype(np.float64)
        ball_true = v.ball_pos.cpu().numpy().astype(np.float64)
        ball_vel_true = v.ball_vel.cpu().numpy().astype(np.float64)
        qd_true = v.arm_qd.cpu().numpy().astype(np.float64)
        tray_vel_true = v.tray_vel.cpu().numpy().astype(np.float64)
        sim_stage = env.views.stage.cpu().numpy()
        step = env.views.episode_step.cpu().numpy()
        fresh = np.flatnonzero(step == 0)
        if fresh.size:
            target = env.views.target.cpu().numpy().astype(np.float64)
            launch = env.views.launch_point.cpu().numpy().astype(np.float64)
            v_req = env.views.v_req.cpu().numpy().astype(np.float64)
        t0 = time.perf_counter()
        s = self.sensing
        for w in fresh:
            prior = {}
            if math.isfinite(s.launch_velocity_std):
                prior = {
                    "ball_pos": ball_true[w] + self.rng.normal(0.0, s.tracker_noise_m, 3),
                    "ball_pos_std": max(s.tracker_noise_m, 1e-4),
                    "ball_vel": ball_vel_true[w] + self.rng.normal(0.0, s.launch_velocity_std, 3),
                    "ball_vel_std": max(s.launch_velocity_std, 1e-3),
                }
            self.runners[w].reset(q_true[w], 0.0, target=target[w], launch_point=launch[w], v_req=v_req[w],
                                  **prior)  # fmt: skip
            self.tracker.reset(w, ball_true[w], 0.0)
        q_meas = q_true
        if self.sensing.encoder_noise_rad > 0.0:
            q_meas = q_true + self.rng.normal(0.0, self.sensing.encoder_noise_rad, q_true.shape)
        for w in range(n):
            r, t = self.runners[w], float(step[w]) * self.dt
            for ts, p in self.tracker.advance(w, t, ball_true[w]):
                r.add_ball_measurement(p, ts)
            self.obs[w] = r.observe(t, q_meas[w])
        actions = self.policy(self.obs)
        q_target = np.stack([self.runners[w].command(actions[w]) for w in range(n)])
        self.runner_time_s += time.perf_counter() - t0
        self.runner_steps += n
        a_eff = np.clip((q_target - q_true) / (self.dt * env.cfg.control.action_scale), -1.0, 1.0)
        self._record(ball_true, ball_vel_true, qd_true, tray_vel_true, sim_stage)
        return torch.as_tensor(a_eff, dtype=torch.float32, device=env.device)

    def _record(self, ball_pos, ball_vel, qd, tray_vel, sim_stage) -> None:
        est = [r.est for r in self.runners]
        err = self._err
        f32 = np.float32
        err["ball_pos"].append(np.linalg.norm(np.stack([e.ball_pos for e in est]) - ball_pos, axis=1).astype(f32))
        err["ball_vel"].append(np.linalg.norm(np.stack([e.ball_vel for e in est]) - ball_vel, axis=1).astype(f32))
        err["joint_vel"].append(np.abs(np.stack([e.joint_vel for e in est]) - qd).max(axis=1).astype(f32))
        err["tray_vel"].append(np.linalg.norm(np.stack([e.tray_vel for e in est]) - tray_vel, axis=1).astype(f32))
        # the simulator's stage after this step's update is the one the runner's update mirrors
        self._stage_agree += int(sum(int(r.stage == s) for r, s in zip(self.runners, sim_stage, strict=True)))
        self._stage_count += self.n

    def estimation(self) -> dict:
        """Errors of the runners' estimates against the simulator's truth over every world and step:
        {ball_pos_m, ball_vel_mps, tray_vel_mps, joint_vel_radps: {median, p95}, stage_agreement: share}."""
        out = {}
        names = {"ball_pos": "ball_pos_m", "ball_vel": "ball_vel_mps", "tray_vel": "tray_vel_mps",
                 "joint_vel": "joint_vel_radps"}  # fmt: skip
        for key, label in names.items():
            e = np.concatenate(self._err[key]) if self._err[key] else np.zeros(1)
            out[label] = {"median": float(np.median(e)), "p95": float(np.percentile(e, 95))}
        out["stage_agreement"] = self._stage_agree / max(self._stage_count, 1)
        return out


class OnnxActor:
    """``actor(obs (N, 52) torch) -> actions (N, 7) torch`` through an ``OnnxPolicy`` on the host: the ideal
    run of ``evaluate_deploy_sim`` uses the very network the runners use."""

    def __init__(self, policy: OnnxPolicy, device):
        self.policy, self.device = policy, device

    def __call__(self, obs):
        import torch

        return torch.as_tensor(self.policy(obs.cpu().numpy()), dtype=torch.float32, device=self.device)


def evaluate_deploy_sim(
    policy: str | Path | None,
    episodes: int = 100,
    seed: int = 0,
    sensing: SensingConfig | None = None,
    num_envs: int | None = None,
    device: str | None = None,
    *,
    config=None,
    json_out: str | Path | None = None,
    console=None,
) -> dict:
    """Closed-loop deploy-sim evaluation of ``policy`` (an exported ``.onnx``, a training checkpoint exported on
    the fly, or None: the shipped policy) in the env it was trained in (its metadata's ``env_config``, noise off,
    every episode a throw): ``episodes`` episodes with one ``PolicyRunner`` per world on simulated
    sensors (``DeploySimActor``), and the same episodes (same env seed: world w's k-th throw is the same in both)
    with the simulator's own observations; both through the same ONNX network. Episode ends and success are the
    simulator's (ground truth), not the runners' stage estimates.

    Returns (and writes to ``json_out``) the keys of ``nonprehensile eval``'s JSON for the deploy run
    (``stages``, ``success``, ``ends``, ``throw_back``, ``episode_length_s``, ``control_steps``,
    ``wall_time_s``, ``episodes``, ``worlds``, ``seed``, ``env_seed``, ``device``, ``robot``,
    ``layout_version``, with ``checkpoint`` = the policy file) plus::

        sensing          SensingConfig as a dict
        ideal            {stages, success, ends, throw_back, episode_length_s, control_steps, wall_time_s}: the
                         same episodes with ideal observations
        success_drop     ideal success rate - deploy success rate (positive: sensing costs success)
        stage_drop       {label: ideal rate - deploy rate} for C … TB
        estimation       DeploySimActor.estimation(): estimate errors against the truth, stage agreement
        runner_us_per_world_step   host time of the runners per world and control step (batched inference), µs
    """
    from rich.console import Console

    from nonprehensile.config import training_config
    from nonprehensile.inputs import (
        EVAL_GPU_ENVS,
        check_writable,
        default_envs,
        resolve_checkpoint,
        resolve_device,
        write_results,
    )
    from nonprehensile.sim.memory import check_worlds_fit
    from nonprehensile.startup import announce_compile
    from nonprehensile.tools import evaluate
    from nonprehensile.tools.export import load_policy_file

    console = console or Console()
    sensing = sensing or SensingConfig()
    if episodes < 1:
        raise DeployError(f"--episodes must be at least 1, got {episodes}")
    if num_envs is not None and num_envs < 1:
        raise DeployError(f"--envs must be at least 1, got {num_envs}")
    if json_out is not None:
        check_writable(json_out, "--json")
    path = resolve_checkpoint(policy)
    onnx_policy, tmp = load_policy_file(path)
    robot = onnx_policy.robot.name
    trained = onnx_policy.env_config or training_config(robot)  # a file exported before it held its env config
    cfg = config if config is not None else evaluate.env_config(trained)
    device = resolve_device(device)
    n = min(num_envs or default_envs(device, EVAL_GPU_ENVS), episodes)
    check_worlds_fit(n, device)
    env_seed = seed + evaluate.EVAL_SEED_OFFSET
    announce_compile(device)
    try:
        ideal, deploy, deploy_actor = _run_ideal_and_deploy(onnx_policy, cfg, sensing, n, device, env_seed, seed,
                                                            episodes)  # fmt: skip
    finally:
        if tmp is not None:
            tmp.cleanup()
    result = {
        "checkpoint": str(path),
        "robot": robot,
        "layout_version": LAYOUT_VERSION,
        "episodes": episodes,
        "worlds": n,
        "seed": seed,
        "env_seed": env_seed,
        "device": device,
        **deploy,
        "sensing": dataclasses.asdict(sensing),
        "ideal": ideal,
        "success_drop": ideal["success"]["rate"] - deploy["success"]["rate"],
        "stage_drop": {k: ideal["stages"][k]["rate"] - deploy["stages"][k]["rate"] for k in STAGE_LABELS},
        "estimation": deploy_actor.estimation(),
        "runner_us_per_world_step": 1e6 * deploy_actor.runner_time_s / max(deploy_actor.runner_steps, 1),
    }
    evaluate.print_report(result, console, run="the deployment runner (tracker and encoders, state estimated)")
    print_comparison(result, console)
    if json_out is not None:
        write_results(result, json_out)
    return result


def _run_ideal_and_deploy(onnx_policy: OnnxPolicy, cfg, sensing: SensingConfig, n: int, device: str, env_seed: int,
                          seed: int, episodes: int):  # fmt: skip
    """The same episodes twice, each in a fresh env of the same seed: with the simulator's observations, then with
    one ``PolicyRunner`` per world on simulated sensors; (ideal summary, deploy summary, the deploy actor)."""
    from nonprehensile.task.env import make_env
    from nonprehensile.tools import evaluate

    runs, deploy_actor = {}, None
    for name in ("ideal", "deploy"):
        env = make_env(n, device, env_seed, cfg)
        if name == "ideal":
            actor = OnnxActor(onnx_policy, env.device)
        else:
            actor = deploy_actor = DeploySimActor(env, onnx_policy, sensing, seed, cfg.randomization.gravity)
        t0 = time.perf_counter()
        records, steps, *_ = evaluate.run_episodes(env, actor, episodes)
        runs[name] = {
            "control_steps": steps,
            "wall_time_s": time.perf_counter() - t0,
            **evaluate.summarize(records, env.control_dt),
        }
        del env
    return runs["ideal"], runs["deploy"], deploy_actor


def print_comparison(r: dict, console) -> None:
    """The deploy-sim run next to the ideal one, stage by stage, and the estimation errors."""
    from rich.table import Table

    s = r["sensing"]
    table = Table(
        title=f"deploy-sim vs ideal observations (tracker {s['tracker_rate_hz']:g} Hz, noise "
        f"{1000 * s['tracker_noise_m']:g} mm, latency {1000 * s['tracker_latency_s']:g} ms; encoder noise "
        f"{s['encoder_noise_rad']:g} rad)",
        title_justify="left",
    )
    for col in ("stage reached", "ideal", "deploy", "drop"):
        table.add_column(col, justify="left" if col == "stage reached" else "right")
    for label in STAGE_LABELS:
        i, d = r["ideal"]["stages"][label]["rate"], r["stages"][label]["rate"]
        table.add_row(label, f"{i:.3f}", f"{d:.3f}", f"{i - d:+.3f}")
    i, d = r["ideal"]["success"]["rate"], r["success"]["rate"]
    table.add_row("success", f"{i:.3f}", f"{d:.3f}", f"{i - d:+.3f}")
    console.print(table)
    e = r["estimation"]
    console.print(
        f"estimates vs truth (median / p95): ball position {1000 * e['ball_pos_m']['median']:.1f} / "
        f"{1000 * e['ball_pos_m']['p95']:.1f} mm, ball velocity {e['ball_vel_mps']['median']:.3f} / "
        f"{e['ball_vel_mps']['p95']:.3f} m/s, tray velocity {e['tray_vel_mps']['median']:.4f} / "
        f"{e['tray_vel_mps']['p95']:.4f} m/s; stage agrees with the simulator's {100 * e['stage_agreement']:.1f}% "
        f"of steps; runners {r['runner_us_per_world_step']:.0f} µs per world and step",
        highlight=False,
    )
