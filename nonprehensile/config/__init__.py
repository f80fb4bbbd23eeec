"""Every knob of nonprehensile, as frozen dataclasses, one per concern, in one file per part of the program:
``sim`` (the simulation, the impedance law, the contact), ``task`` (stages, terminations, rewards,
observations), ``throw`` (randomization and throws), ``env`` (the env's sections together, and training's env),
``sensing`` (the robot cell's sensors and the deployment runner's estimator), ``expert`` (the scripted expert's
gains), ``learning`` (PPO, the distillation,
the network, the training loop), ``overrides`` (``--set``, and configs back from a checkpoint's record);
``checks`` holds the errors and the field checks they share.

Variants are made with ``dataclasses.replace``; a config checks its fields when it is made, naming the field.
Units are SI; "control step" is the 4 ms step at which the policy acts. Import from here: the files are the
layout, not the interface.
"""

from nonprehensile.config.checks import ConfigError, NonprehensileError
from nonprehensile.config.env import (
    TRAINING_ACTION_NOISE,
    TRAINING_MID_TASK_SHARE,
    EnvConfig,
    training_config,
)
from nonprehensile.config.expert import ExpertConfig
from nonprehensile.config.learning import TEACHERS, DistillConfig, NetworkSpec, PPOConfig, RunnerConfig
from nonprehensile.config.overrides import apply_overrides, config_from_dict, parse_overrides
from nonprehensile.config.sensing import SensingConfig
from nonprehensile.config.sim import ContactConfig, ControlConfig, SimConfig
from nonprehensile.config.task import ObservationConfig, RewardConfig, TaskConfig, TerminationConfig
from nonprehensile.config.throw import DEFAULT_GRAVITY, RandomizationConfig, ThrowConfig

__all__ = [
    "DEFAULT_GRAVITY",
    "TEACHERS",
    "TRAINING_ACTION_NOISE",
    "TRAINING_MID_TASK_SHARE",
    "ConfigError",
    "ContactConfig",
    "ControlConfig",
    "DistillConfig",
    "EnvConfig",
    "ExpertConfig",
    "NetworkSpec",
    "NonprehensileError",
    "ObservationConfig",
    "PPOConfig",
    "RandomizationConfig",
    "RewardConfig",
    "RunnerConfig",
    "SensingConfig",
    "SimConfig",
    "TaskConfig",
    "TerminationConfig",
    "ThrowConfig",
    "apply_overrides",
    "config_from_dict",
    "parse_overrides",
    "training_config",
]
