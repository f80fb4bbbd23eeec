"""Deployment: the exported ONNX policy fed from what a real robot cell measures (issue 8).

On the robot, nothing of the simulator is there: FRI reports the measured joint positions every cycle (no
velocities), a ball tracker reports positions at its own rate with noise and latency, and the task (target,
the thrower's position, v_req) comes from the operator. ``PolicyRunner`` turns those into the 52 observation
values the policy was trained on (``layout.OBS_PARTS``, the same formulas as ``kernels/observations.py``), runs
the policy (onnxruntime, one thread) and returns the joint position targets FRI's POSITION command mode takes::

    runner = PolicyRunner("policy.onnx", target=..., launch_point=..., v_req=..., v_req_capped=...)
    runner.reset(q_measured, t=0.0)
    every 4 ms:   runner.add_ball_measurement(p, sample_time)     # whenever the tracker delivers one
                  out = runner.step(t, q_measured)                 # out.q_target -> FRI setJointPosition

Estimation, per cycle (host, NumPy + MuJoCo):
    joint velocities  finite difference of the measured positions through a first-order low-pass
                      (``SensingConfig.velocity_filter_hz``)
    tray pose, velocity  forward kinematics of the robot's MJCF (MuJoCo ``mj_kinematics`` + ``mj_jacBody``,
                      about 2 µs; it matches the simulator's tray state to float32 precision, quaternion sign
                      included), tray velocity = J(q) q̇_est
    ball              a Kalman filter on position and velocity (``BallFilter``): ballistic (gravity) in flight;
                      on the tray it moves with the tray and rolls, the contact fused as soft measurements
                      along the normal; tracker samples are fused at their sample time (latency) and the
                      estimate is predicted forward to the control time; an innovation beyond the gate (an
                      impact, a bounce) re-opens the velocity uncertainty
    stage             ``StageTracker``, a host twin of ``kernels/stages.py`` update_stages, on the estimates

``evaluate_deploy_sim`` closes the loop against the simulator: one runner per world fed with the simulator's
joint positions (+ encoder noise) and its ball sampled like a tracker, against the same throws run with the
simulator's own observations, so the drop in success is what sensing and estimation cost.
``time_runner_cycle`` measures one cycle (estimation + inference) on one CPU core.

Frames: robot base frame (= the simulator's world frame), SI units, quaternions (x, y, z, w) as in the
observation. This module imports neither Warp nor torch at import time: a robot PC needs NumPy, MuJoCo and
onnxruntime only (the deploy-sim evaluation and ``throw_back_velocity`` import the simulator lazily).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import statistics
import tempfile
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from nonprehensile.config import ConfigError, ControlConfig, NonprehensileError, SimConfig, TaskConfig
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, NUM_STAGES, OBS, OBS_DIM, OBS_SCALE, STAGE_LABELS, Stage
from nonprehensile.robots import NUM_JOINTS, RobotSpec, get_robot

TRAY_BODY = "tray"
"""MJCF body whose frame is the tray frame (centre of the top face, +z its normal); as throws.TRAY_BODY."""
DEFAULT_GRAVITY = (0.0, 0.0, -9.81)


class DeployError(NonprehensileError):
    """Bad input to the deployment tools (a file, a flag, a policy without our metadata); one line."""


# --- configuration -----------------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class SensingConfig:
    """What the robot cell measures (the deploy-sim evaluation simulates these sensors) and how the runner
    estimates from it. The runner uses the tracker noise for its filter and the latency to time-stamp samples
    that come without a sample time."""

    # sensors
    tracker_rate_hz: float = 100.0
    """Ball tracker sample rate, Hz."""
    tracker_noise_m: float = 0.005
    """Std of the tracker's position noise, per axis, m (Gaussian, white)."""
    tracker_latency_s: float = 0.010
    """Time from a tracker sample to its arrival at the runner, s."""
    encoder_noise_rad: float = 0.0
    """Std of the measured joint position noise, rad (the iiwa's encoders resolve far below 1e-4 rad)."""
    launch_velocity_std: float = 0.3
    """Deploy-sim only: each episode's ball filter starts from the launch point and the true launch velocity
    plus Gaussian noise of this std per axis, m/s, standing for a tracker that saw the throw begin (on a robot
    the runner starts once the ball flies; the simulator's episode starts at the release). ``inf``: no prior,
    the filter starts from rest and learns the velocity from its first samples."""
    # estimator
    velocity_filter_hz: float = 50.0
    """Cutoff of the first-order low-pass on the finite-difference joint velocity, Hz; 0 = no filter. The
    estimate lags the true velocity by about Δt/2 + Δt (1 - α)/α, α = 1 - exp(-2π cutoff Δt): 3.6 ms at 50 Hz
    and 250 Hz control (2 ms without the filter)."""
    flight_accel_noise: float = 0.3
    """Ball filter process noise in flight: sqrt of the white-noise acceleration spectral density, m/s^1.5
    (what the ballistic model misses: drag, spin, gravity error). Air drag on the 0.1 kg, 8 cm ball is about
    0.35 m/s² at 5 m/s; the simulator has none, and 0.1 would filter its flights better (1.9 vs 2.6 mm rms per
    axis in the tests), but a real ball needs the room."""
    contact_accel_noise: float = 0.5
    """Process noise while the ball is on the tray, m/s^1.5 (rolling relative to the tray)."""
    contact_height_std: float = 0.002
    """On the tray, "height of the ball centre above the top face = ball radius" is fused with this std, m."""
    contact_normal_velocity_std: float = 0.05
    """On the tray, "ball velocity along the normal = the tray's" is fused with this std, m/s."""
    contact_normal_speed: float = 0.5
    """The ball counts as resting on the tray for the filter when it is on the tray (stage rule, 1 cm margin)
    and its speed along the normal relative to the tray is below this, m/s; otherwise it flies (a bounce)."""
    gate_chi2: float = 16.27
    """Squared innovation over its variance (3 dof) beyond which a sample is taken as an impact: 99.9%."""
    impact_velocity_std: float = 3.0
    """Velocity std added to the filter on an impact (the velocity is re-learnt from the next samples), m/s."""

    def validate(self) -> None:
        for name in ("tracker_rate_hz", "contact_normal_speed", "gate_chi2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"sensing.{name}: must be > 0, got {value}")
        for name in ("tracker_noise_m", "tracker_latency_s", "encoder_noise_rad", "velocity_filter_hz",
                     "flight_accel_noise", "contact_accel_noise", "contact_height_std", "contact_normal_velocity_std",
                     "impact_velocity_std"):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"sensing.{name}: must be >= 0, got {value}")
        if not self.launch_velocity_std >= 0.0:  # inf allowed: no prior
            raise ConfigError(f"sensing.launch_velocity_std: must be >= 0 or inf, got {self.launch_velocity_std}")


# --- the policy file ---------------------------------------------------------------------------------------------


class OnnxPolicy:
    """An exported policy (nonprehensile/export.py) in onnxruntime: ``policy(obs (B, 52)) -> action (B, 7)``.

    One intra-op and one inter-op thread, sequential execution: a control loop must not fan out over cores it
    shares with the FRI client. The metadata (robot, action scale, control step, limits) is read from the
    file; a file without it, or for another observation layout, is refused."""

    def __init__(self, path: str | Path, threads: int = 1):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise DeployError(f"no policy file at {self.path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = threads
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for a damaged file
            first = (str(e).strip().splitlines() or [""])[0][:160]
            raise DeployError(f"{self.path} is not a loadable ONNX model ({first})") from None
        props = self.session.get_modelmeta().custom_metadata_map
        if "nonprehensile" not in props:
            raise DeployError(f"{self.path} holds no nonprehensile metadata (export it with `nonprehensile export`)")
        meta = json.loads(props["nonprehensile"])
        if (meta.get("layout_version"), meta.get("obs_dim"), meta.get("action_dim")) != (
            LAYOUT_VERSION,
            OBS_DIM,
            ACTION_DIM,
        ):
            raise DeployError(
                f"{self.path} was exported for observation layout {meta.get('layout_version')}; "
                f"this code builds layout {LAYOUT_VERSION}"
            )
        self.metadata = meta
        try:
            self.robot: RobotSpec = get_robot(meta["robot"]["name"])
        except ValueError as e:
            raise DeployError(f"{self.path}: {e}") from None
        action = meta["action"]
        self.action_scale = float(action["action_scale"])
        self.control_dt = float(action["control_dt"])
        self.target_limit_fraction = float(action["target_limit_fraction"])
        self.q_limit = np.asarray(meta["robot"]["joint_pos_limit"], dtype=np.float64)
        self.input_name = self.session.get_inputs()[0].name
        self.output_name = self.session.get_outputs()[0].name

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.ascontiguousarray(obs, dtype=np.float32)
        return self.session.run([self.output_name], {self.input_name: obs.reshape(-1, OBS_DIM)})[0]


def export_untrained_policy(out: str | Path, seed: int = 0, robot: str = "iiwa7") -> Path:
    """Write an untrained (randomly initialised) policy as ONNX with full metadata: for tests, the bench and
    the FRI dry run where no trained policy exists. Needs torch and onnx."""
    import torch

    from nonprehensile import export
    from nonprehensile.ppo import ActorCritic, NetworkSpec

    out = Path(out)
    spec = NetworkSpec()
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        policy = ActorCritic(spec)
    ckpt = {"network": spec.to_dict(), "run": {"robot": robot, "seed": seed}, "iteration": 0, "saved_at": None}
    metadata = export.policy_metadata(ckpt, Path(f"untrained-seed{seed}"))
    export.export_onnx(policy.actor.eval(), metadata, out)
    return out


def load_policy_file(policy: str | Path) -> tuple[OnnxPolicy, tempfile.TemporaryDirectory | None]:
    """An ``OnnxPolicy`` from an ``.onnx`` file, or from a training checkpoint exported to ONNX in a temporary
    folder (returned, so that the caller keeps it alive; None for an ONNX file)."""
    path = Path(policy)
    if path.suffix == ".onnx":
        return OnnxPolicy(path), None
    from nonprehensile import export, runner

    ckpt = runner.read_checkpoint(path)
    tmp = tempfile.TemporaryDirectory(prefix="nonprehensile-deploy-")
    out = Path(tmp.name) / (path.stem + ".onnx")
    export.export_onnx(runner.load_policy(path, "cpu"), export.policy_metadata(ckpt, path), out)
    return OnnxPolicy(out), tmp


# --- the throw-back velocity -------------------------------------------------------------------------------------


def throw_back_velocity(
    launch_point, *, robot: RobotSpec | str = "iiwa7", task: TaskConfig | None = None, throw=None, gravity=None
) -> tuple[np.ndarray, bool]:
    """(v_req (3,), capped) for a ball thrown from ``launch_point``, computed as the simulator's reset does:
    the lowest-speed ballistic velocity from the release point to the launch point, cut to
    ``throw_speed_fraction`` × the tray's top speed along it at the release pose (``throws.throw_back_budget``,
    the pose chosen for the middle of the launch box). Imports the simulator's host code (Warp)."""
    from nonprehensile import throws
    from nonprehensile.config import RandomizationConfig, ThrowConfig

    robot = get_robot(robot) if isinstance(robot, str) else robot
    task = task or TaskConfig()
    throw = throw or ThrowConfig()
    nominal = RandomizationConfig().gravity
    gravity = np.asarray(nominal if gravity is None else gravity, dtype=np.float64)
    budget = _budget(robot.name, tuple(task.release_point), throw.throw_speed_fraction, tuple(throw.launch_lo),
                     tuple(throw.launch_hi), tuple(nominal))  # fmt: skip
    v = throws.min_speed_velocity(task.release_point, launch_point, gravity)
    v_capped, capped = throws.cap_velocity(v, budget.jacobian, budget.qd_limit, budget.fraction)
    return np.asarray(v_capped, dtype=np.float64), bool(capped)


@functools.lru_cache(maxsize=8)
def _budget(robot: str, release_point, fraction, launch_lo, launch_hi, gravity):
    """The release pose's speed budget (an IK solve, ~0.4 s): once per robot and task."""
    from nonprehensile import throws

    toward = 0.5 * (np.asarray(launch_lo) + np.asarray(launch_hi))
    joint_speed = ControlConfig().top_joint_speed(SimConfig().control_dt)  # the simulator's default law
    return throws.throw_back_budget(get_robot(robot), release_point, fraction, toward=toward, gravity=gravity,
                                    joint_speed=joint_speed)  # fmt: skip


# --- kinematics and dynamics of the arm (MuJoCo, host) -----------------------------------------------------------


class ArmModel:
    """The robot's MJCF in MuJoCo (CPU): tray pose and velocity from joint positions and velocities, and the
    mass matrix and gravity torque for the impedance law. One MjData, reused every call."""

    def __init__(self, robot: RobotSpec):
        self.robot = robot
        self.model = mujoco.MjModel.from_xml_path(robot.mjcf_path)
        self.data = mujoco.MjData(self.model)
        self.tray = self.model.body(TRAY_BODY).id
        self._jac = np.zeros((3, self.model.nv))
        self._mass = np.zeros((self.model.nv, self.model.nv))
        self._bias = np.zeros(self.model.nv)

    def tray_state(self, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(position (3,), quaternion x y z w (4,), normal (3,), linear velocity of the tray frame (3,)) at
        joint positions q and velocities qd (7), base frame. The velocity is J(q) qd of the frame's origin,
        as the simulator reports it (not the centre of mass)."""
        m, d = self.model, self.data
        d.qpos[:NUM_JOINTS] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)  # cdof, which mj_jacBody reads
        mujoco.mj_jacBody(m, d, self._jac, None, self.tray)
        w, x, y, z = d.xquat[self.tray]
        quat = np.array([x, y, z, w])
        normal = d.xmat[self.tray].reshape(3, 3)[:, 2].copy()
        return d.xpos[self.tray].copy(), quat, normal, self._jac[:, :NUM_JOINTS] @ qd

    def mass_and_gravity(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M(q) (7, 7) with the joint armature, g(q) (7,)): the joint-space mass matrix and the torque that
        holds the arm (tray included) against gravity, N·m. The MJCF's gravity (0, 0, -9.81)."""
        m, d = self.model, self.data
        d.qpos[:NUM_JOINTS] = q
        d.qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_crb(m, d)
        mujoco.mj_comVel(m, d)
        mujoco.mj_fullM(m, d, self._mass)
        mujoco.mj_rne(m, d, 0, self._bias)  # with qvel = 0 the bias force is the gravity force alone
        return self._mass[:NUM_JOINTS, :NUM_JOINTS].copy(), self._bias[:NUM_JOINTS].copy()


# --- joint velocities --------------------------------------------------------------------------------------------


class JointVelocityEstimator:
    """q̇ from measured positions: the finite difference over the last cycle, through a first-order low-pass
    (exact discretisation, α = 1 - exp(-2π f_c Δt)); f_c = 0 passes the finite difference through."""

    def __init__(self, cutoff_hz: float, num_joints: int = NUM_JOINTS):
        self.cutoff_hz = float(cutoff_hz)
        self.q = np.zeros(num_joints)
        self.qd = np.zeros(num_joints)
        self.t: float | None = None

    def reset(self, q: np.ndarray, t: float, qd: np.ndarray | None = None) -> None:
        self.q = np.array(q, dtype=np.float64)
        self.qd = np.zeros_like(self.q) if qd is None else np.array(qd, dtype=np.float64)
        self.t = float(t)

    def update(self, q: np.ndarray, t: float) -> np.ndarray:
        """The estimate at time ``t`` (s) from the position measured then."""
        q = np.asarray(q, dtype=np.float64)
        if self.t is None:
            self.reset(q, t)
            return self.qd
        dt = t - self.t
        if dt <= 0.0:  # a repeated or out-of-order sample: nothing new
            return self.qd
        fd = (q - self.q) / dt
        alpha = 1.0 if self.cutoff_hz <= 0.0 else 1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt)
        self.qd = self.qd + alpha * (fd - self.qd)
        self.q = q.copy()
        self.t = float(t)
        return self.qd


# --- the ball ----------------------------------------------------------------------------------------------------


@dataclass
class TrayState:
    """The tray at one control time, as the runner computed it from the joints."""

    t: float
    pos: np.ndarray
    normal: np.ndarray
    vel: np.ndarray


class TrayHistory:
    """The last control cycles' tray states, interpolated at tracker sample times (which fall between them)."""

    def __init__(self, length: int = 64):
        self.states: deque[TrayState] = deque(maxlen=length)

    def clear(self) -> None:
        self.states.clear()

    def push(self, s: TrayState) -> None:
        self.states.append(s)

    def at(self, t: float) -> TrayState | None:
        """Linear interpolation in time (normal renormalised); clamped to the oldest and newest state."""
        if not self.states:
            return None
        newest = self.states[-1]
        if t >= newest.t:
            return newest
        prev = None
        for s in reversed(self.states):
            if s.t <= t:
                prev = s
                break
            nxt = s
        if prev is None:
            return self.states[0]
        u = (t - prev.t) / (nxt.t - prev.t)
        n = prev.normal + u * (nxt.normal - prev.normal)
        return TrayState(
            t, prev.pos + u * (nxt.pos - prev.pos), n / np.linalg.norm(n), prev.vel + u * (nxt.vel - prev.vel)
        )


ROLL_FRACTION = 5.0 / 7.0
"""A solid sphere rolling without slip on a plane accelerates at 5/7 of the tangential (apparent) gravity."""


class BallFilter:
    """Kalman filter on the ball's position and velocity (6 states, base frame).

    Between tracker samples (white-noise acceleration, spectral density s², s = ``flight_accel_noise`` or
    ``contact_accel_noise``):
        in flight       p += v τ + g τ²/2,  v += g τ                          (ballistic)
        on the tray     p += v τ + (Δp_tray - v_tray(t0) τ) + a_roll τ²/2,  v += Δv_tray + a_roll τ
                        (moves with the tray and rolls without slip: a_roll = 5/7 of the tangential part of
                        g - a_tray, the tray's apparent gravity; its rotation is left to the process noise)
    "On the tray" is decided after each sample from the estimate (``_on_tray``); while the tray accelerates away
    from the ball faster than gravity along its normal ((a_tray - g)·n < 0: the ball lifts off, a throw), the
    ballistic model is used. On the tray the contact is fused as two soft measurements along the normal:
    height above the top face = ball radius (std ``contact_height_std``) and normal velocity = the tray's
    (std ``contact_normal_velocity_std``); the tangential motion (rolling) is not constrained.

    A tracker sample is fused at its own sample time (the filter lives at the time of its last sample); the
    estimate at a control time is a prediction from there and is not stored, so latency costs prediction, not
    bias. Samples older than the filter's time are dropped. A sample whose innovation exceeds the gate is an
    impact (catch, bounce, a push by the tray's edge): the velocity uncertainty is re-opened before the update."""

    def __init__(self, sensing: SensingConfig, task: TaskConfig, gravity=DEFAULT_GRAVITY):
        self.cfg = sensing
        self.task = task
        self.gravity = np.asarray(gravity, dtype=np.float64)
        self._eye = np.eye(3)
        self.reset(np.zeros(3), 0.0)

    def reset(self, pos, t: float, vel=None, pos_std: float = 0.1, vel_std: float = 10.0) -> None:
        """Start from a prior: ``pos`` (e.g. the launch point, before the first sample) and ``vel`` (default 0),
        with these stds per axis, m and m/s."""
        v = np.zeros(3) if vel is None else np.asarray(vel, dtype=np.float64)
        self.x = np.concatenate([np.asarray(pos, dtype=np.float64), v])
        self.P = np.diag([pos_std**2] * 3 + [vel_std**2] * 3)
        self.t = float(t)
        self.contact = False
        self.samples = 0
        self.impacts = 0

    def _propagate(self, x, P, t0: float, t1: float, contact: bool, tray: TrayHistory):
        tau = t1 - t0
        if tau <= 0.0:
            return x, P
        p, v = x[:3], x[3:]
        follow = False
        if contact:
            a, b = tray.at(t0), tray.at(t1)
            if a is not None:
                c = self.gravity - (b.vel - a.vel) / tau  # the apparent gravity in the tray's frame
                follow = float(c @ a.normal) <= 0.0  # it presses the ball onto the tray: the contact holds
        if follow:
            # with the tray, plus rolling without slip down the apparent gravity: (5/7) of its tangential part
            roll = ROLL_FRACTION * (c - (c @ a.normal) * a.normal)
            p = p + v * tau + (b.pos - a.pos - a.vel * tau) + (0.5 * tau * tau) * roll
            v = v + (b.vel - a.vel) + tau * roll
        else:
            g = self.gravity
            p = p + v * tau + (0.5 * tau * tau) * g
            v = v + tau * g
        s = self.cfg.contact_accel_noise if contact else self.cfg.flight_accel_noise
        q2 = s * s
        A, B, C = P[:3, :3], P[:3, 3:], P[3:, 3:]
        out = np.empty((6, 6))
        out[:3, :3] = A + tau * (B + B.T) + (tau * tau) * C + (q2 * tau**3 / 3.0) * self._eye
        out[:3, 3:] = B + tau * C + (q2 * tau * tau / 2.0) * self._eye
        out[3:, :3] = out[:3, 3:].T
        out[3:, 3:] = C + (q2 * tau) * self._eye
        return np.concatenate([p, v]), out

    def _on_tray(self, p: np.ndarray, v: np.ndarray, tray: TrayState) -> bool:
        """The stage rule's "on the tray" with a 1 cm margin, and slow along the normal relative to the tray."""
        task, margin = self.task, 0.01
        d = p - tray.pos
        h = float(d @ tray.normal)
        r = float(np.linalg.norm(d - h * tray.normal))
        near = -margin <= h <= task.ball_radius + task.catch_gap + margin and r <= task.tray_radius + margin
        return near and abs(float((v - tray.vel) @ tray.normal)) < self.cfg.contact_normal_speed

    def update(self, z, t: float, tray: TrayHistory) -> bool:
        """Fuse the tracker position ``z`` (3,) sampled at time ``t``; False when it was dropped (too old)."""
        if t < self.t:
            return False
        cfg = self.cfg
        x, P = self._propagate(self.x, self.P, self.t, t, self.contact, tray)
        r = cfg.tracker_noise_m**2 + 1e-12
        y = np.asarray(z, dtype=np.float64) - x[:3]
        S = P[:3, :3] + r * self._eye
        if self.samples >= 2 and float(y @ np.linalg.solve(S, y)) > cfg.gate_chi2:
            self.impacts += 1
            P = P.copy()
            P[:3, :3] += r * self._eye
            P[3:, 3:] += cfg.impact_velocity_std**2 * self._eye
            S = P[:3, :3] + r * self._eye
        K = np.linalg.solve(S, P[:3, :]).T  # P Hᵀ S⁻¹ with H = [I 0]; S is symmetric
        x = x + K @ y
        P = P - K @ P[:3, :]
        ts = tray.at(t)
        self.contact = ts is not None and self._on_tray(x[:3], x[3:], ts)
        if self.contact:
            n = ts.normal
            H = np.zeros((2, 6))
            H[0, :3] = n
            H[1, 3:] = n
            zc = np.array([n @ ts.pos + self.task.ball_radius, n @ ts.vel])
            Rc = np.diag([cfg.contact_height_std**2 + 1e-12, cfg.contact_normal_velocity_std**2 + 1e-12])
            PHt = P @ H.T
            Kc = np.linalg.solve(H @ PHt + Rc, PHt.T).T
            x = x + Kc @ (zc - H @ x)
            P = P - Kc @ PHt.T
        self.x, self.P, self.t = x, 0.5 * (P + P.T), float(t)
        self.samples += 1
        return True

    def estimate(self, t: float, tray: TrayHistory) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) predicted to time ``t`` (the control time), m and m/s."""
        x, _ = self._propagate(self.x, self.P, self.t, t, self.contact, tray)
        return x[:3], x[3:]


# --- the stage machine (host twin of kernels/stages.py) ----------------------------------------------------------


THROW_NONE, THROW_SUCCESS, THROW_FAILED = 0, 1, 2
"""As kernels.stages.ThrowResult (NONE, SUCCESS, FAILED)."""


def ball_on_tray(task: TaskConfig, ball_pos, tray_pos, normal) -> bool:
    """kernels/task_math.py ball_on_tray: gap to the top face along the normal within catch_gap, the centre not
    below the face, inside the disc radius."""
    d = np.asarray(ball_pos) - np.asarray(tray_pos)
    h = float(d @ normal)
    r = float(np.linalg.norm(d - h * np.asarray(normal)))
    return h >= 0.0 and h - task.ball_radius <= task.catch_gap and r <= task.tray_radius


def ball_stable(task: TaskConfig, on: bool, ball_vel, tray_vel) -> bool:
    return (
        on
        and float(np.linalg.norm(ball_vel)) < task.stable_speed
        and float(np.linalg.norm(np.asarray(ball_vel) - np.asarray(tray_vel))) < task.stable_rel_speed
    )


def flight_closest_approach(p0, v0, g, goal, horizon: float, grid: int = 64, refine: int = 24) -> float:
    """kernels/task_math.py flight_closest_approach: the smallest |p0 + v0 t + g t²/2 - goal| for t in
    [0, horizon], by the same grid and golden-section search, m."""
    p0, v0, g, goal = (np.asarray(a, dtype=np.float64) for a in (p0, v0, g, goal))

    def dist(t: float) -> float:
        return float(np.linalg.norm(p0 + v0 * t + (0.5 * t * t) * g - goal))

    dt = horizon / grid
    ts = np.arange(grid + 1) * dt
    path = p0 + ts[:, None] * v0 + (0.5 * ts * ts)[:, None] * g
    ds = np.linalg.norm(path - goal, axis=1)
    i = int(np.argmin(ds))
    best, best_t = float(ds[i]), float(ts[i])
    lo, hi = max(best_t - dt, 0.0), min(best_t + dt, horizon)
    phi = 0.6180339887
    a, b = hi - phi * (hi - lo), lo + phi * (hi - lo)
    fa, fb = dist(a), dist(b)
    for _ in range(refine):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - phi * (hi - lo)
            fa = dist(a)
        else:
            lo, a, fa = a, b, fb
            b = lo + phi * (hi - lo)
            fb = dist(b)
    return min(best, fa, fb)


class StageTracker:
    """The stage machine of ``kernels/stages.py`` (update_stages / reset_stages) for one world, on the host,
    with the same transitions, thresholds (TaskConfig) and counters. The throw back is judged as there; the
    closest approach uses the runner's gravity (the nominal one on a robot: the simulator uses the world's
    perturbed draw, a difference below 1 mm over the flight). After the throw (THROW_SUCCESS or THROW_FAILED,
    where the simulator ends the episode) the stage stays TB and ``throw_result`` keeps the verdict."""

    def __init__(self, task: TaskConfig, gravity=DEFAULT_GRAVITY):
        self.task = task
        self.gravity = np.asarray(gravity, dtype=np.float64)
        self.reset(np.zeros(3))

    def reset(self, ball_pos) -> None:
        self.stage = int(Stage.CATCH)
        self.hold = 0
        self.hover_point = np.array(ball_pos, dtype=np.float64)
        self.completed_mask = 0
        self.throw_result = THROW_NONE
        self.throw_miss = -1.0
        self.reverted = False
        self.completed = -1

    def update(self, ball_pos, ball_vel, tray_pos, normal, tray_vel, target, launch_point, v_req, vreq_capped) -> int:
        """One control step's transition (at most one); returns the new stage."""
        task = self.task
        pb = np.asarray(ball_pos, dtype=np.float64)
        vb = np.asarray(ball_vel, dtype=np.float64)
        on = ball_on_tray(task, pb, tray_pos, normal)
        stable = ball_stable(task, on, vb, tray_vel)
        s, hold = self.stage, self.hold
        new_s, completed, reverted = s, -1, False
        if self.throw_result != THROW_NONE:  # thrown: the episode is over (the simulator resets here)
            self.completed, self.reverted = -1, False
            return s
        if s == Stage.CATCH:
            if on:
                new_s, completed = Stage.STABILIZE, Stage.CATCH
        elif s == Stage.STABILIZE:
            if not on:
                new_s, reverted = Stage.CATCH, True
            elif stable:
                new_s, completed = Stage.HOVER, Stage.STABILIZE
                self.hover_point = pb.copy()
                hold = 1
        elif s == Stage.HOVER:
            near = float(np.linalg.norm(pb - self.hover_point)) <= task.hover_radius
            if (not on) or (not near) or ((not stable) and hold > 0):
                new_s, reverted, hold = Stage.STABILIZE, True, 0
            elif stable:
                hold += 1
                if hold >= task.hover_steps:
                    new_s, completed, hold = Stage.MOVE_TO_TARGET, Stage.HOVER, 0
        elif s == Stage.MOVE_TO_TARGET:
            if not on:
                new_s, reverted, hold = Stage.HOVER, True, 0
            elif float(np.linalg.norm(pb - target)) <= task.target_radius:
                new_s, completed = Stage.HOVER_AT_TARGET, Stage.MOVE_TO_TARGET
                hold = 1 if stable else 0
        elif s == Stage.HOVER_AT_TARGET:
            near = float(np.linalg.norm(pb - target)) <= task.target_radius
            if (not on) or (not near) or ((not stable) and hold > 0):
                new_s, reverted, hold = Stage.MOVE_TO_TARGET, True, 0
            elif stable:
                hold += 1
                if hold >= task.target_hover_steps:
                    new_s, completed, hold = Stage.THROW_BACK, Stage.HOVER_AT_TARGET, 0
        elif s == Stage.THROW_BACK and not on:
            vr = np.asarray(v_req, dtype=np.float64)
            self.throw_miss = flight_closest_approach(pb, vb, self.gravity, launch_point, task.throw_horizon)
            at_release = float(np.linalg.norm(pb - np.asarray(task.release_point))) <= task.release_radius
            fast_enough = float(np.linalg.norm(vb - vr)) < task.throw_speed_tolerance * float(np.linalg.norm(vr))
            reaches = bool(vreq_capped) or self.throw_miss <= task.launch_radius
            if at_release and fast_enough and reaches:
                self.throw_result, completed = THROW_SUCCESS, Stage.THROW_BACK
            else:
                self.throw_result = THROW_FAILED
        if completed >= 0:
            self.completed_mask |= 1 << int(completed)
        self.stage, self.hold = int(new_s), int(hold)
        self.completed, self.reverted = int(completed), reverted
        return self.stage


# --- the observation ---------------------------------------------------------------------------------------------


def build_observation(
    *,
    prev_action,
    joint_pos,
    joint_vel,
    q_limit,
    ball_pos,
    tray_pos,
    ball_vel,
    tray_vel,
    tray_quat,
    target,
    release_point,
    v_req,
    stage: int,
    hover_point=None,
) -> np.ndarray:
    """The 52 values of ``kernels/observations.py`` compute_observations (without its training noise), float32:
    each part times its scale, joint positions over the limits, the target part the hover point in H and the
    target from MT on (zero in C and S), release / v_req parts zero before TB, non-finite values as 0.
    ``hover_point`` is needed in H."""
    obs = np.zeros(OBS_DIM, dtype=np.float64)
    pb, vb = np.asarray(ball_pos, dtype=np.float64), np.asarray(ball_vel, dtype=np.float64)
    obs[OBS["prev_action"]] = np.asarray(prev_action) * OBS_SCALE["prev_action"]
    obs[OBS["joint_pos"]] = np.asarray(joint_pos) / np.asarray(q_limit) * OBS_SCALE["joint_pos"]
    obs[OBS["joint_vel"]] = np.asarray(joint_vel) * OBS_SCALE["joint_vel"]
    obs[OBS["ball_pos"]] = pb * OBS_SCALE["ball_pos"]
    obs[OBS["tray_pos"]] = np.asarray(tray_pos) * OBS_SCALE["tray_pos"]
    obs[OBS["ball_vel"]] = vb * OBS_SCALE["ball_vel"]
    obs[OBS["tray_vel"]] = np.asarray(tray_vel) * OBS_SCALE["tray_vel"]
    obs[OBS["tray_quat"]] = np.asarray(tray_quat) * OBS_SCALE["tray_quat"]
    throw_active = stage >= Stage.THROW_BACK
    if stage >= Stage.HOVER:
        goal = target if stage >= Stage.MOVE_TO_TARGET else hover_point
        if goal is None:
            raise ValueError("build_observation: stage H needs the hover point")
        obs[OBS["target_minus_ball"]] = (np.asarray(goal) - pb) * OBS_SCALE["target_minus_ball"]
    obs[OBS["release_minus_ball"]] = (
        (np.asarray(release_point) - pb) * OBS_SCALE["release_minus_ball"] if throw_active else 0.0
    )
    obs[OBS["vreq_minus_ball_vel"]] = (np.asarray(v_req) - vb) * OBS_SCALE["vreq_minus_ball_vel"] if throw_active else 0
    onehot = np.zeros(NUM_STAGES)
    onehot[stage] = OBS_SCALE["stage_onehot"]
    obs[OBS["stage_onehot"]] = onehot
    obs[~np.isfinite(obs)] = 0.0
    return obs.astype(np.float32)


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
    """The policy on deployment inputs, for one robot (module docstring). Not thread-safe: one control loop.

    ``policy``: an ``OnnxPolicy`` (may be shared by several runners) or the path of an exported ``.onnx``.
    ``target``, ``launch_point`` (the thrower's position: the throw-back goal), ``v_req`` and ``v_req_capped``:
    the task, base frame (``throw_back_velocity`` computes v_req as the simulator does). ``gravity``: the ball
    filter's and the throw test's, m/s². The control step, action scale and limits come from the policy's
    metadata (``control``: to override them, e.g. with the simulator's ControlConfig); ``task`` must be the
    TaskConfig the policy was trained with (the thresholds of the stage machine)."""

    def __init__(
        self,
        policy: OnnxPolicy | str | Path,
        *,
        target,
        launch_point,
        v_req,
        v_req_capped: bool = False,
        sensing: SensingConfig | None = None,
        task: TaskConfig | None = None,
        control: ControlConfig | None = None,
        gravity=DEFAULT_GRAVITY,
        arm: ArmModel | None = None,
    ):
        self.policy = policy if isinstance(policy, OnnxPolicy) else OnnxPolicy(policy)
        self.sensing = sensing or SensingConfig()
        self.sensing.validate()
        self.task = task or TaskConfig()
        self.task.validate()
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
        self.release_point = np.asarray(self.task.release_point, dtype=np.float64)
        self.velocity = JointVelocityEstimator(self.sensing.velocity_filter_hz)
        self.ball = BallFilter(self.sensing, self.task, self.gravity)
        self.tray = TrayHistory()
        self.stages = StageTracker(self.task, self.gravity)
        self.est = Estimates()
        self._obs_in = np.zeros((1, OBS_DIM), dtype=np.float32)
        self._pending: list[tuple[float, np.ndarray]] = []
        self.set_task(target=target, launch_point=launch_point, v_req=v_req, v_req_capped=v_req_capped)
        self.reset(np.asarray(self.robot.home, dtype=np.float64), t=0.0)

    # --- episode --------------------------------------------------------------------------------------------

    def set_task(self, *, target, launch_point, v_req, v_req_capped: bool = False) -> None:
        self.target = np.asarray(target, dtype=np.float64).reshape(3)
        self.launch_point = np.asarray(launch_point, dtype=np.float64).reshape(3)
        self.v_req = np.asarray(v_req, dtype=np.float64).reshape(3)
        self.v_req_capped = bool(v_req_capped)

    def reset(
        self, q, t: float = 0.0, *, ball_pos=None, ball_vel=None, ball_pos_std: float = 0.1,
        ball_vel_std: float | None = None, **task,
    ) -> None:  # fmt: skip
        """Start an episode at time ``t`` (s) from the measured joint positions ``q`` (at rest). The ball filter
        starts from the prior ``ball_pos`` (default: the launch point) ± ``ball_pos_std`` and ``ball_vel``
        ± ``ball_vel_std`` (default: 0 ± 10 m/s, i.e. unknown until two samples have arrived; with ``ball_vel``
        given, ± 0.5 m/s). ``task``: a new target / launch_point / v_req / v_req_capped (all four)."""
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
                               self.launch_point, self.v_req, self.v_req_capped)  # fmt: skip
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


# --- deploy-sim: the runners against the simulator ---------------------------------------------------------------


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
        q_true = v.joint_pos.cpu().numpy().astype(np.float64)
        ball_true = v.ball_pos.cpu().numpy().astype(np.float64)
        ball_vel_true = v.ball_vel.cpu().numpy().astype(np.float64)
        qd_true = v.joint_vel.cpu().numpy().astype(np.float64)
        tray_vel_true = v.tray_vel.cpu().numpy().astype(np.float64)
        sim_stage = env.stage_t.cpu().numpy()
        step = env.episode_step_t.cpu().numpy()
        fresh = np.flatnonzero(step == 0)
        if fresh.size:
            target = env.target_t.cpu().numpy().astype(np.float64)
            launch = env.launch_point_t.cpu().numpy().astype(np.float64)
            v_req = env.v_req_t.cpu().numpy().astype(np.float64)
            capped = env.draws.v_req_capped.numpy()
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
                                  v_req_capped=bool(capped[w]), **prior)  # fmt: skip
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
    the fly, or None: the shipped policy): ``episodes`` episodes with one ``PolicyRunner`` per world on simulated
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

    from nonprehensile import evaluate, runner
    from nonprehensile.env import make_env

    console = console or Console()
    sensing = sensing or SensingConfig()
    sensing.validate()
    if episodes < 1:
        raise DeployError(f"--episodes must be at least 1, got {episodes}")
    if num_envs is not None and num_envs < 1:
        raise DeployError(f"--envs must be at least 1, got {num_envs}")
    if json_out is not None:
        evaluate.check_writable(json_out, "--json")
    path = evaluate.resolve_checkpoint(policy)
    onnx_policy, tmp = load_policy_file(path)
    robot = onnx_policy.robot.name
    device = runner.resolve_device(device)
    n = min(num_envs or evaluate.default_envs(device), episodes)
    cfg = config if config is not None else evaluate.env_config(robot)
    env_seed = seed + evaluate.EVAL_SEED_OFFSET
    try:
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
    finally:
        if tmp is not None:
            tmp.cleanup()
    deploy, ideal = runs["deploy"], runs["ideal"]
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
    evaluate.print_report(result, console)
    print_comparison(result, console)
    if json_out is not None:
        Path(json_out).write_text(json.dumps(result, indent=2) + "\n")
    return result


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
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # a robot PC without torch
        pass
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
            q = home + 0.2 * np.sin(2.0 * np.pi * 0.7 * t + np.arange(7))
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


__all__ = [
    "ArmModel",
    "BallFilter",
    "DeployError",
    "DeploySimActor",
    "JointVelocityEstimator",
    "OnnxPolicy",
    "PolicyRunner",
    "RunnerStep",
    "SensingConfig",
    "StageTracker",
    "TrackerSim",
    "build_observation",
    "evaluate_deploy_sim",
    "export_untrained_policy",
    "load_policy_file",
    "throw_back_velocity",
    "time_runner_cycle",
]
