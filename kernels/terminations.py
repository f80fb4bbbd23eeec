"""Episode ends (paper IV-H; docs/paper_map.md): terminations by cause, success, time-out.

One thread per world; launched after ``update_stages`` and before ``compute_rewards`` (launch order:
``Env._simulate``). Flags are int32 0/1.

``evaluate_terminations`` in:
    params                       TaskParams (kernels/task_math.py)
    arm_q, arm_qd (N, 7) float32   rad, rad/s
    q_limit, qd_limit (7,) float32     symmetric joint position (|q| ≤ q_limit) and velocity limits
    tray_pos, tray_quat, tray_vel, ball_pos, ball_vel (N,)   as for update_stages
    stage (N,) int32             stage after this step's update
    stage_prev (N,) int32        stage at the start of the step (update_stages' stage_prev_out)
    throw_result (N,) int32      update_stages' throw_result_out
    frontier, frontier_steps (N,) int32   update_stages' highest stage reached and steps since it was reached
    episode_step (N,) int32      control steps taken in this episode, this one included (1 after the
                                 first step); the env advances it before this launch
out:
    cause_out (N,) int32         Termination id, 0 = none
    terminated_out (N,) int32    1 on a termination (a failure: not bootstrapped)
    time_out_out (N,) int32      1 on a time-out without termination or success (bootstrapped)
    success_out (N,) int32       1 where the throw back succeeded and nothing terminated
    done_out (N,) int32          terminated | time_out | success: the worlds to reset
    end_count_out (NUM_END_COUNTS,) int32   accumulated with atomics, never cleared here (the env
                                 zeroes it when it logs): [0] episodes ended, [cause] terminations by
                                 cause, [END_COUNT_SUCCESS] successes, [END_COUNT_TIME_OUT] time-outs

Causes, checked in this order, the first that holds is recorded:
    NON_FINITE         any NaN/inf in arm_q, arm_qd or the tray and ball states
    JOINT_POS_LIMIT    |q_j| ≥ term_joint_pos_fraction · q_limit_j for some joint
    JOINT_VEL_LIMIT    |qd_j| ≥ term_joint_vel_fraction · qd_limit_j for some joint
    TRAY_TOO_LOW       tray_pos.z < min_tray_height
    BALL_THROUGH_TRAY  the world was past the catch (stage_prev ≥ S) and the ball centre is below the
                       top face along the normal, inside the radius (tunnelled or pushed through)
    BALL_DROPPED       stage ≥ S and ball z < tray z - drop_depth
    BALL_MISSED        stage == C, ball falling (v_z < 0) and either below the tray plane along the normal
                       (behind the face: the paper's test) or, in world z, more than miss_margin below the
                       lowest point of the disc's rim (fallen past the edge). A ball above the lower half of
                       a tilted tray is not missed.
    THROW_FAILED       the ball left the tray in TB without meeting the throw-back condition
    STAGE_TIMEOUT      the episode's frontier stage (the highest reached) was reached stage_budget[frontier]
                       control steps ago and is not completed: stalling in a stage ends the episode as a
                       failure, so it cannot pay more than finishing (kernels/rewards.py)
A termination outranks a success at the same step; both outrank the time-out.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import warp as wp

from .stages import STAGE_CATCH, STAGE_STABILIZE, THROW_FAILED, THROW_SUCCESS
from .task_math import TaskParams, ball_height, ball_radial, tray_normal
from .world import JOINTS

# No wp.Tape runs through these kernels (only control, rewards and observations are taped, in the tests),
# so their adjoints are not compiled.
wp.set_module_options({"enable_backward": False})


class Termination(IntEnum):
    """Host mirror of the ``CAUSE_*`` constants (``cause_out``)."""

    NONE = 0
    NON_FINITE = 1
    JOINT_POS_LIMIT = 2
    JOINT_VEL_LIMIT = 3
    TRAY_TOO_LOW = 4
    BALL_THROUGH_TRAY = 5
    BALL_DROPPED = 6
    BALL_MISSED = 7
    THROW_FAILED = 8
    STAGE_TIMEOUT = 9


CAUSE_NONE = wp.constant(0)
CAUSE_NON_FINITE = wp.constant(1)
CAUSE_JOINT_POS_LIMIT = wp.constant(2)
CAUSE_JOINT_VEL_LIMIT = wp.constant(3)
CAUSE_TRAY_TOO_LOW = wp.constant(4)
CAUSE_BALL_THROUGH_TRAY = wp.constant(5)
CAUSE_BALL_DROPPED = wp.constant(6)
CAUSE_BALL_MISSED = wp.constant(7)
CAUSE_THROW_FAILED = wp.constant(8)
CAUSE_STAGE_TIMEOUT = wp.constant(9)
NUM_CAUSES = len(Termination)

END_COUNT_EPISODES = wp.constant(0)
END_COUNT_SUCCESS = wp.constant(NUM_CAUSES)
END_COUNT_TIME_OUT = wp.constant(NUM_CAUSES + 1)
NUM_END_COUNTS = NUM_CAUSES + 2
END_COUNT_LABELS: tuple[str, ...] = (
    ("episodes",)
    + tuple(c.name.lower() for c in list(Termination)[1:])
    + (
        "success",
        "time_out",
    )
)
"""Label of each slot of ``end_count_out``."""


@wp.kernel
def evaluate_terminations(
    # In:
    params: TaskParams,
    arm_q: wp.array2d(dtype=wp.float32),
    arm_qd: wp.array2d(dtype=wp.float32),
    q_limit: wp.array(dtype=wp.float32),
    qd_limit: wp.array(dtype=wp.float32),
    tray_pos: wp.array(dtype=wp.vec3),
    tray_quat: wp.array(dtype=wp.quat),
    tray_vel: wp.array(dtype=wp.vec3),
    ball_pos: wp.array(dtype=wp.vec3),
    ball_vel: wp.array(dtype=wp.vec3),
    stage: wp.array(dtype=wp.int32),
    stage_prev: wp.array(dtype=wp.int32),
    throw_result: wp.array(dtype=wp.int32),
    frontier: wp.array(dtype=wp.int32),
    frontier_steps: wp.array(dtype=wp.int32),
    episode_step: wp.array(dtype=wp.int32),
    # Out:
    cause_out: wp.array(dtype=wp.int32),
    terminated_out: wp.array(dtype=wp.int32),
    time_out_out: wp.array(dtype=wp.int32),
    success_out: wp.array(dtype=wp.int32),
    done_out: wp.array(dtype=wp.int32),
    end_count_out: wp.array(dtype=wp.int32),
):
    worldid = wp.tid()
    pb = ball_pos[worldid]
    vb = ball_vel[worldid]
    pt = tray_pos[worldid]
    qt = tray_quat[worldid]

    finite = wp.isfinite(pb) and wp.isfinite(vb) and wp.isfinite(pt) and wp.isfinite(qt)
    finite = finite and wp.isfinite(tray_vel[worldid])
    q_out = False
    qd_out = False
    for j in range(JOINTS):
        q = arm_q[worldid, j]
        qd = arm_qd[worldid, j]
        finite = finite and wp.isfinite(q) and wp.isfinite(qd)
        q_out = q_out or wp.abs(q) >= params.term_joint_pos_fraction * q_limit[j]
        qd_out = qd_out or wp.abs(qd) >= params.term_joint_vel_fraction * qd_limit[j]

    s = stage[worldid]
    cause = CAUSE_NONE
    if not finite:
        cause = CAUSE_NON_FINITE
    elif q_out:
        cause = CAUSE_JOINT_POS_LIMIT
    elif qd_out:
        cause = CAUSE_JOINT_VEL_LIMIT
    elif pt[2] < params.min_tray_height:
        cause = CAUSE_TRAY_TOO_LOW
    else:
        n = tray_normal(qt)
        h = ball_height(pb, pt, n)
        through = h < 0.0 and ball_radial(pb, pt, n) <= params.tray_radius
        # world z of the disc's lowest rim point: the centre lowered by the radius times the tilt's sine
        rim_low_z = pt[2] - params.tray_radius * wp.sqrt(wp.max(1.0 - n[2] * n[2], 0.0))
        f = frontier[worldid]
        if stage_prev[worldid] >= STAGE_STABILIZE and through:
            cause = CAUSE_BALL_THROUGH_TRAY
        elif s >= STAGE_STABILIZE and pb[2] < pt[2] - params.drop_depth:
            cause = CAUSE_BALL_DROPPED
        elif s == STAGE_CATCH and vb[2] < 0.0 and (h < 0.0 or pb[2] < rim_low_z - params.miss_margin):
            cause = CAUSE_BALL_MISSED
        elif throw_result[worldid] == THROW_FAILED:
            cause = CAUSE_THROW_FAILED
        elif throw_result[worldid] != THROW_SUCCESS and frontier_steps[worldid] >= params.stage_budget[f]:
            cause = CAUSE_STAGE_TIMEOUT

    terminated = int(cause != CAUSE_NONE)
    success = int(terminated == 0 and throw_result[worldid] == THROW_SUCCESS)
    time_out = int(terminated == 0 and success == 0 and episode_step[worldid] >= params.time_out_steps)
    done = terminated | success | time_out

    cause_out[worldid] = cause
    terminated_out[worldid] = terminated
    time_out_out[worldid] = time_out
    success_out[worldid] = success
    done_out[worldid] = done
    if done != 0:
        wp.atomic_add(end_count_out, END_COUNT_EPISODES, 1)
    if terminated != 0:
        wp.atomic_add(end_count_out, cause, 1)
    if success != 0:
        wp.atomic_add(end_count_out, END_COUNT_SUCCESS, 1)
    if time_out != 0:
        wp.atomic_add(end_count_out, END_COUNT_TIME_OUT, 1)


# --- per-world state (the launcher: kernels/task.py) ------------------------------------------------------------------


@dataclass
class EpisodeEnds:
    """How each world's episode ends this step (the module docstring's "out", ``end_count_out`` aside), int32
    flags; rewritten every step. ``done`` selects the worlds the env resets."""

    cause: wp.array
    terminated: wp.array
    time_out: wp.array
    success: wp.array
    done: wp.array

    @classmethod
    def allocate(cls, num_worlds: int, device=None) -> EpisodeEnds:
        def ints():
            return wp.zeros(num_worlds, dtype=wp.int32, device=device)

        return cls(cause=ints(), terminated=ints(), time_out=ints(), success=ints(), done=ints())
