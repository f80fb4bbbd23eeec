"""``train --teacher``: DAgger distillation of a teacher into the paper's actor, and the teacher's labels for the
behaviour-cloning term that kickstarts PPO after it. The teacher is the scripted expert (``--teacher expert``, with
the true state) or an ensemble of students distilled from it (``--teacher CKPT,CKPT,…``: ``StudentEnsemble``).

DAgger in rounds (Ross et al. 2011, as the probe of ``shared/reference/feasibility.md`` section 6 ran it): in each
round of ``DistillConfig.round_iterations`` iterations every world executes, step by step, the teacher's action with
probability β and the student's mean otherwise (β halves each round and is 0 from ``beta_rounds`` on); the teacher
labels every observation the student sees; the labelled observations are aggregated in a buffer (the most recent
``buffer_size``, on the env's device), and at the round's end the actor's mean (the Softsign head of Table II)
regresses on all of it by mean squared error, ``updates_per_round`` Adam steps with the learning rate falling by a
cosine, each sample weighted by its stage's ``stage_weights``. The student sees only the 52 observations; the expert
reads the true state. Plain cloning (β = 1 throughout) fails: the student's errors compound where the teacher never
went. rsl_rl's ``Distillation`` instead takes a few gradient steps after every rollout at a constant rate; here that
left the student too imprecise to hold the ball (docs/results.md, "Distillation: session 7's policy").
"""

from __future__ import annotations

import copy
import math
import time

import torch

from nonprehensile.config import DistillConfig
from nonprehensile.layout import ACTION_DIM, OBS_DIM
from nonprehensile.train.ppo import imitation_loss

PHASES = ("distill", "critic", "ppo")
"""What an iteration of ``train --teacher`` does, in order (``Runner.phase``); logged as ``train/phase``, the index."""


class Distiller:
    """The teacher, the labelled buffer and the student's optimizer of one run (one rank), with PPO's verbs: ``act``
    (the executed action; every observation labelled and stored), ``record`` and ``compute_returns`` (nothing to
    keep: the student learns from the labels alone), ``update`` (the round's fit) and ``state_dict``. ``iteration``,
    set by its phase before each rollout, decides the teacher's share β."""

    privileged = False
    """The student reads the policy's observations alone (PPO's flag of the same name: the critic's input)."""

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
        self._acted = 0
        self.loss = float("nan")
        """The imitation loss of the last fit (NaN before the first round ends)."""
        self._fit_s: float | None = None
        self.iteration = 0
        """The iteration the next ``act`` belongs to (``train/phases.py:Distill`` sets it)."""
        equal = len(set(cfg.stage_weights)) == 1
        self.stage_weights = None if equal else torch.tensor(cfg.stage_weights, device=self.device)
        """Per-stage sample weights of the imitation loss, in the distillation and in PPO's behaviour-cloning term;
        None: equal (the plain mean, as runs before them computed it to the last bit)."""

    def round(self, iteration: int) -> int:
        """The DAgger round of ``iteration``."""
        return iteration // self.cfg.round_iterations

    def beta(self, iteration: int) -> float:
        """The teacher's share of the executed actions at ``iteration``."""
        r = self.round(iteration)
        return 0.0 if r >= self.cfg.beta_rounds else 0.5**r

    @torch.inference_mode()
    def label(self, obs: torch.Tensor) -> torch.Tensor:
        """The teacher's action for the current state of every world (its state machine advances: call once per
        step, before the env steps)."""
        return self.teacher(obs).clamp(-1.0, 1.0)

    @torch.inference_mode()
    def act(self, obs: torch.Tensor, critic_obs: torch.Tensor | None = None) -> torch.Tensor:
        """One distillation step's actions: the teacher's with probability β (of ``iteration``) per world, else the
        student's mean; the observation and the teacher's label go into the buffer. ``critic_obs``: unused (PPO's
        signature)."""
        label = self.label(obs)
        student = self.actor(obs)
        beta = self.beta(self.iteration)
        take = torch.rand(obs.shape[0], 1, device=self.device) < beta
        self._actions.copy_(torch.where(take, label, student))
        self.teacher_share += take.float().mean()
        self._acted += 1
        self._store(obs, label)
        return self._actions

    def record(self, reward: torch.Tensor, done: torch.Tensor, time_out: torch.Tensor, final_obs=None) -> torch.Tensor:
        """The env's answer to the last ``act``: nothing of it is kept. Returns ``reward`` (as ``PPO.record`` returns
        what it stored), for the episode statistics."""
        return reward

    def compute_returns(self, last_obs: torch.Tensor, last_critic_obs: torch.Tensor | None = None) -> None:
        """No returns: the student regresses on the teacher's labels."""

    def _store(self, obs: torch.Tensor, label: torch.Tensor) -> None:
        n, size = obs.shape[0], self.cfg.buffer_size
        idx = (torch.arange(n, device=self.device) + self.head) % size
        self.obs[idx] = obs
        self.labels[idx] = label
        self.head = (self.head + n) % size
        self.filled = min(self.filled + n, size)

    def fits_at(self, iteration: int) -> bool:
        """Whether ``iteration`` ends with the student's fit (the end of a round, or of the distillation)."""
        cfg = self.cfg
        return iteration + 1 == cfg.iterations or (iteration + 1) % cfg.round_iterations == 0

    def fit_seconds(self) -> float | None:
        """A round's fit in seconds, before one has run (the ETA's): a few gradient steps timed on a copy of the
        student with its own optimizer and random numbers, so that the run's own stay as they were; None while
        the buffer is empty. Measured once."""
        if self._fit_s is None and self.filled > 0:
            actor = copy.deepcopy(self.actor)
            optimizer = torch.optim.Adam(actor.parameters(), lr=self.cfg.learning_rate_final)
            generator = torch.Generator(device=self.device).manual_seed(0)
            warm, timed = 3, 20
            for k in range(warm + timed):
                if k == warm:
                    self._sync()
                    t0 = time.perf_counter()
                idx = torch.randint(0, self.filled, (min(self.cfg.batch_size, self.filled),), device=self.device,
                                    generator=generator)  # fmt: skip
                self._step(actor, optimizer, idx)
            self._sync()
            self._fit_s = (time.perf_counter() - t0) / timed * self.cfg.updates_per_round
        return self._fit_s

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def _step(self, actor, optimizer, idx: torch.Tensor, dist=None) -> torch.Tensor:
        """One gradient step of ``actor``'s mean on the samples ``idx``; the loss, detached."""
        obs = self.obs[idx]
        loss = imitation_loss(actor(obs), self.labels[idx], obs, self.stage_weights)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if dist is not None and dist.enabled:
            dist.average_gradients_(list(actor.parameters()), loss.detach())
        optimizer.step()
        return loss.detach()

    def update(self, iteration: int, dist=None) -> dict[str, float]:
        """At the end of a round (or of the distillation), ``updates_per_round`` Adam steps of the actor's mean on
        random minibatches of the buffer, the learning rate falling from ``learning_rate`` to ``learning_rate_final``
        by a cosine; other iterations only collect. Returns the imitation loss (mean of the fit's last tenth of steps,
        else the last fit's), β and the buffer's fill. With several ranks the gradients are averaged so that every
        rank's student stays the same."""
        cfg = self.cfg
        if self.fits_at(iteration) and self.filled > 0:
            steps, tail = cfg.updates_per_round, max(cfg.updates_per_round // 10, 1)
            total = torch.zeros((), device=self.device)
            for k in range(steps):
                lr = cfg.learning_rate_final + 0.5 * (cfg.learning_rate - cfg.learning_rate_final) * (
                    1.0 + math.cos(math.pi * k / steps)
                )
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
                idx = torch.randint(0, self.filled, (min(cfg.batch_size, self.filled),), device=self.device)
                loss = self._step(self.actor, self.optimizer, idx, dist)
                if k >= steps - tail:
                    total += loss
            self.loss = float(total / tail)
        share = float(self.teacher_share) / max(self._acted, 1)
        self.teacher_share.zero_()
        self._acted = 0
        return {
            "distill/imitation_loss": self.loss,
            "distill/beta": self.beta(iteration),
            "distill/teacher_share": share,
            "distill/buffer": float(self.filled),
            "distill/round": float(self.round(iteration)),
        }

    def state_dict(self) -> dict:
        """What a checkpoint keeps: the optimizer (the buffer goes to a file of its own: ``buffer_state``)."""
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])

    def buffer_state(self) -> dict:
        """The labelled buffer, oldest sample first: {obs (n, 52), labels (n, 7)} on the host. A resumed distillation
        needs it: refilled from the student's own rollouts alone, one round's fit lost the student's throw
        (docs/results.md, "Distillation does not resume without its buffer")."""
        n, size = self.filled, self.cfg.buffer_size
        order = (torch.arange(n, device=self.device) + self.head - n) % size
        return {"obs": self.obs[order].cpu(), "labels": self.labels[order].cpu()}

    def load_buffer(self, state: dict) -> None:
        """Refill the buffer from ``buffer_state``'s output (its most recent ``buffer_size`` samples)."""
        obs, labels = state["obs"][-self.cfg.buffer_size :], state["labels"][-self.cfg.buffer_size :]
        n = obs.shape[0]
        self.obs[:n] = obs.to(self.device)
        self.labels[:n] = labels.to(self.device)
        self.filled, self.head = n, n % self.cfg.buffer_size


def bc_coefficient(cfg: DistillConfig, ppo_iteration: int) -> float:
    """The behaviour-cloning term's weight ``ppo_iteration`` iterations after the critic's warm-up: ``bc_coef``
    falling linearly to 0 over ``bc_anneal_iterations``."""
    if cfg.bc_anneal_iterations <= 0 or ppo_iteration >= cfg.bc_anneal_iterations:
        return 0.0
    return cfg.bc_coef * (1.0 - max(ppo_iteration, 0) / cfg.bc_anneal_iterations)
