"""The 52-value observation (paper Table I; docs/paper_map.md), in the order and scales of ``layout.OBS_PARTS``.

One thread per world; ``compute_observations`` runs last in the step, after the env has reset the
done worlds, so a reset world's observation is the first of its new episode (launch order: ``Env._simulate``).
It is differentiable (``wp.Tape``). When noise is on, ``add_observation_noise`` follows it, then
``advance_noise_counter`` (one thread) moves the noise stream on.

``compute_observations`` in:
    params                     TaskParams (release_point)
    last_action (N, 7) float32 the action applied this step: the policy's "previous action" next step
    arm_q, arm_qd (N, 7) float32
    q_limit (7,) float32       symmetric position limits: joint_pos part = q / q_limit
    tray_pos, tray_quat, tray_vel, ball_pos, ball_vel, target, v_req (N,)   as for update_stages
    hover_point (N,) vec3      the stage machine's H reference (where S ended)
    stage (N,) int32           the stage after this step's update (or C after a reset)
out:
    obs_out (N, 52) float32
target_minus_ball is the point the stage holds the ball at, minus the ball: the hover point in H, the target from
MT on, zero in C and S (the paper zeroes it in H too, which hid H's 5 cm radius from the policy; docs/results.md).
release_minus_ball and vreq_minus_ball_vel are zero before TB.
The tray quaternion is passed as given (no sign canonicalization: it is continuous in time as
integrated). Non-finite values are written as 0 (such a world is terminated and reset anyway).
``add_observation_noise``: world w's draws of step t come from wp.rand_init(step_noise_key(noise_seed, t), w).

``compute_critic_observations`` runs last: the critic's 67 values (``layout.CRITIC_OBS``), the 52 above followed by
the hold's progress, the frontier stage's budget left, the episode's time, the frontier one-hot and the true ball
state in the tray's frame. ``compute_teacher_observations`` beside it: a teacher's 50 values (``layout.TEACHER_OBS``),
the true state and the episode's task copied as they are, which the scripted expert reads.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from nonprehensile.config import ObservationConfig
from nonprehensile.layout import (
    CRITIC_OBS,
    CRITIC_OBS_DIM,
    CRITIC_OBS_SCALE,
    OBS,
    OBS_DIM,
    OBS_SCALE,
    TEACHER_OBS,
)

from .stages import (
    NUM_STAGES,
    STAGE_HOVER,
    STAGE_HOVER_AT_TARGET,
    STAGE_MOVE_TO_TARGET,
    STAGE_THROW_BACK,
)
from .task_math import TaskParams
from .world import JOINTS

O_PREV_ACTION = wp.constant(OBS["prev_action"].start)
O_JOINT_POS = wp.constant(OBS["joint_pos"].start)
O_JOINT_VEL = wp.constant(OBS["joint_vel"].start)
O_BALL_POS = wp.constant(OBS["ball_pos"].start)
O_TRAY_POS = wp.constant(OBS["tray_pos"].start)
O_BALL_VEL = wp.constant(OBS["ball_vel"].start)
O_TRAY_VEL = wp.constant(OBS["tray_vel"].start)
O_TRAY_QUAT = wp.constant(OBS["tray_quat"].start)
O_TARGET = wp.constant(OBS["target_minus_ball"].start)
O_RELEASE = wp.constant(OBS["release_minus_ball"].start)
O_VREQ = wp.constant(OBS["vreq_minus_ball_vel"].start)
O_STAGE = wp.constant(OBS["stage_onehot"].start)
O_NOISE_END = wp.constant(OBS["stage_onehot"].start)
NUM_OBS = wp.constant(OBS_DIM)

S_PREV_ACTION = wp.constant(OBS_SCALE["prev_action"])
S_JOINT_POS = wp.constant(OBS_SCALE["joint_pos"])
S_JOINT_VEL = wp.constant(OBS_SCALE["joint_vel"])
S_BALL_POS = wp.constant(OBS_SCALE["ball_pos"])
S_TRAY_POS = wp.constant(OBS_SCALE["tray_pos"])
S_BALL_VEL = wp.constant(OBS_SCALE["ball_vel"])
S_TRAY_VEL = wp.constant(OBS_SCALE["tray_vel"])
S_TRAY_QUAT = wp.constant(OBS_SCALE["tray_quat"])
S_TARGET = wp.constant(OBS_SCALE["target_minus_ball"])
S_RELEASE = wp.constant(OBS_SCALE["release_minus_ball"])
S_VREQ = wp.constant(OBS_SCALE["vreq_minus_ball_vel"])
S_STAGE = wp.constant(OBS_SCALE["stage_onehot"])

C_HOLD = wp.constant(CRITIC_OBS["hold_progress"].start)
C_STAGE_TIME = wp.constant(CRITIC_OBS["stage_time_left"].start)
C_EPISODE_TIME = wp.constant(CRITIC_OBS["episode_time"].start)
C_FRONTIER = wp.constant(CRITIC_OBS["frontier_onehot"].start)
C_BALL_POS = wp.constant(CRITIC_OBS["ball_in_tray"].start)
C_BALL_VEL = wp.constant(CRITIC_OBS["ball_vel_in_tray"].start)
S_C_BALL_POS = wp.constant(CRITIC_OBS_SCALE["ball_in_tray"])
S_C_BALL_VEL = wp.constant(CRITIC_OBS_SCALE["ball_vel_in_tray"])
NUM_CRITIC_OBS = wp.constant(CRITIC_OBS_DIM)

# Parts whose layout the kernel hard-codes (sizes); a test checks them against layout.OBS_PARTS.
assert OBS["prev_action"].stop - OBS["prev_action"].start == 7
assert OBS["tray_quat"].stop - OBS["tray_quat"].start == 4


@wp.func
def _finite_or_zero(x: float) -> float:
    return wp.where(wp.isfinite(x), x, 0.0)


@wp.func
def _put3(obs: wp.array2d(dtype=wp.float32), worldid: int, start: int, v: wp.vec3, scale: float):
    for i in range(3):
        obs[worldid, start + i] = _finite_or_zero(v[i] * scale)


@wp.kernel
def compute_observations(
    # In:
    params: TaskParams,
    last_action: wp.array2d(dtype=wp.float32),
    arm_q: wp.array2d(dtype=wp.float32),
    arm_qd: wp.array2d(dtype=wp.float32),
    q_limit: wp.array(dtype=wp.float32),
    tray_pos: wp.array(dtype=wp.vec3),
    tray_quat: wp.array(dtype=wp.quat),
    tray_vel: wp.array(dtype=wp.vec3),
    ball_pos: wp.array(dtype=wp.vec3),
    ball_vel: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    v_req: wp.array(dtype=wp.vec3),
    hover_point: wp.array(dtype=wp.vec3),
    stage: wp.array(dtype=wp.int32),
    # Out:
    obs_out: wp.array2d(dtype=wp.float32),
):
    worldid = wp.tid()
    s = stage[worldid]
    pb = ball_pos[worldid]
    vb = ball_vel[worldid]

    for j in range(JOINTS):
        obs_out[worldid, O_PREV_ACTION + j] = _finite_or_zero(last_action[worldid, j] * S_PREV_ACTION)
        obs_out[worldid, O_JOINT_POS + j] = _finite_or_zero(arm_q[worldid, j] / q_limit[j] * S_JOINT_POS)
        obs_out[worldid, O_JOINT_VEL + j] = _finite_or_zero(arm_qd[worldid, j] * S_JOINT_VEL)
    _put3(obs_out, worldid, O_BALL_POS, pb, S_BALL_POS)
    _put3(obs_out, worldid, O_TRAY_POS, tray_pos[worldid], S_TRAY_POS)
    _put3(obs_out, worldid, O_BALL_VEL, vb, S_BALL_VEL)
    _put3(obs_out, worldid, O_TRAY_VEL, tray_vel[worldid], S_TRAY_VEL)
    q = tray_quat[worldid]
    for i in range(4):
        obs_out[worldid, O_TRAY_QUAT + i] = _finite_or_zero(q[i] * S_TRAY_QUAT)

    zero = wp.vec3(0.0)
    goal = wp.where(s >= STAGE_MOVE_TO_TARGET, target[worldid], hover_point[worldid])
    throw_active = s >= STAGE_THROW_BACK
    _put3(obs_out, worldid, O_TARGET, wp.where(s >= STAGE_HOVER, goal - pb, zero), S_TARGET)
    _put3(obs_out, worldid, O_RELEASE, wp.where(throw_active, params.release_point - pb, zero), S_RELEASE)
    _put3(obs_out, worldid, O_VREQ, wp.where(throw_active, v_req[worldid] - vb, zero), S_VREQ)
    for k in range(NUM_STAGES):
        obs_out[worldid, O_STAGE + k] = wp.where(k == s, S_STAGE, 0.0)


@wp.func
def _put3_clipped(out: wp.array2d(dtype=wp.float32), worldid: int, start: int, v: wp.vec3, scale: float, bound: float):
    for i in range(3):
        out[worldid, start + i] = wp.clamp(_finite_or_zero(v[i] * scale), -bound, bound)


@wp.kernel(enable_backward=False)
def compute_critic_observations(
    # In:
    params: TaskParams,
    obs: wp.array2d(dtype=wp.float32),
    tray_pos: wp.array(dtype=wp.vec3),
    tray_quat: wp.array(dtype=wp.quat),
    tray_vel: wp.array(dtype=wp.vec3),
    ball_pos: wp.array(dtype=wp.vec3),
    ball_vel: wp.array(dtype=wp.vec3),
    stage: wp.array(dtype=wp.int32),
    hold_steps: wp.array(dtype=wp.int32),
    frontier: wp.array(dtype=wp.int32),
    frontier_steps: wp.array(dtype=wp.int32),
    episode_step: wp.array(dtype=wp.int32),
    # Out:
    critic_obs_out: wp.array2d(dtype=wp.float32),
):
    """The critic's observation (``layout.CRITIC_OBS``): the policy's 52 values as the policy saw them (noise
    included), then the stage clocks and the true ball state in the tray's frame. Runs after the observation (and its
    noise), on the same state: after a reset, the new episode's."""
    worldid = wp.tid()
    for i in range(NUM_OBS):
        critic_obs_out[worldid, i] = obs[worldid, i]
    s = stage[worldid]
    need = wp.int32(0)
    if s == STAGE_HOVER:
        need = params.hover_steps
    elif s == STAGE_HOVER_AT_TARGET:
        need = params.target_hover_steps
    hold = wp.float32(0.0)
    if need > 0:
        hold = float(hold_steps[worldid]) / float(need)
    critic_obs_out[worldid, C_HOLD] = hold
    f = frontier[worldid]
    budget = params.stage_budget[f]
    left = wp.float32(1.0)
    if budget > 0:
        left = wp.clamp(1.0 - float(frontier_steps[worldid]) / float(budget), 0.0, 1.0)
    critic_obs_out[worldid, C_STAGE_TIME] = left
    critic_obs_out[worldid, C_EPISODE_TIME] = float(episode_step[worldid]) / float(wp.max(params.time_out_steps, 1))
    for k in range(NUM_STAGES):
        critic_obs_out[worldid, C_FRONTIER + k] = wp.where(k == f, 1.0, 0.0)
    q = tray_quat[worldid]
    _put3_clipped(critic_obs_out, worldid, C_BALL_POS, wp.quat_rotate_inv(q, ball_pos[worldid] - tray_pos[worldid]),
                  S_C_BALL_POS, S_C_BALL_POS)  # fmt: skip
    _put3_clipped(critic_obs_out, worldid, C_BALL_VEL, wp.quat_rotate_inv(q, ball_vel[worldid] - tray_vel[worldid]),
                  S_C_BALL_VEL, 10.0 * S_C_BALL_VEL)  # fmt: skip


def noise_std_per_value(cfg: ObservationConfig, q_limit) -> np.ndarray:
    """(52,) float32: the std of the noise on each observation value in policy units, 0 where none is added
    (ObservationConfig's physical stds times the layout's scales; joint positions also divided by the limits)."""
    std = np.zeros(OBS_DIM, dtype=np.float64)
    for name, value in cfg.part_std().items():
        std[OBS[name]] = value * OBS_SCALE[name]
    std[OBS["joint_pos"]] /= np.asarray(q_limit, dtype=np.float64)
    return std.astype(np.float32)


@wp.func
def step_noise_key(seed: int, counter: int) -> int:
    """A fresh seed for every step: hashing the step counter, rather than adding it to the offset, keeps the
    streams of different steps apart (an offset counter·N + w wraps int32 after 2^31 / N steps)."""
    return int(wp.rand_init(seed, counter))


@wp.kernel
def add_observation_noise(
    # In:
    params: TaskParams,
    noise_std: wp.array(dtype=wp.float32),
    stage: wp.array(dtype=wp.int32),
    noise_counter: wp.array(dtype=wp.int32),
    # In/Out (the noise added in place):
    obs: wp.array2d(dtype=wp.float32),
):
    """Gaussian noise (std ``noise_std[i]`` for value i, from ``noise_std_per_value``) on every measured value of
    the parts the stage shows, in place. Its own kernel so that ``compute_observations`` writes each value once
    (differentiable); the noise does not depend on the state, so the in-place add passes gradients through
    unchanged."""
    worldid = wp.tid()
    s = stage[worldid]
    target_active = s >= STAGE_HOVER
    throw_active = s >= STAGE_THROW_BACK
    rng = wp.rand_init(step_noise_key(params.noise_seed, noise_counter[0]), worldid)
    for i in range(O_JOINT_POS, O_NOISE_END):
        active = True
        if i >= O_TARGET and i < O_RELEASE:
            active = target_active
        elif i >= O_RELEASE:
            active = throw_active
        noise = noise_std[i] * wp.randn(rng)
        if active:
            obs[worldid, i] += noise


@wp.kernel(enable_backward=False)
def advance_noise_counter(
    # In/Out:
    counter: wp.array(dtype=wp.int32),
):
    """One thread: move a noise stream (observations or actions) on by one step."""
    counter[0] = counter[0] + 1


T_ARM_Q = wp.constant(TEACHER_OBS["arm_q"].start)
T_ARM_QD = wp.constant(TEACHER_OBS["arm_qd"].start)
T_TRAY_POS = wp.constant(TEACHER_OBS["tray_pos"].start)
T_TRAY_VEL = wp.constant(TEACHER_OBS["tray_vel"].start)
T_BALL_POS = wp.constant(TEACHER_OBS["ball_pos"].start)
T_BALL_VEL = wp.constant(TEACHER_OBS["ball_vel"].start)
T_ACTION = wp.constant(TEACHER_OBS["action"].start)
T_STAGE = wp.constant(TEACHER_OBS["stage"].start)
T_EPISODE_STEP = wp.constant(TEACHER_OBS["episode_step"].start)
T_HOVER_POINT = wp.constant(TEACHER_OBS["hover_point"].start)
T_TARGET = wp.constant(TEACHER_OBS["target"].start)
T_LAUNCH_POINT = wp.constant(TEACHER_OBS["launch_point"].start)
T_LAUNCH_VELOCITY = wp.constant(TEACHER_OBS["launch_velocity"].start)
T_GRAVITY = wp.constant(TEACHER_OBS["gravity"].start)


@wp.func
def _copy3(out: wp.array2d(dtype=wp.float32), worldid: int, start: int, v: wp.vec3):
    for i in range(3):
        out[worldid, start + i] = v[i]


@wp.kernel(enable_backward=False)
def compute_teacher_observations(
    # In:
    arm_q: wp.array2d(dtype=wp.float32),
    arm_qd: wp.array2d(dtype=wp.float32),
    tray_pos: wp.array(dtype=wp.vec3),
    tray_vel: wp.array(dtype=wp.vec3),
    ball_pos: wp.array(dtype=wp.vec3),
    ball_vel: wp.array(dtype=wp.vec3),
    action: wp.array2d(dtype=wp.float32),
    stage: wp.array(dtype=wp.int32),
    episode_step: wp.array(dtype=wp.int32),
    hover_point: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    launch_point: wp.array(dtype=wp.vec3),
    launch_velocity: wp.array(dtype=wp.vec3),
    gravity: wp.array(dtype=wp.vec3),
    # Out:
    teacher_obs_out: wp.array2d(dtype=wp.float32),
):
    """One thread per world: ``layout.TEACHER_OBS``, the true state and the episode's task as they are (a copy:
    every value exactly the buffer's, the ints as floats)."""
    w = wp.tid()
    for j in range(JOINTS):
        teacher_obs_out[w, T_ARM_Q + j] = arm_q[w, j]
        teacher_obs_out[w, T_ARM_QD + j] = arm_qd[w, j]
        teacher_obs_out[w, T_ACTION + j] = action[w, j]
    _copy3(teacher_obs_out, w, T_TRAY_POS, tray_pos[w])
    _copy3(teacher_obs_out, w, T_TRAY_VEL, tray_vel[w])
    _copy3(teacher_obs_out, w, T_BALL_POS, ball_pos[w])
    _copy3(teacher_obs_out, w, T_BALL_VEL, ball_vel[w])
    teacher_obs_out[w, T_STAGE] = float(stage[w])
    teacher_obs_out[w, T_EPISODE_STEP] = float(episode_step[w])
    _copy3(teacher_obs_out, w, T_HOVER_POINT, hover_point[w])
    _copy3(teacher_obs_out, w, T_TARGET, target[w])
    _copy3(teacher_obs_out, w, T_LAUNCH_POINT, launch_point[w])
    _copy3(teacher_obs_out, w, T_LAUNCH_VELOCITY, launch_velocity[w])
    _copy3(teacher_obs_out, w, T_GRAVITY, gravity[w])
