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

from dataclasses import dataclass

import newton
import numpy as np
import torch
import warp as wp

from nonprehensile.config import ConfigError, EnvConfig
from nonprehensile.kernels import reset as reset_k
from nonprehensile.kernels import rewards as reward_k
from nonprehensile.kernels import task as task_k
from nonprehensile.kernels import terminations as term_k
from nonprehensile.kernels import world as world_k
from nonprehensile.kernels.task import TaskData
from nonprehensile.layout import ACTION_DIM, STAGE_LABELS
from nonprehensile.sim import throwback, throws
from nonprehensile.sim.scene import Scene


@dataclass(frozen=True)
class TaskViews:
    """The task's buffers as torch views of ``TaskData`` (zero-copy, on the env's device, one row per world): what
    tools read of the task between steps. Current after ``reset`` and every ``step``; worlds that end in a step are
    reset inside it, so ``stage_prev``, ``completed``, ``throw_result`` and the ends (``cause``, ``success``,
    ``done``, ``time_out``) describe the ending step while ``stage``, ``hover_point``, the draws and
    ``episode_step`` describe the new episode, and ``last_*`` the episode that ended last in each world."""

    obs: torch.Tensor
    """(N, 52), the policy's observation (``layout.OBS``)."""
    critic_obs: torch.Tensor
    """(N, 67), the critic's (``layout.CRITIC_OBS``)."""
    teacher_obs: torch.Tensor
    """(N, 50), a teacher's: the true state and the episode's task, unscaled (``layout.TEACHER_OBS``)."""
    actions_in: torch.Tensor
    """(N, 7), the actions ``step`` was given."""
    reward: torch.Tensor
    reward_terms: torch.Tensor
    """(N, NUM_TERMS), each term's raw value (``Env.term_names``)."""
    done: torch.Tensor
    """(N,) int32 flags; so are ``time_out`` and ``success``."""
    time_out: torch.Tensor
    success: torch.Tensor
    cause: torch.Tensor
    """(N,) int32, the end's cause (``kernels.terminations.Termination``; 0 while the episode goes on)."""
    stage: torch.Tensor
    """(N,) int32, the stage (``layout.Stage``)."""
    hover_point: torch.Tensor
    """(N, 3), the point H's hold keeps the ball over."""
    stage_prev: torch.Tensor
    completed: torch.Tensor
    """(N,) int32, the stage completed this step (-1: none)."""
    throw_result: torch.Tensor
    episode_step: torch.Tensor
    target: torch.Tensor
    """(N, 3), the episode's draws: the carry's target, where the ball was thrown from, its launch velocity, the
    throw-back velocity asked for, gravity."""
    launch_point: torch.Tensor
    launch_velocity: torch.Tensor
    v_req: torch.Tensor
    gravity: torch.Tensor
    last_threw: torch.Tensor
    last_throw_landing: torch.Tensor
    last_throw_distance: torch.Tensor
    last_throw_short: torch.Tensor

    @classmethod
    def of(cls, d: TaskData) -> TaskViews:
        t, s, e, c, dr = wp.to_torch, d.stages, d.events, d.counters, d.draws
        return cls(
            obs=t(d.obs), critic_obs=t(d.critic_obs), teacher_obs=t(d.teacher_obs), actions_in=t(d.actions_in),
            reward=t(d.rewards.reward),
            reward_terms=t(d.rewards.reward_terms), done=t(d.ends.done), time_out=t(d.ends.time_out),
            success=t(d.ends.success), cause=t(d.ends.cause), stage=t(s.stage), hover_point=t(s.hover_point),
            stage_prev=t(e.stage_prev), completed=t(e.completed), throw_result=t(e.throw_result),
            episode_step=t(d.episode_step), target=t(dr.target), launch_point=t(dr.launch_point),
            launch_velocity=t(dr.ball_vel), v_req=t(dr.v_req), gravity=t(dr.gravity), last_threw=t(c.last_threw),
            last_throw_landing=t(c.last_throw_landing), last_throw_distance=t(c.last_throw_distance),
            last_throw_short=t(c.last_throw_short),
        )  # fmt: skip


class Env:
    """N worlds of the task (the module docstring has the contract). What tools read (``SURFACE``): the step's
    contract, ``views`` (``TaskViews``: the task's buffers as torch views), ``scene`` (the simulated world: its
    ``views`` and ``kin`` after the step, ``kernels/world.py``), ``release`` (the robot's release reference,
    ``throwback.ReleaseReference``), ``cfg`` and the labels. The task's model and data (``model``, ``data``:
    ``kernels/task.py``) are the env's own; tests/test_structure.py holds that no tool reads them."""

    SURFACE = ("num_envs", "device", "seed", "cfg", "control_dt", "episode_length_s", "scene", "views", "release",
               "critic_obs", "graph", "solver_pools", "reset", "step", "capture", "episode_counters", "stage_labels",
               "term_names", "info_vector_names", "end_count_labels")  # fmt: skip
    term_names = reward_k.TERM_NAMES
    info_vector_names = {"reward_terms": tuple(f"reward/{name}" for name in reward_k.TERM_NAMES)}
    end_count_labels = term_k.END_COUNT_LABELS
    stage_labels = STAGE_LABELS

    def __init__(self, num_envs: int, device: str | None = None, seed: int = 0, config: EnvConfig | None = None):
        self.cfg = cfg = config or EnvConfig()
        cfg.validate()
        self.scene = sc = Scene(num_envs, device=device, sim=cfg.sim, control=cfg.control, contact=cfg.contact)
        for name in ("ball_radius", "tray_radius"):
            if not np.isclose(getattr(cfg.task, name), getattr(sc, name)):
                raise ConfigError(
                    f"env.task.{name}: {getattr(cfg.task, name)} differs from the robot model's {getattr(sc, name)}"
                )
        self.num_envs = n = sc.num_worlds
        self.wp_device = sc.device
        self.device = torch.device(str(self.wp_device))
        self.seed = int(seed)
        self.graph = None
        if self.wp_device.is_cuda:
            # PyTorch works on Warp's stream: the policy, the env's buffers and the captured step stay in order
            # without a sync, and the capture is not on the legacy default stream (which cannot be captured).
            torch.cuda.set_stream(wp.stream_to_torch(self.wp_device.stream))
        with wp.ScopedDevice(self.wp_device):
            self.release = throwback.release_reference(sc.robot.name)
            self.sampler = throws.ResetSampler(sc.robot, n, seed=self.seed, contact=cfg.contact,
                                               randomization=cfg.randomization, throw=cfg.throw,
                                               device=self.wp_device)  # fmt: skip
            q_lim, qd_lim, _ = sc.robot.limits()
            self.model = task_k.TaskModel.build(cfg, q_lim, qd_lim, self.release.point, _nominal_ball(sc),
                                                self.sampler.params, self.seed, self.wp_device)  # fmt: skip
            self.data = task_k.TaskData.allocate(n, sc, self.sampler.reset_count, self.wp_device)
        self.views = TaskViews.of(self.data)

    @property
    def control_dt(self) -> float:
        return self.cfg.sim.control_dt

    @property
    def episode_length_s(self) -> float:
        return self.cfg.termination.time_out_steps * self.control_dt

    @property
    def critic_obs(self) -> torch.Tensor:
        """(N, 67), the critic's observation of the state ``obs`` shows (``layout.CRITIC_OBS``)."""
        return self.views.critic_obs

    @property
    def solver_pools(self) -> tuple[int, int]:
        """(contacts of all worlds, constraint rows per world) that MuJoCo Warp has room for."""
        mjd = self.scene.solver.mjw_data
        return int(mjd.naconmax), int(mjd.njmax)

    # --- the step -----------------------------------------------------------------------------------

    def _reset_worlds(self, flags: wp.array) -> None:
        """Draw, write and settle the worlds whose flag is set (launches only)."""
        sc, m, d = self.scene, self.model, self.data
        self.sampler.launch(flags, d.draws)
        task_k.launch_apply_world_resets(m, d, sc, flags)
        newton.eval_fk(sc.model, sc.state_0.joint_q, sc.state_0.joint_qd, sc.state_0)
        task_k.launch_place_mid_task_starts(m, d, sc, flags)
        sc.solver.reset(sc.state_0, d.world_mask, flags=newton.StateFlags.NONE)
        sc.read_state()
        task_k.launch_reset_stages(d, sc.kin, flags)

    def _observe(self, flags: wp.array) -> None:
        m, d, kin = self.model, self.data, self.scene.kin
        task_k.launch_update_joint_history(d, kin, flags)
        task_k.launch_update_potentials(m, d, kin, flags)
        task_k.launch_observations(m, d, kin)
        task_k.launch_critic_observations(m, d, kin)
        task_k.launch_teacher_observations(d, kin)

    def _simulate(self) -> None:
        """The one place the launch order of a control step is written (the kernels' docstrings refer here)."""
        sc, m, d = self.scene, self.model, self.data
        task_k.launch_prepare_actions(m, d)
        sc.simulate()
        world_k.launch_track_solver_pools(sc.solver.mjw_data, d.counters.solver_peak)
        task_k.launch_update_stages(m, d, sc.kin)
        task_k.launch_evaluate_terminations(m, d, sc.kin)
        task_k.launch_compute_rewards(m, d, sc.kin)
        task_k.launch_count_episode_ends(d)
        self._reset_worlds(d.ends.done)
        self._observe(d.ends.done)

    # --- public API ---------------------------------------------------------------------------------

    def reset(self) -> torch.Tensor:
        """Reset every world (new draws) and return the first observations (N, 52)."""
        # capture first: the warm-up step that loads every module before the capture is then undone here
        self.capture()
        with wp.ScopedDevice(self.wp_device):
            self._reset_worlds(self.data.all_worlds)
            self._observe(self.data.all_worlds)
        return self.views.obs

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
        v = self.views
        v.actions_in.copy_(actions)
        with wp.ScopedDevice(self.wp_device):
            if self.graph is not None:
                wp.capture_launch(self.graph)
            else:
                self._simulate()
        info = {"reward_terms": v.reward_terms.mean(dim=0)}
        return v.obs, v.reward, v.done.bool(), v.time_out.bool(), info

    def episode_counters(self) -> dict[str, torch.Tensor]:
        """Cumulative device counters since construction: episode ends by cause (``end_count``, labels in
        ``end_count_labels``), episodes that reached each stage (``reached``, C…TB), the sum of the thrown-back
        balls' distance towards the thrower and their count, and the peak use of MuJoCo Warp's pools
        (``solver_peak``: the most contacts of all worlds at once, the most constraint rows of a world; their room is
        ``solver_pools``)."""
        t, c = wp.to_torch, self.data.counters
        return {
            "end_count": t(c.end_count),
            "reached": t(c.reached),
            "throw_distance_sum": t(c.throw_distance_sum),
            "throw_count": t(c.throw_count),
            "solver_peak": t(c.solver_peak),
        }


def _nominal_ball(sc: Scene) -> reset_k.NominalBall:
    """The ball's nominal MuJoCo constants (the reset scales them with the drawn mass)."""
    mjw = sc.solver.mjw_model
    return reset_k.NominalBall(
        mass=float(sc.model.body_mass.numpy()[sc.ball_body]),
        inertia=wp.vec3(*mjw.body_inertia.numpy()[0, sc.mjc_ball_body]),
        invweight=wp.vec2(*mjw.body_invweight0.numpy()[0, sc.mjc_ball_body]),
        mjc_body=sc.mjc_ball_body,
    )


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
