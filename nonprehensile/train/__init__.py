"""Training runs: the rollout loop around ``PPO``, run folders, checkpoints, resume, TensorBoard and the live
progress view; ``train`` is what ``nonprehensile train`` calls, ``load_policy`` what play / eval / export use.

Modules: ``runner`` (the loop), ``checkpoint`` (format, atomic writes, compatibility, RNG state), ``logger``
(episode statistics, counters, the live view), ``signals`` (Ctrl-C and SIGTERM save), ``launch`` (flags, device,
run folder, ranks: ``train``).

The env contract (``nonprehensile.env.make_env(num_envs, device, seed, config)``; the tests' ``ToyReachEnv``)::

    env.num_envs, env.device                   int, torch.device
    env.reset() -> obs                         (N, 52) float32
    env.step(actions (N, 7)) -> obs, reward (N,), done (N,) bool, time_out (N,) bool, info
        done = terminated | time_out | success; done worlds are already reset and obs is their new first
        observation; the tensors are views overwritten by the next step. info: 0-dim tensors or numbers
        ("reward/<term>", "stage_reached/<stage>", "success", "termination/<cause>"), all optional; an
        optional info["final_obs"] (N, 52) bootstraps the time-outs from where they were cut off.
    env.close()                                optional

A run lives in ``<log_root>/<run-name>/``: ``config.json`` (everything the run was started with), the
TensorBoard event files, and ``checkpoints/model_<iteration>.pt`` (``iteration`` = iterations completed).
Checkpoint format (a dict, ``torch.save``; loads with ``weights_only=True``)::

    format "nonprehensile-ppo", format_version 1
    layout_version, obs_dim, action_dim, stage_labels      the observation layout it was trained on
    network            NetworkSpec as a dict (sizes, activation, actor output)
    model, optimizer   state dicts of ActorCritic and Adam
    learning_rate, entropy_coef, skipped_updates           schedule and robustness state
    iteration, target_iterations, env_steps             env_steps: the worlds of all ranks
    ppo_config, runner_config                              the dataclasses as dicts
    run                {name, seed, num_envs (per rank), device (rank 0's), robot, ranks}
    rng                {torch, cuda (list), numpy (tuple, keys as a tensor), python}
    saved_at           ISO time
"""

from nonprehensile.train.checkpoint import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    IncompatibleCheckpointError,
    check_compatible,
    latest_checkpoint,
    load_policy,
    read_checkpoint,
    save_atomic,
)
from nonprehensile.train.launch import (
    CPU_DEFAULT_ENVS,
    GPU_DEFAULT_ENVS,
    TrainSetupError,
    check_train,
    create_env,
    resolve_device,
    resolve_resume,
    train,
)
from nonprehensile.train.logger import EnvCounters, EpisodeStats
from nonprehensile.train.runner import Runner, TrainResult

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CPU_DEFAULT_ENVS",
    "GPU_DEFAULT_ENVS",
    "CheckpointError",
    "EnvCounters",
    "EpisodeStats",
    "IncompatibleCheckpointError",
    "Runner",
    "TrainResult",
    "TrainSetupError",
    "check_compatible",
    "check_train",
    "create_env",
    "latest_checkpoint",
    "load_policy",
    "read_checkpoint",
    "resolve_device",
    "resolve_resume",
    "save_atomic",
    "train",
]
