"""``PolicyRunner``: the policy on deployment inputs for one robot, one control cycle at a time (the package
docstring shows the loop), ``throw_back_velocity`` for the operator's task, and ``time_runner_cycle``."""

from __future__ import annotations

import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from nonprehensile.config import DEFAULT_GRAVITY, ControlConfig, SensingConfig, TaskConfig
from nonprehensile.deploy.estimation import ArmModel, BallFilter, JointVelocityEstimator, TrayHistory, TrayState
from nonprehensile.deploy.policy import OnnxPolicy
from nonprehensile.layout import ACTION_DIM, NUM_JOINTS, OBS_DIM
from nonprehensile.sim.robots import RobotSpec, get_robot
from nonprehensile.sim.throwback import release_reference, required_velocity
from nonprehensile.task.task_np import StageTracker, build_observation

# --- the throw-back velocity -------------------------------------------------------------------------------------


def throw_back_velocity(
    launch_point, *, robot: RobotSpec | str = "iiwa7", throw=None, gravity=None
) -> tuple[np.ndarray, bool]:
    """(v_req (3,), capped) for a ball thrown from ``launch_point``, computed as the simulator's reset does
    (``throwback.required_velocity``): the lowest-speed ballistic velocity from the robot's release point to the
    launch point, its speed cut to κ (``ThrowConfig.release_speed_share``) × the robot's reference throw's speed.
    NumPy only."""
    from nonprehensile.config import RandomizationConfig, ThrowConfig

    robot = get_robot(robot) if isinstance(robot, str) else robot
    throw = throw or ThrowConfig()
    gravity = np.asarray(RandomizationConfig().gravity if gravity is None else gravity, dtype=np.float64)
    ref = release_reference(robot.name)
    v, capped = required_velocity(ref.point, launch_point, gravity, throw.release_speed_share * ref.speed)
    return np.asarray(v, dtype=np.float64), bool(capped)


# --- the runner --------------------------------------------------------------------------------------------------


@dataclass
class RunnerStep:
    """What one control cycle produced."""

    action: np.ndarray
    """The policy's action (7,), clipped to [-1, 1], non-finite values zeroed (as the simulator does)."""
    q_target: np.ndarray
    """Joint position targets (7,), rad: clamp(q + Δt·a·k_a, ±fraction·limit), for FRI's POSITION mode."""
    obs: np.ndarray
    """The 52 observation values the policy saw (float32)."""
    stage: int
    """The runner's stage after this cycle's update (Stage)."""


@dataclass
class Estimates:
    """The runner's current estimates (after the last ``observe``), base frame, SI."""

    joint_vel: np.ndarray = field(default_factory=lambda: np.zeros(NUM_JOINTS))
    tray_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tray_quat: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 0.0, 1.0]))
    tray_normal: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    tray_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ball_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    ball_vel: np.ndarray = field(default_factory=lambda: np.zeros(3))


class PolicyRunner:
    """The policy on deployment inputs, for one robot (``nonprehensile.deploy``'s docstring shows the loop). Not
    thread-safe: one control loop.

    ``policy``: an ``OnnxPolicy`` (may be shared by several runners) or the path of an exported ``.onnx``.
    ``target``, ``launch_point`` (the thrower's position: the throw-back's direction) and ``v_req``: the task, base
    frame (``throw_back_velocity`` computes v_req as the simulator does). ``gravity``: the ball
    filter's and the throw test's, m/s². The control step, action scale and limits come from the policy's
    metadata (``control``: to override them, e.g. with the simulator's ControlConfig); ``task`` must be the
    TaskConfig the policy was trained with (the thresholds of the stage machine): by default the metadata's, or
    TaskConfig() for a file exported before the metadata held it."""

    def __init__(
        self,
        policy: OnnxPolicy | str | Path,
        *,
        target,
        launch_point,
        v_req,
        sensing: SensingConfig | None = None,
        task: TaskConfig | None = None,
        control: ControlConfig | None = None,
        gravity=DEFAULT_GRAVITY,
        arm: ArmModel | None = None,
    ):
        self.policy = policy if isinstance(policy, OnnxPolicy) else OnnxPolicy(policy)
        self.sensing = sensing or SensingConfig()
        trained = self.policy.env_config
        self.task = task or (trained.task if trained is not None else TaskConfig())
        controller = self.policy.metadata.get("controller") or {}
        self.control = control or ControlConfig(
            action_scale=self.policy.action_scale,
            target_limit_fraction=self.policy.target_limit_fraction,
            stiffness=tuple(controller.get("stiffness", ControlConfig().stiffness)),
            damping=tuple(controller.get("damping", ControlConfig().damping)),
        )
        self.robot = self.policy.robot
        self.arm = arm or ArmModel(self.robot)
        self.dt = self.policy.control_dt
        self.q_limit = self.policy.q_limit
        _, _, tau_lim = self.robot.limits()
        self.tau_limit = tau_lim.astype(np.float64)
        self.gravity = np.asarray(gravity, dtype=np.float64)
        self.release_point = np.asarray(release_reference(self.robot.name).point, dtype=np.float64)
        self.velocity = JointVelocityEstimator(self.sensing.velocity_filter_hz)
        self.ball = BallFilter(self.sensing, self.task, self.gravity)
        self.tray = TrayHistory()
        self.stages = StageTracker(self.task, self.release_point, self.gravity)
        self.est = Estimates()
        self._obs_in = np.zeros((1, OBS_DIM), dtype=np.float32)
        self._pending: list[tuple[float, np.ndarray]] = []
        self.set_task(target=target, launch_point=launch_point, v_req=v_req)
        self.reset(np.asarray(self.robot.home, dtype=np.float64), t=0.0)

    # --- episode --------------------------------------------------------------------------------------------

    def set_task(self, *, target, launch_point, v_req) -> None:
        self.target = np.asarray(target, dtype=np.float64).reshape(3)
        self.launch_point = np.asarray(launch_point, dtype=np.float64).reshape(3)
        self.v_req = np.asarray(v_req, dtype=np.float64).reshape(3)

    def reset(
        self, q, t: float = 0.0, *, ball_pos=None, ball_vel=None, ball_pos_std: float = 0.1,
        ball_vel_std: float | None = None, **task,
    ) -> None:  # fmt: skip
        """Start an episode at time ``t`` (s) from the measured joint positions ``q`` (at rest). The ball filter
        starts from the prior ``ball_pos`` (default: the launch point) ± ``ball_pos_std`` and ``ball_vel``
        ± ``ball_vel_std`` (default: 0 ± 10 m/s, i.e. unknown until two samples have arrived; with ``ball_vel``
        given, ± 0.5 m/s). ``task``: a new target / launch_point / v_req (all three)."""
        if task:
            self.set_task(**task)
        self.q = np.asarray(q, dtype=np.float64).copy()
        self.t = float(t)
        self.velocity.reset(self.q, t)
        self.tray.clear()
        self._pending.clear()
        start = self.launch_point if ball_pos is None else ball_pos
        if ball_vel_std is None:
            ball_vel_std = 10.0 if ball_vel is None else 0.5
        self.ball.reset(start, t, vel=ball_vel, pos_std=ball_pos_std, vel_std=ball_vel_std)
        self.stages.reset(start)
        self.prev_action = np.zeros(ACTION_DIM)
        self._fresh = True

    # --- inputs ---------------------------------------------------------------------------------------------

    def add_ball_measurement(self, position, sample_time: float | None = None) -> None:
        """A tracker sample: ball centre (3,), base frame, m, taken at ``sample_time`` (s, the runner's clock;
        default: now minus ``tracker_latency_s``). Fused at the next ``observe`` (in sample-time order)."""
        ts = (self.t - self.sensing.tracker_latency_s) if sample_time is None else float(sample_time)
        self._pending.append((ts, np.asarray(position, dtype=np.float64).reshape(3)))

    # --- the cycle ------------------------------------------------------------------------------------------

    def observe(self, t: float, q, *, qd=None, ball_pos=None, ball_vel=None) -> np.ndarray:
        """Estimate the state at control time ``t`` (s) from the joint positions ``q`` measured then (7, rad),
        update the stage and return the 52 observation values. ``qd``, ``ball_pos``, ``ball_vel``: known values
        that replace the estimates (ideal inputs, for tests and comparisons)."""
        self.t = float(t)
        self.q = np.asarray(q, dtype=np.float64).copy()
        est = self.est
        est.joint_vel = self.velocity.update(self.q, t) if qd is None else np.asarray(qd, dtype=np.float64)
        if qd is not None:
            self.velocity.reset(self.q, t, est.joint_vel)
        est.tray_pos, est.tray_quat, est.tray_normal, est.tray_vel = self.arm.tray_state(self.q, est.joint_vel)
        self.tray.push(TrayState(self.t, est.tray_pos, est.tray_normal, est.tray_vel))
        if self._pending:
            for ts, z in sorted(self._pending, key=lambda s: s[0]):
                self.ball.update(z, ts, self.tray)
            self._pending.clear()
        est.ball_pos, est.ball_vel = self.ball.estimate(self.t, self.tray)
        if ball_pos is not None:
            est.ball_pos = np.asarray(ball_pos, dtype=np.float64)
        if ball_vel is not None:
            est.ball_vel = np.asarray(ball_vel, dtype=np.float64)
        if not self._fresh:  # the simulator's first observation of an episode comes before any stage update
            self.stages.update(est.ball_pos, est.ball_vel, est.tray_pos, est.tray_normal, est.tray_vel, self.target,
                               self.launch_point, self.v_req)  # fmt: skip
        self._fresh = False
        return build_observation(
            prev_action=self.prev_action, joint_pos=self.q, joint_vel=est.joint_vel, q_limit=self.q_limit,
            ball_pos=est.ball_pos, tray_pos=est.tray_pos, ball_vel=est.ball_vel, tray_vel=est.tray_vel,
            tray_quat=est.tray_quat, target=self.target, release_point=self.release_point, v_req=self.v_req,
            stage=self.stages.stage, hover_point=self.stages.hover_point,
        )  # fmt: skip

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The policy's output for one observation (52,): the Softsign mean, in (-1, 1); ``command`` clips."""
        self._obs_in[0] = obs
        return self.policy(self._obs_in)[0].astype(np.float64)

    def command(self, action) -> np.ndarray:
        """Joint position targets from ``action`` and the q of this cycle; the action becomes the next
        observation's previous action."""
        a = np.asarray(action, dtype=np.float64)
        a = np.clip(np.where(np.isfinite(a), a, 0.0), -1.0, 1.0)
        self.prev_action = a
        lim = self.control.target_limit_fraction * self.q_limit
        return np.clip(self.q + self.dt * a * self.control.action_scale, -lim, lim)

    def step(self, t: float, q, **ideal) -> RunnerStep:
        """One control cycle: ``observe`` (``ideal``: its keyword overrides), the policy, ``command``."""
        obs = self.observe(t, q, **ideal)
        q_target = self.command(self.act(obs))
        return RunnerStep(action=self.prev_action, q_target=q_target, obs=obs, stage=self.stages.stage)

    def torque(self, q_target, q=None, qd=None, include_gravity: bool = True) -> np.ndarray:
        """The simulator's impedance law at the measured q (default: this cycle's) and q̇ (default: the
        estimate): clip(M(q) (Ks (q_target - q) - Kd q̇) + g(q), ±tau_max), N·m. For FRI's TORQUE mode pass
        ``include_gravity=False``: the robot adds its own gravity compensation."""
        q = self.q if q is None else np.asarray(q, dtype=np.float64)
        qd = self.est.joint_vel if qd is None else np.asarray(qd, dtype=np.float64)
        mass, g = self.arm.mass_and_gravity(q)
        c = self.control
        qdd = np.asarray(c.stiffness) * (np.asarray(q_target) - q) - np.asarray(c.damping) * qd
        tau = mass @ qdd + (g if include_gravity else 0.0)
        return np.clip(tau, -self.tau_limit, self.tau_limit)

    @property
    def stage(self) -> int:
        return self.stages.stage

    @property
    def ball_sample_age(self) -> float:
        """Time since the sample of the last fused tracker measurement, s: the estimate is a prediction over this
        long (a control loop should stop trusting it when the tracker loses the ball)."""
        return self.t - self.ball.t

    @property
    def throw_result(self) -> int:
        """THROW_NONE until the ball leaves the tray in TB, then THROW_SUCCESS or THROW_FAILED."""
        return self.stages.throw_result


# --- timing ------------------------------------------------------------------------------------------------------


def time_runner_cycle(
    onnx_path: str | Path, cycles: int = 5000, sensing: SensingConfig | None = None, core: int | None = 0
) -> dict:
    """Time ``cycles`` control cycles of one ``PolicyRunner`` on one CPU core: tracker samples due (100 Hz),
    joint velocity, forward kinematics, ball filter, stage, observation, ONNX inference and the joint targets,
    on a synthetic episode (joints swinging, a ball thrown at the tray). ``core``: the CPU the process is pinned
    to during the timing (None: not pinned; restored afterwards). onnxruntime and torch use one thread.

    Returns {median_us, p99_us, mean_us, max_us (the whole cycle), estimation_median_us (samples, velocities,
    kinematics, filter, stage, observation), inference_median_us (ONNX and the joint targets), cycles, core}.
    The synthetic ball never lands, so the filter's contact update (a 2-row measurement more) is not timed."""
    sensing = sensing or SensingConfig()
    torch = sys.modules.get("torch")  # only where this process already has it (the bench); a robot PC has none
    if torch is not None:
        torch.set_num_threads(1)
    pinned = None
    if core is not None and hasattr(os, "sched_setaffinity"):
        pinned = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {core})
    try:
        policy = OnnxPolicy(onnx_path)
        dt = policy.control_dt
        home = np.asarray(policy.robot.home, dtype=np.float64)
        launch = np.array([2.8, 0.0, 1.2])
        v0 = np.array([-3.0, 0.0, 2.5])
        r = PolicyRunner(policy, target=[0.45, 0.1, 0.97], launch_point=launch, v_req=[2.0, 0.5, 2.0],
                         sensing=sensing)  # fmt: skip
        rng = np.random.default_rng(0)
        period = 1.0 / sensing.tracker_rate_hz
        g = np.asarray(DEFAULT_GRAVITY)
        total, est, inf = [], [], []
        next_sample = 0.0
        warmup = 200
        r.reset(home, 0.0)
        for k in range(cycles + warmup):
            t = k * dt
            tf = t % 1.2  # a throw every 1.2 s
            if tf < dt:
                r.reset(home, t)
            q = home + 0.2 * np.sin(2.0 * np.pi * 0.7 * t + np.arange(NUM_JOINTS))
            c0 = time.perf_counter_ns()
            while next_sample <= t - sensing.tracker_latency_s:
                ft = next_sample % 1.2
                r.add_ball_measurement(launch + v0 * ft + 0.5 * g * ft * ft + rng.normal(0, 0.005, 3), next_sample)
                next_sample += period
            obs = r.observe(t, q)
            c1 = time.perf_counter_ns()
            r.command(r.act(obs))
            c2 = time.perf_counter_ns()
            if k >= warmup:
                total.append(c2 - c0)
                est.append(c1 - c0)
                inf.append(c2 - c1)
    finally:
        if pinned is not None:
            os.sched_setaffinity(0, pinned)
    total_us = np.asarray(total) / 1e3
    return {
        "median_us": float(np.median(total_us)),
        "p99_us": float(np.percentile(total_us, 99)),
        "mean_us": float(total_us.mean()),
        "max_us": float(total_us.max()),
        "estimation_median_us": statistics.median(est) / 1e3,
        "inference_median_us": statistics.median(inf) / 1e3,
        "cycles": cycles,
        "core": core,
    }
