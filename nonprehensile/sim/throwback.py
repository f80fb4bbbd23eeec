"""The throw-back as decided on 2026-12-17 (docs/paper_map.md, IV-C): "throw it back towards the thrower, as far as
this arm can". NumPy only: the simulator's reset kernel (``kernels/randomize.py``) and the robot-side runner
(``nonprehensile.deploy``) compute the same numbers from it.

- **Release reference** (``ReleaseReference``, one per robot in ``assets/<robot>_release.json``, made by
  ``examples/release_reference.py``): a throw found in the simulator (a wind-up pose and one action held for some
  steps), the pose and the ball's position at its release (the release point), the ball's speed there, and the tray
  Jacobian at that pose.
- **v_req**: the direction of the lowest-speed ballistic velocity from the release point to the world's launch
  point; its speed is the lower of that speed and κ × the reference throw's speed (``ThrowConfig.release_speed_share``).
  SPEC section 3 asked for κ × v_max, v_max the tray frame's largest speed exactly along that direction at the release
  pose (the linear programme ``max_speed_along``); measured, that is 0.32 m/s at the reference release pose while
  the reference throw's ball leaves at 1.6 m/s (it rolls over the tray as the tray turns, and a sideways tray motion
  does not stop it from flying towards the thrower), so a v_req from it would ask for a fifth of what the arm throws
  (docs/paper_map.md, IV-C). The programme is kept for that record: the script stores its value beside the throw.
- **Release**: the ball leaves contact with the tray (kernels/task_math.py ``ball_in_contact``).
- **Success**: released within ``release_radius`` of the release point, its horizontal velocity within
  ``throw_angle_tolerance`` of the direction towards the thrower (v_req's horizontal one), at least
  ``throw_speed_fraction`` · |v_req| fast, and its free flight lands on the floor (z = 0) at least
  ``throw_min_distance`` horizontally from the release point towards the thrower (``landing``, ``thrown_distance``).
  The elevation is judged by the landing, not by v_req's direction (``TaskConfig.throw_angle_tolerance``).
"""

from __future__ import annotations

import functools
import itertools
import json
from dataclasses import dataclass
from importlib import resources

import numpy as np

from nonprehensile.layout import NUM_JOINTS

# --- the linear programme: the tray's top speed along a direction ---------------------------------------------


@functools.lru_cache(maxsize=1)
def lp_vertices() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The candidate bases of ``max_speed_along``'s programme: (basic (K, 2) joint pairs, other (K, 5) joints,
    signs (K, 5) of the other joints at their bounds), K = C(7, 2) · 2⁵ = 672.

    The programme max s subject to J (b ⊙ x) = s u, |x_i| ≤ 1 has 8 variables and 3 equality rows, so a vertex has
    three basic variables (s, always, being free, and two joints) and the other five joints at ±1: enumerating the
    vertices and keeping the best feasible one solves it exactly, with fixed work (a kernel can do the same)."""
    basic, other, signs = [], [], []
    for pair in itertools.combinations(range(NUM_JOINTS), 2):
        rest = [i for i in range(NUM_JOINTS) if i not in pair]
        for pattern in itertools.product((-1.0, 1.0), repeat=len(rest)):
            basic.append(pair)
            other.append(rest)
            signs.append(pattern)
    return np.asarray(basic, np.int32), np.asarray(other, np.int32), np.asarray(signs, np.float32)


def max_speed_along(jacobian, direction, qd_max) -> tuple[np.ndarray, np.ndarray]:
    """(v_max (...), joint speeds (..., 7)): the largest speed s of the tray frame exactly along the unit
    ``direction`` (..., 3) that joint speeds |q̇_i| ≤ ``qd_max``_i can give through ``jacobian`` (3, 7), m/s, with
    the joint speeds that give it (J q̇ = s u). Tilt is free: the tray may turn while it moves."""
    jac = np.asarray(jacobian, np.float64)
    b = np.asarray(qd_max, np.float64)
    u = np.asarray(direction, np.float64)
    cols = jac * b[None, :]  # (3, 7): joint i at full speed
    basic, other, signs = lp_vertices()
    # at each vertex: [c_i c_j -u] (x_i, x_j, s) = -sum over the other joints of c_l sign_l
    rhs = -np.einsum("klr,kl->kr", cols.T[other], signs)  # (K, 3)
    flat_u = u.reshape(-1, 3)
    speeds = np.zeros(len(flat_u))
    qd = np.zeros((len(flat_u), NUM_JOINTS))
    ci, cj = cols.T[basic[:, 0]], cols.T[basic[:, 1]]  # (K, 3)
    for n, un in enumerate(flat_u):
        mats = np.stack((ci, cj, np.broadcast_to(-un, ci.shape)), axis=2)  # (K, 3, 3) columns
        det = np.linalg.det(mats)
        ok = np.abs(det) > 1e-12
        sol = np.zeros((len(mats), 3))
        sol[ok] = np.linalg.solve(mats[ok], rhs[ok][:, :, None])[:, :, 0]
        feasible = ok & (np.abs(sol[:, 0]) <= 1.0 + 1e-6) & (np.abs(sol[:, 1]) <= 1.0 + 1e-6) & (sol[:, 2] > 0.0)
        if not feasible.any():
            continue
        k = int(np.argmax(np.where(feasible, sol[:, 2], -np.inf)))
        speeds[n] = sol[k, 2]
        x = np.zeros(NUM_JOINTS)
        x[other[k]] = signs[k]
        x[basic[k]] = sol[k, :2]
        qd[n] = x * b
    return speeds.reshape(u.shape[:-1]), qd.reshape(*u.shape[:-1], NUM_JOINTS)


def min_speed_velocity(start, goal, gravity) -> np.ndarray:
    """The slowest ballistic launch velocity from ``start`` that reaches ``goal``, m/s (arrays broadcast).

    In the plane of d = goal - start and gravity, with h = d·up (up = -g/|g|), L = |d| and elevation θ, the speed
    needed is v² = |g| (L² - h²) / (2 cos²θ (sqrt(L² - h²) tanθ - h)); its minimum is at tanθ = (h + L) /
    sqrt(L² - h²) with v² = |g| (L + h). The velocity vector is then simply sqrt(|g| / (2L)) (d + L up), and the
    flight takes sqrt(2L / |g|). Exact for tilted gravity too."""
    s, goal, g = (np.asarray(a, dtype=np.float64) for a in (start, goal, gravity))
    d = goal - s
    dist = np.linalg.norm(d, axis=-1, keepdims=True)
    g_norm = np.linalg.norm(g, axis=-1, keepdims=True)
    up = -g / g_norm
    with np.errstate(divide="ignore", invalid="ignore"):
        v = np.sqrt(g_norm / (2.0 * dist)) * (d + dist * up)
    return np.where(dist > 1e-9, v, 0.0)


def release_joint_speeds(robot, control=None, control_dt: float | None = None) -> np.ndarray:
    """The joint speeds v_max's programme allows, rad/s (7): the lower of each joint's velocity limit (``robot``: a
    ``RobotSpec``) and the impedance law's top speed (``ControlConfig.top_joint_speed``: what a full action settles
    at, about half the limits)."""
    from nonprehensile.config import ControlConfig, SimConfig

    top = (control or ControlConfig()).top_joint_speed(control_dt or SimConfig().control_dt)
    return np.minimum(np.asarray(robot.qd_limit, np.float64), top)


def required_velocity(release_point, launch_point, gravity, max_speed: float) -> tuple[np.ndarray, bool]:
    """(v_req (3,), capped): the slowest ballistic velocity from the release point to ``launch_point``, its speed
    cut to ``max_speed`` (κ × the reference throw's speed; the reset kernel's twin)."""
    v = min_speed_velocity(release_point, launch_point, gravity)
    speed = float(np.linalg.norm(v))
    return (v * (max_speed / speed), True) if speed > max_speed else (v, False)


def floor_landing(p0, v0, gravity) -> np.ndarray:
    """Where the free flight p0 + v0 t + g t²/2 meets the floor z = 0, m (kernels/task_math.py floor_landing)."""
    p0, v0, g = (np.asarray(a, dtype=np.float64) for a in (p0, v0, gravity))
    if p0[2] <= 0.0:
        return p0.copy()
    a, b = 0.5 * g[2], v0[2]
    t = (-b - np.sqrt(b * b - 4.0 * a * p0[2])) / (2.0 * a)
    return p0 + v0 * t + 0.5 * t * t * g


def toward_thrower(release_point, launch_point) -> np.ndarray:
    """The horizontal unit vector from the release point towards the launch point."""
    d = np.asarray(launch_point, np.float64) - np.asarray(release_point, np.float64)
    h = np.array([d[0], d[1], 0.0])
    return h / max(float(np.linalg.norm(h)), 1e-9)


def thrown_distance(landing, release_point, launch_point) -> tuple[float, float]:
    """(distance from the release point towards the thrower, distance short of the thrower), m, along the horizontal
    line from the release point to the launch point."""
    ahead = toward_thrower(release_point, launch_point)
    landing, release_point, launch_point = (np.asarray(a, np.float64) for a in (landing, release_point, launch_point))
    return float((landing - release_point) @ ahead), float((launch_point - landing) @ ahead)


# --- the release reference of each robot ----------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class ReleaseReference:
    """Where and how a robot throws back (``assets/<robot>_release.json``, made by ``examples/release_reference.py``,
    checked against the MJCF by ``tests/test_throwback.py``). Base frame, SI units."""

    robot: str
    release_q: tuple[float, ...]
    """Joint positions at the release of the reference throw, rad (7)."""
    point: tuple[float, float, float]
    """The release point: the ball's centre at the release of the reference throw, m."""
    speed: float
    """The ball's speed at the release of the reference throw, m/s: v_req asks for κ of it."""
    jacobian: tuple[tuple[float, ...], ...]
    """Linear Jacobian of the tray frame's origin at ``release_q``, (3, 7), m/rad (``max_speed_along``'s record)."""
    windup_q: tuple[float, ...]
    """The pose the expert's throw starts from, tray level, ball at rest at its centre, rad (7)."""
    push_action: tuple[float, ...]
    """The expert's throw: this action (7, in [-1, 1]) held from the wind-up pose …"""
    push_steps: int
    """… for this many control steps, then zero (the law brakes)."""
    measured: dict
    """What the script measured of the reference throw (landing distance, speed, angle; informational)."""

    @property
    def jacobian_array(self) -> np.ndarray:
        return np.asarray(self.jacobian, np.float64)


def reference_path(robot: str):
    return resources.files("nonprehensile.assets").joinpath(f"{robot}_release.json")


@functools.lru_cache(maxsize=8)
def release_reference(robot: str) -> ReleaseReference:
    """The release reference of the robot named ``robot`` (ValueError if it has none: run
    ``examples/release_reference.py --robot NAME``)."""
    path = reference_path(robot)
    if not path.is_file():
        raise ValueError(f"{robot}: no release reference (assets/{robot}_release.json); make one with "
                         f"python examples/release_reference.py --robot {robot}")  # fmt: skip
    d = json.loads(path.read_text())
    return ReleaseReference(
        robot=d["robot"],
        release_q=tuple(d["release_q"]),
        point=tuple(d["release_point"]),
        speed=float(d["release_speed"]),
        jacobian=tuple(tuple(row) for row in d["release_jacobian"]),
        windup_q=tuple(d["windup_q"]),
        push_action=tuple(d["push_action"]),
        push_steps=int(d["push_steps"]),
        measured=dict(d.get("measured", {})),
    )
