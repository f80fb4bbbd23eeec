"""Throws and throw-backs (paper III-A.1 and IV-C), on the host, once at start.

- The catch workspace: where a level tray can be put (``ThrowConfig``: a box cut by a reach sphere and a
  plane; ``in_workspace``), checked by inverse kinematics on the robot's MJCF (``solve_tray_ik``).
- The ballistic throw: launch velocity through a catch point in a given flight time
  (``ballistic_velocity``), then the paper's launch perturbations (in the reset kernel).
- The throw-back's v_req (``nonprehensile.sim.throwback``: the release reference, the programme of the tray's top
  speed), computed per world by the reset kernel.
- ``ResetSampler``: the per-world reset draws of ``kernels/randomize.py`` with their parameters, counters
  and a graph-capturable launch.

The NumPy functions here are the twins of the ``@wp.func``s in ``kernels/randomize.py``; the tests compare
them. Frames: robot base frame = world frame of each world (+x towards the thrower, +z up), SI units.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np
import warp as wp

from nonprehensile.config import (
    ContactConfig,
    RandomizationConfig,
    ThrowConfig,
)
from nonprehensile.kernels.randomize import ResetDraws, ResetParams, sample_resets
from nonprehensile.layout import NUM_JOINTS
from nonprehensile.sim.robots import RobotSpec
from nonprehensile.sim.throwback import ReleaseReference, release_reference

TRAY_BODY = "tray"
"""MJCF body whose frame is the tray frame (centre of the tray's top face, +z its normal)."""


# ---------------------------------------------------------------------------------------------------------
# Ballistics (twins of kernels/randomize.py). Arrays broadcast: points (..., 3), times (...).


def ballistic_velocity(catch_point, launch_point, flight_time, gravity) -> np.ndarray:
    """Launch velocity, m/s, that takes a ball from ``launch_point`` to ``catch_point`` in ``flight_time`` s
    under ``gravity`` (a vector, m/s²): v0 = (c - p0 - g T²/2) / T."""
    c, p0, g = (np.asarray(a, dtype=np.float64) for a in (catch_point, launch_point, gravity))
    t = np.asarray(flight_time, dtype=np.float64)[..., None]
    return (c - p0 - 0.5 * g * t**2) / t


def ballistic_position(p0, v0, gravity, t) -> np.ndarray:
    """Position of a ball launched at p0 with v0 after t seconds (t broadcasts against the leading axes)."""
    p0, v0, g = (np.asarray(a, dtype=np.float64) for a in (p0, v0, gravity))
    t = np.asarray(t, dtype=np.float64)[..., None]
    return p0 + v0 * t + 0.5 * g * t**2


# ---------------------------------------------------------------------------------------------------------
# Workspace


def in_workspace(points, cfg: ThrowConfig) -> np.ndarray:
    """Whether tray-frame positions (..., 3) lie in the catch workspace (box ∩ reach sphere ∩ cut);
    the vectorized ``ThrowConfig.in_workspace``."""
    p = np.asarray(points, dtype=np.float64)
    in_box = np.all((p >= cfg.workspace_lo) & (p <= cfg.workspace_hi), axis=-1)
    in_reach = np.linalg.norm(p - np.asarray(cfg.workspace_reach_center), axis=-1) <= cfg.workspace_reach
    a, b, c, d = cfg.workspace_cut
    above_cut = p @ np.array([a, b, c]) >= d
    return in_box & in_reach & above_cut


def workspace_boundary(cfg: ThrowConfig, inside, directions) -> np.ndarray:
    """Points on the boundary of the catch workspace, (K, 3): from the point ``inside`` along each of the
    unit ``directions`` (K, 3) to where the workspace ends (bisection; the workspace is convex)."""
    inside = np.asarray(inside, dtype=np.float64)
    if not in_workspace(inside, cfg):
        raise ValueError(f"{tuple(inside)} is not inside the workspace")
    u = np.asarray(directions, dtype=np.float64)
    lo, hi = np.zeros(len(u)), np.full(len(u), 2.0)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        ok = in_workspace(inside + mid[:, None] * u, cfg)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return inside + lo[:, None] * u


# ---------------------------------------------------------------------------------------------------------
# Kinematics on the MJCF (MuJoCo, CPU)


@functools.lru_cache(maxsize=4)
def _load_model(mjcf_path: str) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_path(mjcf_path)


@dataclass(frozen=True)
class TrayIK:
    """A solution of ``solve_tray_ik``."""

    q: np.ndarray
    """Joint positions, rad (7)."""
    position_error: float
    """|tray frame - point|, m."""
    tilt: float
    """Angle between the tray normal and the one asked for (+z: level), rad."""
    collides: bool
    """Whether the arm or tray touches itself at q (MuJoCo contacts other than the ball's)."""
    converged: bool
    """Error below the tolerances, joints inside the limit fraction, no self-contact."""


def _kinematics(model: mujoco.MjModel, data: mujoco.MjData, q: np.ndarray) -> None:
    data.qpos[:NUM_JOINTS] = q
    mujoco.mj_kinematics(model, data)
    mujoco.mj_comPos(model, data)


def tray_pose(robot: RobotSpec, q) -> tuple[np.ndarray, np.ndarray]:
    """(position (3,), rotation matrix (3, 3)) of the tray frame at joint positions q (7), base frame."""
    model = _load_model(robot.mjcf_path)
    data = mujoco.MjData(model)
    _kinematics(model, data, np.asarray(q, dtype=np.float64))
    body = model.body(TRAY_BODY).id
    return data.xpos[body].copy(), data.xmat[body].reshape(3, 3).copy()


def tray_jacobian(robot: RobotSpec, q) -> np.ndarray:
    """Translational Jacobian of the tray frame's origin with respect to the 7 joints at q, (3, 7), m/rad."""
    model = _load_model(robot.mjcf_path)
    data = mujoco.MjData(model)
    _kinematics(model, data, np.asarray(q, dtype=np.float64))
    jacp = np.zeros((3, model.nv))
    mujoco.mj_jacBody(model, data, jacp, None, model.body(TRAY_BODY).id)
    return jacp[:, :NUM_JOINTS].copy()


def _self_contact(model: mujoco.MjModel, data: mujoco.MjData) -> bool:
    mujoco.mj_collision(model, data)
    ball = model.body("ball").id
    for c in data.contact[: data.ncon]:
        if model.geom_bodyid[c.geom1] != ball and model.geom_bodyid[c.geom2] != ball and c.dist < 0.0:
            return True
    return False


def ik_starts(robot: RobotSpec, point) -> list[np.ndarray]:
    """Start poses for ``solve_tray_ik``: joint 1 turned towards the point, the home elbow and two more, each
    with the elbow swung out of the vertical plane (joint 3, compensated by joint 5) by 0 and ±0.8 rad, the
    wrist pitched so that the tray is level for the planar pose (q6 = q4 - q2)."""
    yaw = float(np.arctan2(point[1], point[0]))
    q2_home, q4_home = robot.home[1], robot.home[3]
    starts = []
    for q2, q4 in ((q2_home, q4_home), (0.9, -1.6), (-0.3, -1.6)):
        for swivel in (0.0, 0.8, -0.8):
            starts.append(np.array([yaw, q2, swivel, q4, -swivel, q4 - q2, 0.0]))
    return starts


def _solve_tray_ik_from(
    model: mujoco.MjModel,
    robot: RobotSpec,
    target: np.ndarray,
    q_start: np.ndarray,
    limit_fraction: float,
    iterations: int,
    position_tolerance: float,
    tilt_tolerance: float,
    normal: np.ndarray,
) -> TrayIK:
    data = mujoco.MjData(model)
    body = model.body(TRAY_BODY).id
    q_max = limit_fraction * np.asarray(robot.q_limit)
    q = np.clip(np.asarray(q_start, dtype=np.float64), -q_max, q_max)
    q_rest = q.copy()
    jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    z = normal
    for _ in range(iterations):
        _kinematics(model, data, q)
        rot = data.xmat[body].reshape(3, 3)
        error_pos = target - data.xpos[body]
        error_rot = np.cross(rot[:, 2], z)  # the rotation that turns the tray's normal onto z
        if np.linalg.norm(error_pos) < 0.1 * position_tolerance and np.linalg.norm(error_rot) < 0.1 * tilt_tolerance:
            break
        mujoco.mj_jacBody(model, data, jacp, jacr, body)
        # Tilt rows on the tray's own x and y axes only: its yaw about the normal is left free.
        jac = np.vstack([jacp[:, :NUM_JOINTS], rot[:, :2].T @ jacr[:, :NUM_JOINTS]])
        error = np.concatenate([error_pos, rot[:, :2].T @ error_rot])
        jac_pinv = jac.T @ np.linalg.inv(jac @ jac.T + 1e-4 * np.eye(5))
        dq = jac_pinv @ error + (np.eye(NUM_JOINTS) - jac_pinv @ jac) @ (0.1 * (q_rest - q))
        step = np.linalg.norm(dq)
        if step > 0.3:
            dq *= 0.3 / step
        q = np.clip(q + dq, -q_max, q_max)
    _kinematics(model, data, q)
    position_error = float(np.linalg.norm(target - data.xpos[body]))
    tilt = float(np.arccos(np.clip(data.xmat[body].reshape(3, 3)[:, 2] @ z, -1.0, 1.0)))
    collides = _self_contact(model, data)
    converged = position_error < position_tolerance and tilt < tilt_tolerance and not collides
    return TrayIK(q=q, position_error=position_error, tilt=tilt, collides=collides, converged=converged)


def solve_tray_ik(
    robot: RobotSpec,
    point,
    *,
    q_start=None,
    limit_fraction: float = 0.95,
    iterations: int = 400,
    position_tolerance: float = 1e-4,
    tilt_tolerance: float = 1e-3,
    all_starts: bool = False,
    normal=(0.0, 0.0, 1.0),
):
    """Joint positions that put the tray frame at ``point`` (m, base frame) with the tray level (or its
    normal along the unit vector ``normal``; ``tilt`` is then the angle from it).

    Damped least squares on five rows (3 position, 2 tilt: the tray's yaw is free), the null space pulled
    towards the start pose, joints clipped to ``limit_fraction`` of their limits at every step; a solution
    converges when within the tolerances (m, rad) and free of self-contact. From ``q_start`` if given,
    else from each of ``ik_starts`` in turn: the first converged solution, or the one closest to the
    point. With ``all_starts``, the list of the converged solutions from every start (maybe empty).
    """
    model = _load_model(robot.mjcf_path)
    target = np.asarray(point, dtype=np.float64)
    unit = np.asarray(normal, dtype=np.float64) / np.linalg.norm(normal)
    starts = [np.asarray(q_start, dtype=np.float64)] if q_start is not None else ik_starts(robot, target)
    solutions = []
    for q0 in starts:
        ik = _solve_tray_ik_from(
            model, robot, target, q0, limit_fraction, iterations, position_tolerance, tilt_tolerance, unit
        )
        if ik.converged and not all_starts:
            return ik
        solutions.append(ik)
    if all_starts:
        return [ik for ik in solutions if ik.converged]
    return min(solutions, key=lambda ik: ik.position_error)


# ---------------------------------------------------------------------------------------------------------
# The reset kernel's parameters, outputs and launch


def make_reset_params(
    contact: ContactConfig, randomization: RandomizationConfig, throw: ThrowConfig, release: ReleaseReference
) -> ResetParams:
    """The ``ResetParams`` struct of kernels/randomize.py from the validated configs and the robot's release
    reference."""
    p = ResetParams()
    p.restitution = wp.vec2(*contact.restitution)
    p.friction = wp.vec2(*contact.friction)
    p.ball_mass_scale = wp.vec2(*randomization.ball_mass_scale)
    p.gravity = wp.vec3(*randomization.gravity)
    p.gravity_noise = wp.vec3(randomization.gravity_noise, randomization.gravity_noise, randomization.gravity_noise)
    p.joint_q_noise = randomization.joint_q_noise
    p.catch_lo, p.catch_hi = wp.vec3(*throw.catch_lo), wp.vec3(*throw.catch_hi)
    p.flight_time = wp.vec2(*throw.flight_time)
    p.launch_lo, p.launch_hi = wp.vec3(*throw.launch_lo), wp.vec3(*throw.launch_hi)
    p.launch_pos_noise = wp.vec3(*randomization.launch_pos_noise)
    p.launch_vel_noise = wp.vec3(*randomization.launch_vel_noise)
    p.target_lo, p.target_hi = wp.vec3(*throw.target_lo), wp.vec3(*throw.target_hi)
    p.target_min_distance = throw.target_min_distance
    p.release_point = wp.vec3(*(float(x) for x in release.point))
    p.release_speed = throw.release_speed_share * release.speed
    return p


class ResetSampler:
    """The reset draws of every world: parameters and per-world reset counters on the device; ``launch`` is one
    kernel launch, capturable in a CUDA graph."""

    def __init__(
        self,
        robot: RobotSpec,
        num_worlds: int,
        *,
        seed: int = 0,
        contact: ContactConfig | None = None,
        randomization: RandomizationConfig | None = None,
        throw: ThrowConfig | None = None,
        device=None,
    ):
        self.num_worlds = num_worlds
        self.seed = int(seed)
        self.device = wp.get_device(device)
        self.reference = release_reference(robot.name)
        self.params = make_reset_params(contact or ContactConfig(), randomization or RandomizationConfig(),
                                        throw or ThrowConfig(), self.reference)  # fmt: skip
        self.home_q = wp.array(np.asarray(robot.home), dtype=wp.float32, device=self.device)
        self.reset_count = wp.zeros(num_worlds, dtype=wp.int32, device=self.device)

    def launch(self, reset_mask: wp.array, out: ResetDraws) -> None:
        """Draw for the worlds with ``reset_mask`` (N,) int32 != 0, into ``out``; other rows are untouched."""
        wp.launch(
            sample_resets,
            dim=self.num_worlds,
            inputs=[self.params, self.seed, self.home_q, reset_mask],
            outputs=[
                self.reset_count,
                out.restitution,
                out.friction,
                out.ball_mass_scale,
                out.gravity,
                out.joint_q0,
                out.catch_point,
                out.flight_time,
                out.launch_nominal,
                out.launch_point,
                out.ball_vel,
                out.target,
                out.v_req,
                out.v_req_capped,
            ],
            device=self.device,
        )
