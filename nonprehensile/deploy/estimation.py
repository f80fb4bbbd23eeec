"""Estimation on the robot PC, from what FRI and a ball tracker report: joint velocities from measured positions,
the tray's pose and velocity from the arm's MJCF (MuJoCo, host), and the ball's state from tracker samples
(a Kalman filter that knows the tray)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import mujoco
import numpy as np

from nonprehensile.config import DEFAULT_GRAVITY, SensingConfig, TaskConfig
from nonprehensile.layout import NUM_JOINTS
from nonprehensile.sim.robots import RobotSpec

TRAY_BODY = "tray"
"""MJCF body whose frame is the tray frame (centre of the top face, +z its normal); as throws.TRAY_BODY."""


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
