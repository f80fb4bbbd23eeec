"""Rewards (SPEC section 6): every term in one fused kernel, weighted by one stage × term table.

One thread per world. ``compute_rewards`` runs after ``evaluate_terminations``; ``update_joint_history``
runs at the end of the step, after the env has reset the done worlds (launch order in
kernels/stages.py). The reward of a step uses the table row of ``stage_prev``, the stage the world was
in when the policy chose the action (so a completion is paid by the row of the stage it completes, and
a termination penalty grows with the stage the world was in).

Raw terms do not depend on the stage; all stage dependence is the table. ``reward_*`` terms have
weights ≥ 0, ``cost_*`` terms are ≥ 0 and have weights ≤ 0 (a test checks). p_ee, v_ee, z_ee are the
tray's top-face centre, linear velocity and normal; Z = +z (world up).

``compute_rewards`` in:
    params                     TaskParams (kernels/task_math.py)
    weights (NUM_STAGES, NUM_TERMS) float32   from ``make_reward_weights``
    joint_q, joint_qd (N, 7) float32
    qd_prev, qdd_prev (N, 7) float32   joint velocity and acceleration of the previous control step
                                       (kept by update_joint_history)
    q_limit, qd_limit (7,) float32     symmetric joint limits
    action, prev_action (N, 7) float32 the action applied this step (clipped) and the one before
    tray_pos, tray_quat, tray_vel, ball_pos, ball_vel, target, v_req (N,)   as for update_stages
    stage_prev, completed, first_completion, reverted (N,) int32   update_stages' event outputs
    terminated, cause (N,) int32       evaluate_terminations' outputs
out:
    reward_terms_out (N, NUM_TERMS) float32   raw value of every term (unweighted), for logging
    reward_out (N,) float32                   Σ_k weights[stage_prev, k] · term_k
    qdd_out (N, 7) float32                    this step's joint acceleration (for update_joint_history)
A world with non-finite state gets all raw terms 0 except cost_termination = 1: its reward is just the
termination penalty, so NaN never reaches the learner.

Differentiable: wp.Tape gives gradients of the reward w.r.t. the ball and tray states (the count and
event terms are piecewise constant).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from nonprehensile.config import ConfigError, RewardConfig
from nonprehensile.layout import NUM_STAGES

from .task_math import TaskParams, tray_normal
from .terminations import CAUSE_NON_FINITE

# The stage × term weight table, the only place reward weights are typed (SPEC section 6).
# Rows are the terms in the kernel's order (the columns of reward_terms_out).
# Tuned where the spec leaves weights open: the sign-change penalty at the spec's 1 per joint measured
# −3.2 per step under the initial policy (std 1, 16 worlds, 150 steps) against about +0.5 of task reward,
# so it would drown every other term; 0.05 per joint keeps it a nudge (−0.16 per step at the start).
#   term name                      C      S      H      MT     HT     TB
REWARD_TABLE: tuple[tuple[str, tuple[float, float, float, float, float, float]], ...] = (
    ("reward_distance",           (1.0,   1.0,   1.0,   1.0,   1.0,   0.0)),  # 1/(1+|p_ee-p_b|²)
    ("reward_orientation",        (1.0,   0.0,   0.0,   0.0,   0.0,   0.0)),  # -(z_ee · v̂_b)
    ("reward_orientation_held",   (0.0,   1.0,   1.0,   1.0,   1.0,   0.0)),  # constant 1: the "c" cells
    ("reward_relvel",             (1.0,   1.0,   1.0,   1.0,   1.0,   0.0)),  # e^-|p_ee-p_b|² / (1+|v_ee-v_b|²)
    ("reward_stability",          (0.0,   1.0,   1.0,   1.0,   1.0,   0.0)),  # 1/(1+|v_b|)
    ("reward_gravity",            (0.0,   1.0,   1.0,   1.0,   1.0,   0.0)),  # z_ee · Z
    ("reward_target",             (0.0,   0.0,   0.0,   1.0,   1.0,   0.0)),  # 1/(1+k|p_target-p_b|²)
    ("reward_throw_velocity",     (0.0,   0.0,   0.0,   0.0,   0.0,   1.0)),  # 1/(1+|v_ee-v_req|²)
    ("reward_throw_position",     (0.0,   0.0,   0.0,   0.0,   0.0,   1.0)),  # 1/(1+|p_ee-p_release|²)
    ("reward_throw_orientation",  (0.0,   0.0,   0.0,   0.0,   0.0,   1.0)),  # cos∠(v_req, v_b)
    ("reward_awake",              (0.2,   0.4,   0.8,   1.2,   1.6,   1.8)),  # constant 1
    ("reward_completion",         (5.0,   0.0,  15.0,  25.0,  35.0,  30.0)),  # 1 when the row's stage is completed
    ("cost_termination",        (-10.0, -15.0, -20.0, -25.0, -30.0, -35.0)),  # 1 on termination; 10·(1+0.5·stage)
    ("cost_reversion",           (-0.4,  -0.4,  -0.4,  -0.4,  -0.4,  -0.4)),  # 1 on a drop back one stage
    ("cost_joint_pos_limit",     (-1.0,  -1.0,  -1.0,  -1.0,  -1.0,  -1.0)),  # joints at ≥ 97% of position limit
    ("cost_joint_vel_limit",     (-1.0,  -1.0,  -1.0,  -1.0,  -1.0,  -1.0)),  # joints at ≥ 97% of velocity limit
    ("cost_action_sign_change",  (-0.05, -0.05, -0.05, -0.05, -0.05, -0.05)),  # joints whose softshrink(a) flips
    ("cost_joint_acc",           (-1e-3, -1e-3, -1e-3, -1e-3, -1e-3, -1e-3)),  # |qdd|, rad/s²
    ("cost_joint_jerk",          (-1e-5, -1e-5, -1e-5, -1e-5, -1e-5, -1e-5)),  # |qddd|, rad/s³
)  # fmt: skip

TERM_NAMES: tuple[str, ...] = tuple(name for name, _ in REWARD_TABLE)
NUM_TERMS = len(TERM_NAMES)

T_DISTANCE = wp.constant(TERM_NAMES.index("reward_distance"))
T_ORIENTATION = wp.constant(TERM_NAMES.index("reward_orientation"))
T_ORIENTATION_HELD = wp.constant(TERM_NAMES.index("reward_orientation_held"))
T_RELVEL = wp.constant(TERM_NAMES.index("reward_relvel"))
T_STABILITY = wp.constant(TERM_NAMES.index("reward_stability"))
T_GRAVITY = wp.constant(TERM_NAMES.index("reward_gravity"))
T_TARGET = wp.constant(TERM_NAMES.index("reward_target"))
T_THROW_VELOCITY = wp.constant(TERM_NAMES.index("reward_throw_velocity"))
T_THROW_POSITION = wp.constant(TERM_NAMES.index("reward_throw_position"))
T_THROW_ORIENTATION = wp.constant(TERM_NAMES.index("reward_throw_orientation"))
T_AWAKE = wp.constant(TERM_NAMES.index("reward_awake"))
T_COMPLETION = wp.constant(TERM_NAMES.index("reward_completion"))
T_TERMINATION = wp.constant(TERM_NAMES.index("cost_termination"))
T_REVERSION = wp.constant(TERM_NAMES.index("cost_reversion"))
T_JOINT_POS_LIMIT = wp.constant(TERM_NAMES.index("cost_joint_pos_limit"))
T_JOINT_VEL_LIMIT = wp.constant(TERM_NAMES.index("cost_joint_vel_limit"))
T_ACTION_SIGN_CHANGE = wp.constant(TERM_NAMES.index("cost_action_sign_change"))
T_JOINT_ACC = wp.constant(TERM_NAMES.index("cost_joint_acc"))
T_JOINT_JERK = wp.constant(TERM_NAMES.index("cost_joint_jerk"))

JOINTS = wp.constant(7)


def reward_weight_table(cfg: RewardConfig | None = None) -> np.ndarray:
    """The (NUM_STAGES, NUM_TERMS) float32 weights: REWARD_TABLE with cfg.weight_overrides applied."""
    rows = dict(REWARD_TABLE)
    for name, weights in (cfg or RewardConfig()).weight_overrides:
        if name not in rows:
            raise ConfigError(f"rewards.weight_overrides: unknown term {name!r}; known: {', '.join(TERM_NAMES)}")
        if len(weights) != NUM_STAGES:
            raise ConfigError(f"rewards.weight_overrides[{name!r}]: need {NUM_STAGES} weights, got {len(weights)}")
        rows[name] = tuple(weights)
    return np.asarray([rows[name] for name in TERM_NAMES], dtype=np.float32).T.copy()


def make_reward_weights(cfg: RewardConfig | None = None, device=None) -> wp.array:
    """The weight table as the wp.array2d ``compute_rewards`` takes."""
    return wp.array(reward_weight_table(cfg), dtype=wp.float32, device=device)


@wp.func
def _emit(
    terms_out: wp.array2d(dtype=wp.float32),
    weights: wp.array2d(dtype=wp.float32),
    worldid: int,
    s: int,
    k: int,
    value: float,
    bad: bool,
) -> float:
    """Write raw term k (0 for a non-finite world) and return its weighted value for the stage row s."""
    v = wp.where(bad, 0.0, value)
    terms_out[worldid, k] = v
    return weights[s, k] * v


@wp.func
def _softshrink(x: float, lam: float) -> float:
    return wp.sign(x) * wp.max(wp.abs(x) - lam, 0.0)


@wp.func
def _sqrt_safe(x: float) -> float:
    # The adjoint of sqrt is infinite at 0 (a joint at rest); the branch keeps gradients finite.
    if x > 0.0:
        return wp.sqrt(x)
    return 0.0


@wp.kernel
def compute_rewards(
    # In:
    params: TaskParams,
    weights: wp.array2d(dtype=wp.float32),
    joint_q: wp.array2d(dtype=wp.float32),
    joint_qd: wp.array2d(dtype=wp.float32),
    qd_prev: wp.array2d(dtype=wp.float32),
    qdd_prev: wp.array2d(dtype=wp.float32),
    q_limit: wp.array(dtype=wp.float32),
    qd_limit: wp.array(dtype=wp.float32),
    action: wp.array2d(dtype=wp.float32),
    prev_action: wp.array2d(dtype=wp.float32),
    tray_pos: wp.array(dtype=wp.vec3),
    tray_quat: wp.array(dtype=wp.quat),
    tray_vel: wp.array(dtype=wp.vec3),
    ball_pos: wp.array(dtype=wp.vec3),
    ball_vel: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    v_req: wp.array(dtype=wp.vec3),
    stage_prev: wp.array(dtype=wp.int32),
    completed: wp.array(dtype=wp.int32),
    first_completion: wp.array(dtype=wp.int32),
    reverted: wp.array(dtype=wp.int32),
    terminated: wp.array(dtype=wp.int32),
    cause: wp.array(dtype=wp.int32),
    # Out:
    reward_terms_out: wp.array2d(dtype=wp.float32),
    reward_out: wp.array(dtype=wp.float32),
    qdd_out: wp.array2d(dtype=wp.float32),
):
    worldid = wp.tid()
    s = stage_prev[worldid]
    bad = cause[worldid] == CAUSE_NON_FINITE

    p_ee = tray_pos[worldid]
    v_ee = tray_vel[worldid]
    z_ee = tray_normal(tray_quat[worldid])
    p_b = ball_pos[worldid]
    v_b = ball_vel[worldid]
    vr = v_req[worldid]

    d2 = wp.length_sq(p_ee - p_b)
    dv2 = wp.length_sq(v_ee - v_b)
    dt = params.control_dt

    # Joint terms: limit counts, sign flips, finite-difference acceleration and jerk.
    n_q = wp.float32(0.0)
    n_qd = wp.float32(0.0)
    n_flip = wp.float32(0.0)
    acc2 = wp.float32(0.0)
    jerk2 = wp.float32(0.0)
    for j in range(JOINTS):
        q = joint_q[worldid, j]
        qd = joint_qd[worldid, j]
        n_q += wp.where(wp.abs(q) >= params.penalty_joint_pos_fraction * q_limit[j], 1.0, 0.0)
        n_qd += wp.where(wp.abs(qd) >= params.penalty_joint_vel_fraction * qd_limit[j], 1.0, 0.0)
        a_now = _softshrink(action[worldid, j], params.softshrink)
        a_before = _softshrink(prev_action[worldid, j], params.softshrink)
        n_flip += wp.where(a_now * a_before < 0.0, 1.0, 0.0)
        qdd = (qd - qd_prev[worldid, j]) / dt
        qddd = (qdd - qdd_prev[worldid, j]) / dt
        acc2 += qdd * qdd
        jerk2 += qddd * qddd
        qdd_out[worldid, j] = wp.where(bad, 0.0, qdd)

    done_completion = completed[worldid] >= 0 and (first_completion[worldid] != 0 or params.bonus_once == 0)

    terms = reward_terms_out
    r = wp.float32(0.0)
    r += _emit(terms, weights, worldid, s, T_DISTANCE, 1.0 / (1.0 + d2), bad)
    r += _emit(terms, weights, worldid, s, T_ORIENTATION, -wp.dot(z_ee, wp.normalize(v_b)), bad)
    r += _emit(terms, weights, worldid, s, T_ORIENTATION_HELD, 1.0, bad)
    r += _emit(terms, weights, worldid, s, T_RELVEL, wp.exp(-d2) / (1.0 + dv2), bad)
    r += _emit(terms, weights, worldid, s, T_STABILITY, 1.0 / (1.0 + wp.length(v_b)), bad)
    r += _emit(terms, weights, worldid, s, T_GRAVITY, z_ee[2], bad)
    dt2 = wp.length_sq(target[worldid] - p_b)
    r += _emit(terms, weights, worldid, s, T_TARGET, 1.0 / (1.0 + params.target_sharpness * dt2), bad)
    r += _emit(terms, weights, worldid, s, T_THROW_VELOCITY, 1.0 / (1.0 + wp.length_sq(v_ee - vr)), bad)
    dr2 = wp.length_sq(p_ee - params.release_point)
    r += _emit(terms, weights, worldid, s, T_THROW_POSITION, 1.0 / (1.0 + dr2), bad)
    cos_throw = wp.dot(wp.normalize(vr), wp.normalize(v_b))
    r += _emit(terms, weights, worldid, s, T_THROW_ORIENTATION, cos_throw, bad)
    r += _emit(terms, weights, worldid, s, T_AWAKE, 1.0, bad)
    r += _emit(terms, weights, worldid, s, T_COMPLETION, wp.where(done_completion, 1.0, 0.0), bad)
    r += _emit(terms, weights, worldid, s, T_TERMINATION, wp.where(terminated[worldid] != 0, 1.0, 0.0), False)
    r += _emit(terms, weights, worldid, s, T_REVERSION, wp.where(reverted[worldid] != 0, 1.0, 0.0), bad)
    r += _emit(terms, weights, worldid, s, T_JOINT_POS_LIMIT, n_q, bad)
    r += _emit(terms, weights, worldid, s, T_JOINT_VEL_LIMIT, n_qd, bad)
    r += _emit(terms, weights, worldid, s, T_ACTION_SIGN_CHANGE, n_flip, bad)
    r += _emit(terms, weights, worldid, s, T_JOINT_ACC, _sqrt_safe(acc2), bad)
    r += _emit(terms, weights, worldid, s, T_JOINT_JERK, _sqrt_safe(jerk2), bad)
    reward_out[worldid] = r


@wp.kernel(enable_backward=False)
def update_joint_history(
    # In:
    joint_qd: wp.array2d(dtype=wp.float32),
    qdd: wp.array2d(dtype=wp.float32),
    reset: wp.array(dtype=wp.int32),
    # Out:
    qd_prev_out: wp.array2d(dtype=wp.float32),
    qdd_prev_out: wp.array2d(dtype=wp.float32),
):
    """Keep this step's joint velocity and acceleration for the next step's finite differences. Launch
    after the env has reset the done worlds (``reset`` = terminations' done_out), with one thread per
    (world, joint): a reset world starts from its new joint velocity with zero acceleration, so the first
    step of an episode has no spurious acceleration or jerk."""
    worldid, j = wp.tid()
    qd_prev_out[worldid, j] = joint_qd[worldid, j]
    if reset[worldid] != 0:
        qdd_prev_out[worldid, j] = 0.0
    else:
        qdd_prev_out[worldid, j] = qdd[worldid, j]
