"""Task knobs as one ``@wp.struct`` and the geometry shared by the stage, termination, reward and
observation kernels.

``TaskParams`` holds every scalar knob of the four task kernels (TaskConfig, TerminationConfig,
RewardConfig, ObservationConfig and the control step); build it once with ``make_task_params`` and
pass the same struct to every launch. Frames: robot base frame = world frame, world up is +Z;
quaternions are Warp's (x, y, z, w). Gravity is never assumed here: kernels that need it read the
per-world gravity array.
"""

from __future__ import annotations

import math

import warp as wp

from nonprehensile.config import ObservationConfig, RewardConfig, TaskConfig, TerminationConfig

vec6i = wp.types.vector(length=6, dtype=wp.int32)
"""One int per stage (C … TB)."""


@wp.struct
class TaskParams:
    # Stage machine and throw test (TaskConfig).
    ball_radius: float
    tray_radius: float
    catch_gap: float
    stable_speed: float
    stable_rel_speed: float
    hover_radius: float
    hover_steps: int
    target_radius: float
    target_hover_steps: int
    release_point: wp.vec3
    release_radius: float
    release_gap: float
    throw_cos_tolerance: float
    throw_speed_fraction: float
    throw_min_distance: float
    # Terminations (TerminationConfig).
    term_joint_pos_fraction: float
    term_joint_vel_fraction: float
    min_tray_height: float
    drop_depth: float
    miss_margin: float
    time_out_steps: int
    stage_budget: vec6i
    # Rewards (RewardConfig).
    control_dt: float
    penalty_joint_pos_fraction: float
    penalty_joint_vel_fraction: float
    softshrink: float
    target_sharpness: float
    release_sharpness: float
    bonus_once: int
    potential_scale: float
    shaping_gamma: float
    # Observations (ObservationConfig).
    noise_seed: int


def make_task_params(
    task: TaskConfig | None = None,
    terminations: TerminationConfig | None = None,
    rewards: RewardConfig | None = None,
    observations: ObservationConfig | None = None,
    control_dt: float = 0.004,
    release_point=(0.0, 0.0, 0.0),
) -> TaskParams:
    """The struct every task kernel takes, from the four configs (defaults where None), the control step in s
    (SimConfig.control_dt) and the robot's release point (``throwback.release_reference(robot).point``), m."""
    task = task or TaskConfig()
    terminations = terminations or TerminationConfig()
    rewards = rewards or RewardConfig()
    observations = observations or ObservationConfig()
    p = TaskParams()
    p.ball_radius = task.ball_radius
    p.tray_radius = task.tray_radius
    p.catch_gap = task.catch_gap
    p.stable_speed = task.stable_speed
    p.stable_rel_speed = task.stable_rel_speed
    p.hover_radius = task.hover_radius
    p.hover_steps = task.hover_steps
    p.target_radius = task.target_radius
    p.target_hover_steps = task.target_hover_steps
    p.release_point = wp.vec3(*(float(x) for x in release_point))
    p.release_radius = task.release_radius
    p.release_gap = task.release_gap
    p.throw_cos_tolerance = math.cos(math.radians(task.throw_angle_tolerance))
    p.throw_speed_fraction = task.throw_speed_fraction
    p.throw_min_distance = task.throw_min_distance
    p.term_joint_pos_fraction = terminations.joint_pos_fraction
    p.term_joint_vel_fraction = terminations.joint_vel_fraction
    p.min_tray_height = terminations.min_tray_height
    p.drop_depth = terminations.drop_depth
    p.miss_margin = terminations.miss_margin
    p.time_out_steps = terminations.time_out_steps
    p.stage_budget = vec6i(*terminations.stage_budget_steps)
    p.control_dt = control_dt
    p.penalty_joint_pos_fraction = rewards.joint_pos_fraction
    p.penalty_joint_vel_fraction = rewards.joint_vel_fraction
    p.softshrink = rewards.softshrink
    p.target_sharpness = rewards.target_sharpness
    p.release_sharpness = rewards.release_sharpness
    p.bonus_once = int(rewards.bonus_once)
    p.potential_scale = rewards.potential_scale
    p.shaping_gamma = rewards.gamma
    p.noise_seed = observations.noise_seed
    return p


@wp.func
def tray_normal(q: wp.quat) -> wp.vec3:
    """Unit normal of the tray's top face (the tray frame's +z axis)."""
    return wp.quat_rotate(q, wp.vec3(0.0, 0.0, 1.0))


@wp.func
def ball_height(ball_pos: wp.vec3, tray_pos: wp.vec3, n: wp.vec3) -> float:
    """Height of the ball centre above the tray's top face along the normal, m (= ball radius at rest)."""
    return wp.dot(ball_pos - tray_pos, n)


@wp.func
def ball_radial(ball_pos: wp.vec3, tray_pos: wp.vec3, n: wp.vec3) -> float:
    """Distance of the ball centre from the normal through the tray centre, m."""
    d = ball_pos - tray_pos
    return wp.length(d - wp.dot(d, n) * n)


@wp.func
def ball_on_tray(p: TaskParams, ball_pos: wp.vec3, tray_pos: wp.vec3, n: wp.vec3) -> bool:
    """The ball touches (or nearly touches) the top face: gap along the normal <= catch_gap, centre not
    below the face (a ball under or through the tray is not on it) and inside the disc radius."""
    h = ball_height(ball_pos, tray_pos, n)
    r = ball_radial(ball_pos, tray_pos, n)
    return h >= 0.0 and h - p.ball_radius <= p.catch_gap and r <= p.tray_radius


@wp.func
def ball_stable(p: TaskParams, on_tray: bool, ball_vel: wp.vec3, tray_vel: wp.vec3) -> bool:
    return on_tray and wp.length(ball_vel) < p.stable_speed and wp.length(ball_vel - tray_vel) < p.stable_rel_speed


@wp.func
def world_gravity(gravity: wp.array(dtype=wp.vec3), worldid: int) -> wp.vec3:
    """Gravity of a world: one shared entry (shape 1) or one per world (shape N, or Newton's N + 1 with
    the global world last)."""
    if gravity.shape[0] == 1:
        return gravity[0]
    return gravity[worldid]


@wp.func
def ball_in_contact(p: TaskParams, ball_pos: wp.vec3, tray_pos: wp.vec3, n: wp.vec3) -> bool:
    """TB's release test: the ball still touches the top face (gap along the normal at most release_gap, centre
    not below the face, inside the disc). Its negation is the release, whatever the ball does next."""
    h = ball_height(ball_pos, tray_pos, n)
    r = ball_radial(ball_pos, tray_pos, n)
    return h >= 0.0 and h - p.ball_radius <= p.release_gap and r <= p.tray_radius


@wp.func
def floor_landing(p0: wp.vec3, v0: wp.vec3, g: wp.vec3) -> wp.vec3:
    """Where the free flight p0 + v0 t + g t²/2 meets the floor z = 0 (the robot's base plane), m; p0 itself if it is
    not above the floor. Gravity points down (the configs refuse perturbations that could turn it)."""
    if p0[2] <= 0.0:
        return p0
    a = 0.5 * g[2]
    b = v0[2]
    t = (-b - wp.sqrt(b * b - 4.0 * a * p0[2])) / (2.0 * a)
    return p0 + v0 * t + (0.5 * t * t) * g


@wp.func
def toward_thrower(release_point: wp.vec3, launch_point: wp.vec3) -> wp.vec3:
    """The horizontal unit vector from the release point towards the launch point (the thrower)."""
    d = launch_point - release_point
    h = wp.vec3(d[0], d[1], 0.0)
    return h / wp.max(wp.length(h), 1.0e-9)
