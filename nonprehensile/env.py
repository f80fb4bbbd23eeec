"""The six-stage task as a vectorized environment: ``reset()`` and ``step(actions)`` on N worlds.

Contract (rsl_rl / Isaac Lab style), all torch tensors on ``env.device``:

    obs = env.reset()                                         # (N, 52)
    obs, reward, done, time_out, info = env.step(actions)     # actions (N, 7) in [-1, 1] (clipped here)

``done`` = terminated | time-out | success. Worlds that are done are reset inside the step and ``obs``
holds their new episode's first observation. ``time_out`` marks the episodes cut by the 10 s limit
(bootstrap them). The returned tensors are views of buffers that the next step overwrites.
``info["reward_terms"]`` is the per-term mean over worlds this step (names in ``env.term_names``);
episode statistics accumulate on the device (``env.episode_counters()``), read once per iteration.

One step is launches only: action noise and clip, 2 physics steps (impacts, impedance law, solver),
state read-out, stage machine, terminations, rewards, the reset of finished worlds (draws, state,
per-world physics parameters, MuJoCo buffers), observations. On CUDA it is one captured graph.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import newton
import numpy as np
import torch
import warp as wp

from nonprehensile import throws
from nonprehensile.config import (
    ConfigError,
    ContactConfig,
    ControlConfig,
    ObservationConfig,
    RandomizationConfig,
    RewardConfig,
    SimConfig,
    TaskConfig,
    TerminationConfig,
    ThrowConfig,
)
from nonprehensile.kernels import control as control_k
from nonprehensile.kernels import observations as obs_k
from nonprehensile.kernels import reset as reset_k
from nonprehensile.kernels import rewards as reward_k
from nonprehensile.kernels import stages as stage_k
from nonprehensile.kernels import task_math
from nonprehensile.kernels import terminations as term_k
from nonprehensile.kernels import world as world_k
from nonprehensile.layout import ACTION_DIM, NUM_STAGES, OBS_DIM, STAGE_LABELS, Stage
from nonprehensile.scene import Scene


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    sim: SimConfig = field(default_factory=SimConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    contact: ContactConfig = field(default_factory=ContactConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    termination: TerminationConfig = field(default_factory=TerminationConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    observation: ObservationConfig = field(default_factory=ObservationConfig)
    randomization: RandomizationConfig = field(default_factory=RandomizationConfig)
    throw: ThrowConfig = field(default_factory=ThrowConfig)
    action_noise_std: float = 0.0
    """Std of Gaussian noise added to the policy's actions before the clip to [-1, 1]; 0 disables (training
    uses ``TRAINING_ACTION_NOISE``)."""
    mid_task_share: float = 0.0
    """Curriculum: share of episodes that start with the ball resting on the tray in a later stage
    (``mid_task_stages``) instead of with a throw. Training may use it; ``eval`` always throws (0)."""
    mid_task_stages: tuple[int, ...] = (int(Stage.STABILIZE), int(Stage.MOVE_TO_TARGET),
                                         int(Stage.HOVER_AT_TARGET), int(Stage.THROW_BACK))  # fmt: skip
    """Stages a curriculum start is drawn from, uniformly."""

    def validate(self) -> None:
        for part in (self.sim, self.control, self.contact, self.task, self.termination, self.reward,
                     self.observation, self.randomization, self.throw):  # fmt: skip
            part.validate()
        if not (np.isfinite(self.action_noise_std) and self.action_noise_std >= 0.0):
            raise ConfigError(f"action_noise_std: must be >= 0, got {self.action_noise_std}")
        if self.sim.solver != "mujoco":
            # Featherstone is there for gradients through short scene rollouts; it has no calibrated ball contact
            raise ConfigError(f"sim.solver: the task env needs 'mujoco', got {self.sim.solver!r}")
        if not 0.0 <= self.mid_task_share <= 1.0:
            raise ConfigError(f"mid_task_share: must lie in [0, 1], got {self.mid_task_share}")
        if not self.mid_task_stages or any(not 0 < s < NUM_STAGES for s in self.mid_task_stages):
            raise ConfigError(f"mid_task_stages: need stage ids in 1..{NUM_STAGES - 1}, got {self.mid_task_stages}")
        budget = self.termination.stage_budget_steps
        for stage, held in (
            (Stage.HOVER, self.task.hover_steps),
            (Stage.HOVER_AT_TARGET, self.task.target_hover_steps),
        ):
            if budget[stage] <= held:
                raise ConfigError(
                    f"terminations.stage_budget_steps: {STAGE_LABELS[stage]} gets {budget[stage]} steps but must be "
                    f"held for {held}"
                )


TRAINING_ACTION_NOISE = 0.05
"""Std of the action noise in training, in action units (5% of a full joint-rate command)."""


def training_config(robot: str = "iiwa7", *, mid_task_share: float = 0.0, gamma: float = 0.995) -> EnvConfig:
    """The env config ``train`` (and ``bench``) runs: the defaults for ``robot`` with observation and action noise
    on (SPEC section 5, as in the paper), the curriculum share of mid-task starts, and the reward shaping's γ set
    to the learner's (it must match for the shaping to leave the best policy unchanged)."""
    cfg = EnvConfig()
    return replace(
        cfg,
        sim=replace(cfg.sim, robot=robot),
        observation=replace(cfg.observation, noise_scale=1.0),
        reward=replace(cfg.reward, gamma=gamma),
        action_noise_std=TRAINING_ACTION_NOISE,
        mid_task_share=mid_task_share,
    )


class Env:
    def __init__(self, num_envs: int, device: str | None = None, seed: int = 0, config: EnvConfig | None = None):
        self.cfg = cfg = config or EnvConfig()
        cfg.validate()
        self.scene = Scene(num_envs, device=device, sim=cfg.sim, control=cfg.control, contact=cfg.contact)
        for name in ("ball_radius", "tray_radius"):
            if not np.isclose(getattr(cfg.task, name), getattr(self.scene, name)):
                raise ConfigError(
                    f"task.{name}: {getattr(cfg.task, name)} differs from the robot model's {getattr(self.scene, name)}"
                )
        self.num_envs = n = self.scene.num_worlds
        self.wp_device = self.scene.device
        self.device = torch.device(str(self.wp_device))
        self.seed = int(seed)
        self.control_dt = cfg.sim.control_dt
        self.episode_length_s = cfg.termination.time_out_steps * self.control_dt
        self.term_names = reward_k.TERM_NAMES
        self.info_vector_names = {"reward_terms": tuple(f"reward/{name}" for name in reward_k.TERM_NAMES)}
        self.end_count_labels = term_k.END_COUNT_LABELS
        self.graph = None
        if self.wp_device.is_cuda:
            # PyTorch works on Warp's stream: the policy, the env's buffers and the captured step stay in order
            # without a sync, and the capture is not on the legacy default stream (which cannot be captured).
            torch.cuda.set_stream(wp.stream_to_torch(self.wp_device.stream))
        with wp.ScopedDevice(self.wp_device):
            self._allocate(n)

    # --- buffers ------------------------------------------------------------------------------------

    def _allocate(self, n: int) -> None:
        cfg, sc = self.cfg, self.scene
        i32 = wp.int32

        def zeros_i(size=n):
            return wp.zeros(size, dtype=i32)

        self.params = task_math.make_task_params(
            cfg.task, cfg.termination, cfg.reward, cfg.observation, control_dt=self.control_dt
        )
        self.weights = reward_k.make_reward_weights(cfg.reward, self.wp_device)
        q_lim, qd_lim, _ = sc.robot.limits()
        self.q_limit = wp.array(q_lim, dtype=wp.float32)
        self.qd_limit = wp.array(qd_lim, dtype=wp.float32)

        # reset draws (kernels/randomize.py through throws.ResetSampler)
        self.sampler = throws.ResetSampler(sc.robot, n, seed=self.seed, contact=cfg.contact,
                                           randomization=cfg.randomization, throw=cfg.throw, task=cfg.task,
                                           control=cfg.control, control_dt=self.control_dt,
                                           device=self.wp_device)  # fmt: skip
        self.draws = throws.ResetDraws.allocate(n, self.wp_device)
        self.world_mask = wp.zeros(n + 1, dtype=wp.bool)
        self.start_stage = zeros_i()
        self.start_choices = wp.array(np.asarray(cfg.mid_task_stages, np.int32), dtype=wp.int32)

        # task state
        self.actions_in = wp.zeros((n, ACTION_DIM), dtype=wp.float32)
        self.prev_action = wp.zeros((n, ACTION_DIM), dtype=wp.float32)
        self.episode_step = zeros_i()
        self.stage = zeros_i()
        self.hold_steps = zeros_i()
        self.hover_point = wp.zeros(n, dtype=wp.vec3)
        self.completed_mask = zeros_i()
        self.frontier = zeros_i()
        self.frontier_steps = zeros_i()
        self.stage_prev = zeros_i()
        self.completed = zeros_i()
        self.first_completion = zeros_i()
        self.reverted = zeros_i()
        self.throw_result = zeros_i()
        self.throw_miss = wp.full(n, -1.0, dtype=wp.float32)
        self.cause = zeros_i()
        self.terminated = zeros_i()
        self.time_out = zeros_i()
        self.success = zeros_i()
        self.done = zeros_i()
        self.qd_prev = wp.zeros((n, 7), dtype=wp.float32)
        self.qdd_prev = wp.zeros((n, 7), dtype=wp.float32)
        self.qdd = wp.zeros((n, 7), dtype=wp.float32)
        self.reward_terms = wp.zeros((n, reward_k.NUM_TERMS), dtype=wp.float32)
        self.reward = wp.zeros(n, dtype=wp.float32)
        self.phi = wp.zeros(n, dtype=wp.float32)
        self.phi_next = wp.zeros(n, dtype=wp.float32)
        self.obs = wp.zeros((n, OBS_DIM), dtype=wp.float32)
        self.noise_counter = zeros_i(1)
        self.action_noise_counter = zeros_i(1)
        self.obs_noise_std = wp.array(obs_k.noise_std_per_value(cfg.observation, q_lim), dtype=wp.float32)
        self.obs_noise_on = bool(np.any(self.obs_noise_std.numpy() > 0.0))
        # cumulative episode statistics
        self.end_count = zeros_i(term_k.NUM_END_COUNTS)
        self.reached_count = zeros_i(NUM_STAGES)
        self.throw_miss_sum = wp.zeros(1, dtype=wp.float32)
        self.throw_count = zeros_i(1)
        self.last_throw_miss = wp.full(n, -1.0, dtype=wp.float32)
        self.solver_peak = zeros_i(2)
        mjd = sc.solver.mjw_data
        self.solver_pools = (int(mjd.naconmax), int(mjd.njmax))
        """(contacts of all worlds, constraint rows per world) that MuJoCo Warp has room for."""

        # the ball's nominal MuJoCo constants (the reset scales them with the drawn mass)
        self.mjw = sc.solver.mjw_model
        self.mjc_ball_body = sc.mjc_ball_body
        self.ball_inertia0 = wp.vec3(*self.mjw.body_inertia.numpy()[0, self.mjc_ball_body])
        self.ball_invweight0 = wp.vec2(*self.mjw.body_invweight0.numpy()[0, self.mjc_ball_body])
        self.ball_mass0 = float(sc.model.body_mass.numpy()[sc.ball_body])

        t = wp.to_torch
        self._obs_t = t(self.obs)
        self._reward_t = t(self.reward)
        self._done_t = t(self.done)
        self._time_out_t = t(self.time_out)
        self._actions_in_t = t(self.actions_in)
        self._reward_terms_t = t(self.reward_terms)
        self.stage_t = t(self.stage)
        self.cause_t = t(self.cause)
        self.success_t = t(self.success)
        self.throw_miss_t = t(self.throw_miss)
        self.last_throw_miss_t = t(self.last_throw_miss)
        """(N,) closest approach of the thrown-back flight to the launch point in each world's last finished
        episode, m (−1: no throw); ``throw_miss_t`` is the live value, cleared when the world resets."""
        self.target_t = t(self.draws.target)
        self.launch_point_t = t(self.draws.ball_pos)
        self.v_req_t = t(self.draws.v_req)
        self.episode_step_t = t(self.episode_step)

    # --- the step -----------------------------------------------------------------------------------

    def _reset_worlds(self, flags: wp.array) -> None:
        """Draw, write and settle the worlds whose flag is set (launches only)."""
        sc, n = self.scene, self.num_envs
        self.sampler.launch(flags, self.draws)
        d = self.draws
        mjw, s = self.mjw, sc.state_0
        wp.launch(
            reset_k.apply_world_resets,
            dim=n,
            inputs=[flags, d.joint_q0, d.ball_pos, d.ball_vel, d.restitution, d.friction, d.ball_mass_scale,
                    d.gravity, self.ball_mass0, self.ball_inertia0, self.ball_invweight0, sc.layout,
                    self.mjc_ball_body],
            outputs=[s.joint_q, s.joint_qd, sc.joint_target, sc.action, self.prev_action, self.episode_step,
                     sc.restitution, sc.friction, sc.ball_mass, sc.gravity, self.world_mask, mjw.opt.gravity,
                     mjw.body_mass, mjw.body_subtreemass, mjw.body_inertia, mjw.body_invweight0],
        )  # fmt: skip
        newton.eval_fk(sc.model, s.joint_q, s.joint_qd, s)
        wp.launch(
            reset_k.place_mid_task_starts,
            dim=n,
            inputs=[flags, self.cfg.mid_task_share, self.seed, self.sampler.reset_count, self.start_choices,
                    sc.layout, s.body_q, self.cfg.task.ball_radius, self.sampler.params],
            outputs=[self.start_stage, s.joint_q, s.joint_qd, d.target],
        )  # fmt: skip
        sc.solver.reset(s, self.world_mask, flags=newton.StateFlags.NONE)
        sc.read_state()
        wp.launch(
            stage_k.reset_stages,
            dim=n,
            inputs=[flags, sc.ball_pos, self.start_stage],
            outputs=[self.stage, self.hold_steps, self.hover_point, self.completed_mask, self.frontier,
                     self.frontier_steps, self.throw_miss],
        )  # fmt: skip

    def _task_inputs(self) -> list:
        sc = self.scene
        return [sc.tray_pos, sc.tray_quat, sc.tray_vel, sc.ball_pos, sc.ball_vel]

    def _observe(self, reset_flags: wp.array) -> None:
        sc, n = self.scene, self.num_envs
        wp.launch(reward_k.update_joint_history, dim=(n, 7), inputs=[sc.joint_vel, self.qdd, reset_flags],
                  outputs=[self.qd_prev, self.qdd_prev])  # fmt: skip
        wp.launch(reward_k.update_potentials, dim=n,
                  inputs=[self.params, self.weights, reset_flags, self.phi_next, *self._task_inputs(),
                          self.draws.target, self.draws.v_req, self.stage, self.hold_steps],
                  outputs=[self.phi])  # fmt: skip
        wp.launch(
            obs_k.compute_observations,
            dim=n,
            inputs=[self.params, sc.action, sc.joint_pos, sc.joint_vel, self.q_limit, *self._task_inputs(),
                    self.draws.target, self.draws.v_req, self.hover_point, self.stage],
            outputs=[self.obs],
        )  # fmt: skip
        if self.obs_noise_on:
            wp.launch(obs_k.add_observation_noise, dim=n,
                      inputs=[self.params, self.obs_noise_std, self.stage, self.noise_counter],
                      outputs=[self.obs])  # fmt: skip
            wp.launch(obs_k.advance_noise_counter, dim=1, inputs=[self.noise_counter])

    def _simulate(self) -> None:
        sc, n = self.scene, self.num_envs
        wp.launch(control_k.prepare_actions, dim=(n, ACTION_DIM),
                  inputs=[self.actions_in, self.cfg.action_noise_std, self.seed + 7919, self.action_noise_counter],
                  outputs=[sc.action, self.episode_step, self.prev_action])  # fmt: skip
        if self.cfg.action_noise_std > 0.0:
            wp.launch(obs_k.advance_noise_counter, dim=1, inputs=[self.action_noise_counter])
        sc.simulate()
        mjd = sc.solver.mjw_data
        wp.launch(world_k.track_solver_pools, dim=n, inputs=[mjd.nacon, mjd.nefc], outputs=[self.solver_peak])
        wp.launch(
            stage_k.update_stages,
            dim=n,
            inputs=[self.params, *self._task_inputs(), self.draws.target, self.draws.ball_pos,
                    self.draws.v_req, self.draws.v_req_capped, sc.gravity, self.stage, self.hold_steps,
                    self.hover_point, self.completed_mask, self.frontier, self.frontier_steps],
            outputs=[self.stage_prev, self.completed, self.first_completion, self.reverted, self.throw_result,
                     self.throw_miss],
        )  # fmt: skip
        wp.launch(
            term_k.evaluate_terminations,
            dim=n,
            inputs=[self.params, sc.joint_pos, sc.joint_vel, self.q_limit, self.qd_limit, *self._task_inputs(),
                    self.stage, self.stage_prev, self.throw_result, self.frontier, self.frontier_steps,
                    self.episode_step],
            outputs=[self.cause, self.terminated, self.time_out, self.success, self.done, self.end_count],
        )  # fmt: skip
        wp.launch(
            reward_k.compute_rewards,
            dim=n,
            inputs=[self.params, self.weights, sc.joint_pos, sc.joint_vel, self.qd_prev, self.qdd_prev,
                    self.q_limit, self.qd_limit, sc.action, self.prev_action, *self._task_inputs(),
                    self.draws.target, self.draws.v_req, self.stage, self.hold_steps, self.stage_prev, self.completed,
                    self.first_completion, self.reverted, self.terminated, self.success, self.cause, self.phi],
            outputs=[self.reward_terms, self.reward, self.phi_next, self.qdd],
        )  # fmt: skip
        wp.launch(
            reset_k.count_episode_ends,
            dim=n,
            inputs=[self.done, self.completed_mask, self.throw_miss, NUM_STAGES],
            outputs=[self.reached_count, self.throw_miss_sum, self.throw_count, self.last_throw_miss],
        )
        self._reset_worlds(self.done)
        self._observe(self.done)

    # --- public API ---------------------------------------------------------------------------------

    def reset(self) -> torch.Tensor:
        """Reset every world (new draws) and return the first observations (N, 52)."""
        # capture first: the warm-up step that loads every module before the capture is then undone here
        self.capture()
        with wp.ScopedDevice(self.wp_device):
            ones = wp.ones(self.num_envs, dtype=wp.int32)
            self._reset_worlds(ones)
            self._observe(ones)
        return self._obs_t

    def capture(self) -> None:
        """Record ``step`` as one graph: a CUDA graph on the GPU, Warp's CPU graph on the CPU (which replays the
        launches without Python's per-launch cost, about 10× faster at 32 worlds). Neither kind of capture runs
        the launches it records."""
        if self.graph is not None:
            return
        check_capturable(self.wp_device)
        with wp.ScopedDevice(self.wp_device):
            self._simulate()  # loads every module before the capture
            with wp.ScopedCapture() as cap:
                self._simulate()
            self.graph = cap.graph

    def step(self, actions: torch.Tensor):
        if actions.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(f"actions must have shape ({self.num_envs}, {ACTION_DIM}), got {tuple(actions.shape)}")
        self._actions_in_t.copy_(actions)
        with wp.ScopedDevice(self.wp_device):
            if self.graph is not None:
                wp.capture_launch(self.graph)
            else:
                self._simulate()
        info = {"reward_terms": self._reward_terms_t.mean(dim=0)}
        return self._obs_t, self._reward_t, self._done_t.bool(), self._time_out_t.bool(), info

    def episode_counters(self) -> dict[str, torch.Tensor]:
        """Cumulative device counters since construction: episode ends by cause (``end_count``, labels in
        ``end_count_labels``), episodes that reached each stage (``reached``, C…TB), and the throw-back
        closest-approach sum and count, and the peak use of MuJoCo Warp's pools (``solver_peak``: the most contacts of
        all worlds at once, the most constraint rows of a world; their room is ``solver_pools``)."""
        t = wp.to_torch
        return {
            "end_count": t(self.end_count),
            "reached": t(self.reached_count),
            "throw_miss_sum": t(self.throw_miss_sum),
            "throw_count": t(self.throw_count),
            "solver_peak": t(self.solver_peak),
        }

    @property
    def stage_labels(self) -> tuple[str, ...]:
        return STAGE_LABELS


def check_capturable(device) -> None:
    """ConfigError in one line if a CUDA graph of the step cannot be captured on ``device``: MuJoCo Warp allocates
    inside its step, which a capture records only from CUDA memory pools."""
    device = wp.get_device(device)
    if device.is_cuda and not wp.is_mempool_enabled(device):
        raise ConfigError(
            f"{device}: CUDA memory pools are off, and the step (MuJoCo Warp allocates inside it) can only be captured "
            "as a CUDA graph with them; turn them on (wp.set_mempool_enabled) or use a device that has them"
        )


def make_env(num_envs: int, device: str | None = None, seed: int = 0, config: EnvConfig | None = None) -> Env:
    return Env(num_envs, device=device, seed=seed, config=config)
