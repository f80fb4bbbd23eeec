"""Rewards (paper IV-D, IV-E, Table V; docs/paper_map.md): every term in one fused kernel, weighted by one
stage × term table.

One thread per world. ``compute_rewards`` runs after ``evaluate_terminations``; ``update_potentials`` and
``update_joint_history`` run at the end of the step, after the env has reset the done worlds (launch order:
``Env._simulate``).

Two kinds of term, both weighted by the table row of a stage:

- **State terms** (``reward_distance`` … ``reward_target_progress``, the first ``NUM_STATE_TERMS``
  rows) are not paid per step. They make a potential Φ(s) = Σ_k w[stage(s), k] · term_k(s), with the row
  of the stage the state is in, and the step pays the potential-based shaping
  ``potential_scale · (γ Φ(s′) − Φ(s))`` (Ng, Harada & Russell 1999), with Φ = 0 after a termination or a
  success and γ the learner's discount. The quality terms (all but the last two) weigh 1 in sum in every row
  and are each at most 1, so their part of Φ is ≤ 1 with equality in a stage's ideal state. The two progress
  terms (``PROGRESS_TERM_NAMES``) measure how far the holds of H and HT have come (0 before the stage, held
  steps / steps needed in it, 1 after it) and weigh the same in every stage, so Φ does not jump at a
  transition; they make every held step pay and a broken hold take its earnings back. Shaping of this form
  sums along any path to γ^T Φ(s_T) − Φ(s_0): it guides every step, yet cannot make staying anywhere worth
  more than moving on.
- **Step terms** (completion bonuses, termination and reversion penalties, joint-limit, sign-change,
  acceleration and jerk costs) are paid in the step they happen, by the row of ``stage_prev``, the stage
  the world was in when the policy chose the action (a completion is paid by the row of the stage it
  completes; a termination penalty grows with the stage the world was in).

Why not the paper's per-step rewards (docs/results.md, "Progress must pay"): paid every step, a reward
r is worth about r / (1 − γ) = 200 r to a world that keeps it until a bootstrapped time-out, so a ball
held still in S…HT outbid every completion bonus and the throw (which ends the episode) never paid.
With the shaping above and the stage budgets (TerminationConfig.stage_budget_steps), every policy's
return is −Φ(s_0) plus its discounted bonuses minus its penalties and costs: progress is what pays.

Raw terms do not depend on the stage, except the progress terms (which stage's hold they count); all other
stage dependence is the table. ``reward_*`` terms have
weights ≥ 0, ``cost_*`` terms are ≥ 0 and have weights ≤ 0 (a test checks). p_rest is where a resting
ball's centre is (the tray's top-face centre plus one ball radius along the normal), v_ee and z_ee the
tray's linear velocity and normal; Z = +z (world up).

``compute_rewards`` in:
    params                     TaskParams (kernels/task_math.py)
    weights (NUM_STAGES, NUM_TERMS) float32   from ``make_reward_weights``
    arm_q, arm_qd (N, 7) float32
    qd_prev, qdd_prev (N, 7) float32   joint velocity and acceleration of the previous control step
                                       (kept by update_joint_history)
    q_limit, qd_limit (7,) float32     symmetric joint limits
    action, prev_action (N, 7) float32 the action applied this step (clipped) and the one before
    tray_pos, tray_quat, tray_vel, ball_pos, ball_vel, target, v_req (N,)   as for update_stages
    stage (N,) int32                   the stage after this step's update (the row of Φ(s′))
    hold_steps (N,) int32              the stage machine's hold count after this step's update
    frontier (N,) int32                the highest stage reached (a stage time-out is that stage's budget run out)
    stage_prev, completed, first_completion, reverted (N,) int32   update_stages' event outputs
    terminated, success, cause (N,) int32   evaluate_terminations' outputs
    phi (N,) float32                   Φ(s) of the state the step started from (update_potentials)
out:
    reward_terms_out (N, NUM_TERMS) float32   raw value of every term (unweighted), for logging
    reward_out (N,) float32                   the shaping plus Σ_k weights[stage_prev, k] · step term_k
    phi_next_out (N,) float32                 Φ(s′) (before the terminal zero), for update_potentials
    qdd_out (N, 7) float32                    this step's joint acceleration (for update_joint_history)
A world with non-finite state gets all raw terms 0 except cost_termination = 1 and Φ(s′) = 0: its reward is
the termination penalty minus the shaping's −Φ(s), so NaN never reaches the learner.

Differentiable: wp.Tape gives gradients of the reward w.r.t. the ball and tray states (the count and
event terms are piecewise constant).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from nonprehensile.config import ConfigError, RewardConfig
from nonprehensile.layout import NUM_STAGES

from .stages import STAGE_HOVER, STAGE_HOVER_AT_TARGET
from .task_math import TaskParams, tray_normal
from .terminations import CAUSE_NON_FINITE, CAUSE_STAGE_TIMEOUT
from .world import JOINTS, NUM_JOINTS

# The stage × term weight table, the only place reward weights are typed (paper Table V, as amended by
# docs/results.md, "Progress must pay"). Rows are the terms in the kernel's order (the columns of reward_terms_out); the
# first NUM_STATE_TERMS rows are state terms (the potential Φ, weights per stage summing to 1), the rest
# step terms. Where this departs from the paper's table, and why (docs/results.md, "Progress must pay"):
# - the paper's per-step awake reward (0.2 … 1.8) and the constant-1 orientation cells of S…HT are gone:
#   constants paid per step are exactly what made stalling pay; a constant inside Φ would only shift it;
# - TB keeps the holding terms that a throw does not fight (ball near the rest spot, moving with the
#   tray) beside the throw terms, so entering TB costs little potential;
# - S has a completion bonus (10): stabilizing no longer pays per step, and the H bonus is 250 steps away;
# - the success bonus is 50 (from 30): the throw is the hardest step and the furthest discounted;
# - a stage time-out (the stage's budget B run out) costs the termination penalty divided by γ^B: from the step a
#   stage is reached, waiting out its budget is then worth exactly what failing at once is, and less from any later
#   step (SPEC section 6, property 4; with the plain penalty, holding the ball in TB until the budget, −20.1, beat
#   throwing and failing, −29.2, while no throw could succeed: the TB time-outs of the CPU runs);
# - the termination penalty is 10 in every stage, not the spec's 10·(1 + 0.5·stage): with it, a learner that
#   cannot yet do the next stage lost by completing this one (S, H, MT: the bonus is smaller than the next
#   stage's extra penalty, 10 − 20, 15 − 25, 25 − 30), so waiting out the budget paid more than progress
#   (docs/results.md). Failing a throw costs no more than running out TB's budget.
# - the progress terms: without them a ball held still earned nothing until H's 250th held step, and no CPU run
#   learned H (docs/results.md, "Each stage alone on the CPU"); TB's throw position and velocity look at the
#   release point (release_sharpness);
# - the smoothness costs are a tenth of the first ones (which were already below the spec's 1 per joint for the
#   sign change): with no reward paid per step, a cost paid every step is worth up to 200× itself, and a
#   policy that ends the episode escapes it. Under the initial policy (std 0.5, training noise, 64 worlds,
#   150 steps) the first weights cost 0.28 per step (sign change 0.15, jerk 0.11, acceleration 0.03),
#   about 56 over the discount horizon, more than any termination penalty: dropping the ball would have
#   paid. These cost 0.028 per step, about 6 over the horizon, below the smallest penalty (10).
#   term name                      C      S      H      MT     HT     TB
REWARD_TABLE: tuple[tuple[str, tuple[float, float, float, float, float, float]], ...] = (
    # state terms: Φ(s) = Σ w[stage(s)] · term(s); each stage column sums to 1
    ("reward_distance",           (1/3,   0.25,  0.25,  0.15,  0.15,  0.15)),  # 1/(1+|p_rest-p_b|²)
    ("reward_orientation",        (1/3,   0.0,   0.0,   0.0,   0.0,   0.0)),   # -(z_ee · v̂_b)
    ("reward_relvel",             (1/3,   0.25,  0.25,  0.15,  0.15,  0.15)),  # e^-|p_rest-p_b|² / (1+|v_ee-v_b|²)
    ("reward_stability",          (0.0,   0.25,  0.25,  0.15,  0.15,  0.0)),   # 1/(1+|v_b|)
    ("reward_gravity",            (0.0,   0.25,  0.25,  0.15,  0.15,  0.0)),   # z_ee · Z
    ("reward_target",             (0.0,   0.0,   0.0,   0.4,   0.4,   0.0)),   # 1/(1+k|p_target-p_b|²)
    ("reward_throw_velocity",     (0.0,   0.0,   0.0,   0.0,   0.0,   0.3)),   # e^-k|p_rest-p_rel|²/(1+|v_ee-v_req|²)
    ("reward_throw_position",     (0.0,   0.0,   0.0,   0.0,   0.0,   0.2)),   # 1/(1+k|p_rest-p_release|²)
    ("reward_throw_orientation",  (0.0,   0.0,   0.0,   0.0,   0.0,   0.2)),   # cos∠(v_req, v_b)
    # progress terms (part of Φ, the same weight in every stage, outside the sum to 1): how far the holds of
    # H and HT have come, 0 before the stage, held steps / steps needed in it, 1 after it
    ("reward_hover_progress",     (1.0,   1.0,   1.0,   1.0,   1.0,   1.0)),   # H's hold
    ("reward_target_progress",    (0.5,   0.5,   0.5,   0.5,   0.5,   0.5)),   # HT's hold
    # step terms, paid by the row of the stage the step started in
    ("reward_completion",         (5.0,  10.0,  15.0,  25.0,  35.0,  50.0)),  # 1 when the row's stage is completed
    ("cost_termination",        (-10.0, -10.0, -10.0, -10.0, -10.0, -10.0)),  # 1 on a termination; γ^-B: time-out
    ("cost_reversion",           (-0.4,  -0.4,  -0.4,  -0.4,  -0.4,  -0.4)),  # 1 on a drop back that goes on
    ("cost_joint_pos_limit",     (-1.0,  -1.0,  -1.0,  -1.0,  -1.0,  -1.0)),  # joints at ≥ 97% of position limit
    ("cost_joint_vel_limit",     (-1.0,  -1.0,  -1.0,  -1.0,  -1.0,  -1.0)),  # joints at ≥ 97% of velocity limit
    ("cost_action_sign_change",  (-5e-3, -5e-3, -5e-3, -5e-3, -5e-3, -5e-3)),  # joints whose softshrink(a) flips
    ("cost_joint_acc",           (-1e-4, -1e-4, -1e-4, -1e-4, -1e-4, -1e-4)),  # |qdd|, rad/s²
    ("cost_joint_jerk",          (-1e-6, -1e-6, -1e-6, -1e-6, -1e-6, -1e-6)),  # |qddd|, rad/s³
)  # fmt: skip

TERM_NAMES: tuple[str, ...] = tuple(name for name, _ in REWARD_TABLE)
NUM_TERMS = len(TERM_NAMES)
STATE_TERM_NAMES: tuple[str, ...] = TERM_NAMES[: TERM_NAMES.index("reward_completion")]
"""The terms that make the potential Φ (the first rows of the table)."""
PROGRESS_TERM_NAMES: tuple[str, ...] = ("reward_hover_progress", "reward_target_progress")
"""The state terms that measure progress through the task rather than the quality of a state: their weight is
the same in every stage (Φ does not jump at a transition) and outside the rows' sum to 1."""
NUM_STATE_TERMS = wp.constant(len(STATE_TERM_NAMES))

T_DISTANCE = wp.constant(TERM_NAMES.index("reward_distance"))
T_ORIENTATION = wp.constant(TERM_NAMES.index("reward_orientation"))
T_RELVEL = wp.constant(TERM_NAMES.index("reward_relvel"))
T_STABILITY = wp.constant(TERM_NAMES.index("reward_stability"))
T_GRAVITY = wp.constant(TERM_NAMES.index("reward_gravity"))
T_TARGET = wp.constant(TERM_NAMES.index("reward_target"))
T_THROW_VELOCITY = wp.constant(TERM_NAMES.index("reward_throw_velocity"))
T_THROW_POSITION = wp.constant(TERM_NAMES.index("reward_throw_position"))
T_THROW_ORIENTATION = wp.constant(TERM_NAMES.index("reward_throw_orientation"))
T_HOVER_PROGRESS = wp.constant(TERM_NAMES.index("reward_hover_progress"))
T_TARGET_PROGRESS = wp.constant(TERM_NAMES.index("reward_target_progress"))
T_COMPLETION = wp.constant(TERM_NAMES.index("reward_completion"))
T_TERMINATION = wp.constant(TERM_NAMES.index("cost_termination"))
T_REVERSION = wp.constant(TERM_NAMES.index("cost_reversion"))
T_JOINT_POS_LIMIT = wp.constant(TERM_NAMES.index("cost_joint_pos_limit"))
T_JOINT_VEL_LIMIT = wp.constant(TERM_NAMES.index("cost_joint_vel_limit"))
T_ACTION_SIGN_CHANGE = wp.constant(TERM_NAMES.index("cost_action_sign_change"))
T_JOINT_ACC = wp.constant(TERM_NAMES.index("cost_joint_acc"))
T_JOINT_JERK = wp.constant(TERM_NAMES.index("cost_joint_jerk"))
assert STATE_TERM_NAMES[-len(PROGRESS_TERM_NAMES) :] == PROGRESS_TERM_NAMES  # state terms first, progress last

state_terms_vec = wp.types.vector(length=len(STATE_TERM_NAMES), dtype=wp.float32)


def reward_weight_table(cfg: RewardConfig | None = None) -> np.ndarray:
    """The (NUM_STAGES, NUM_TERMS) float32 weights: REWARD_TABLE with cfg.weight_overrides applied. The state
    weights of every stage other than the progress terms' must sum to 1 (their part of Φ is ≤ 1, with 1 in
    each stage's ideal state); a progress term must weigh the same in every stage."""
    rows = dict(REWARD_TABLE)
    for name, weights in (cfg or RewardConfig()).weight_overrides:
        if name not in rows:
            raise ConfigError(f"env.reward.weight_overrides: unknown term {name!r}; known: {', '.join(TERM_NAMES)}")
        if len(weights) != NUM_STAGES:
            raise ConfigError(f"env.reward.weight_overrides[{name!r}]: need {NUM_STAGES} weights, got {len(weights)}")
        rows[name] = tuple(weights)
    table = np.asarray([rows[name] for name in TERM_NAMES], dtype=np.float64).T
    n_quality = len(STATE_TERM_NAMES) - len(PROGRESS_TERM_NAMES)
    sums = table[:, :n_quality].sum(axis=1)
    if not np.allclose(sums, 1.0, atol=1e-6):
        raise ConfigError(
            f"env.reward.weight_overrides: the state-term weights of each stage must sum to 1, got {np.round(sums, 4)}"
        )
    for name in PROGRESS_TERM_NAMES:
        column = table[:, TERM_NAMES.index(name)]
        if not np.all(column == column[0]) or column[0] < 0.0:
            raise ConfigError(
                f"env.reward.weight_overrides[{name!r}]: a progress term needs one weight >= 0 in every "
                f"stage (else Φ jumps at a transition), got {column.tolist()}"
            )
    return table.astype(np.float32)


def make_reward_weights(cfg: RewardConfig | None = None, device=None) -> wp.array:
    """The weight table as the wp.array2d ``compute_rewards`` takes."""
    return wp.array(reward_weight_table(cfg), dtype=wp.float32, device=device)


@wp.func
def _state_terms(
    params: TaskParams,
    tray_pos: wp.vec3,
    tray_quat: wp.quat,
    v_ee: wp.vec3,
    p_b: wp.vec3,
    v_b: wp.vec3,
    target: wp.vec3,
    vr: wp.vec3,
    stage: int,
    hold: int,
) -> state_terms_vec:
    """The raw state terms of one world, in the table's order (``stage``, ``hold``: the stage machine's)."""
    z_ee = tray_normal(tray_quat)
    p_rest = tray_pos + params.ball_radius * z_ee
    d2 = wp.length_sq(p_rest - p_b)
    d2_release = wp.length_sq(p_rest - params.release_point)
    out = state_terms_vec()
    out[T_DISTANCE] = 1.0 / (1.0 + d2)
    out[T_ORIENTATION] = -wp.dot(z_ee, wp.normalize(v_b))
    out[T_RELVEL] = wp.exp(-d2) / (1.0 + wp.length_sq(v_ee - v_b))
    out[T_STABILITY] = 1.0 / (1.0 + wp.length(v_b))
    out[T_GRAVITY] = z_ee[2]
    out[T_TARGET] = 1.0 / (1.0 + params.target_sharpness * wp.length_sq(target - p_b))
    # The throw speed pays near the release point only: paid anywhere, it made the tray fling the ball off
    # where TB began (docs/results.md).
    out[T_THROW_VELOCITY] = wp.exp(-params.release_sharpness * d2_release) / (1.0 + wp.length_sq(v_ee - vr))
    out[T_THROW_POSITION] = 1.0 / (1.0 + params.release_sharpness * d2_release)
    out[T_THROW_ORIENTATION] = wp.dot(wp.normalize(vr), wp.normalize(v_b))
    out[T_HOVER_PROGRESS] = _hold_progress(stage, STAGE_HOVER, hold, params.hover_steps)
    out[T_TARGET_PROGRESS] = _hold_progress(stage, STAGE_HOVER_AT_TARGET, hold, params.target_hover_steps)
    return out


@wp.func
def _hold_progress(stage: int, hold_stage: int, hold: int, needed: int) -> float:
    """0 before ``hold_stage``, the share of its hold done while in it, 1 after it. Paid through Φ, every held
    step pays c·w/needed and a broken hold takes back what it had earned: holding still is worth something
    at every step, not only 250 steps later, and stalling still pays nothing."""
    if stage < hold_stage:
        return 0.0
    if stage > hold_stage:
        return 1.0
    return wp.min(float(hold) / float(needed), 1.0)


@wp.func
def _potential(weights: wp.array2d(dtype=wp.float32), s: int, terms: state_terms_vec) -> float:
    phi = 0.0
    for k in range(NUM_STATE_TERMS):
        phi += weights[s, k] * terms[k]
    return phi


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
def _termination(params: TaskParams, terminated: int, cause: int, frontier: int) -> float:
    """The raw termination term: 1, or γ^-B for a stage time-out (B: the budget of the stage that ran out), so that
    from the step the stage is reached the time-out's discounted cost equals an immediate failure's."""
    if terminated == 0:
        return 0.0
    if cause == CAUSE_STAGE_TIMEOUT:
        return wp.pow(params.shaping_gamma, -float(params.stage_budget[frontier]))
    return 1.0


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
    arm_q: wp.array2d(dtype=wp.float32),
    arm_qd: wp.array2d(dtype=wp.float32),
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
    stage: wp.array(dtype=wp.int32),
    hold_steps: wp.array(dtype=wp.int32),
    frontier: wp.array(dtype=wp.int32),
    stage_prev: wp.array(dtype=wp.int32),
    completed: wp.array(dtype=wp.int32),
    first_completion: wp.array(dtype=wp.int32),
    reverted: wp.array(dtype=wp.int32),
    terminated: wp.array(dtype=wp.int32),
    success: wp.array(dtype=wp.int32),
    cause: wp.array(dtype=wp.int32),
    phi: wp.array(dtype=wp.float32),
    # Out:
    reward_terms_out: wp.array2d(dtype=wp.float32),
    reward_out: wp.array(dtype=wp.float32),
    phi_next_out: wp.array(dtype=wp.float32),
    qdd_out: wp.array2d(dtype=wp.float32),
):
    worldid = wp.tid()
    s = stage_prev[worldid]
    bad = cause[worldid] == CAUSE_NON_FINITE
    dt = params.control_dt

    # Joint terms: limit counts, sign flips, finite-difference acceleration and jerk.
    n_q = wp.float32(0.0)
    n_qd = wp.float32(0.0)
    n_flip = wp.float32(0.0)
    acc2 = wp.float32(0.0)
    jerk2 = wp.float32(0.0)
    for j in range(JOINTS):
        q = arm_q[worldid, j]
        qd = arm_qd[worldid, j]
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

    terms = reward_terms_out
    # The potential of the state the step ends in, with the row of the stage it ends in.
    state = _state_terms(params, tray_pos[worldid], tray_quat[worldid], tray_vel[worldid], ball_pos[worldid],
                         ball_vel[worldid], target[worldid], v_req[worldid], stage[worldid],
                         hold_steps[worldid])  # fmt: skip
    for k in range(NUM_STATE_TERMS):
        terms[worldid, k] = wp.where(bad, 0.0, state[k])
    phi_next = wp.where(bad, 0.0, _potential(weights, stage[worldid], state))
    phi_next_out[worldid] = phi_next
    ends = terminated[worldid] != 0 or success[worldid] != 0
    r = params.potential_scale * (params.shaping_gamma * wp.where(ends, 0.0, phi_next) - phi[worldid])

    done_completion = completed[worldid] >= 0 and (first_completion[worldid] != 0 or params.bonus_once == 0)
    r += _emit(terms, weights, worldid, s, T_COMPLETION, wp.where(done_completion, 1.0, 0.0), bad)
    r += _emit(terms, weights, worldid, s, T_TERMINATION, _termination(params, terminated[worldid], cause[worldid],
                                                                      frontier[worldid]), False)  # fmt: skip
    # a drop back that ends the episode is paid by the termination alone: the reversion cost is there against cycles
    reverts = reverted[worldid] != 0 and terminated[worldid] == 0
    r += _emit(terms, weights, worldid, s, T_REVERSION, wp.where(reverts, 1.0, 0.0), bad)
    r += _emit(terms, weights, worldid, s, T_JOINT_POS_LIMIT, n_q, bad)
    r += _emit(terms, weights, worldid, s, T_JOINT_VEL_LIMIT, n_qd, bad)
    r += _emit(terms, weights, worldid, s, T_ACTION_SIGN_CHANGE, n_flip, bad)
    r += _emit(terms, weights, worldid, s, T_JOINT_ACC, _sqrt_safe(acc2), bad)
    r += _emit(terms, weights, worldid, s, T_JOINT_JERK, _sqrt_safe(jerk2), bad)
    reward_out[worldid] = r


@wp.kernel(enable_backward=False)
def update_potentials(
    # In:
    params: TaskParams,
    weights: wp.array2d(dtype=wp.float32),
    reset: wp.array(dtype=wp.int32),
    phi_next: wp.array(dtype=wp.float32),
    tray_pos: wp.array(dtype=wp.vec3),
    tray_quat: wp.array(dtype=wp.quat),
    tray_vel: wp.array(dtype=wp.vec3),
    ball_pos: wp.array(dtype=wp.vec3),
    ball_vel: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    v_req: wp.array(dtype=wp.vec3),
    stage: wp.array(dtype=wp.int32),
    hold_steps: wp.array(dtype=wp.int32),
    # Out:
    phi_out: wp.array(dtype=wp.float32),
):
    """Φ of the state the next step starts from: ``compute_rewards``' Φ(s′), or for a world that was reset
    (``reset`` = terminations' done_out) the potential of its new episode's first state. Launch after the
    reset, before the next step."""
    worldid = wp.tid()
    if reset[worldid] == 0:
        phi_out[worldid] = phi_next[worldid]
        return
    state = _state_terms(params, tray_pos[worldid], tray_quat[worldid], tray_vel[worldid], ball_pos[worldid],
                         ball_vel[worldid], target[worldid], v_req[worldid], stage[worldid],
                         hold_steps[worldid])  # fmt: skip
    phi_out[worldid] = _potential(weights, stage[worldid], state)


@wp.kernel(enable_backward=False)
def update_joint_history(
    # In:
    arm_qd: wp.array2d(dtype=wp.float32),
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
    qd_prev_out[worldid, j] = arm_qd[worldid, j]
    if reset[worldid] != 0:
        qdd_prev_out[worldid, j] = 0.0
    else:
        qdd_prev_out[worldid, j] = qdd[worldid, j]


# --- per-world buffers (the launchers: kernels/task.py) ---------------------------------------------------------------


@dataclass
class RewardBuffers:
    """The reward's per-world buffers: this step's terms and reward (outputs), the potentials Φ(s) and Φ(s′),
    and the joint history the acceleration and jerk costs difference against."""

    reward_terms: wp.array
    """(N, NUM_TERMS) float32, raw value of every term this step (names in TERM_NAMES)."""
    reward: wp.array
    """(N,) float32, this step's reward."""
    phi: wp.array
    """(N,) float32, Φ(s) of the state the step starts from."""
    phi_next: wp.array
    """(N,) float32, Φ(s′) (before the terminal zero)."""
    qd_prev: wp.array
    """(N, 7) float32, the previous step's joint velocity."""
    qdd_prev: wp.array
    """(N, 7) float32, the previous step's joint acceleration."""
    qdd: wp.array
    """(N, 7) float32, this step's joint acceleration."""

    @classmethod
    def allocate(cls, num_worlds: int, device=None) -> RewardBuffers:
        def f32(*shape):
            return wp.zeros(shape, dtype=wp.float32, device=device)

        n, j = num_worlds, NUM_JOINTS
        return cls(reward_terms=f32(n, NUM_TERMS), reward=f32(n), phi=f32(n), phi_next=f32(n), qd_prev=f32(n, j),
                   qdd_prev=f32(n, j), qdd=f32(n, j))  # fmt: skip
