"""Throws and throw-backs (paper III-A.1 and IV-C), on the host, once at start.

- The catch workspace: where a level tray can be put (``ThrowConfig``: a box cut by a reach sphere and a
  plane; ``in_workspace``), checked by inverse kinematics on the robot's MJCF (``solve_tray_ik``).
- The ballistic throw: launch velocity through a catch point in a given flight time
  (``ballistic_velocity``), then the paper's launch perturbations (in the reset kernel).
- The throw-back: the lowest-speed ballistic velocity from the release point to the launch point
  (``min_speed_velocity``), capped at a speed budget from the Jacobian of the tray at the release pose and
  the joint velocity limits (``throw_back_budget``, ``cap_velocity``).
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
    ControlConfig,
    RandomizationConfig,
    SimConfig,
    TaskConfig,
    ThrowConfig,
)
from nonprehensile.kernels.randomize import ResetParams, sample_resets
from nonprehensile.robots import NUM_JOINTS, RobotSpec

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


def min_speed_velocity(start, goal, gravity) -> np.ndarray:
    """The slowest ballistic launch velocity from ``start`` that reaches ``goal``, m/s.

    In the plane of d = goal - start and gravity, with h = d·up (up = -g/|g|), L = |d| and elevation θ,
    the speed needed is v² = |g| (L² - h²) / (2 cos²θ (sqrt(L² - h²) tanθ - h)); its minimum is at
    tanθ = (h + L) / sqrt(L² - h²) with v² = |g| (L + h). The velocity vector is then simply
    sqrt(|g| / (2L)) (d + L up), and the flight takes sqrt(2L / |g|). Exact for tilted gravity too.
    """
    s, goal, g = (np.asarray(a, dtype=np.float64) for a in (start, goal, gravity))
    d = goal - s
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    g_norm = np.linalg.norm(g, axis=-1, keepdims=True)
    up = -g / g_norm
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.sqrt(g_norm / (2.0 * dist)) * (d + dist * up)
    return np.where(dist > 1e-9, v, 0.0)


def top_speed(direction, jacobian, qd_limit) -> np.ndarray:
    """Top speed of the tray point along unit vector(s) ``direction`` (..., 3), m/s: every joint at its
    velocity limit with the helpful sign, sum_i |direction · J[:, i]| qd_limit[i] (J: 3x7, m/rad)."""
    u = np.asarray(direction, dtype=np.float64)
    return np.abs(u @ np.asarray(jacobian, dtype=np.float64)) @ np.asarray(qd_limit, dtype=np.float64)


def cap_velocity(v, jacobian, qd_limit, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(v scaled down to ``fraction`` × the top speed along its direction where it is faster, capped?)."""
    v = np.asarray(v, dtype=np.float64)
    speed = np.linalg.norm(v, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(speed[..., None] > 0.0, v / speed[..., None], 0.0)
    v_max = fraction * top_speed(u, jacobian, qd_limit)
    capped = speed > v_max
    scale = np.where(capped, v_max / np.where(capped, speed, 1.0), 1.0)
    return v * scale[..., None], capped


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


@dataclass(frozen=True)
class ThrowBackBudget:
    """What the arm can give a ball at the release point: v_max(u) = fraction × sum_i |u · J_i| qd_max_i, with
    qd_max the lower of the velocity limits and the impedance law's top joint speed."""

    q_release: np.ndarray
    """Release pose: tray level at the release point, rad (7)."""
    jacobian: np.ndarray
    """Translational Jacobian of the tray frame at q_release, (3, 7), m/rad."""
    qd_limit: np.ndarray
    """Joint speeds the arm can reach, rad/s (7): velocity limits, cut to the law's top speed where given."""
    fraction: float
    """Share of the top speed that v_req may ask for."""

    def v_max(self, direction) -> np.ndarray:
        """Speed budget along unit vector(s) ``direction`` (..., 3), m/s."""
        return self.fraction * top_speed(direction, self.jacobian, self.qd_limit)


def throw_back_budget(
    robot: RobotSpec,
    release_point,
    fraction: float = 0.8,
    *,
    toward=None,
    gravity=(0.0, 0.0, -9.81),
    joint_speed=None,
) -> ThrowBackBudget:
    """The throw-back speed budget at ``release_point``: the tray level there, joints inside 95% of their
    limits, each joint at most at ``joint_speed`` (rad/s, 7; ``ControlConfig.top_joint_speed``: the speed the
    impedance law settles at under a full action) where that is below its velocity limit. The arm is
    redundant, so the release pose is, among the IK solutions from ``ik_starts``, the one with the highest
    top speed along the slowest throw to ``toward`` (default: the middle of the default launch box). Raises
    ValueError when no start reaches the point level."""
    solutions = solve_tray_ik(robot, release_point, all_starts=True)
    if not solutions:
        raise ValueError(f"{robot.name}: release point {tuple(release_point)} not reachable with a level tray")
    if toward is None:
        toward = 0.5 * (np.asarray(ThrowConfig().launch_lo) + np.asarray(ThrowConfig().launch_hi))
    v = min_speed_velocity(release_point, toward, gravity)
    u = v / np.linalg.norm(v)
    qd_limit = np.asarray(robot.qd_limit, dtype=np.float64)
    if joint_speed is not None:
        qd_limit = np.minimum(qd_limit, np.asarray(joint_speed, dtype=np.float64))
    jacobians = [tray_jacobian(robot, ik.q) for ik in solutions]
    best = int(np.argmax([top_speed(u, jac, qd_limit) for jac in jacobians]))
    return ThrowBackBudget(q_release=solutions[best].q, jacobian=jacobians[best], qd_limit=qd_limit, fraction=fraction)


# ---------------------------------------------------------------------------------------------------------
# The reset kernel's parameters, outputs and launch


def make_reset_params(
    contact: ContactConfig, randomization: RandomizationConfig, throw: ThrowConfig, task: TaskConfig
) -> ResetParams:
    """The ``ResetParams`` struct of kernels/randomize.py from the validated configs."""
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
    p.release_point = wp.vec3(*task.release_point)
    p.throw_speed_fraction = throw.throw_speed_fraction
    return p


@dataclass
class ResetDraws:
    """Outputs of ``sample_resets``, one row per world; allocate once, the kernel writes reset worlds only."""

    restitution: wp.array
    """(N,) float32, coefficient of restitution ball–tray."""
    friction: wp.array
    """(N,) float32, Coulomb friction for tray and ball shapes."""
    ball_mass_scale: wp.array
    """(N,) float32, factor on the ball's nominal mass and inertia."""
    gravity: wp.array
    """(N,) vec3, m/s²."""
    joint_q0: wp.array
    """(N, 7) float32, initial joint positions, rad."""
    catch_point: wp.array
    """(N,) vec3, m: the unperturbed flight's ball centre at flight_time."""
    flight_time: wp.array
    """(N,) float32, s."""
    launch_nominal: wp.array
    """(N,) vec3, m: launch point before the perturbation."""
    launch_point: wp.array
    """(N,) vec3, m: where the ball is thrown from (perturbed), its first position; also the throw-back goal."""
    ball_vel: wp.array
    """(N,) vec3, m/s: ball launch velocity (perturbed)."""
    target: wp.array
    """(N,) vec3, m: move-to-target point for the ball centre."""
    v_req: wp.array
    """(N,) vec3, m/s: throw-back velocity the ball should leave the tray with."""
    v_req_capped: wp.array
    """(N,) int32: 1 where v_req was cut to the speed budget (the free flight falls short of launch_point)."""

    @classmethod
    def allocate(cls, num_worlds: int, device=None) -> ResetDraws:
        def scalars(dtype=wp.float32):
            return wp.zeros(num_worlds, dtype=dtype, device=device)

        def vectors():
            return wp.zeros(num_worlds, dtype=wp.vec3, device=device)

        return cls(
            restitution=scalars(),
            friction=scalars(),
            ball_mass_scale=scalars(),
            gravity=vectors(),
            joint_q0=wp.zeros((num_worlds, NUM_JOINTS), dtype=wp.float32, device=device),
            catch_point=vectors(),
            flight_time=scalars(),
            launch_nominal=vectors(),
            launch_point=vectors(),
            ball_vel=vectors(),
            target=vectors(),
            v_req=vectors(),
            v_req_capped=scalars(wp.int32),
        )


class ResetSampler:
    """The reset draws of every world: parameters, the release Jacobian and per-world reset counters on the
    device; ``launch`` is one kernel launch, capturable in a CUDA graph."""

    def __init__(
        self,
        robot: RobotSpec,
        num_worlds: int,
        *,
        seed: int = 0,
        contact: ContactConfig | None = None,
        randomization: RandomizationConfig | None = None,
        throw: ThrowConfig | None = None,
        task: TaskConfig | None = None,
        control: ControlConfig | None = None,
        control_dt: float | None = None,
        device=None,
    ):
        contact = contact or ContactConfig()
        task = task or TaskConfig()
        randomization = randomization or RandomizationConfig()
        throw = throw or ThrowConfig()
        self.num_worlds = num_worlds
        self.seed = int(seed)
        self.device = wp.get_device(device)
        self.params = make_reset_params(contact, randomization, throw, task)
        launch_mid = 0.5 * (np.asarray(throw.launch_lo) + np.asarray(throw.launch_hi))
        joint_speed = (control or ControlConfig()).top_joint_speed(control_dt or SimConfig().control_dt)
        self.budget = throw_back_budget(robot, task.release_point, throw.throw_speed_fraction, toward=launch_mid,
                                        gravity=randomization.gravity, joint_speed=joint_speed)  # fmt: skip
        self.home_q = wp.array(np.asarray(robot.home), dtype=wp.float32, device=self.device)
        self.release_jacobian = wp.array(self.budget.jacobian.T.copy(), dtype=wp.vec3, device=self.device)
        self.qd_limit = wp.array(self.budget.qd_limit, dtype=wp.float32, device=self.device)
        self.reset_count = wp.zeros(num_worlds, dtype=wp.int32, device=self.device)

    def launch(self, reset_mask: wp.array, out: ResetDraws) -> None:
        """Draw for the worlds with ``reset_mask`` (N,) int32 != 0, into ``out``; other rows are untouched."""
        wp.launch(
            sample_resets,
            dim=self.num_worlds,
            inputs=[self.params, self.seed, self.home_q, self.release_jacobian, self.qd_limit, reset_mask],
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
