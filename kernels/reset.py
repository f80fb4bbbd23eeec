"""Writing the draws of ``randomize.py`` into the simulation for the worlds that reset, and the
per-episode bookkeeping. One thread per world; worlds whose ``reset`` flag is 0 are left untouched.

Physics parameters go straight into MuJoCo Warp's per-world model arrays (exact, inside the graph, no
``notify_model_changed``): gravity, and the ball's mass with the quantities MuJoCo derives from it
(inertia, subtree mass, inverse weight). The drawn restitution, friction and gravity are the scene's buffers
themselves (``ResetDraws.allocate(..., physics=scene)``), which the impact and control laws read; the ball's mass is
written there from its drawn scale. The impact law also writes MuJoCo's geom friction of ball and tray from the
scene's friction before every physics step (kernels/contact.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import warp as wp

from nonprehensile.layout import NUM_JOINTS

from .randomize import ResetParams, draw_target
from .stages import STAGE_HOVER_AT_TARGET
from .task_math import tray_normal
from .terminations import NUM_END_COUNTS
from .world import WorldLayout, set_ball_state

if TYPE_CHECKING:
    import newton

# No wp.Tape runs through these kernels (only control, rewards and observations are taped, in the tests),
# so their adjoints are not compiled.
wp.set_module_options({"enable_backward": False})


@wp.kernel
def apply_world_resets(
    # In:
    reset: wp.array(dtype=wp.int32),
    joint_q0: wp.array2d(dtype=wp.float32),
    ball_pos0: wp.array(dtype=wp.vec3),
    ball_vel0: wp.array(dtype=wp.vec3),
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
    ball_mass_out: wp.array(dtype=wp.float32),
    world_mask_out: wp.array(dtype=wp.bool),
    mjw_gravity_out: wp.array(dtype=wp.vec3),
    mjw_body_mass_out: wp.array2d(dtype=wp.float32),
    mjw_body_subtreemass_out: wp.array2d(dtype=wp.float32),
    mjw_body_inertia_out: wp.array2d(dtype=wp.vec3),
    mjw_body_invweight0_out: wp.array2d(dtype=wp.vec2),
):
    worldid = wp.tid()
    flag = reset[worldid] != 0
    world_mask_out[worldid] = flag
    if not flag:
        return
    qo = worldid * layout.coords_per_world
    do = worldid * layout.dofs_per_world
    for i in range(NUM_JOINTS):
        joint_q_out[qo + i] = joint_q0[worldid, i]
        joint_qd_out[do + i] = 0.0
        joint_target_out[worldid, i] = joint_q0[worldid, i]
        action_out[worldid, i] = 0.0
        prev_action_out[worldid, i] = 0.0
    set_ball_state(layout, joint_q_out, joint_qd_out, worldid, ball_pos0[worldid], ball_vel0[worldid])
    bq = qo + layout.ball_coord
    joint_q_out[bq + 3] = 0.0
    joint_q_out[bq + 4] = 0.0
    joint_q_out[bq + 5] = 0.0
    joint_q_out[bq + 6] = 1.0
    episode_step_out[worldid] = 0

    s = ball_mass_scale[worldid]
    ball_mass_out[worldid] = nominal_ball_mass * s
    mjw_gravity_out[worldid] = gravity_draw[worldid]
    # (restitution, friction and gravity were drawn into the scene's own arrays, which the draws are; MuJoCo's geom
    # friction of ball and tray follows the scene's friction: the impact kernel writes it every step)
    # a free body: scaling its mass scales its inertia and inverse weights exactly
    mjw_body_mass_out[worldid, mjc_ball_body] = nominal_ball_mass * s
    mjw_body_subtreemass_out[worldid, mjc_ball_body] = nominal_ball_mass * s
    mjw_body_inertia_out[worldid, mjc_ball_body] = nominal_ball_inertia * s
    mjw_body_invweight0_out[worldid, mjc_ball_body] = nominal_ball_invweight / s


@wp.kernel
def count_episode_ends(
    # In:
    done: wp.array(dtype=wp.int32),
    completed_mask: wp.array(dtype=wp.int32),
    throw_result: wp.array(dtype=wp.int32),
    throw_landing: wp.array(dtype=wp.vec3),
    throw_distance: wp.array(dtype=wp.float32),
    throw_short: wp.array(dtype=wp.float32),
    num_stages: int,
    # Out (cumulative, never cleared here):
    reached_out: wp.array(dtype=wp.int32),
    throw_distance_sum_out: wp.array(dtype=wp.float32),
    throw_count_out: wp.array(dtype=wp.int32),
    # Out (per world, the episode that ended last; 0 where it threw nothing):
    last_threw_out: wp.array(dtype=wp.int32),
    last_throw_landing_out: wp.array(dtype=wp.vec3),
    last_throw_distance_out: wp.array(dtype=wp.float32),
    last_throw_short_out: wp.array(dtype=wp.float32),
):
    """For each episode that ends this step: which stages it reached (C always; stage k once stage k−1
    was completed) and, where the ball was thrown back (released in TB; the episode ends in that step), where it
    lands and how far it goes towards the thrower."""
    worldid = wp.tid()
    if done[worldid] == 0:
        return
    threw = throw_result[worldid] != 0
    last_threw_out[worldid] = wp.where(threw, 1, 0)
    last_throw_landing_out[worldid] = throw_landing[worldid]
    last_throw_distance_out[worldid] = throw_distance[worldid]
    last_throw_short_out[worldid] = throw_short[worldid]
    mask = completed_mask[worldid]
    wp.atomic_add(reached_out, 0, 1)
    for k in range(1, num_stages):
        if (mask >> (k - 1)) & 1 != 0:
            wp.atomic_add(reached_out, k, 1)
    if threw:
        wp.atomic_add(throw_distance_sum_out, 0, throw_distance[worldid])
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
    worldid = wp.tid()
    if reset[worldid] == 0:
        return
    start_stage_out[worldid] = 0
    if share <= 0.0:
        return
    rng = wp.rand_init(seed + 104729, worldid + reset.shape[0] * reset_count[worldid])
    if wp.randf(rng) >= share:
        return
    k = wp.min(int(wp.randf(rng) * float(start_choices.shape[0])), start_choices.shape[0] - 1)
    stage = start_choices[k]
    start_stage_out[worldid] = stage
    x = body_q[worldid * layout.bodies_per_world + layout.tray_body]
    p = wp.transform_get_translation(x) + (ball_radius + 0.001) * tray_normal(wp.transform_get_rotation(x))
    set_ball_state(layout, joint_q_out, joint_qd_out, worldid, p, wp.vec3(0.0))
    if stage >= STAGE_HOVER_AT_TARGET:  # hover at the target, so the target is here
        target_out[worldid] = p
    elif wp.length(target_out[worldid] - p) < reset_params.target_min_distance:
        target_out[worldid] = draw_target(reset_params, rng, p)


# --- the episode counters and what the resets write (the launchers: kernels/task.py) ----------------------------------


@dataclass
class EpisodeCounters:
    """Cumulative per-run statistics on the device (never cleared by the step; the logger reads differences)."""

    end_count: wp.array
    """(NUM_END_COUNTS,) int32, episode ends by cause (kernels/terminations.py END_COUNT_LABELS)."""
    reached: wp.array
    """(NUM_STAGES,) int32, ended episodes that reached each stage."""
    throw_distance_sum: wp.array
    """(1,) float32, sum of the thrown-back balls' distance towards the thrower, m."""
    throw_count: wp.array
    """(1,) int32, ended episodes with a throw back."""
    last_threw: wp.array
    """(N,) int32, 1 where each world's last ended episode threw the ball back."""
    last_throw_landing: wp.array
    """(N,) vec3, where that throw lands on the floor, m."""
    last_throw_distance: wp.array
    """(N,) float32, how far it goes from the release point towards the thrower, m."""
    last_throw_short: wp.array
    """(N,) float32, how far short of the thrower it lands, m."""
    solver_peak: wp.array
    """(2,) int32, the most contacts of all worlds at once and the most constraint rows of a world
    (kernels/world.py track_solver_pools)."""

    @classmethod
    def allocate(cls, num_worlds: int, num_stages: int, device=None) -> EpisodeCounters:
        def ints(size):
            return wp.zeros(size, dtype=wp.int32, device=device)

        def floats(size):
            return wp.zeros(size, dtype=wp.float32, device=device)

        return cls(end_count=ints(NUM_END_COUNTS), reached=ints(num_stages), throw_distance_sum=floats(1),
                   throw_count=ints(1), last_threw=ints(num_worlds),
                   last_throw_landing=wp.zeros(num_worlds, dtype=wp.vec3, device=device),
                   last_throw_distance=floats(num_worlds), last_throw_short=floats(num_worlds),
                   solver_peak=ints(2))  # fmt: skip


@dataclass
class NominalBall:
    """The ball's MuJoCo constants before the mass draw (the reset scales them with it)."""

    mass: float
    inertia: wp.vec3
    invweight: wp.vec2
    mjc_body: int
    """The ball's body index in MuJoCo Warp's model."""


class ResetScene(Protocol):
    """What the resets write of the scene (``nonprehensile.sim.scene.Scene``, which imports these kernels and so is
    named here by its shape): Newton's current state, MuJoCo Warp's model and the per-world buffers."""

    layout: WorldLayout
    state_0: newton.State
    solver: newton.solvers.SolverMuJoCo
    joint_target: wp.array
    """(N, 7) float32."""
    action: wp.array
    """(N, 7) float32."""
    ball_mass: wp.array
    """(N,) float32."""
