"""The contract between a batched env and the training loop (``train/runner.py``) that drives it, like rsl_rl's
``VecEnv``: the whole of what the loop may assume. ``nonprehensile.task.env.Env`` keeps it, and so do the tests' toy
envs; ``evaluate`` and ``play`` step an env through it too, but read the task env's views besides (``Env.views``:
stages, throws).

    env.num_envs, env.device                   int, torch.device
    env.reset() -> obs                         (N, 52) float32
    env.step(actions (N, 7)) -> obs, reward (N,), done (N,) bool, time_out (N,) bool, info
        done = terminated | time_out | success; done worlds are already reset and obs is their new first
        observation; the tensors are views overwritten by the next step. info: 0-dim tensors or numbers
        ("reward/<term>", "stage_reached/<stage>", "success", "termination/<cause>"; ``metrics`` says how each
        adds up), all optional; an optional info["final_obs"] (N, 52) bootstraps the time-outs from where they were
        cut off.

Optional, read where present: ``env.critic_obs`` (N, 67), the critic's observation (``layout.CRITIC_OBS``) of the
state the last returned ``obs`` shows, a view kept current by ``reset`` and ``step`` (``ppo.critic_obs=privileged``
needs it, with ``info["final_critic_obs"]`` in place of ``final_obs``); ``env.close()``;
``env.info_vector_names`` ({info key: the names of a vector's
entries}); ``env.episode_counters()`` with ``env.end_count_labels`` and ``env.solver_pools`` (cumulative device
counters of episode ends, stages reached and the solver's pools: ``train/logger.py:EnvCounters``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    import torch


@runtime_checkable
class VecEnv(Protocol):
    num_envs: int
    device: torch.device

    def reset(self) -> torch.Tensor: ...

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict]: ...
