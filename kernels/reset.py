"""Writing the draws of ``randomize.py`` into the simulation for the worlds that reset, and the
per-episode bookkeeping. One thread per world; worlds whose ``reset`` flag is 0 are left untouched.

Physics parameters go straight into MuJoCo Warp's per-world model arrays (exact, inside the graph, no
``notify_model_changed``): gravity, and the ball's mass with the quantities MuJoCo derives from it
(inertia, subtree mass, inverse weight). Restitution, friction and ball mass are kept in the scene's
buffers, which the impact law reads; it also writes MuJoCo's geom friction of ball and tray from the
scene's friction before every physics step (kernels/contact.py).
"""

import warp as wp

from .randomize import ResetParams, draw_target
from .stages import STAGE_HOVER_AT_TARGET
from .task_math import tray_normal
from .world import WorldLayout, set_ball_state


@wp.kernel
def apply_world_resets(
    # In:
    reset: wp.array(dtype=wp.int32),
    joint_q0: wp.array2d(dtype=wp.float32),
    ball_pos0: wp.array(dtype=wp.vec3),
    ball_vel0: wp.array(dtype=wp.vec3),
    restitution_draw: wp.array(dtype=wp.float32),
    friction_draw: wp.array(dtype=wp.float32),
    ball_mass_scale: wp.array(dtype=wp.float32),
    gravity_draw: wp.array(dtype=wp.vec3),
    nominal_ball_mass: float,
    nominal_ball_inertia: wp.vec3,
    nominal_ball_invweight: wp.vec2,
    layout: WorldLayout,
    mjc_ball_body: int,
    # Out (state, per-world scene buffers, MuJoCo Warp model arrays):
    joint_q_out: wp.array(dtype=wp.float32),
    joint_qd_out: wp.array(dtype=wp.float32),
    joint_target_out: wp.array2d(dtype=wp.float32),
    action_out: wp.array2d(dtype=wp.float32),
    prev_action_out: wp.array2d(dtype=wp.float32),
    episode_step_out: wp.array(dtype=wp.int32),
    restitution_out: wp.array(dtype=wp.float32),
    friction_out: wp.array(dtype=wp.float32),
    ball_mass_out: wp.array(dtype=wp.float32),
    gravity_out: wp.array(dtype=wp.vec3),
    world_mask_out: wp.array(dtype=wp.bool),
    mjw_gravity: wp.array(dtype=wp.vec3),
    mjw_body_mass: wp.array2d(dtype=wp.float32),
    mjw_body_subtreemass: wp.array2d(dtype=wp.float32),
    mjw_body_inertia: wp.array2d(dtype=wp.vec3),
    mjw_body_invweight0: wp.array2d(dtype=wp.vec2),
):
    w = wp.tid()
    flag = reset[w] != 0
    world_mask_out[w] = flag
    if not flag:
        return
    qo = w * layout.coords_per_world
    do = w * layout.dofs_per_world
    for i in range(7):
        joint_q_out[qo + i] = joint_q0[w, i]
        joint_qd_out[do + i] = 0.0
        joint_target_out[w, i] = joint_q0[w, i]
        action_out[w, i] = 0.0
        prev_action_out[w, i] = 0.0
    set_ball_state(layout, joint_q_out, joint_qd_out, w, ball_pos0[w], ball_vel0[w])
    bq = qo + layout.ball_coord
    joint_q_out[bq + 3] = 0.0
    joint_q_out[bq + 4] = 0.0
    joint_q_out[bq + 5] = 0.0
    joint_q_out[bq + 6] = 1.0
    episode_step_out[w] = 0

    e = restitution_draw[w]
    mu = friction_draw[w]
    s = ball_mass_scale[w]
    g = gravity_draw[w]
    restitution_out[w] = e
    friction_out[w] = mu
    ball_mass_out[w] = nominal_ball_mass * s
    gravity_out[w] = g
    mjw_gravity[w] = g
    # (MuJoCo's geom friction of ball and tray follows friction_out: the impact kernel writes it every step)
    # a free body: scaling its mass scales its inertia and inverse weights exactly
    mjw_body_mass[w, mjc_ball_body] = nominal_ball_mass * s
    mjw_body_subtreemass[w, mjc_ball_body] = nominal_ball_mass * s
    mjw_body_inertia[w, mjc_ball_body] = nominal_ball_inertia * s
    mjw_body_invweight0[w, mjc_ball_body] = nominal_ball_invweight / s


@wp.kernel
def count_episode_ends(
    # In:
    done: wp.array(dtype=wp.int32),
    completed_mask: wp.array(dtype=wp.int32),
    throw_miss: wp.array(dtype=wp.float32),
    num_stages: int,
    # Out (cumulative, never cleared here):
    reached_out: wp.array(dtype=wp.int32),
    throw_miss_sum_out: wp.array(dtype=wp.float32),
    throw_count_out: wp.array(dtype=wp.int32),
    # Out (per world, the episode that ended last; the reset clears the live values):
    last_throw_miss_out: wp.array(dtype=wp.float32),
):
    """For each episode that ends this step: which stages it reached (C always; stage k once stage k−1
    was completed) and, where the ball was thrown back, how close its flight came to the launch point."""
    w = wp.tid()
    if done[w] == 0:
        return
    last_throw_miss_out[w] = throw_miss[w]
    mask = completed_mask[w]
    wp.atomic_add(reached_out, 0, 1)
    for k in range(1, num_stages):
        if (mask >> (k - 1)) & 1 != 0:
            wp.atomic_add(reached_out, k, 1)
    if throw_miss[w] >= 0.0:
        wp.atomic_add(throw_miss_sum_out, 0, throw_miss[w])
        wp.atomic_add(throw_count_out, 0, 1)


@wp.kernel
def place_mid_task_starts(
    # In:
    reset: wp.array(dtype=wp.int32),
    share: float,
    seed: int,
    reset_count: wp.array(dtype=wp.int32),
    start_choices: wp.array(dtype=wp.int32),
    layout: WorldLayout,
    body_q: wp.array(dtype=wp.transform),
    ball_radius: float,
    reset_params: ResetParams,
    # Out:
    start_stage_out: wp.array(dtype=wp.int32),
    joint_q_out: wp.array(dtype=wp.float32),
    joint_qd_out: wp.array(dtype=wp.float32),
    target_out: wp.array(dtype=wp.vec3),
):
    """Curriculum: a ``share`` of the resetting worlds start mid-task, the ball resting on the centre of the
    level tray of the initial pose, in a stage drawn from ``start_choices``; the others start with the
    throw (stage C). A world that starts at the target hover (HT) gets its target where the ball is; one that
    starts before it gets a new target if the drawn one (kept away from the catch point) lies within
    target_min_distance of where its ball actually starts, so that MT always asks for a move.
    Runs after forward kinematics of the reset pose (``body_q``)."""
    w = wp.tid()
    if reset[w] == 0:
        return
    start_stage_out[w] = 0
    if share <= 0.0:
        return
    rng = wp.rand_init(seed + 104729, w + reset.shape[0] * reset_count[w])
    if wp.randf(rng) >= share:
        return
    k = wp.min(int(wp.randf(rng) * float(start_choices.shape[0])), start_choices.shape[0] - 1)
    stage = start_choices[k]
    start_stage_out[w] = stage
    x = body_q[w * layout.bodies_per_world + layout.tray_body]
    p = wp.transform_get_translation(x) + (ball_radius + 0.001) * tray_normal(wp.transform_get_rotation(x))
    set_ball_state(layout, joint_q_out, joint_qd_out, w, p, wp.vec3(0.0))
    if stage >= STAGE_HOVER_AT_TARGET:  # hover at the target, so the target is here
        target_out[w] = p
    elif wp.length(target_out[w] - p) < reset_params.target_min_distance:
        target_out[w] = draw_target(reset_params, rng, p)
