"""Every section of the env together (``nonprehensile.task.env.Env``), and the env training runs."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from nonprehensile.config.checks import ConfigError
from nonprehensile.config.sim import ContactConfig, ControlConfig, SimConfig
from nonprehensile.config.task import ObservationConfig, RewardConfig, TaskConfig, TerminationConfig
from nonprehensile.config.throw import RandomizationConfig, ThrowConfig
from nonprehensile.layout import NUM_STAGES, STAGE_LABELS, Stage


@dataclass(frozen=True, kw_only=True)
class EnvConfig:
    """Every section of one env (``nonprehensile.task.env.Env``), and the noise and curriculum of training."""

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

    def __post_init__(self) -> None:
        # the sections check themselves; the rule across sections (stage budgets vs holds) waits for validate(),
        # so that --set can change both one after the other
        self._check_fields()

    def validate(self) -> None:
        """The rule across sections; the sections and this config's own fields were checked when made."""
        budget = self.termination.stage_budget_steps
        for stage, held in (
            (Stage.HOVER, self.task.hover_steps),
            (Stage.HOVER_AT_TARGET, self.task.target_hover_steps),
        ):
            if budget[stage] <= held:
                raise ConfigError(
                    f"env.termination.stage_budget_steps: {STAGE_LABELS[stage]} gets {budget[stage]} steps but must be "
                    f"held for {held}"
                )

    def _check_fields(self) -> None:
        if not (np.isfinite(self.action_noise_std) and self.action_noise_std >= 0.0):
            raise ConfigError(f"env.action_noise_std: must be >= 0, got {self.action_noise_std}")
        if self.sim.solver != "mujoco":
            # Featherstone is there for gradients through short scene rollouts; it has no calibrated ball contact
            raise ConfigError(f"env.sim.solver: the task env needs 'mujoco', got {self.sim.solver!r}")
        if not 0.0 <= self.mid_task_share <= 1.0:
            raise ConfigError(f"env.mid_task_share: must lie in [0, 1], got {self.mid_task_share}")
        if not self.mid_task_stages or any(not 0 < s < NUM_STAGES for s in self.mid_task_stages):
            raise ConfigError(f"env.mid_task_stages: need stage ids in 1..{NUM_STAGES - 1}, got {self.mid_task_stages}")


TRAINING_ACTION_NOISE = 0.05
"""Std of the action noise in training, in action units (5% of a full joint-rate command)."""
TRAINING_MID_TASK_SHARE = 0.3
"""``train``'s curriculum share (``EnvConfig.mid_task_share``) when neither ``--mid-task-share`` nor a resumed run
gives one."""


def training_config(robot: str = "iiwa7", *, mid_task_share: float = 0.0, gamma: float = 0.999) -> EnvConfig:
    """The env config ``train`` (and ``bench``) runs: the defaults for ``robot`` with observation and action noise
    on (as in the paper, III-C), the curriculum share of mid-task starts, and the reward shaping's γ set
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
