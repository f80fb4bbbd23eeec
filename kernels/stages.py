"""The stage machine (paper III-A, IV-A; docs/paper_map.md): the only code that writes ``stage``.

One thread per world. Each control step, after the physics, launches ``update_stages``, then the terminations and
rewards that read its events, and for the worlds that ended ``reset_stages`` after their new draws; the order is
written once, in ``Env._simulate`` (nonprehensile/task/env.py), a list of launches.

All buffers come from the caller and are written in place; nothing reads back to the host, so the
sequence can sit inside a captured CUDA graph. One TaskParams (make_task_params) serves every kernel.

``update_stages`` in:
    params           TaskParams (kernels/task_math.py)
    tray_pos (N,) vec3     centre of the tray's top face, m
    tray_quat (N,) quat    tray orientation (x, y, z, w); normal = rotate(q, +z)
    tray_vel (N,) vec3     linear velocity of the tray frame, m/s
    ball_pos, ball_vel (N,) vec3
    target (N,) vec3       MT/HT target point, m
    launch_point (N,) vec3 where the ball was thrown from (the thrower: the throw-back's direction), m
    v_req (N,) vec3        the throw-back velocity asked for, m/s (nonprehensile/sim/throwback.py)
    gravity (1,), (N,) or (N+1,) vec3  per-world gravity, m/s² (Newton's model.gravity fits)
in/out (the stage machine's state, zeroed for a world by ``reset_stages``):
    stage (N,) int32          current stage, STAGE_*
    hold_steps (N,) int32     consecutive qualifying steps in H or HT (the entry step counts if stable)
    hover_point (N,) vec3     ball position when S ended (the H reference)
    completed_mask (N,) int32 bit k set once stage k was completed this episode
    frontier (N,) int32       the highest stage reached this episode (the start stage after a reset)
    frontier_steps (N,) int32 control steps since the frontier was first reached (0 on the step it is
                              reached; a reversion and re-entry do not restart it): the stage budget
                              (evaluate_terminations) is counted on it
out (events of this step, overwritten every step):
    stage_prev_out (N,) int32      the stage at the start of the step (the reward row of this step)
    completed_out (N,) int32       the stage completed this step, or -1
    first_completion_out (N,) int32  1 where that completion is the first of its stage this episode
    reverted_out (N,) int32        1 where the world dropped back one stage this step
    throw_result_out (N,) int32    THROW_NONE, THROW_SUCCESS or THROW_FAILED (TB: the ball was released)
    throw_landing_out (N,) vec3    where the released ball's free flight meets the floor (z = 0), m
    throw_distance_out (N,) float32  how far that is from the release point horizontally towards the thrower, m
    throw_short_out (N,) float32   how far short of the thrower (the launch point) it lands, along the same line, m
                                   (the three are written at the release step; 0 after a reset)

Transitions, at most one per world and step (on = ball_on_tray, stable = ball_stable, task_math.py):
    C:  on → S (completes C, "caught").
    S:  not on → C (reversion). stable → H; hover point = ball position, hold = 1 (completes S).
    H:  not on, or farther than hover_radius from the hover point, or unstable after having been stable
        (hold > 0) → S (reversion, hold = 0). Otherwise stable → hold += 1; hold ≥ hover_steps → MT
        (completes H). On the tray, near, not yet stable (only after MT→H): wait.
    MT: not on → H (reversion, hold = 0). Within target_radius of the target → HT, hold = 1 if stable
        else 0 (completes MT).
    HT: like H, around the target, falling back to MT; hold ≥ target_hover_steps → TB (completes HT).
    TB: the release (the ball no longer in contact, task_math.ball_in_contact: a gap of release_gap, not
        catch_gap) is the throw. Success (completes TB) when the ball is released within release_radius of the
        release point, its horizontal velocity within throw_angle_tolerance of the direction towards the thrower,
        its speed at least throw_speed_fraction·|v_req|, and its free flight lands at least throw_min_distance
        from the release point horizontally towards the thrower; otherwise THROW_FAILED (a termination). There is
        no reversion from TB.
A ball that leaves the tray in MT drops one stage per step (MT → H → S → C) unless it lands back.
"""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

from nonprehensile.layout import Stage, ThrowResult

from .task_math import (
    TaskParams,
    ball_in_contact,
    ball_on_tray,
    ball_stable,
    floor_landing,
    toward_thrower,
    tray_normal,
    world_gravity,
)

# No wp.Tape runs through these kernels (only control, rewards and observations are taped, in the tests),
# so their adjoints are not compiled.
wp.set_module_options({"enable_backward": False})

# the ids of layout.Stage and layout.ThrowResult, as constants a kernel can read
STAGE_CATCH = wp.constant(int(Stage.CATCH))
STAGE_STABILIZE = wp.constant(int(Stage.STABILIZE))
STAGE_HOVER = wp.constant(int(Stage.HOVER))
STAGE_MOVE_TO_TARGET = wp.constant(int(Stage.MOVE_TO_TARGET))
STAGE_HOVER_AT_TARGET = wp.constant(int(Stage.HOVER_AT_TARGET))
STAGE_THROW_BACK = wp.constant(int(Stage.THROW_BACK))
NUM_STAGES = wp.constant(len(Stage))


THROW_NONE = wp.constant(int(ThrowResult.NONE))
THROW_SUCCESS = wp.constant(int(ThrowResult.SUCCESS))
THROW_FAILED = wp.constant(int(ThrowResult.FAILED))


@wp.func
def hold_step(on: bool, near: bool, stable: bool, hold: int, needed: int):
    """The rule of H and HT, (hold after, outcome): the ball off the tray, away from the point it is held over, or
    unsettled once the hold began, reverts (outcome -1, hold 0); a stable step adds to the hold, and the hold's
    ``needed``-th completes the stage (outcome 1, hold 0); otherwise the stage goes on (0). ``task_np.hold_step`` is
    its host twin."""
    if (not on) or (not near) or ((not stable) and hold > 0):
        return 0, -1
    if stable:
        held = hold + 1
        if held >= needed:
            return 0, 1
        return held, 0
    return hold, 0


@wp.kernel
def update_stages(
    # In:
    params: TaskParams,
    tray_pos: wp.array(dtype=wp.vec3),
    tray_quat: wp.array(dtype=wp.quat),
    tray_vel: wp.array(dtype=wp.vec3),
    ball_pos: wp.array(dtype=wp.vec3),
    ball_vel: wp.array(dtype=wp.vec3),
    target: wp.array(dtype=wp.vec3),
    launch_point: wp.array(dtype=wp.vec3),
    v_req: wp.array(dtype=wp.vec3),
    gravity: wp.array(dtype=wp.vec3),
    # In/Out:
    stage: wp.array(dtype=wp.int32),
    hold_steps: wp.array(dtype=wp.int32),
    hover_point: wp.array(dtype=wp.vec3),
    completed_mask: wp.array(dtype=wp.int32),
    frontier: wp.array(dtype=wp.int32),
    frontier_steps: wp.array(dtype=wp.int32),
    # Out:
    stage_prev_out: wp.array(dtype=wp.int32),
    completed_out: wp.array(dtype=wp.int32),
    first_completion_out: wp.array(dtype=wp.int32),
    reverted_out: wp.array(dtype=wp.int32),
    throw_result_out: wp.array(dtype=wp.int32),
    throw_landing_out: wp.array(dtype=wp.vec3),
    throw_distance_out: wp.array(dtype=wp.float32),
    throw_short_out: wp.array(dtype=wp.float32),
):
    worldid = wp.tid()
    s = stage[worldid]
    stage_prev_out[worldid] = s

    pb = ball_pos[worldid]
    vb = ball_vel[worldid]
    pt = tray_pos[worldid]
    n = tray_normal(tray_quat[worldid])
    on = ball_on_tray(params, pb, pt, n)
    stable = ball_stable(params, on, vb, tray_vel[worldid])
    hold = hold_steps[worldid]

    new_s = s
    completed = wp.int32(-1)
    reverted = wp.int32(0)
    throw_result = THROW_NONE

    if s == STAGE_CATCH:
        if on:
            new_s = STAGE_STABILIZE
            completed = STAGE_CATCH
    elif s == STAGE_STABILIZE:
        if not on:
            new_s = STAGE_CATCH
            reverted = 1
        elif stable:
            new_s = STAGE_HOVER
            completed = STAGE_STABILIZE
            hover_point[worldid] = pb
            hold = 1
    elif s == STAGE_HOVER:
        near = wp.length(pb - hover_point[worldid]) <= params.hover_radius
        hold, outcome = hold_step(on, near, stable, hold, params.hover_steps)
        if outcome < 0:
            new_s = STAGE_STABILIZE
            reverted = 1
        elif outcome > 0:
            new_s = STAGE_MOVE_TO_TARGET
            completed = STAGE_HOVER
    elif s == STAGE_MOVE_TO_TARGET:
        if not on:
            new_s = STAGE_HOVER
            reverted = 1
            hold = 0
        elif wp.length(pb - target[worldid]) <= params.target_radius:
            new_s = STAGE_HOVER_AT_TARGET
            completed = STAGE_MOVE_TO_TARGET
            hold = wp.where(stable, 1, 0)
    elif s == STAGE_HOVER_AT_TARGET:
        near = wp.length(pb - target[worldid]) <= params.target_radius
        hold, outcome = hold_step(on, near, stable, hold, params.target_hover_steps)
        if outcome < 0:
            new_s = STAGE_MOVE_TO_TARGET
            reverted = 1
        elif outcome > 0:
            new_s = STAGE_THROW_BACK
            completed = STAGE_HOVER_AT_TARGET
    elif s == STAGE_THROW_BACK:
        if not ball_in_contact(params, pb, pt, n):
            vr = v_req[worldid]
            rel = params.release_point
            land = floor_landing(pb, vb, world_gravity(gravity, worldid))
            lp = launch_point[worldid]
            ahead = toward_thrower(rel, lp)
            distance = wp.dot(land - rel, ahead)  # ahead is horizontal: the heights drop out
            throw_landing_out[worldid] = land
            throw_distance_out[worldid] = distance
            throw_short_out[worldid] = wp.dot(lp - land, ahead)
            speed = wp.length(vb)
            at_release = wp.length(pb - rel) <= params.release_radius
            # aimed in the horizontal plane: the elevation is judged by the landing (TaskConfig.throw_angle_tolerance)
            vh = wp.vec3(vb[0], vb[1], 0.0)
            aimed = wp.dot(vh, ahead) >= params.throw_cos_tolerance * wp.length(vh)
            fast_enough = speed >= params.throw_speed_fraction * wp.length(vr)
            far_enough = distance >= params.throw_min_distance
            if at_release and aimed and fast_enough and far_enough:
                throw_result = THROW_SUCCESS
                completed = STAGE_THROW_BACK
            else:
                throw_result = THROW_FAILED

    first = wp.int32(0)
    if completed >= 0:
        bit = 1 << completed
        mask = completed_mask[worldid]
        if (mask & bit) == 0:
            first = 1
        completed_mask[worldid] = mask | bit

    if new_s > frontier[worldid]:
        frontier[worldid] = new_s
        frontier_steps[worldid] = 0
    else:
        frontier_steps[worldid] = frontier_steps[worldid] + 1

    stage[worldid] = new_s
    hold_steps[worldid] = hold
    completed_out[worldid] = completed
    first_completion_out[worldid] = first
    reverted_out[worldid] = reverted
    throw_result_out[worldid] = throw_result


@wp.kernel
def reset_stages(
    # In:
    reset: wp.array(dtype=wp.int32),
    ball_pos: wp.array(dtype=wp.vec3),
    start_stage: wp.array(dtype=wp.int32),
    # Out:
    stage_out: wp.array(dtype=wp.int32),
    hold_steps_out: wp.array(dtype=wp.int32),
    hover_point_out: wp.array(dtype=wp.vec3),
    completed_mask_out: wp.array(dtype=wp.int32),
    frontier_out: wp.array(dtype=wp.int32),
    frontier_steps_out: wp.array(dtype=wp.int32),
    throw_landing_out: wp.array(dtype=wp.vec3),
    throw_distance_out: wp.array(dtype=wp.float32),
    throw_short_out: wp.array(dtype=wp.float32),
):
    """Start the stage machine of every world with ``reset[w] != 0`` in ``start_stage[w]`` (C for a throw;
    a later stage for a curriculum start with the ball already on the tray). The hover point is the
    ball's current position (a placeholder until S ends). The stages before the start stage count as
    completed: a curriculum start stands for having done them, and their bonuses must not be paid after a
    drop back into them (with none counted, a policy started in S learned to toss the ball up and catch it
    again for C's bonus; docs/results.md). The event outputs of ``update_stages`` are not touched; they are
    rewritten by the next update."""
    worldid = wp.tid()
    if reset[worldid] == 0:
        return
    stage_out[worldid] = start_stage[worldid]
    hold_steps_out[worldid] = 0
    hover_point_out[worldid] = ball_pos[worldid]
    completed_mask_out[worldid] = (1 << start_stage[worldid]) - 1
    frontier_out[worldid] = start_stage[worldid]
    frontier_steps_out[worldid] = 0
    throw_landing_out[worldid] = wp.vec3(0.0)
    throw_distance_out[worldid] = 0.0
    throw_short_out[worldid] = 0.0


# --- per-world state (the launchers: kernels/task.py) -----------------------------------------------------------------


def _ints(n: int, device, value: int = 0) -> wp.array:
    return wp.full(n, value, dtype=wp.int32, device=device)


@dataclass
class StageState:
    """The stage machine's state of every world (the module docstring's "in/out"): ``update_stages`` advances
    it, ``reset_stages`` starts it."""

    stage: wp.array
    hold_steps: wp.array
    hover_point: wp.array
    completed_mask: wp.array
    frontier: wp.array
    frontier_steps: wp.array

    @classmethod
    def allocate(cls, num_worlds: int, device=None) -> StageState:
        return cls(stage=_ints(num_worlds, device), hold_steps=_ints(num_worlds, device),
                   hover_point=wp.zeros(num_worlds, dtype=wp.vec3, device=device),
                   completed_mask=_ints(num_worlds, device), frontier=_ints(num_worlds, device),
                   frontier_steps=_ints(num_worlds, device))  # fmt: skip


@dataclass
class StageEvents:
    """What this step's ``update_stages`` did in every world (the module docstring's "out"), read by the
    terminations and the rewards; rewritten every step, except the throw's landing, distance and shortfall, which
    are written at the release and cleared by ``reset_stages``."""

    stage_prev: wp.array
    completed: wp.array
    first_completion: wp.array
    reverted: wp.array
    throw_result: wp.array
    throw_landing: wp.array
    throw_distance: wp.array
    throw_short: wp.array

    @classmethod
    def allocate(cls, num_worlds: int, device=None) -> StageEvents:
        return cls(stage_prev=_ints(num_worlds, device), completed=_ints(num_worlds, device, -1),
                   first_completion=_ints(num_worlds, device), reverted=_ints(num_worlds, device),
                   throw_result=_ints(num_worlds, device),
                   throw_landing=wp.zeros(num_worlds, dtype=wp.vec3, device=device),
                   throw_distance=wp.zeros(num_worlds, dtype=wp.float32, device=device),
                   throw_short=wp.zeros(num_worlds, dtype=wp.float32, device=device))  # fmt: skip
