"""``train --teacher expert``: DAgger distillation of a scripted teacher into the paper's actor, as rsl_rl's
``Distillation`` does it, and the teacher's labels for the behaviour-cloning term that kickstarts PPO after it.

Each distillation iteration runs one rollout in which every world executes, step by step, the teacher's action with
probability β and the student's mean otherwise (β decays from 1 to 0: ``DistillConfig.beta_iterations``); the
teacher labels every observation the student sees; the labelled observations go into a buffer of the most recent
``buffer_size`` (aggregated, as DAgger does; all on the env's device), and the actor's mean (the Softsign head of Table
II) regresses on them by mean squared error. The student sees only the 52 observations; the teacher reads the true
state. Plain cloning of the teacher's own rollouts (β = 1 throughout) failed in the probe of
``shared/reference/feasibility.md`` section 6: the student's errors compound where the teacher never went.
"""

from __future__ import annotations

import torch

from nonprehensile.config import DistillConfig
from nonprehensile.layout import ACTION_DIM, OBS_DIM


def make_teacher(name: str, env):
    """The teacher ``name`` on ``env`` (``config.TEACHERS``)."""
    if name == "expert":
        from nonprehensile.expert import Expert

        return Expert(env)
    raise ValueError(f"unknown teacher {name!r}")


class Distiller:
    """The teacher, the labelled buffer and the student's optimizer of one run (one rank)."""

    def __init__(self, cfg: DistillConfig, teacher, actor: torch.nn.Module, num_envs: int, device: torch.device):
        self.cfg, self.teacher, self.actor = cfg, teacher, actor
        self.device = torch.device(device)
        self.obs = torch.zeros(cfg.buffer_size, OBS_DIM, device=self.device)
        self.labels = torch.zeros(cfg.buffer_size, ACTION_DIM, device=self.device)
        self.filled = 0
        self.head = 0
        self.optimizer = torch.optim.Adam(actor.parameters(), lr=cfg.learning_rate)
        self._actions = torch.zeros(num_envs, ACTION_DIM, device=self.device)
        self.teacher_share = torch.zeros((), device=self.device)

    def beta(self, iteration: int) -> float:
        """The teacher's share of the executed actions at ``iteration``."""
        if self.cfg.beta_iterations <= 0:
            return 0.0
        return max(0.0, 1.0 - iteration / self.cfg.beta_iterations)

    @torch.inference_mode()
    def label(self, obs: torch.Tensor) -> torch.Tensor:
        """The teacher's action for the current state of every world (its state machine advances: call once per
        step, before the env steps)."""
        return self.teacher(obs).clamp(-1.0, 1.0)

    @torch.inference_mode()
    def act(self, obs: torch.Tensor, iteration: int) -> torch.Tensor:
        """One distillation step's actions: the teacher's with probability β per world, else the student's mean; the
        observation and the teacher's label go into the buffer."""
        label = self.label(obs)
        student = self.actor(obs)
        beta = self.beta(iteration)
        take = torch.rand(obs.shape[0], 1, device=self.device) < beta
        self._actions.copy_(torch.where(take, label, student))
        self.teacher_share += take.float().mean()
        self._store(obs, label)
        return self._actions

    def _store(self, obs: torch.Tensor, label: torch.Tensor) -> None:
        n, size = obs.shape[0], self.cfg.buffer_size
        idx = (torch.arange(n, device=self.device) + self.head) % size
        self.obs[idx] = obs
        self.labels[idx] = label
        self.head = (self.head + n) % size
        self.filled = min(self.filled + n, size)

    def update(self, iteration: int, dist=None) -> dict[str, float]:
        """``updates_per_iteration`` Adam steps of the actor's mean on random minibatches of the buffer; the mean
        imitation loss (over the last step's minibatch of each) and β. With several ranks the gradients are averaged
        so that every rank's student stays the same."""
        cfg = self.cfg
        params = list(self.actor.parameters())
        total = torch.zeros((), device=self.device)
        for _ in range(cfg.updates_per_iteration):
            idx = torch.randint(0, self.filled, (min(cfg.batch_size, self.filled),), device=self.device)
            loss = (self.actor(self.obs[idx]) - self.labels[idx]).square().mean()
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if dist is not None and dist.enabled:
                dist.average_gradients_(params, loss.detach())
            self.optimizer.step()
            total += loss.detach()
        steps = max(cfg.updates_per_iteration, 1)
        loss_mean, share = torch.stack((total / steps, self.teacher_share)).tolist()
        self.teacher_share.zero_()
        return {
            "distill/imitation_loss": loss_mean,
            "distill/beta": self.beta(iteration),
            "distill/teacher_share": share,
            "distill/buffer": float(self.filled),
        }

    def state_dict(self) -> dict:
        """What a checkpoint keeps: the optimizer (the buffer is refilled after a resume)."""
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])


def bc_coefficient(cfg: DistillConfig, ppo_iteration: int) -> float:
    """The behaviour-cloning term's weight ``ppo_iteration`` iterations after the critic's warm-up: ``bc_coef``
    falling linearly to 0 over ``bc_anneal_iterations``."""
    if cfg.bc_anneal_iterations <= 0 or ppo_iteration >= cfg.bc_anneal_iterations:
        return 0.0
    return cfg.bc_coef * (1.0 - max(ppo_iteration, 0) / cfg.bc_anneal_iterations)
