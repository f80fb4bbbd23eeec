"""What one iteration of each training phase does, with one set of verbs: ``enter`` (the first iteration after
another phase), ``rollout`` (``ppo.steps_per_env`` env steps, one loop for every phase: its algorithm, ``PPO`` or the
``Distiller``, acts and records with the same verbs), ``update`` and ``time``. ``Distill`` is DAgger (the
student and the teacher act, every step labelled, the student fit at each round's end), ``CriticWarmup`` PPO's
critic alone with the actor held, ``Learn`` PPO (with the behaviour-cloning term after a distillation). The runner
walks ``Runner.phase``'s schedule and calls these verbs: it holds no branch on which phase it is in."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import torch

if TYPE_CHECKING:
    from nonprehensile.config import DistillConfig, PPOConfig
    from nonprehensile.train.distill import Distiller
    from nonprehensile.train.distributed import Distributed
    from nonprehensile.train.logger import EpisodeStats, IterationClock
    from nonprehensile.train.ppo import PPO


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
    ``train/phase``). Its ``algorithm`` acts, records and updates with PPO's verbs (``PPO`` or ``Distiller``), so one
    rollout serves every phase."""

    name = ""

    def __init__(self, runner: Trainer):
        self.runner = runner

    @property
    def algorithm(self) -> PPO | Distiller:
        return self.runner.algo

    def enter(self, previous: Phase) -> None:
        """The first iteration of this phase after ``previous`` (also at a resume that lands on the switch)."""

    def begin(self, it: int) -> None:
        """Before iteration ``it``'s rollout."""

    def label(self, step: int, obs: torch.Tensor) -> None:
        """Before the policy acts on ``obs`` at rollout step ``step``."""

    def rollout(self, obs: torch.Tensor, it: int, episode: EpisodeStats) -> torch.Tensor:
        """``ppo.steps_per_env`` env steps: the algorithm acts, the env steps, the algorithm records; then its
        returns."""
        r, algo = self.runner, self.algorithm
        final = "final_critic_obs" if algo.privileged else "final_obs"
        self.begin(it)
        for step in range(r.ppo_cfg.steps_per_env):
            self.label(step, obs)
            obs, reward, done, time_out, info = r.env.step(algo.act(obs, r.critic_obs()))
            episode.step(algo.record(reward, done, time_out, info.get(final)), done, info)
        algo.compute_returns(obs, r.critic_obs())
        return obs

    def update(self, it: int) -> dict[str, float]:
        raise NotImplementedError

    def time(self, clock: IterationClock, it: int, rollout_s: float, update_s: float) -> None:
        """The iteration's time for the ETA, by kind."""
        clock.add(self.name, rollout_s + update_s)


class Distill(Phase):
    """DAgger: the student acts (the teacher with the round's share β), the teacher labels every step; the student
    is fit to the buffer at each round's end (``distill.Distiller``)."""

    name = "distill"

    @property
    def algorithm(self) -> Distiller:
        return self.runner.distiller

    def begin(self, it: int) -> None:
        self.runner.distiller.iteration = it  # β of this round

    def update(self, it: int) -> dict[str, float]:
        return self.runner.distiller.update(it, self.runner.dist)

    def time(self, clock: IterationClock, it: int, rollout_s: float, update_s: float) -> None:
        if self.runner.distiller.fits_at(it):  # a round's fit: its own kind, minutes on a CPU
            clock.add(self.name, rollout_s)
            clock.add("fit", update_s)
        else:
            super().time(clock, it, rollout_s, update_s)


class _Rollouts(Phase):
    """PPO's rollout: while the behaviour-cloning weight is above 0, each observation is labelled before the policy
    acts on it (the teacher's label or the frozen student's, ``Runner.bc_label``; labelling in the warm-up as well
    keeps a scripted teacher's state in step)."""

    _bc = 0.0

    def begin(self, it: int) -> None:
        self._bc = self.runner.bc_coef(it)

    def label(self, step: int, obs: torch.Tensor) -> None:
        if self._bc > 0.0:
            self.runner.algo.storage.teacher_actions[step].copy_(self.runner.bc_label(obs))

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
