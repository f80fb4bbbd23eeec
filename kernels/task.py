"""The task's model and data, as mujoco_warp's ``(m, d)``, and the launchers that run the task's kernels on them.

``TaskModel`` is what stays fixed for a run: the task's knobs (``TaskParams``), the stage × term reward table, the
joint limits, the noise, the curriculum's start stages, the ball's nominal MuJoCo constants. ``TaskData`` is every
world's task state, allocated once (``TaskData.allocate``): the episode's draws, the stage machine, this step's
events, ends and reward, the observations, the cumulative counters. A launcher takes the model, the data and the
scene's ``WorldKinematics`` (``kin``), plus, for a reset, which worlds (``flags``) and the scene it writes; it runs
one or two kernels of the modules beside this one. The env writes the launch order once (``Env._simulate``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import warp as wp

from nonprehensile.config import EnvConfig
from nonprehensile.layout import ACTION_DIM, CRITIC_OBS_DIM, NUM_STAGES, OBS_DIM, TEACHER_OBS_DIM

from . import control, observations, reset, rewards, stages, terminations
from .randomize import PhysicsArrays, ResetDraws, ResetParams
from .reset import EpisodeCounters, NominalBall, ResetScene
from .rewards import RewardBuffers
from .stages import StageEvents, StageState
from .task_math import TaskParams, make_task_params
from .terminations import EpisodeEnds
from .world import WorldKinematics


@dataclass
class TaskModel:
    """What the task's kernels read and no step changes (mujoco_warp's ``m``)."""

    params: TaskParams
    weights: wp.array
    """(NUM_STAGES, NUM_TERMS) float32, the stage × term reward table (``rewards.reward_weight_table``)."""
    q_limit: wp.array
    """(7,) float32, the joints' position limits, rad."""
    qd_limit: wp.array
    """(7,) float32, their velocity limits, rad/s."""
    obs_noise_std: wp.array | None
    """(OBS_DIM,) float32, the observation noise per value; None where every value is noise-free."""
    action_noise_std: float
    action_noise_seed: int
    """The env's seed offset by a prime, so that the action noise's stream is not the one the seed starts elsewhere."""
    seed: int
    """The env's seed: the curriculum's start draws (``place_mid_task_starts``)."""
    mid_task_share: float
    start_choices: wp.array
    """(k,) int32, the stages a curriculum start may begin in."""
    ball: NominalBall
    reset_params: ResetParams
    """The reset sampler's parameters (``throws.ResetSampler.params``), whose draws the curriculum starts repeat."""

    @classmethod
    def build(cls, cfg: EnvConfig, q_limit, qd_limit, release_point, ball: NominalBall, reset_params: ResetParams,
              seed: int, device=None) -> TaskModel:  # fmt: skip
        """The model of ``cfg`` for an arm of limits ``q_limit``, ``qd_limit`` and its release point."""
        params = make_task_params(cfg.task, cfg.termination, cfg.reward, cfg.observation,
                                  control_dt=cfg.sim.control_dt, release_point=release_point)  # fmt: skip
        std = observations.noise_std_per_value(cfg.observation, q_limit)
        return cls(
            params=params, weights=rewards.make_reward_weights(cfg.reward, device),
            q_limit=wp.array(q_limit, dtype=wp.float32, device=device),
            qd_limit=wp.array(qd_limit, dtype=wp.float32, device=device),
            obs_noise_std=wp.array(std, dtype=wp.float32, device=device) if np.any(std > 0.0) else None,
            action_noise_std=float(cfg.action_noise_std), action_noise_seed=int(seed) + 7919, seed=int(seed),
            mid_task_share=float(cfg.mid_task_share),
            start_choices=wp.array(np.asarray(cfg.mid_task_stages, np.int32), dtype=wp.int32, device=device),
            ball=ball, reset_params=reset_params,
        )  # fmt: skip


class ScenePart(PhysicsArrays, Protocol):
    """The scene's arrays that the task's data holds as its own (``TaskData.allocate``)."""

    action: wp.array
    """(N, 7) float32, the control input."""


@dataclass
class TaskData:
    """Every world's task state, one row per world (mujoco_warp's ``d``). ``action`` is the scene's control input
    (the impedance law reads it), the same array, and so are the draws' restitution, friction and gravity (the
    physics reads them); ``reset_count`` is the reset sampler's."""

    actions_in: wp.array
    """(N, 7) float32, the policy's actions as given to ``step``."""
    action: wp.array
    """(N, 7) float32, the action applied: noised and clipped."""
    prev_action: wp.array
    episode_step: wp.array
    """(N,) int32, control steps since the episode began."""
    start_stage: wp.array
    world_mask: wp.array
    """(N + 1,) bool, the worlds MuJoCo Warp resets."""
    all_worlds: wp.array
    """(N,) int32 ones: the flags of ``Env.reset``."""
    reset_count: wp.array
    draws: ResetDraws
    stages: StageState
    events: StageEvents
    ends: EpisodeEnds
    rewards: RewardBuffers
    counters: EpisodeCounters
    obs: wp.array
    """(N, OBS_DIM) float32, the policy's observation."""
    critic_obs: wp.array
    """(N, CRITIC_OBS_DIM) float32, the critic's (``layout.CRITIC_OBS``)."""
    teacher_obs: wp.array
    """(N, TEACHER_OBS_DIM) float32, a teacher's (``layout.TEACHER_OBS``)."""
    obs_noise_counter: wp.array
    action_noise_counter: wp.array

    @classmethod
    def allocate(cls, num_worlds: int, scene: ScenePart, reset_count: wp.array, device=None) -> TaskData:
        """``scene``: the arrays the data shares with the simulation (its action, and the physics the draws write)."""
        n = num_worlds

        def ints(size=n):
            return wp.zeros(size, dtype=wp.int32, device=device)

        return cls(
            actions_in=wp.zeros((n, ACTION_DIM), dtype=wp.float32, device=device), action=scene.action,
            prev_action=wp.zeros((n, ACTION_DIM), dtype=wp.float32, device=device), episode_step=ints(),
            start_stage=ints(), world_mask=wp.zeros(n + 1, dtype=wp.bool, device=device),
            all_worlds=wp.ones(n, dtype=wp.int32, device=device), reset_count=reset_count,
            draws=ResetDraws.allocate(n, device, physics=scene), stages=StageState.allocate(n, device),
            events=StageEvents.allocate(n, device), ends=EpisodeEnds.allocate(n, device),
            rewards=RewardBuffers.allocate(n, device), counters=EpisodeCounters.allocate(n, NUM_STAGES, device),
            obs=wp.zeros((n, OBS_DIM), dtype=wp.float32, device=device),
            critic_obs=wp.zeros((n, CRITIC_OBS_DIM), dtype=wp.float32, device=device),
            teacher_obs=wp.zeros((n, TEACHER_OBS_DIM), dtype=wp.float32, device=device),
            obs_noise_counter=ints(1), action_noise_counter=ints(1),
        )  # fmt: skip


# --- a control step ----------------------------------------------------------------------------------------


def launch_prepare_actions(m: TaskModel, d: TaskData) -> None:
    """``prepare_actions`` on every (world, joint), then the action noise's counter moves on (where noise is on)."""
    wp.launch(control.prepare_actions, dim=d.action.shape,
              inputs=[d.actions_in, m.action_noise_std, m.action_noise_seed, d.action_noise_counter],
              outputs=[d.action, d.episode_step, d.prev_action])  # fmt: skip
    if m.action_noise_std > 0.0:
        wp.launch(observations.advance_noise_counter, dim=1, inputs=[d.action_noise_counter])


def launch_update_stages(m: TaskModel, d: TaskData, kin: WorldKinematics) -> None:
    """``update_stages`` on every world."""
    s, e, dr = d.stages, d.events, d.draws
    wp.launch(
        stages.update_stages,
        dim=s.stage.shape[0],
        inputs=[m.params, *kin.task_inputs(), dr.target, dr.launch_point, dr.v_req, dr.gravity, s.stage,
                s.hold_steps, s.hover_point, s.completed_mask, s.frontier, s.frontier_steps],
        outputs=[e.stage_prev, e.completed, e.first_completion, e.reverted, e.throw_result, e.throw_landing,
                 e.throw_distance, e.throw_short],
    )  # fmt: skip


def launch_evaluate_terminations(m: TaskModel, d: TaskData, kin: WorldKinematics) -> None:
    """``evaluate_terminations`` on every world; ``d.counters.end_count`` accumulates."""
    s, ends = d.stages, d.ends
    wp.launch(
        terminations.evaluate_terminations,
        dim=ends.done.shape[0],
        inputs=[m.params, kin.arm_q, kin.arm_qd, m.q_limit, m.qd_limit, *kin.task_inputs(), s.stage,
                d.events.stage_prev, d.events.throw_result, s.frontier, s.frontier_steps, d.episode_step],
        outputs=[ends.cause, ends.terminated, ends.time_out, ends.success, ends.done, d.counters.end_count],
    )  # fmt: skip


def launch_compute_rewards(m: TaskModel, d: TaskData, kin: WorldKinematics) -> None:
    """``compute_rewards`` on every world."""
    s, e, ends, buf = d.stages, d.events, d.ends, d.rewards
    wp.launch(
        rewards.compute_rewards,
        dim=buf.reward.shape[0],
        inputs=[m.params, m.weights, kin.arm_q, kin.arm_qd, buf.qd_prev, buf.qdd_prev, m.q_limit, m.qd_limit,
                d.action, d.prev_action, *kin.task_inputs(), d.draws.target, d.draws.v_req, s.stage, s.hold_steps,
                s.frontier, e.stage_prev, e.completed, e.first_completion, e.reverted, ends.terminated,
                ends.success, ends.cause, buf.phi],
        outputs=[buf.reward_terms, buf.reward, buf.phi_next, buf.qdd],
    )  # fmt: skip


def launch_count_episode_ends(d: TaskData) -> None:
    """``count_episode_ends``: the counters of the episodes that end this step."""
    e, c = d.events, d.counters
    wp.launch(
        reset.count_episode_ends,
        dim=d.ends.done.shape[0],
        inputs=[d.ends.done, d.stages.completed_mask, e.throw_result, e.throw_landing, e.throw_distance,
                e.throw_short, c.reached.shape[0]],
        outputs=[c.reached, c.throw_distance_sum, c.throw_count, c.last_threw, c.last_throw_landing,
                 c.last_throw_distance, c.last_throw_short],
    )  # fmt: skip


# --- the resets of the worlds whose flag is set ------------------------------------------------------------


def launch_apply_world_resets(m: TaskModel, d: TaskData, scene: ResetScene, flags: wp.array) -> None:
    """``apply_world_resets``: the drawn state into the scene's Newton state and per-world buffers and into MuJoCo
    Warp's model."""
    dr, b, s, mjw = d.draws, m.ball, scene.state_0, scene.solver.mjw_model
    wp.launch(
        reset.apply_world_resets,
        dim=flags.shape[0],
        inputs=[flags, dr.joint_q0, dr.launch_point, dr.ball_vel, dr.ball_mass_scale, dr.gravity, b.mass, b.inertia,
                b.invweight, scene.layout, b.mjc_body],
        outputs=[s.joint_q, s.joint_qd, scene.joint_target, d.action, d.prev_action, d.episode_step, scene.ball_mass,
                 d.world_mask, mjw.opt.gravity, mjw.body_mass, mjw.body_subtreemass, mjw.body_inertia,
                 mjw.body_invweight0],
    )  # fmt: skip


def launch_place_mid_task_starts(m: TaskModel, d: TaskData, scene: ResetScene, flags: wp.array) -> None:
    """``place_mid_task_starts`` after forward kinematics of the reset pose, repeating the reset sampler's draws of
    this reset (``d.reset_count``)."""
    s = scene.state_0
    wp.launch(
        reset.place_mid_task_starts,
        dim=flags.shape[0],
        inputs=[flags, m.mid_task_share, m.seed, d.reset_count, m.start_choices, scene.layout, s.body_q,
                m.params.ball_radius, m.reset_params],
        outputs=[d.start_stage, s.joint_q, s.joint_qd, d.draws.target],
    )  # fmt: skip


def launch_reset_stages(d: TaskData, kin: WorldKinematics, flags: wp.array) -> None:
    """``reset_stages``: the stage machine of each reset world starts at its start stage."""
    s, e = d.stages, d.events
    wp.launch(
        stages.reset_stages,
        dim=s.stage.shape[0],
        inputs=[flags, kin.ball_pos, d.start_stage],
        outputs=[s.stage, s.hold_steps, s.hover_point, s.completed_mask, s.frontier, s.frontier_steps,
                 e.throw_landing, e.throw_distance, e.throw_short],
    )  # fmt: skip


# --- what the policy and the critic see of the state the step ends in --------------------------------------


def launch_update_joint_history(d: TaskData, kin: WorldKinematics, flags: wp.array) -> None:
    """``update_joint_history``, one thread per (world, joint); reset worlds start theirs again."""
    buf = d.rewards
    wp.launch(rewards.update_joint_history, dim=buf.qd_prev.shape, inputs=[kin.arm_qd, buf.qdd, flags],
              outputs=[buf.qd_prev, buf.qdd_prev])  # fmt: skip


def launch_update_potentials(m: TaskModel, d: TaskData, kin: WorldKinematics, flags: wp.array) -> None:
    """``update_potentials``: Φ(s) of the next step, recomputed for the worlds just reset."""
    buf, s = d.rewards, d.stages
    wp.launch(
        rewards.update_potentials,
        dim=buf.phi.shape[0],
        inputs=[m.params, m.weights, flags, buf.phi_next, *kin.task_inputs(), d.draws.target, d.draws.v_req,
                s.stage, s.hold_steps],
        outputs=[buf.phi],
    )  # fmt: skip


def launch_observations(m: TaskModel, d: TaskData, kin: WorldKinematics) -> None:
    """``compute_observations`` into ``d.obs``, then, where the model has observation noise, the noise and the
    advance of its counter."""
    n = d.obs.shape[0]
    wp.launch(
        observations.compute_observations,
        dim=n,
        inputs=[m.params, d.action, kin.arm_q, kin.arm_qd, m.q_limit, *kin.task_inputs(), d.draws.target,
                d.draws.v_req, d.stages.hover_point, d.stages.stage],
        outputs=[d.obs],
    )  # fmt: skip
    if m.obs_noise_std is not None:
        wp.launch(observations.add_observation_noise, dim=n,
                  inputs=[m.params, m.obs_noise_std, d.stages.stage, d.obs_noise_counter], outputs=[d.obs])  # fmt: skip
        wp.launch(observations.advance_noise_counter, dim=1, inputs=[d.obs_noise_counter])


def launch_critic_observations(m: TaskModel, d: TaskData, kin: WorldKinematics) -> None:
    """``compute_critic_observations`` into ``d.critic_obs`` from the policy's ``d.obs``, written first."""
    s = d.stages
    wp.launch(
        observations.compute_critic_observations,
        dim=d.critic_obs.shape[0],
        inputs=[m.params, d.obs, *kin.task_inputs(), s.stage, s.hold_steps, s.frontier, s.frontier_steps,
                d.episode_step],
        outputs=[d.critic_obs],
    )  # fmt: skip


def launch_teacher_observations(d: TaskData, kin: WorldKinematics) -> None:
    """``compute_teacher_observations`` into ``d.teacher_obs``: the state the step ends in, for a teacher."""
    s, dr = d.stages, d.draws
    wp.launch(
        observations.compute_teacher_observations,
        dim=d.teacher_obs.shape[0],
        inputs=[kin.arm_q, kin.arm_qd, kin.tray_pos, kin.tray_vel, kin.ball_pos, kin.ball_vel, d.action, s.stage,
                d.episode_step, s.hover_point, dr.target, dr.launch_point, dr.ball_vel, dr.gravity],
        outputs=[d.teacher_obs],
    )  # fmt: skip
