"""Training runs: the rollout loop around ``PPO``, run folders, checkpoints, resume, TensorBoard and the live
progress view; ``train`` is what ``nonprehensile train`` calls, ``load_policy`` what play / eval / export use.

Modules: ``runner`` (the loop), ``checkpoint`` (format, atomic writes, compatibility, the trained env config, RNG
state), ``logger`` (episode statistics, counters, the live view), ``signals`` (Ctrl-C and SIGTERM save; exit codes
130 and 143), ``lock`` (one writer per run folder), ``launch`` (flags, run folder, ranks: ``train``).

The env a run trains on keeps the contract of ``nonprehensile.task.vec_env.VecEnv``
(``nonprehensile.task.env.make_env(num_envs, device, seed, config)``; the tests' ``ToyReachEnv``).

A run lives in ``<log_root>/<run-name>/``: ``config.json`` (everything the run was started with, and each resume's
changes), ``train.lock`` while a ``train`` writes there, the
TensorBoard event files, and ``checkpoints/model_<iteration>.pt`` (``iteration`` = iterations completed).
Checkpoint format (a dict, ``torch.save``; loads with ``weights_only=True``)::

    format "nonprehensile-ppo", format_version 1
    layout_version, obs_dim, action_dim, stage_labels      the observation layout it was trained on
    network            NetworkSpec as a dict (sizes, activation, actor output)
    model              the state dict of ActorCritic
    optimizer          {actor, critic}: the state dicts of their two Adams (before: one Adam over every parameter,
                       which ``PPO.load_state_dict`` splits)
    learning_rate, entropy_coef, skipped_updates           schedule and robustness state (critic_learning_rate
                       where ppo.critic_learning_rate gives the critic a rate of its own)
    iteration, target_iterations, env_steps             env_steps: the worlds of all ranks
    ppo_config, runner_config                              the dataclasses as dicts
    env_config         the EnvConfig the run trains on, as a dict (noise, curriculum, γ, every --set env.… in);
                       absent in checkpoints before it: ``trained_env_config`` then rebuilds ``training_config``
    run                {name, seed, num_envs (per rank), device (rank 0's), robot, ranks, mid_task_share,
                        overrides: every --set of the run, a resumed run's first}
    rng                {torch, cuda (list), numpy (tuple, keys as a tensor), python}
    saved_at           ISO time
"""

from nonprehensile.inputs import latest_checkpoint
from nonprehensile.policies import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    IncompatibleCheckpointError,
    check_compatible,
    checkpoint_robot,
    load_policy,
    read_checkpoint,
    trained_env_config,
)
from nonprehensile.train.checkpoint import save_atomic
from nonprehensile.train.launch import (
    TrainOptions,
    TrainSetupError,
    check_train,
    create_env,
    resolve_resume,
    train,
)
from nonprehensile.train.logger import EnvCounters, EpisodeStats
from nonprehensile.train.runner import Runner, TrainResult

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "EnvCounters",
    "EpisodeStats",
    "IncompatibleCheckpointError",
    "Runner",
    "TrainResult",
    "TrainOptions",
    "TrainSetupError",
    "check_compatible",
    "check_train",
    "checkpoint_robot",
    "create_env",
    "latest_checkpoint",
    "load_policy",
    "read_checkpoint",
    "resolve_resume",
    "save_atomic",
    "train",
    "trained_env_config",
]
