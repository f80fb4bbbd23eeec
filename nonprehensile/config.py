"""Every knob of nonprehensile, as frozen dataclasses, one per concern.

Variants are made with ``dataclasses.replace``; ``validate()`` refuses impossible values at start,
naming the field. Units are SI; "control step" is the 4 ms step at which the policy acts.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, is_dataclass, replace

import numpy as np

from nonprehensile.layout import ACTION_DIM, NUM_STAGES, OBS_DIM, STAGE_LABELS, Stage


class NonprehensileError(ValueError):
    """Bad input from the user (a flag, a config value, a file): the command line prints the message as one line
    and exits with code 2. Every error meant for the user derives from it."""


class ConfigError(NonprehensileError):
    """An impossible configuration value; the message names the field."""


def _check_range(name: str, lo_hi: tuple[float, float], lo: float = -math.inf, hi: float = math.inf) -> None:
    a, b = lo_hi
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ConfigError(f"{name}: bounds must be finite, got {lo_hi}")
    if a > b:
        raise ConfigError(f"{name}: min {a} is greater than max {b}")
    if a < lo or b > hi:
        raise ConfigError(f"{name}: {lo_hi} lies outside [{lo}, {hi}]")


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{name}: must be > 0, got {value}")


def _check_nonnegative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"{name}: must be >= 0, got {value}")


class _Checked:
    """A config checks itself when it is made, so a ``dataclasses.replace`` with an impossible value fails at
    once, naming the field."""

    def __post_init__(self) -> None:
        self.validate()


@dataclass(frozen=True, kw_only=True)
class SimConfig(_Checked):
    robot: str = "iiwa7"
    """Robot model: ``iiwa7`` (KUKA LBR iiwa 7 R800, the paper's) or ``iiwa14`` (iiwa 14 R820)."""
    physics_dt: float = 0.002
    """Physics step, s (500 Hz)."""
    decimation: int = 2
    """Physics steps per control step (250 Hz control)."""
    solver: str = "mujoco"
    """``mujoco`` (Newton's SolverMuJoCo on MuJoCo Warp, the default) or ``featherstone`` (Newton's
    differentiable SolverFeatherstone, for gradients through short rollouts; no calibrated contact)."""
    njmax: int = 48
    """Constraint rows per world reserved in MuJoCo Warp (ball–tray contact, ball–arm contacts,
    joint limits)."""
    nconmax: int = 8
    """Contacts per world reserved in MuJoCo Warp (one pool for all worlds). Measured with a 0.02 m contact gap,
    128 CPU worlds, random actions: 2 per world at most with every ball on its tray, 0.2 with throws; the env
    logs the peak share of the pool (``perf/contact_pool_peak``; 1.0 = full, contacts dropped)."""
    contact_gap: float = 0.02
    """Distance at which MuJoCo Warp starts to track a pair of shapes as a (not yet active) contact, m. Newton's
    default, 0.1 m, kept ten contacts per world at the home pose, nine of them 2–16 cm apart (links 0–2, 4–7,
    4–tray, 5–tray, the ball and the wrist); 0.02 m keeps two and is still more than a ball at 8 m/s moves in a
    physics step (16 mm)."""

    @property
    def control_dt(self) -> float:
        return self.physics_dt * self.decimation

    def validate(self) -> None:
        _check_positive("sim.physics_dt", self.physics_dt)
        if self.decimation < 1:
            raise ConfigError(f"sim.decimation: must be >= 1, got {self.decimation}")
        if self.decimation % 2:
            # Newton swaps two State objects each physics step; an even count keeps the current state in
            # the same object after every control step, which the captured graph relies on.
            raise ConfigError(f"sim.decimation: must be even (state swap), got {self.decimation}")
        if self.solver not in ("mujoco", "featherstone"):
            raise ConfigError(f"sim.solver: must be 'mujoco' or 'featherstone', got {self.solver!r}")
        if self.njmax < 1 or self.nconmax < 1:
            raise ConfigError("sim.njmax / sim.nconmax: must be >= 1")
        _check_nonnegative("sim.contact_gap", self.contact_gap)


@dataclass(frozen=True, kw_only=True)
class ControlConfig(_Checked):
    """The computed-torque joint impedance law (paper IV-F, Eq. 1–7)."""

    action_scale: float = 18.0
    """k_a: an action of 1 moves the joint target by k_a·Δt rad within one control step."""
    stiffness: tuple[float, ...] = (400.0, 400.0, 400.0, 400.0, 400.0, 100.0, 100.0)
    """Ks, 1/s² (a desired acceleration per rad of error; M(q) turns it into torque)."""
    damping: tuple[float, ...] = (28.0, 28.0, 28.0, 28.0, 28.0, 14.0, 14.0)
    """Kd, 1/s."""
    target_limit_fraction: float = 0.98
    """Joint targets are clamped to this fraction of the position limits."""

    def validate(self) -> None:
        _check_positive("control.action_scale", self.action_scale)
        if len(self.stiffness) != 7 or len(self.damping) != 7:
            raise ConfigError("control.stiffness / control.damping: need 7 values each")
        for i, (k, d) in enumerate(zip(self.stiffness, self.damping, strict=True)):
            _check_nonnegative(f"control.stiffness[{i}]", k)
            _check_nonnegative(f"control.damping[{i}]", d)
        if not 0.0 < self.target_limit_fraction <= 1.0:
            raise ConfigError(f"control.target_limit_fraction: must lie in (0, 1], got {self.target_limit_fraction}")

    def top_joint_speed(self, control_dt: float) -> np.ndarray:
        """The joint speeds the law settles at under a full action (a = ±1), rad/s (7).

        The target is q + k_a·Δt·a, re-set from q every control step, so the desired acceleration
        Ks·k_a·Δt·a − Kd·q̇ vanishes at q̇ = Ks·k_a·Δt / Kd: 1.03 rad/s for joints 1–5 and 0.51 rad/s for
        joints 6–7 with the spec's gains, about half the iiwa's velocity limits (tests/test_control.py
        measures it). What the policy can make the tray do is bounded by this, not by the limits alone."""
        ks, kd = np.asarray(self.stiffness, np.float64), np.asarray(self.damping, np.float64)
        with np.errstate(divide="ignore"):
            return np.where(kd > 0.0, ks * self.action_scale * control_dt / kd, np.inf)


@dataclass(frozen=True, kw_only=True)
class ContactConfig(_Checked):
    """Ball–tray contact. MuJoCo has no restitution: the bounce comes from the contact's solref,
    calibrated against the coefficient of restitution asked for (docs/physics.md)."""

    restitution: tuple[float, float] = (0.2, 0.4)
    """Coefficient of restitution of ball on tray, sampled per world at reset."""
    friction: tuple[float, float] = (0.5, 1.0)
    """Effective Coulomb friction of the ball–tray pair, sampled per world at reset. MuJoCo has one
    coefficient per shape (no static/dynamic split) and takes the max of the pair, so tray and ball get
    the same value, drawn from the union of the paper's static [0.7, 1.0] and dynamic [0.5, 0.8]."""

    def validate(self) -> None:
        _check_range("contact.restitution", self.restitution, 0.0, 1.0)
        _check_range("contact.friction", self.friction, 0.0)
        if self.restitution[1] >= 1.0:
            raise ConfigError("contact.restitution: a soft contact cannot return all the energy; max must be < 1")


# === task: stages, terminations, rewards, observations (kernels/stages.py, rewards.py, ...) ===
@dataclass(frozen=True, kw_only=True)
class TaskConfig(_Checked):
    """The stage machine and the throw-back test (paper III-A and IV-A; kernels/stages.py).

    "On the tray" means: the ball's gap to the top face along the tray normal,
    ``dot(p_ball - p_tray, n) - ball_radius``, is at most ``catch_gap``, the ball's centre is not below
    the top face, and its distance from the normal through the tray centre is at most ``tray_radius``.
    "Stable" means on the tray with |v_ball| < ``stable_speed`` and |v_ball - v_tray| < ``stable_rel_speed``.
    """

    ball_radius: float = 0.04
    """Ball radius, m (must match the ball in assets/)."""
    tray_radius: float = 0.15
    """Tray disc radius, m (must match the tray in assets/)."""
    catch_gap: float = 0.02
    """Largest gap between ball and tray top face, along the normal, that still counts as on the tray, m."""
    stable_speed: float = 0.3
    """Ball speed below which the ball counts as stable, m/s."""
    stable_rel_speed: float = 0.3
    """Ball speed relative to the tray below which the ball counts as stable, m/s."""
    hover_radius: float = 0.05
    """H: the ball must stay within this distance of the hover point (where S ended), m."""
    hover_steps: int = 250
    """H→MT after this many consecutive stable control steps near the hover point (the S→H step counts)."""
    target_radius: float = 0.05
    """MT→HT when the ball is within this distance of the target; HT must stay within it, m."""
    target_hover_steps: int = 60
    """HT→TB after this many consecutive stable control steps near the target."""
    release_radius: float = 0.15
    """TB: the ball must leave the tray within this distance of the release point (the robot's release reference,
    ``throwback.release_reference``), m."""
    release_gap: float = 0.005
    """TB: the ball counts as released (thrown) once its gap to the top face along the normal exceeds this, or it is
    outside the disc, m: contact lost, not the 2 cm of ``catch_gap`` (a ball thrown at 0.6 m/s along the normal does
    not rise 2 cm above a tray that stops: 0.63 m/s would be needed)."""
    throw_angle_tolerance: float = 20.0
    """TB success: the released ball's velocity lies within this angle of v_req's direction, degrees."""
    throw_speed_fraction: float = 0.8
    """TB success: the released ball is at least this fraction of |v_req| fast."""
    throw_min_distance: float = 0.3
    """TB success: the ball's free flight lands on the floor (z = 0) at least this far from the release point,
    horizontally towards the thrower, m (SPEC: never below 0.3 m, a real throw)."""

    def validate(self) -> None:
        for name in (
            "ball_radius",
            "tray_radius",
            "stable_speed",
            "stable_rel_speed",
            "hover_radius",
            "target_radius",
            "release_radius",
            "release_gap",
            "throw_angle_tolerance",
            "throw_speed_fraction",
        ):
            _check_positive(f"task.{name}", getattr(self, name))
        _check_nonnegative("task.catch_gap", self.catch_gap)
        if self.hover_steps < 1 or self.target_hover_steps < 1:
            raise ConfigError("task.hover_steps / task.target_hover_steps: must be >= 1")
        if not self.throw_angle_tolerance < 180.0:
            raise ConfigError(
                f"task.throw_angle_tolerance: must be below 180 degrees, got {self.throw_angle_tolerance}"
            )
        if not self.throw_speed_fraction <= 1.0:
            raise ConfigError(f"task.throw_speed_fraction: must lie in (0, 1], got {self.throw_speed_fraction}")
        if not (math.isfinite(self.throw_min_distance) and self.throw_min_distance >= 0.3):
            raise ConfigError(
                f"task.throw_min_distance: must be at least 0.3 m (a real throw), got {self.throw_min_distance}"
            )


@dataclass(frozen=True, kw_only=True)
class TerminationConfig(_Checked):
    """Episode ends other than success (paper IV-H; kernels/terminations.py)."""

    joint_pos_fraction: float = 0.98
    """Terminate when a joint reaches this fraction of its position limit."""
    joint_vel_fraction: float = 0.98
    """Terminate when a joint reaches this fraction of its velocity limit."""
    min_tray_height: float = 0.30
    """Terminate when the tray's top-face centre is lower than this, m."""
    drop_depth: float = 0.10
    """After the catch (stage S or later): terminate when the ball centre is this far below the tray
    centre in world z, m (the paper's "more than 10 cm", read as in docs/paper_map.md, IV-H)."""
    miss_margin: float = 0.0
    """In C: terminate when the ball is falling and its centre is more than this below the lowest point of
    the tray's rim in world z, m (fallen past the edge; a ball behind the face is missed as well)."""
    time_out_steps: int = 3250
    """Time-out after this many control steps (13 s at 250 Hz); not a failure, bootstrapped. The paper's 10 s would
    cut off the throw-back (about 5.5 s) after a catch, a hover and a move that take 3–4 s."""
    stage_budget_steps: tuple[int, int, int, int, int, int] = (500, 375, 500, 625, 250, 1500)
    """Control steps each stage (C, S, H, MT, HT, TB) may take from the step it is first reached until it is
    completed; past that the episode ends as ``stage_timeout``, a termination with its penalty. With time-outs
    bootstrapped, staying in a stage is otherwise worth as much as holding on forever, which no completion
    bonus can outbid (docs/results.md, "Progress must pay"). A reversion does not restart the clock. H and HT
    need 250 and 60 held steps; the rest is room for a second try. TB's 1500 steps (6 s) hold the expert's carry
    to the wind-up pose (about 4.7 s: the robots' throws wind up with the elbow swung round by 2.4 rad), the ball's
    settling there and the throw (0.4 s)."""

    def validate(self) -> None:
        for name in ("joint_pos_fraction", "joint_vel_fraction"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ConfigError(f"terminations.{name}: must lie in (0, 1], got {value}")
        _check_nonnegative("terminations.min_tray_height", self.min_tray_height)
        _check_nonnegative("terminations.drop_depth", self.drop_depth)
        _check_nonnegative("terminations.miss_margin", self.miss_margin)
        if self.time_out_steps < 1:
            raise ConfigError(f"terminations.time_out_steps: must be >= 1, got {self.time_out_steps}")
        if len(self.stage_budget_steps) != 6 or min(self.stage_budget_steps) < 1:
            raise ConfigError(f"terminations.stage_budget_steps: need 6 values >= 1, got {self.stage_budget_steps}")


@dataclass(frozen=True, kw_only=True)
class RewardConfig(_Checked):
    """Knobs of the fused reward kernel (paper IV-D, IV-E, Table V; kernels/rewards.py). The stage × term weight
    table is ``REWARD_TABLE`` in kernels/rewards.py; ``weight_overrides`` replaces rows of it by name."""

    weight_overrides: tuple[tuple[str, tuple[float, ...]], ...] = ()
    """(term name, six weights for C, S, H, MT, HT, TB) rows replacing the defaults of ``REWARD_TABLE``,
    e.g. ``(("cost_joint_jerk", (-1e-6,) * 6),)``. Unknown names are refused when the table is built."""
    joint_pos_fraction: float = 0.97
    """Penalize each joint at or beyond this fraction of its position limit."""
    joint_vel_fraction: float = 0.97
    """Penalize each joint at or beyond this fraction of its velocity limit."""
    softshrink: float = 0.05
    """λ of SoftShrink for the action sign-change penalty; smaller actions count as zero."""
    target_sharpness: float = 5.0
    """k in r_target = 1 / (1 + k |p_target - p_ball|²), 1/m²."""
    release_sharpness: float = 5.0
    """k in TB's r_throw_position = 1 / (1 + k d²) and the gate e^(-k d²) of r_throw_velocity, with d the
    distance of the ball's rest spot from the release point, 1/m² (the paper's k = 1 paid a throw from 0.9 m
    away almost as well as one from the release point)."""
    bonus_once: bool = True
    """Pay each task-completion bonus at most once per episode, so that a reversion followed by the same
    completion (e.g. bounce off and re-catch) cannot farm bonuses."""
    potential_scale: float = 10.0
    """c in the shaping c·(γΦ(s′) − Φ(s)) of the state terms (Φ ≤ 2.5: 1 for the quality terms, 1.5 for the
    progress of the holds; kernels/rewards.py): the most the shaping can pay or take back over a whole episode.
    10 keeps the quality part below the completion bonuses it guides the policy to (5 … 50)."""
    gamma: float = 0.999
    """γ of the shaping: it must be the learner's discount (PPOConfig.gamma; the trainer sets it) for the
    shaping to leave the best policy unchanged."""

    def validate(self) -> None:
        for name in ("joint_pos_fraction", "joint_vel_fraction"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ConfigError(f"rewards.{name}: must lie in (0, 1], got {value}")
        _check_nonnegative("rewards.softshrink", self.softshrink)
        _check_nonnegative("rewards.target_sharpness", self.target_sharpness)
        _check_nonnegative("rewards.release_sharpness", self.release_sharpness)
        _check_nonnegative("rewards.potential_scale", self.potential_scale)
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"rewards.gamma: must lie in (0, 1], got {self.gamma}")
        for row in self.weight_overrides:
            if len(row) != 2 or len(row[1]) != 6 or not all(math.isfinite(w) for w in row[1]):
                raise ConfigError(f"rewards.weight_overrides: need (name, 6 finite weights), got {row!r}")


@dataclass(frozen=True, kw_only=True)
class ObservationConfig(_Checked):
    """The 52-value observation (paper Table I; layout in nonprehensile/layout.py) and its noise.

    Noise is Gaussian, drawn afresh every step for every world, on the measured parts only: joint positions and
    velocities, ball and tray states, and the task vectors the stage shows (not the previous action, the stage
    one-hot, or parts the stage zeroes). Each std below is in physical units and is converted to policy units by
    the observation's scale. Off by default; training turns it on (``noise_scale`` = 1, as in the paper),
    ``eval --noise`` too."""

    noise_scale: float = 0.0
    """Multiplies every std below; 0 disables the noise."""
    joint_pos_noise: float = 0.002
    """Joint positions, rad (~2 mm at the tray for a 1 m lever)."""
    joint_vel_noise: float = 0.05
    """Joint velocities, rad/s."""
    ball_pos_noise: float = 0.005
    """Ball position (and the target and release points relative to it), m: a motion-capture tracker."""
    ball_vel_noise: float = 0.05
    """Ball velocity (and v_req relative to it), m/s."""
    tray_pos_noise: float = 0.002
    """Tray position, m (forward kinematics of the measured joints on the robot)."""
    tray_vel_noise: float = 0.02
    """Tray velocity, m/s."""
    tray_quat_noise: float = 0.005
    """Each tray quaternion component (about 0.6° of rotation)."""
    noise_seed: int = 0
    """Seed of the observation noise."""

    def part_std(self) -> dict[str, float]:
        """Physical noise std of each measured observation part (layout.OBS_PARTS names), noise_scale applied."""
        k = self.noise_scale
        return {
            "joint_pos": k * self.joint_pos_noise,
            "joint_vel": k * self.joint_vel_noise,
            "ball_pos": k * self.ball_pos_noise,
            "tray_pos": k * self.tray_pos_noise,
            "ball_vel": k * self.ball_vel_noise,
            "tray_vel": k * self.tray_vel_noise,
            "tray_quat": k * self.tray_quat_noise,
            "target_minus_ball": k * self.ball_pos_noise,
            "release_minus_ball": k * self.ball_pos_noise,
            "vreq_minus_ball_vel": k * self.ball_vel_noise,
        }

    def validate(self) -> None:
        for name in ("noise_scale", "joint_pos_noise", "joint_vel_noise", "ball_pos_noise", "ball_vel_noise",
                     "tray_pos_noise", "tray_vel_noise", "tray_quat_noise"):  # fmt: skip
            _check_nonnegative(f"observations.{name}", getattr(self, name))


# === randomization and throws (kernels/randomize.py, nonprehensile/throws.py) ===
_Vec3 = tuple[float, float, float]

_TRAY_BELOW_BALL = 0.05
"""Catch and target points are ball centres; a ball resting on the tray has its centre one radius (0.04 m,
the MJCF in assets/) above the tray frame. The configs keep points this far below them inside the workspace."""


def _check_box3(name: str, lo: _Vec3, hi: _Vec3) -> None:
    if len(lo) != 3 or len(hi) != 3:
        raise ConfigError(f"{name}: lo and hi need 3 values each, got {lo}, {hi}")
    for axis, a, b in zip("xyz", lo, hi, strict=True):
        _check_range(f"{name} {axis}", (a, b))


DEFAULT_GRAVITY: _Vec3 = (0.0, 0.0, -9.81)
"""Nominal gravity, m/s²: the simulator's before its per-world perturbation, and the robot side's."""


def _box3_corners(lo: _Vec3, hi: _Vec3) -> list[_Vec3]:
    return [tuple((lo, hi)[(k >> i) & 1][i] for i in range(3)) for k in range(8)]


@dataclass(frozen=True, kw_only=True)
class RandomizationConfig(_Checked):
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
        _check_range("randomization.ball_mass_scale", self.ball_mass_scale, 0.0)
        if self.ball_mass_scale[0] <= 0.0:
            raise ConfigError(f"randomization.ball_mass_scale: min must be > 0, got {self.ball_mass_scale[0]}")
        if len(self.gravity) != 3 or not all(math.isfinite(g) for g in self.gravity):
            raise ConfigError(f"randomization.gravity: need 3 finite values, got {self.gravity}")
        _check_nonnegative("randomization.gravity_noise", self.gravity_noise)
        if math.sqrt(3.0) * self.gravity_noise >= math.hypot(*self.gravity):
            raise ConfigError(
                f"randomization.gravity: |g| {math.hypot(*self.gravity):.3f} must exceed the perturbation "
                f"(gravity_noise {self.gravity_noise} per axis); the throws are ballistic"
            )
        _check_nonnegative("randomization.joint_q_noise", self.joint_q_noise)
        for name in ("launch_pos_noise", "launch_vel_noise"):
            value = getattr(self, name)
            if len(value) != 3:
                raise ConfigError(f"randomization.{name}: need 3 values, got {value}")
            for axis, v in zip("xyz", value, strict=True):
                _check_nonnegative(f"randomization.{name} {axis}", v)


@dataclass(frozen=True, kw_only=True)
class ThrowConfig(_Checked):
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
        _check_box3("throw.workspace", self.workspace_lo, self.workspace_hi)
        _check_box3("throw.catch", self.catch_lo, self.catch_hi)
        _check_box3("throw.launch", self.launch_lo, self.launch_hi)
        _check_box3("throw.target", self.target_lo, self.target_hi)
        _check_positive("throw.workspace_reach", self.workspace_reach)
        if len(self.workspace_cut) != 4 or not all(math.isfinite(v) for v in self.workspace_cut):
            raise ConfigError(f"throw.workspace_cut: need 4 finite values (a, b, c, d), got {self.workspace_cut}")
        for name, lo, hi in (("catch", self.catch_lo, self.catch_hi), ("target", self.target_lo, self.target_hi)):
            # The workspace is convex, so the box is inside when its corners are.
            for x, y, z in _box3_corners(lo, hi):
                for p in ((x, y, z), (x, y, z - _TRAY_BELOW_BALL)):
                    if not self.in_workspace(p):
                        raise ConfigError(
                            f"throw.{name}_lo/hi: the point {tuple(round(v, 4) for v in p)} (a corner of the box, "
                            "or the tray under it) lies outside the workspace"
                        )
        _check_range("throw.flight_time", self.flight_time, 0.0)
        _check_positive("throw.flight_time min", self.flight_time[0])
        if self.launch_lo[0] <= self.workspace_hi[0]:
            raise ConfigError("throw.launch_lo: the launch box must lie in front of (+x) the workspace")
        # The ball must come down onto the tray: at the catch point, v_z = Δz/T - g T/2 < 0. Checked for the
        # highest catch point, the lowest launch point and the shortest flight, with g = 9 m/s² (below any
        # gravity the randomization gives) and 1 m/s to spare for the launch perturbations.
        t0 = self.flight_time[0]
        vz = (self.catch_hi[2] - self.launch_lo[2]) / t0 - 0.5 * 9.0 * t0
        if vz > -1.0:
            raise ConfigError(
                f"throw.flight_time: the ball would reach the catch point rising or flat (v_z = {vz:.2f} m/s); "
                "lengthen the flight or lower the catch box"
            )
        _check_positive("throw.target_min_distance", self.target_min_distance)
        half_diagonal = 0.5 * math.dist(self.target_lo, self.target_hi)
        if self.target_min_distance > half_diagonal:
            # The sampler's fallback, the target-box corner farthest from the catch point, is always at least
            # half the box diagonal away; a larger minimum could not be guaranteed.
            raise ConfigError(
                f"throw.target_min_distance: {self.target_min_distance} exceeds half the target box diagonal "
                f"{half_diagonal:.3f}"
            )
        if not 0.0 < self.release_speed_share <= 1.0:
            raise ConfigError(f"throw.release_speed_share: must lie in (0, 1], got {self.release_speed_share}")


# === the env: every section of it together (nonprehensile/env.py) ===


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    """Every section of one env (``nonprehensile.env.Env``), and the noise and curriculum of training."""

    sim: SimConfig = field(default_factory=SimConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    termination: TerminationConfig = field(default_factory=TerminationConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    throw: ThrowConfig = field(default_factory=ThrowConfig)
    action_noise_std: float = 0.0
    """Std of Gaussian noise added to the policy's actions before the clip to [-1, 1]; 0 disables (training
    uses ``TRAINING_ACTION_NOISE``)."""
    mid_task_share: float = 0.0
    """Curriculum: share of episodes that start with the ball resting on the tray in a later stage
    (``mid_task_stages``) instead of with a throw. Training may use it; ``eval`` always throws (0)."""
    mid_task_stages: tuple[int, ...] = (int(Stage.STABILIZE), int(Stage.MOVE_TO_TARGET),
                                         int(Stage.HOVER_AT_TARGET), int(Stage.THROW_BACK))  # fmt: skip
    """Stages a curriculum start is drawn from, uniformly."""

    def __post_init__(self) -> None:
        # the sections check themselves; the rule across sections (stage budgets vs holds) waits for validate(),
        # so that --set can change both one after the other
        self._check_fields()

    def validate(self) -> None:
        """The rule across sections; the sections and this config's own fields were checked when made."""
        budget = self.termination.stage_budget_steps
        for stage, held in (
            (Stage.HOVER, self.task.hover_steps),
            (Stage.HOVER_AT_TARGET, self.task.target_hover_steps),
        ):
            if budget[stage] <= held:
                raise ConfigError(
                    f"terminations.stage_budget_steps: {STAGE_LABELS[stage]} gets {budget[stage]} steps but must be "
                    f"held for {held}"
                )

    def _check_fields(self) -> None:
        if not (np.isfinite(self.action_noise_std) and self.action_noise_std >= 0.0):
            raise ConfigError(f"action_noise_std: must be >= 0, got {self.action_noise_std}")
        if self.sim.solver != "mujoco":
            # Featherstone is there for gradients through short scene rollouts; it has no calibrated ball contact
            raise ConfigError(f"sim.solver: the task env needs 'mujoco', got {self.sim.solver!r}")
        if not 0.0 <= self.mid_task_share <= 1.0:
            raise ConfigError(f"mid_task_share: must lie in [0, 1], got {self.mid_task_share}")
        if not self.mid_task_stages or any(not 0 < s < NUM_STAGES for s in self.mid_task_stages):
            raise ConfigError(f"mid_task_stages: need stage ids in 1..{NUM_STAGES - 1}, got {self.mid_task_stages}")


TRAINING_ACTION_NOISE = 0.05
"""Std of the action noise in training, in action units (5% of a full joint-rate command)."""
TRAINING_MID_TASK_SHARE = 0.3
"""``train``'s curriculum share (``EnvConfig.mid_task_share``) when neither ``--mid-task-share`` nor a resumed run
gives one."""


def training_config(robot: str = "iiwa7", *, mid_task_share: float = 0.0, gamma: float = 0.999) -> EnvConfig:
    """The env config ``train`` (and ``bench``) runs: the defaults for ``robot`` with observation and action noise
    on (as in the paper, III-C), the curriculum share of mid-task starts, and the reward shaping's γ set
    to the learner's (it must match for the shaping to leave the best policy unchanged)."""
    cfg = EnvConfig()
    return replace(
        cfg,
        sim=replace(cfg.sim, robot=robot),
        observation=replace(cfg.observation, noise_scale=1.0),
        reward=replace(cfg.reward, gamma=gamma),
        action_noise_std=TRAINING_ACTION_NOISE,
        mid_task_share=mid_task_share,
    )


# === deployment (nonprehensile/deploy/, nonprehensile/deploy_sim.py) ===


@dataclass(frozen=True, kw_only=True)
class SensingConfig(_Checked):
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


# === learning (nonprehensile/ppo.py, nonprehensile/train/) ===


@dataclass(frozen=True, kw_only=True)
class PPOConfig(_Checked):
    """PPO and the network (paper Tables II and III). The paper's PPO table is blank; the
    defaults are rsl_rl's, except γ."""

    steps_per_env: int = 24
    """Control steps each world runs per iteration (rollout length)."""
    num_epochs: int = 5
    """Passes over one rollout per iteration."""
    num_minibatches: int = 4
    """Minibatches per epoch."""
    gamma: float = 0.999
    """Discount per control step. At 250 Hz, γ = 0.99 looks only 1/(1-γ) = 100 steps = 0.4 s ahead, shorter
    than one hover (250 steps = 1 s) whose completion bonus the policy must work towards. 0.999 looks 1000 steps =
    4 s ahead: the throw-back, which carries the ball to a wind-up pose for about 3 s before it throws (the arm's
    wrist is slow under the paper's law), pays its success 4 s after TB begins, and a stage time-out can cost what
    failing at once costs with a penalty of 10/γ^B = 27 for TB's 1000 steps (0.995 would need 1,490: SPEC section 6,
    property 4). Sessions 1–5 used 0.995 (docs/results.md)."""
    lam: float = 0.95
    """GAE λ."""
    clip_ratio: float = 0.2
    """Clip range of the policy ratio and of the value change."""
    value_coef: float = 1.0
    """Weight of the value loss."""
    clip_value_loss: bool = True
    """Clip the value loss (rsl_rl's ``use_clipped_value_loss``)."""
    learning_rate: float = 1e-3
    """Initial Adam learning rate."""
    adaptive_lr: bool = True
    """Adapt the learning rate to ``desired_kl`` (rsl_rl's "adaptive" schedule) after each minibatch."""
    desired_kl: float = 0.01
    """KL target: above 2× it the learning rate is divided by 1.5, below 1/2 of it multiplied by 1.5."""
    lr_bounds: tuple[float, float] = (1e-5, 1e-2)
    """Range of the adaptive learning rate."""
    max_grad_norm: float = 1.0
    """Gradients are clipped to this global norm."""
    normalize_advantages: bool = True
    """Normalize the advantages over the whole rollout (zero mean, unit std)."""
    init_std: float = 0.3
    """Initial action standard deviation (actions span [-1, 1]; an action a moves the joint target by
    a·k_a·Δt = 0.072 a rad per control step). Below rsl_rl's 1.0, which moves the tray too much to keep a ball on
    it: docs/results.md, "The action std", has the runs."""
    std_bounds: tuple[float, float] = (0.05, 0.4)
    """The action std is clamped to this range (its log-std parameter too): the surrogate and the entropy bonus
    widen the std early on, and under a bound of 1.0 it grew past what lets a ball rest on the tray
    (docs/results.md, "The action std")."""
    entropy_coef_min: float = 0.001
    """c_min of the dynamic entropy coefficient (paper IV-G): its value at a large std."""
    entropy_coef_max: float = 0.01
    """c_max: its value as the std approaches 0."""
    entropy_std_center: float = 0.75
    """Mean std at which the coefficient is halfway between c_min and c_max."""
    entropy_std_sharpness: float = 10.0
    """Slope of the logistic in the mean std: c = c_min + (c_max - c_min) / (1 + exp(k (std - center)))."""
    entropy_cutoff_iteration: int = 3500
    """The coefficient is 0 for iterations after this one (iterations count from 0)."""
    hidden_sizes: tuple[int, ...] = (256, 128, 64, 64)
    """Hidden layers of the actor and of the critic (ELU)."""
    stage_embedding_size: int = 9
    """Width of the linear embedding of the stage one-hot."""

    def validate(self) -> None:
        for name in ("steps_per_env", "num_epochs", "num_minibatches", "stage_embedding_size"):
            if getattr(self, name) < 1:
                raise ConfigError(f"ppo.{name}: must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.gamma <= 1.0:
            raise ConfigError(f"ppo.gamma: must lie in (0, 1], got {self.gamma}")
        if not 0.0 <= self.lam <= 1.0:
            raise ConfigError(f"ppo.lam: must lie in [0, 1], got {self.lam}")
        for name in ("clip_ratio", "learning_rate", "desired_kl", "max_grad_norm", "init_std"):
            _check_positive(f"ppo.{name}", getattr(self, name))
        _check_nonnegative("ppo.value_coef", self.value_coef)
        _check_range("ppo.lr_bounds", self.lr_bounds, 0.0)
        _check_range("ppo.std_bounds", self.std_bounds, 0.0)
        if self.lr_bounds[0] <= 0.0 or self.std_bounds[0] <= 0.0:
            raise ConfigError("ppo.lr_bounds / ppo.std_bounds: the lower bound must be > 0")
        if not self.std_bounds[0] <= self.init_std <= self.std_bounds[1]:
            raise ConfigError(f"ppo.init_std: {self.init_std} lies outside ppo.std_bounds {self.std_bounds}")
        _check_range("ppo.entropy_coef_min/max", (self.entropy_coef_min, self.entropy_coef_max), 0.0)
        _check_nonnegative("ppo.entropy_std_sharpness", self.entropy_std_sharpness)
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ConfigError(f"ppo.hidden_sizes: need at least one layer, all >= 1, got {self.hidden_sizes}")


@dataclass(frozen=True, kw_only=True)
class DistillConfig(_Checked):
    """``train --teacher expert``: DAgger distillation of the scripted expert into the actor (the student acts, the
    teacher labels every step, the actor's mean regresses on the labels), then PPO kickstarted from the student: the
    critic learns first with the actor held, the action std starts low, and a behaviour-cloning term on the
    teacher's labels is annealed away (nonprehensile/train/distill.py)."""

    iterations: int = 256
    """Iterations of distillation (each one rollout of ``ppo.steps_per_env`` steps); PPO takes over after them."""
    round_iterations: int = 32
    """Iterations of one DAgger round: the worlds run with the round's β, every step labelled, then the student is fit
    to everything labelled so far (``updates_per_round`` Adam steps)."""
    beta_rounds: int = 4
    """The teacher's share β of the executed actions halves each round (1, 1/2, 1/4, …) and is 0 from this round on
    (DAgger: plain cloning of the teacher's own rollouts compounds the student's errors)."""
    buffer_size: int = 1_000_000
    """The labelled observations kept for the regression, the most recent ones (per rank)."""
    batch_size: int = 512
    """Samples of one distillation gradient step."""
    updates_per_round: int = 6000
    """Adam steps on the buffer at the end of each round (about three passes over a full buffer)."""
    learning_rate: float = 1e-3
    """Adam's learning rate at the start of each round's fit."""
    learning_rate_final: float = 1e-4
    """… falling to this one by a cosine over the fit (at a constant 1e-3 the student stayed too imprecise to hold the
    ball: H completed from 36% of S starts, against 100% with the decay; docs/results.md, "Distillation: the shipped
    policy")."""
    critic_warmup_iterations: int = 50
    """PPO's first iterations after distillation update the critic only (the actor held), so that the first policy
    gradients come from a value function fitted to the student's own returns."""
    ppo_init_std: float = 0.1
    """The action std PPO starts from after distillation (the student's mean is already good; a wide std would
    undo it)."""
    bc_coef: float = 1.0
    """Weight of the behaviour-cloning term (mean squared error of the actor's mean to the teacher's label) in the
    PPO loss when PPO starts; annealed linearly to 0 over ``bc_anneal_iterations``."""
    bc_anneal_iterations: int = 500
    """PPO iterations over which the behaviour-cloning term goes to 0 (counted after the critic's warm-up)."""

    def validate(self) -> None:
        for name in ("iterations", "round_iterations", "buffer_size", "batch_size", "updates_per_round"):
            if getattr(self, name) < 1:
                raise ConfigError(f"distill.{name}: must be >= 1, got {getattr(self, name)}")
        for name in ("beta_rounds", "critic_warmup_iterations", "bc_anneal_iterations"):
            if getattr(self, name) < 0:
                raise ConfigError(f"distill.{name}: must be >= 0, got {getattr(self, name)}")
        _check_positive("distill.learning_rate", self.learning_rate)
        _check_positive("distill.learning_rate_final", self.learning_rate_final)
        _check_positive("distill.ppo_init_std", self.ppo_init_std)
        _check_nonnegative("distill.bc_coef", self.bc_coef)


TEACHERS = ("expert",)
"""What ``train --teacher`` takes: the scripted expert of all six stages (``nonprehensile.expert``)."""


@dataclass(frozen=True, kw_only=True)
class NetworkSpec:
    """What a checkpoint must match to be loaded into a network: sizes and the fixed choices of Table II."""

    obs_dim: int = OBS_DIM
    action_dim: int = ACTION_DIM
    num_stages: int = NUM_STAGES
    stage_embedding_size: int = 9
    hidden_sizes: tuple[int, ...] = (256, 128, 64, 64)
    activation: str = "elu"
    actor_output: str = "softsign"

    @classmethod
    def from_config(cls, cfg: PPOConfig) -> NetworkSpec:
        return cls(stage_embedding_size=cfg.stage_embedding_size, hidden_sizes=tuple(cfg.hidden_sizes))

    @classmethod
    def from_dict(cls, d: dict) -> NetworkSpec:
        d = dict(d)
        d["hidden_sizes"] = tuple(d["hidden_sizes"])
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True, kw_only=True)
class RunnerConfig(_Checked):
    """The training loop around PPO: length, checkpoints, logging."""

    num_iterations: int = 5000
    """Iterations a run trains for in total (a resumed run counts the iterations it already has)."""
    save_interval: int = 100
    """A checkpoint every this many iterations, and one at the end."""
    log_root: str = "runs"
    """Folder holding one folder per run (``<log_root>/<run-name>/``)."""
    print_interval: int = 10
    """When the console is not a terminal (a log file), one progress line every this many iterations."""

    def validate(self) -> None:
        for name in ("num_iterations", "save_interval", "print_interval"):
            if getattr(self, name) < 1:
                raise ConfigError(f"runner.{name}: must be >= 1, got {getattr(self, name)}")
        if not self.log_root:
            raise ConfigError("runner.log_root: must not be empty")


def parse_overrides(
    items: list[str] | tuple[str, ...], sections: tuple[str, ...] | None = None, why: str = ""
) -> dict[str, list[tuple[str, str]]]:
    """``section.field=value`` strings (e.g. ``ppo.init_std=0.3``, ``env.reward.potential_scale=5``) by section, in
    order; ConfigError for one without a section, a field or a value, or (``sections`` given) with a section not
    in ``sections`` (``why``: a reason appended to that message)."""
    out: dict[str, list[tuple[str, str]]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, path = key.strip().partition(".")
        if not sep or not dot or not path or not value.strip():
            raise ConfigError(f"--set {item!r}: use section.field=value, e.g. ppo.init_std=0.3")
        out.setdefault(section, []).append((path, value.strip()))
    unknown = sorted(set(out) - set(sections or out))
    if unknown:
        names = f"only {sections[0]}" if len(sections) == 1 else ", ".join(sections[:-1]) + f" or {sections[-1]}"
        raise ConfigError(f"--set {unknown[0]}.…: unknown section; use {names}{why}")
    return out


def _coerce(name: str, text: str, current):
    """``text`` as a value of the type of ``current`` (bool, int, float, str, or a tuple of those)."""
    try:
        if isinstance(current, bool):
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            return text.lower() in ("true", "1")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, str):
            return text
        if isinstance(current, tuple):
            parts = [p.strip() for p in text.strip("()[] ").split(",") if p.strip()]
            kind = type(current[0]) if current else float
            return tuple(kind(p) for p in parts)
    except ValueError:
        pass
    raise ConfigError(f"--set {name}={text}: not a valid {type(current).__name__} (now {current!r})")


def apply_overrides(cfg, section: str, overrides: list[tuple[str, str]]):
    """``cfg`` (a config dataclass) with each ``(field path, value text)`` replaced, nested dataclasses by dotted
    paths, then validated; ConfigError naming ``section.path`` for an unknown field or a bad value."""
    for path, text in overrides:
        cfg = _replace_path(cfg, section, path.split("."), text)
    cfg.validate()
    return cfg


def _replace_path(cfg, prefix: str, parts: list[str], text: str):
    from dataclasses import is_dataclass, replace

    name = f"{prefix}.{parts[0]}"
    known = [f.name for f in fields(cfg)]
    if parts[0] not in known:
        raise ConfigError(f"--set {name}: unknown field; {prefix} has {', '.join(known)}")
    current = getattr(cfg, parts[0])
    if len(parts) > 1:
        if not is_dataclass(current):
            raise ConfigError(f"--set {name}.{'.'.join(parts[1:])}: {name} has no fields")
        return replace(cfg, **{parts[0]: _replace_path(current, name, parts[1:], text)})
    if is_dataclass(current):
        raise ConfigError(f"--set {name}: a section; set one of its fields, e.g. {name}.{fields(current)[0].name}")
    return replace(cfg, **{parts[0]: _coerce(name, text, current)})


def config_from_dict(cls, d: dict):
    """A config dataclass back from its ``asdict`` (a checkpoint's record, an exported policy's metadata): nested
    configs rebuilt, lists turned back into tuples at every depth. A field the record lacks keeps its default (the
    record predates the field); a key with no field here is dropped (a record from later code). The config checks
    itself as it is made (ConfigError)."""
    default = cls()
    kwargs = {}
    for f in fields(cls):
        if f.name not in d:
            continue
        value, current = d[f.name], getattr(default, f.name)
        if is_dataclass(current) and isinstance(value, dict):
            kwargs[f.name] = config_from_dict(type(current), value)
        else:
            kwargs[f.name] = _as_tuples(value)
    return cls(**kwargs)


def _as_tuples(value):
    return tuple(_as_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


__all__ = [
    "ConfigError",
    "ContactConfig",
    "ControlConfig",
    "SimConfig",
    "field",
]
