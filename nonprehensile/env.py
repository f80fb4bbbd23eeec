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

import newton
import numpy as np
import torch
import warp as wp

from nonprehensile import throwback, throws
from nonprehensile.config import ConfigError, EnvConfig
from nonprehensile.kernels import control as control_k
from nonprehensile.kernels import observations as obs_k
from nonprehensile.kernels import randomize as randomize_k
from nonprehensile.kernels import reset as reset_k
from nonprehensile.kernels import rewards as reward_k
from nonprehensile.kernels import stages as stage_k
from nonprehensile.kernels import task_math
from nonprehensile.kernels import terminations as term_k
from nonprehensile.kernels import world as world_k
from nonprehensile.layout import ACTION_DIM, CRITIC_OBS_DIM, NUM_STAGES, OBS_DIM, STAGE_LABELS
from nonprehensile.scene import Scene


class Env:
    """N worlds of the task (the module docstring has the contract). What tools read between steps, all on the
    device, one row per world:

        scene.kin    WorldKinematics (kernels/world.py): arm, tray and ball after the step
        scene.views  the same as torch views, with the action, joint targets and torques
        draws        ResetDraws (kernels/randomize.py): the episode's draws (launch point, target, v_req, physics)
        stages       StageState (kernels/stages.py): stage, hold count, hover point, completed stages
        events       StageEvents: this step's completion, reversion and throw result
        ends         EpisodeEnds (kernels/terminations.py): cause, terminated, time-out, success, done
        rewards      RewardBuffers (kernels/rewards.py): this step's terms and reward, Φ
        counters     EpisodeCounters (kernels/reset.py): cumulative ends, stages reached, throws

    and as torch views: ``stage_t``, ``cause_t``, ``success_t``, ``target_t``, ``launch_point_t``, ``v_req_t``,
    ``episode_step_t``, and of the episode that ended last in each world ``last_threw_t``, ``last_throw_landing_t``,
    ``last_throw_distance_t``, ``last_throw_short_t``; ``critic_obs`` (N, 67) is the critic's observation of the
    state ``obs`` shows (``layout.CRITIC_OBS``), current after ``reset`` and every ``step``. ``release`` is the
    robot's release reference (``throwback.ReleaseReference``). Worlds that end in a step are reset inside it:
    ``events`` and ``ends`` still describe the ending step, ``stages`` and ``scene.kin`` the new episode."""

    def __init__(self, num_envs: int, device: str | None = None, seed: int = 0, config: EnvConfig | None = None):
        self.cfg = cfg = config or EnvConfig()
        cfg.validate()
        self.scene = Scene(num_envs, device=device, sim=cfg.sim, control=cfg.control, contact=cfg.contact)
        for name in ("ball_radius", "tray_radius"):
            if not np.isclose(getattr(cfg.task, name), getattr(self.scene, name)):
                raise ConfigError(
                    f"env.task.{name}: {getattr(cfg.task, name)} differs from the robot model's "
                    f"{getattr(self.scene, name)}"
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

        self.release = throwback.release_reference(sc.robot.name)
        self.params = task_math.make_task_params(
            cfg.task, cfg.termination, cfg.reward, cfg.observation, control_dt=self.control_dt,
            release_point=self.release.point,
        )  # fmt: skip
        self.weights = reward_k.make_reward_weights(cfg.reward, self.wp_device)
        q_lim, qd_lim, _ = sc.robot.limits()
        self.q_limit = wp.array(q_lim, dtype=wp.float32)
        self.qd_limit = wp.array(qd_lim, dtype=wp.float32)

        # reset draws (kernels/randomize.py through throws.ResetSampler)
        self.sampler = throws.ResetSampler(sc.robot, n, seed=self.seed, contact=cfg.contact,
                                           randomization=cfg.randomization, throw=cfg.throw,
                                           device=self.wp_device)  # fmt: skip
        self.draws = randomize_k.ResetDraws.allocate(n, self.wp_device)
        self.world_mask = wp.zeros(n + 1, dtype=wp.bool)
        self.start_stage = zeros_i()
        self.start_choices = wp.array(np.asarray(cfg.mid_task_stages, np.int32), dtype=wp.int32)

        # task state (kernels/stages.py, terminations.py, rewards.py, reset.py)
        self.actions_in = wp.zeros((n, ACTION_DIM), dtype=wp.float32)
        self.prev_action = wp.zeros((n, ACTION_DIM), dtype=wp.float32)
        self.episode_step = zeros_i()
        self.stages = stage_k.StageState.allocate(n)
        self.events = stage_k.StageEvents.allocate(n)
        self.ends = term_k.EpisodeEnds.allocate(n)
        self.rewards = reward_k.RewardBuffers.allocate(n)
        self.obs = wp.zeros((n, OBS_DIM), dtype=wp.float32)
        self.critic_obs_wp = wp.zeros((n, CRITIC_OBS_DIM), dtype=wp.float32)
        self.noise_counter = zeros_i(1)
        self.action_noise_counter = zeros_i(1)
        self.obs_noise_std = wp.array(obs_k.noise_std_per_value(cfg.observation, q_lim), dtype=wp.float32)
        self.obs_noise_on = bool(np.any(self.obs_noise_std.numpy() > 0.0))
        self.counters = reset_k.EpisodeCounters.allocate(n, NUM_STAGES)
        mjd = sc.solver.mjw_data
        self.solver_pools = (int(mjd.naconmax), int(mjd.njmax))
        """(contacts of all worlds, constraint rows per world) that MuJoCo Warp has room for."""

        # the ball's nominal MuJoCo constants (the reset scales them with the drawn mass)
        mjw = sc.solver.mjw_model
        self.ball0 = reset_k.NominalBall(
            mass=float(sc.model.body_mass.numpy()[sc.ball_body]),
            inertia=wp.vec3(*mjw.body_inertia.numpy()[0, sc.mjc_ball_body]),
            invweight=wp.vec2(*mjw.body_invweight0.numpy()[0, sc.mjc_ball_body]),
            mjc_body=sc.mjc_ball_body,
        )

        t = wp.to_torch
        self._obs_t = t(self.obs)
        self.critic_obs = t(self.critic_obs_wp)
        self._reward_t = t(self.rewards.reward)
        self._done_t = t(self.ends.done)
        self._time_out_t = t(self.ends.time_out)
        self._actions_in_t = t(self.actions_in)
        self._reward_terms_t = t(self.rewards.reward_terms)
        self.stage_t = t(self.stages.stage)
        self.cause_t = t(self.ends.cause)
        self.success_t = t(self.ends.success)
        self.last_threw_t = t(self.counters.last_threw)
        self.last_throw_landing_t = t(self.counters.last_throw_landing)
        self.last_throw_distance_t = t(self.counters.last_throw_distance)
        self.last_throw_short_t = t(self.counters.last_throw_short)
        self.target_t = t(self.draws.target)
        self.launch_point_t = t(self.draws.launch_point)
        self.v_req_t = t(self.draws.v_req)
        self.episode_step_t = t(self.episode_step)

    # --- the step -----------------------------------------------------------------------------------

    def _reset_worlds(self, flags: wp.array) -> None:
        """Draw, write and settle the worlds whose flag is set (launches only)."""
        sc = self.scene
        self.sampler.launch(flags, self.draws)
        reset_k.launch_apply_world_resets(flags, self.draws, self.ball0, sc, self.prev_action, self.episode_step,
                                          self.world_mask)  # fmt: skip
        newton.eval_fk(sc.model, sc.state_0.joint_q, sc.state_0.joint_qd, sc.state_0)
        reset_k.launch_place_mid_task_starts(flags, self.cfg.mid_task_share, self.seed, self.sampler.reset_count,
                                             self.sampler.params, self.start_choices, sc, self.cfg.task.ball_radius,
                                             self.start_stage, self.draws)  # fmt: skip
        sc.solver.reset(sc.state_0, self.world_mask, flags=newton.StateFlags.NONE)
        sc.read_state()
        stage_k.launch_reset_stages(flags, sc.kin.ball_pos, self.start_stage, self.stages, self.events)

    def _observe(self, reset_flags: wp.array) -> None:
        kin = self.scene.kin
        reward_k.launch_update_joint_history(kin, reset_flags, self.rewards)
        reward_k.launch_update_potentials(self.params, self.weights, reset_flags, kin, self.draws, self.stages,
                                          self.rewards)  # fmt: skip
        noise = (self.obs_noise_std, self.noise_counter) if self.obs_noise_on else (None, None)
        obs_k.launch_observations(self.params, self.scene.action, kin, self.q_limit, self.draws, self.stages,
                                  self.obs, *noise)  # fmt: skip
        obs_k.launch_critic_observations(self.params, self.obs, kin, self.stages, self.episode_step,
                                         self.critic_obs_wp)  # fmt: skip

    def _simulate(self) -> None:
        """The one place the launch order of a control step is written (the kernels' docstrings refer here)."""
        sc, kin, c = self.scene, self.scene.kin, self.counters
        control_k.launch_prepare_actions(self.actions_in, self.cfg.action_noise_std, self.seed + 7919,
                                         self.action_noise_counter, sc.action, self.episode_step,
                                         self.prev_action)  # fmt: skip
        sc.simulate()
        world_k.launch_track_solver_pools(sc.solver.mjw_data, c.solver_peak)
        stage_k.launch_update_stages(self.params, kin, self.draws, sc.gravity, self.stages, self.events)
        term_k.launch_evaluate_terminations(self.params, kin, self.q_limit, self.qd_limit, self.stages, self.events,
                                            self.episode_step, self.ends, c.end_count)  # fmt: skip
        reward_k.launch_compute_rewards(self.params, self.weights, kin, self.q_limit, self.qd_limit, sc.action,
                                        self.prev_action, self.draws, self.stages, self.events, self.ends,
                                        self.rewards)  # fmt: skip
        reset_k.launch_count_episode_ends(self.ends, self.stages, self.events, c)
        self._reset_worlds(self.ends.done)
        self._observe(self.ends.done)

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
        ``end_count_labels``), episodes that reached each stage (``reached``, C…TB), the sum of the thrown-back
        balls' distance towards the thrower and their count, and the peak use of MuJoCo Warp's pools
        (``solver_peak``: the most contacts of all worlds at once, the most constraint rows of a world; their room is
        ``solver_pools``)."""
        t, c = wp.to_torch, self.counters
        return {
            "end_count": t(c.end_count),
            "reached": t(c.reached),
            "throw_distance_sum": t(c.throw_distance_sum),
            "throw_count": t(c.throw_count),
            "solver_peak": t(c.solver_peak),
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
