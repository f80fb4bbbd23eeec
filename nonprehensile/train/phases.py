"""What one iteration of each training phase does, with one set of verbs: ``enter`` (the first iteration after
another phase), ``rollout`` (``ppo.steps_per_env`` env steps), ``update`` and ``time``. ``Distill`` is DAgger (the
student and the teacher act, every step labelled, the student fit at each round's end), ``CriticWarmup`` PPO's
critic alone with the actor held, ``Learn`` PPO (with the behaviour-cloning term after a distillation). The runner
walks ``Runner.phase``'s schedule and calls these verbs: it holds no branch on which phase it is in."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import torch

if TYPE_CHECKING:
    from nonprehensile.config import DistillConfig, PPOConfig
    from nonprehensile.distributed import Distributed
    from nonprehensile.ppo import PPO
    from nonprehensile.train.distill import Distiller
    from nonprehensile.train.logger import EpisodeStats, IterationClock


class Trainer(Protocol):
    """What a phase reads of the run (``train.runner.Runner``)."""

    env: Any
    algo: PPO
    distiller: Distiller | None
    dist: Distributed
    ppo_cfg: PPOConfig
    distill_cfg: DistillConfig

    def bc_coef(self, iteration: int) -> float: ...

    def bc_label(self, obs: torch.Tensor) -> torch.Tensor: ...

    def critic_obs(self) -> torch.Tensor | None: ...

    def end_warmup_on_fit(self, it: int, losses: dict) -> None: ...


class Phase:
    """One phase of a run; ``name`` is one of ``distill.PHASES`` (what ``Runner.phase`` returns, and the log's
    ``train/phase``)."""

    name = ""

    def __init__(self, runner: Trainer):
        self.runner = runner

    def enter(self, previous: Phase) -> None:
        """The first iteration of this phase after ``previous`` (also at a resume that lands on the switch)."""

    def rollout(self, obs: torch.Tensor, it: int, episode: EpisodeStats) -> torch.Tensor:
        raise NotImplementedError

    def update(self, it: int) -> dict[str, float]:
        raise NotImplementedError

    def time(self, clock: IterationClock, it: int, rollout_s: float, update_s: float) -> None:
        """The iteration's time for the ETA, by kind."""
        clock.add(self.name, rollout_s + update_s)


class Distill(Phase):
    """DAgger: the student acts (the teacher with the round's share β), the teacher labels every step; the student
    is fit to the buffer at each round's end (``distill.Distiller``)."""

    name = "distill"

    def rollout(self, obs: torch.Tensor, it: int, episode: EpisodeStats) -> torch.Tensor:
        r = self.runner
        for _ in range(r.ppo_cfg.steps_per_env):
            obs, reward, done, _, info = r.env.step(r.distiller.act(obs, it))
            episode.step(reward, done, info)
        return obs

    def update(self, it: int) -> dict[str, float]:
        return self.runner.distiller.update(it, self.runner.dist)

    def time(self, clock: IterationClock, it: int, rollout_s: float, update_s: float) -> None:
        if self.runner.distiller.fits_at(it):  # a round's fit: its own kind, minutes on a CPU
            clock.add(self.name, rollout_s)
            clock.add("fit", update_s)
        else:
            super().time(clock, it, rollout_s, update_s)


class _Rollouts(Phase):
    """PPO's rollout: the policy acts and every step is recorded with its returns; while the behaviour-cloning
    weight is above 0, each observation is labelled too (the teacher's label or the frozen student's,
    ``Runner.bc_label``; labelling in the warm-up as well keeps a scripted teacher's state in step)."""

    def rollout(self, obs: torch.Tensor, it: int, episode: EpisodeStats) -> torch.Tensor:
        r, algo = self.runner, self.runner.algo
        bc = r.bc_coef(it)
        for step in range(r.ppo_cfg.steps_per_env):
            if bc > 0.0:  # the label of the observation the policy acts on
                algo.storage.teacher_actions[step].copy_(r.bc_label(obs))
            actions = algo.act(obs, r.critic_obs())
            obs, reward, done, time_out, info = r.env.step(actions)
            algo.record(reward, done, time_out, info.get("final_critic_obs" if algo.privileged else "final_obs"))
            episode.step(algo.storage.rewards[step], done, info)
        algo.compute_returns(obs, r.critic_obs())
        return obs

    def _update(self, it: int, value_only: bool) -> dict[str, float]:
        r = self.runner
        weights = r.distiller.stage_weights if r.distiller is not None else None
        return r.algo.update(it, value_only=value_only, bc_coef=r.bc_coef(it), bc_stage_weights=weights)


class CriticWarmup(_Rollouts):
    """After a distillation: the critic learns alone, the actor held, from the student's own returns; its std starts
    at ``distill.ppo_init_std`` (the student's mean is already good). Its end: ``Runner.warmup_end``."""

    name = "critic"

    def enter(self, previous: Phase) -> None:
        self.runner.algo.policy.start_std_(self.runner.distill_cfg.ppo_init_std)  # PPO from the student, narrow

    def update(self, it: int) -> dict[str, float]:
        losses = self._update(it, value_only=True)
        self.runner.end_warmup_on_fit(it, losses)
        return losses


class Learn(_Rollouts):
    """PPO. After a distillation its first actor steps are small (``distill.ppo_learning_rate``) and, where the
    critic's warm-up was skipped, its std starts as the warm-up's would have."""

    name = "ppo"

    def enter(self, previous: Phase) -> None:
        if isinstance(previous, Distill):  # no warm-up between (distill.critic_warmup_iterations=0)
            self.runner.algo.policy.start_std_(self.runner.distill_cfg.ppo_init_std)
        self.runner.algo.set_learning_rate(self.runner.distill_cfg.ppo_learning_rate)

    def update(self, it: int) -> dict[str, float]:
        return self._update(it, value_only=False)
