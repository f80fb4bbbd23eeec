"""The task: stages, terminations, rewards and observations (``env.task``, ``env.termination``, ``env.reward``,
``env.observation``; kernels/stages.py, terminations.py, rewards.py, observations.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from nonprehensile.config.checks import Checked, ConfigError, check_fraction, check_nonnegative, check_positive
from nonprehensile.layout import NUM_STAGES


@dataclass(frozen=True, kw_only=True)
class TaskConfig(Checked):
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
    """TB success: the released ball's horizontal velocity lies within this angle of the horizontal direction from
    the release point towards the thrower (v_req's), degrees. The elevation is judged by the landing
    (``throw_min_distance``), not by v_req's: v_req points along the slowest throw that reaches the thrower (45–52°
    up), which no throw of this arm can make, and at the speed the arm makes the throws that land farthest leave
    15–40° flatter than that (docs/results.md, "The aim judged where the ball goes")."""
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
            check_positive(f"env.task.{name}", getattr(self, name))
        check_nonnegative("env.task.catch_gap", self.catch_gap)
        if self.hover_steps < 1 or self.target_hover_steps < 1:
            raise ConfigError("env.task.hover_steps / env.task.target_hover_steps: must be >= 1")
        if not self.throw_angle_tolerance < 180.0:
            raise ConfigError(
                f"env.task.throw_angle_tolerance: must be below 180 degrees, got {self.throw_angle_tolerance}"
            )
        if not self.throw_speed_fraction <= 1.0:
            raise ConfigError(f"env.task.throw_speed_fraction: must lie in (0, 1], got {self.throw_speed_fraction}")
        if not (math.isfinite(self.throw_min_distance) and self.throw_min_distance >= 0.3):
            raise ConfigError(
                f"env.task.throw_min_distance: must be at least 0.3 m (a real throw), got {self.throw_min_distance}"
            )


@dataclass(frozen=True, kw_only=True)
class TerminationConfig(Checked):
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
            check_fraction(f"env.termination.{name}", getattr(self, name))
        check_nonnegative("env.termination.min_tray_height", self.min_tray_height)
        check_nonnegative("env.termination.drop_depth", self.drop_depth)
        check_nonnegative("env.termination.miss_margin", self.miss_margin)
        if self.time_out_steps < 1:
            raise ConfigError(f"env.termination.time_out_steps: must be >= 1, got {self.time_out_steps}")
        if len(self.stage_budget_steps) != NUM_STAGES or min(self.stage_budget_steps) < 1:
            raise ConfigError(
                f"env.termination.stage_budget_steps: need {NUM_STAGES} values >= 1, got {self.stage_budget_steps}"
            )


@dataclass(frozen=True, kw_only=True)
class RewardConfig(Checked):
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
            check_fraction(f"env.reward.{name}", getattr(self, name))
        check_nonnegative("env.reward.softshrink", self.softshrink)
        check_nonnegative("env.reward.target_sharpness", self.target_sharpness)
        check_nonnegative("env.reward.release_sharpness", self.release_sharpness)
        check_nonnegative("env.reward.potential_scale", self.potential_scale)
        check_fraction("env.reward.gamma", self.gamma)
        for row in self.weight_overrides:
            if len(row) != 2 or len(row[1]) != NUM_STAGES or not all(math.isfinite(w) for w in row[1]):
                raise ConfigError(f"env.reward.weight_overrides: need (name, {NUM_STAGES} finite weights), got {row!r}")


@dataclass(frozen=True, kw_only=True)
class ObservationConfig(Checked):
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
            check_nonnegative(f"env.observation.{name}", getattr(self, name))
