"""Randomization and throws (``env.randomization``, ``env.throw``; kernels/randomize.py, sim/throws.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from nonprehensile.config.checks import (
    Checked,
    ConfigError,
    check_fraction,
    check_nonnegative,
    check_positive,
    check_range,
)

_Vec3 = tuple[float, float, float]

_TRAY_BELOW_BALL = 0.05
"""Catch and target points are ball centres; a ball resting on the tray has its centre one radius (0.04 m,
the MJCF in assets/) above the tray frame. The configs keep points this far below them inside the workspace."""


def _check_box3(name: str, lo: _Vec3, hi: _Vec3) -> None:
    if len(lo) != 3 or len(hi) != 3:
        raise ConfigError(f"{name}: lo and hi need 3 values each, got {lo}, {hi}")
    for axis, a, b in zip("xyz", lo, hi, strict=True):
        check_range(f"{name} {axis}", (a, b))


DEFAULT_GRAVITY: _Vec3 = (0.0, 0.0, -9.81)
"""Nominal gravity, m/s²: the simulator's before its per-world perturbation, and the robot side's."""


def _box3_corners(lo: _Vec3, hi: _Vec3) -> list[_Vec3]:
    return [tuple((lo, hi)[(k >> i) & 1][i] for i in range(3)) for k in range(8)]


@dataclass(frozen=True, kw_only=True)
class RandomizationConfig(Checked):
    """Per-world draws at reset (paper Table IV), made by ``kernels/randomize.py``.
    Ball–tray friction and restitution are drawn from the ranges in ``ContactConfig``."""

    ball_mass_scale: tuple[float, float] = (0.8, 1.2)
    """Factor on the ball's nominal mass (and inertia), uniform."""
    gravity: _Vec3 = DEFAULT_GRAVITY
    """Nominal gravity, m/s²; each world gets this plus the perturbation."""
    gravity_noise: float = 0.05
    """Gravity perturbation, m/s², uniform in ±this on each axis."""
    joint_q_noise: float = 0.05
    """Initial joint positions: the robot's home pose plus uniform ±this on each joint, rad."""
    launch_pos_noise: _Vec3 = (0.1, 0.05, 0.05)
    """Ball launch position perturbation, m, uniform in ±this per axis, added after the ballistic solve."""
    launch_vel_noise: _Vec3 = (0.1, 0.1, 0.1)
    """Ball launch velocity perturbation, m/s, uniform in ±this per axis, added after the ballistic solve."""

    def validate(self) -> None:
        check_range("env.randomization.ball_mass_scale", self.ball_mass_scale, 0.0)
        if self.ball_mass_scale[0] <= 0.0:
            raise ConfigError(f"env.randomization.ball_mass_scale: min must be > 0, got {self.ball_mass_scale[0]}")
        if len(self.gravity) != 3 or not all(math.isfinite(g) for g in self.gravity):
            raise ConfigError(f"env.randomization.gravity: need 3 finite values, got {self.gravity}")
        check_nonnegative("env.randomization.gravity_noise", self.gravity_noise)
        if math.sqrt(3.0) * self.gravity_noise >= math.hypot(*self.gravity):
            raise ConfigError(
                f"env.randomization.gravity: |g| {math.hypot(*self.gravity):.3f} must exceed the perturbation "
                f"(gravity_noise {self.gravity_noise} per axis); the throws are ballistic"
            )
        check_nonnegative("env.randomization.joint_q_noise", self.joint_q_noise)
        for name in ("launch_pos_noise", "launch_vel_noise"):
            value = getattr(self, name)
            if len(value) != 3:
                raise ConfigError(f"env.randomization.{name}: need 3 values, got {value}")
            for axis, v in zip("xyz", value, strict=True):
                check_nonnegative(f"env.randomization.{name} {axis}", v)


@dataclass(frozen=True, kw_only=True)
class ThrowConfig(Checked):
    """Where throws come from and go to (paper III-A.1 and IV-C), robot base frame (+x towards the thrower, +z up).

    The catch workspace is where the tray frame can be held level with the joints inside 95% of their
    limits and no self-contact: the box ``workspace_lo..hi``, cut by the reach sphere and by the plane
    ``workspace_cut``. The tests check it with inverse kinematics on the MJCF of both robots. Catch points
    and targets are ball centres, drawn from boxes that lie inside it (with the tray below them).
    """

    workspace_lo: _Vec3 = (0.40, -0.25, 0.60)
    """Catch workspace box, lower corner, m (tray frame)."""
    workspace_hi: _Vec3 = (0.75, 0.25, 1.00)
    """Catch workspace box, upper corner, m (tray frame)."""
    workspace_reach_center: _Vec3 = (0.0, 0.0, 0.49)
    """Centre of the reach sphere, m: with the tray level the wrist centre sits 0.146 m straight below the
    tray frame, so this is the iiwa 7's shoulder (0.34 m) moved up by that."""
    workspace_reach: float = 0.78
    """Radius of the reach sphere, m: 97.5% of the iiwa 7's shoulder-to-wrist 0.8 m, so the elbow stays bent
    by at least ~25° (away from the stretched-arm singularity)."""
    workspace_cut: tuple[float, float, float, float] = (0.8, 0.0, 1.0, 1.22)
    """(a, b, c, d): the workspace keeps a·x + b·y + c·z >= d. Low points close to the base need the arm
    folded with the wrist pitched far back, where the MJCF's capsules touch (link 5 on link 7, the forearm
    on the tray; iiwa 14: link 2 on link 4); this plane, fitted to an IK scan of both robots, cuts them off."""
    catch_lo: _Vec3 = (0.54, -0.12, 0.84)
    """Box the catch point (the unperturbed flight's ball centre after ``flight_time``) is drawn from, lower
    corner, m. Small and central: the paper's launch perturbations move the actual flight up to ~0.22 m
    away from it (closest approach), and every perturbed flight must still cross the workspace."""
    catch_hi: _Vec3 = (0.64, 0.12, 0.90)
    """Catch point box, upper corner, m."""
    flight_time: tuple[float, float] = (0.6, 0.9)
    """Time from launch to the catch point, s, uniform. With the launch box below, catch speeds are
    4.4–5.8 m/s, arriving 40–70° below the horizontal; the ball rises to at most 2.2 m."""
    launch_lo: _Vec3 = (2.5, -0.25, 1.0)
    """Nominal launch point box (the thrower's hand, before the perturbation), lower corner, m."""
    launch_hi: _Vec3 = (3.0, 0.25, 1.5)
    """Nominal launch point box, upper corner, m."""
    target_lo: _Vec3 = (0.42, -0.20, 0.94)
    """Box the move-to-target point (for the ball centre) is drawn from, lower corner, m: nearer and higher
    than the catch box, the other end of the band the level tray can reach."""
    target_hi: _Vec3 = (0.50, 0.20, 1.00)
    """Target box, upper corner, m."""
    target_min_distance: float = 0.15
    """The target is at least this far from the catch point (a stand-in for the hover point, which is
    known only once S ends), m: MT always asks for a move (its threshold is 0.05 m)."""
    release_speed_share: float = 0.7
    """κ: v_req's speed is the lower of the slowest ballistic speed to the launch point and κ times the ball's speed at
    the release of the robot's reference throw (``throwback.ReleaseReference.speed``, 1.6 m/s for the iiwa 7)."""

    def in_workspace(self, p: _Vec3) -> bool:
        """Whether the tray frame can be at p (the workspace: box, reach sphere and cut)."""
        a, b, c, d = self.workspace_cut
        return (
            all(lo <= v <= hi for lo, v, hi in zip(self.workspace_lo, p, self.workspace_hi, strict=True))
            and math.dist(p, self.workspace_reach_center) <= self.workspace_reach
            and a * p[0] + b * p[1] + c * p[2] >= d
        )

    def validate(self) -> None:
        _check_box3("env.throw.workspace", self.workspace_lo, self.workspace_hi)
        _check_box3("env.throw.catch", self.catch_lo, self.catch_hi)
        _check_box3("env.throw.launch", self.launch_lo, self.launch_hi)
        _check_box3("env.throw.target", self.target_lo, self.target_hi)
        check_positive("env.throw.workspace_reach", self.workspace_reach)
        if len(self.workspace_cut) != 4 or not all(math.isfinite(v) for v in self.workspace_cut):
            raise ConfigError(f"env.throw.workspace_cut: need 4 finite values (a, b, c, d), got {self.workspace_cut}")
        for name, lo, hi in (("catch", self.catch_lo, self.catch_hi), ("target", self.target_lo, self.target_hi)):
            # The workspace is convex, so the box is inside when its corners are.
            for x, y, z in _box3_corners(lo, hi):
                for p in ((x, y, z), (x, y, z - _TRAY_BELOW_BALL)):
                    if not self.in_workspace(p):
                        raise ConfigError(
                            f"env.throw.{name}_lo/hi: the point {tuple(round(v, 4) for v in p)} (a corner of the box, "
                            "or the tray under it) lies outside the workspace"
                        )
        check_range("env.throw.flight_time", self.flight_time, 0.0)
        check_positive("env.throw.flight_time min", self.flight_time[0])
        if self.launch_lo[0] <= self.workspace_hi[0]:
            raise ConfigError("env.throw.launch_lo: the launch box must lie in front of (+x) the workspace")
        # The ball must come down onto the tray: at the catch point, v_z = Δz/T - g T/2 < 0. Checked for the
        # highest catch point, the lowest launch point and the shortest flight, with g = 9 m/s² (below any
        # gravity the randomization gives) and 1 m/s to spare for the launch perturbations.
        t0 = self.flight_time[0]
        vz = (self.catch_hi[2] - self.launch_lo[2]) / t0 - 0.5 * 9.0 * t0
        if vz > -1.0:
            raise ConfigError(
                f"env.throw.flight_time: the ball would reach the catch point rising or flat (v_z = {vz:.2f} m/s); "
                "lengthen the flight or lower the catch box"
            )
        check_positive("env.throw.target_min_distance", self.target_min_distance)
        half_diagonal = 0.5 * math.dist(self.target_lo, self.target_hi)
        if self.target_min_distance > half_diagonal:
            # The sampler's fallback, the target-box corner farthest from the catch point, is always at least
            # half the box diagonal away; a larger minimum could not be guaranteed.
            raise ConfigError(
                f"env.throw.target_min_distance: {self.target_min_distance} exceeds half the target box diagonal "
                f"{half_diagonal:.3f}"
            )
        check_fraction("env.throw.release_speed_share", self.release_speed_share)
