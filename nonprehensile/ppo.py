"""PPO for the six-stage task: the network of paper Table II, rollout storage on the env's device, GAE with
time-out bootstrapping, the clipped surrogate and value losses, the KL-adaptive learning rate and the dynamic
entropy coefficient of paper IV-G.

The rollout (``act`` / ``record``) never reads a device value back to the host; ``update`` syncs once per
minibatch (the KL decides the learning rate, a non-finite loss skips the step).

With several ranks (``nonprehensile.distributed``) each holds the same network and its own rollout; the advantage
normalization uses the statistics of all rollouts, and each minibatch's gradients, KL and non-finite flag are
averaged over the ranks in one all-reduce before clipping, so every rank takes the same step.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from nonprehensile.config import NetworkSpec, PPOConfig
from nonprehensile.distributed import Distributed
from nonprehensile.layout import ACTION_DIM, OBS, OBS_DIM

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class StageMLP(nn.Module):
    """Stage one-hot → linear embedding, concatenated with the other observations → ELU MLP → head.

    The stage one-hot is the last ``num_stages`` observation values (``OBS["stage_onehot"]``)."""

    def __init__(self, spec: NetworkSpec, out_dim: int, out_activation: nn.Module | None = None):
        super().__init__()
        stage = OBS["stage_onehot"]
        if spec.obs_dim != OBS_DIM or stage.stop != OBS_DIM or stage.stop - stage.start != spec.num_stages:
            raise ValueError(f"network spec {spec} does not fit the observation layout (stage one-hot last)")
        self.num_other = stage.start
        self.stage_embedding = nn.Linear(spec.num_stages, spec.stage_embedding_size)
        layers: list[nn.Module] = []
        width = self.num_other + spec.stage_embedding_size
        for h in spec.hidden_sizes:
            layers += [nn.Linear(width, h), nn.ELU()]
            width = h
        layers.append(nn.Linear(width, out_dim))
        if out_activation is not None:
            layers.append(out_activation)
        self.mlp = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        stage = self.stage_embedding(obs[..., self.num_other :])
        return self.mlp(torch.cat((obs[..., : self.num_other], stage), dim=-1))


class ActorCritic(nn.Module):
    """Separate actor (Softsign mean in (-1, 1)) and critic of the same trunk, and a state-independent log-std
    clamped to ``std_bounds``."""

    def __init__(
        self,
        spec: NetworkSpec,
        init_std: float = PPOConfig.init_std,
        std_bounds: tuple[float, float] = PPOConfig.std_bounds,
    ):
        super().__init__()
        self.spec = spec
        self.actor = StageMLP(spec, spec.action_dim, nn.Softsign())
        self.critic = StageMLP(spec, 1)
        self.log_std = nn.Parameter(torch.full((spec.action_dim,), math.log(init_std)))
        self.log_std_bounds = (math.log(std_bounds[0]), math.log(std_bounds[1]))

    @property
    def std(self) -> torch.Tensor:
        return self.log_std.clamp(*self.log_std_bounds).exp()

    @torch.no_grad()
    def start_std_(self, std: float) -> None:
        """Set the action std to ``std`` (within the bounds), e.g. for PPO starting from a distilled actor."""
        self.log_std.fill_(math.log(std))
        self.clamp_log_std_()

    @torch.no_grad()
    def clamp_log_std_(self) -> None:
        """Keep the parameter itself inside the bounds (the clamp in ``std`` alone would stop its gradient)."""
        self.log_std.clamp_(*self.log_std_bounds)

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1)

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(sampled action, its log-prob, value, mean) for a batch of observations."""
        mean = self.actor(obs)
        std = self.std
        action = mean + std * torch.randn_like(mean)
        return action, gaussian_log_prob(action, mean, std), self.value(obs), mean

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor):
        """(log-prob of ``actions``, entropy, value, mean, std) under the current parameters."""
        mean = self.actor(obs)
        std = self.std
        entropy = (0.5 + _LOG_SQRT_2PI + std.log()).sum().expand(obs.shape[:-1])
        return gaussian_log_prob(actions, mean, std), entropy, self.value(obs), mean, std


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over the last axis. Written out (not torch.distributions) so
    that a non-finite value flows through to the loss check instead of raising in argument validation."""
    return (-0.5 * ((x - mean) / std).square() - std.log() - _LOG_SQRT_2PI).sum(-1)


def gaussian_kl(old_mean: torch.Tensor, old_std: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """KL(old ‖ new) of diagonal Gaussians, summed over the action dimensions and averaged over the batch (what the
    adaptive learning rate follows; rsl_rl's formula)."""
    return (
        (torch.log(std / old_std + 1e-5) + (old_std.square() + (old_mean - mean).square()) / (2.0 * std.square()) - 0.5)
        .sum(-1)
        .mean()
    )


def imitation_loss(
    mean: torch.Tensor, label: torch.Tensor, obs: torch.Tensor, stage_weights: torch.Tensor | None = None
) -> torch.Tensor:
    """The mean squared error of the actor's mean to a teacher's labels (the distillation's loss and PPO's
    behaviour-cloning term). With ``stage_weights`` (NUM_STAGES,) each sample weighs its stage's (the stage its
    observation shows), normalized over the batch; None: the plain mean."""
    err = (mean - label).square()
    if stage_weights is None:
        return err.mean()
    weight = obs[:, OBS["stage_onehot"]] @ stage_weights
    return (weight * err.mean(dim=1)).sum() / weight.sum().clamp(min=1e-9)


def entropy_coefficient(mean_std: float, iteration: int, cfg: PPOConfig) -> float:
    """c = c_min + (c_max - c_min) / (1 + exp(k (mean_std - center))) for iteration <= cut-off, else 0 (paper
    IV-G): the bonus grows as the policy's std shrinks, then stops so the policy can settle."""
    if iteration > cfg.entropy_cutoff_iteration:
        return 0.0
    x = cfg.entropy_std_sharpness * (mean_std - cfg.entropy_std_center)
    logistic = 0.5 * (1.0 - math.tanh(0.5 * x))  # = 1 / (1 + e^x) without overflow
    return cfg.entropy_coef_min + (cfg.entropy_coef_max - cfg.entropy_coef_min) * logistic


def compute_gae(
    rewards: torch.Tensor,
    values: torch.Tensor,
    dones: torch.Tensor,
    time_outs: torch.Tensor,
    last_values: torch.Tensor,
    gamma: float,
    lam: float,
    bootstrap_values: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns, each (T, N), of a rollout of T steps in N worlds.

    ``dones[t]`` (any end: termination, success, time-out) cuts the recursion after step t; a time-out is not a
    failure, so its reward gets γ·V of where the episode was cut off (rsl_rl): ``bootstrap_values[t]`` if the env
    gave the final observation, else V(obs[t]) = ``values[t]``, a close stand-in 4 ms earlier.
    ``last_values`` is V of the observation after the last step."""
    boot = values if bootstrap_values is None else bootstrap_values
    rewards = rewards + gamma * boot * time_outs.float()
    not_done = 1.0 - dones.float()
    advantages = torch.empty_like(values)
    advantage = torch.zeros_like(last_values)
    next_values = last_values
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * not_done[t] * next_values - values[t]
        advantage = delta + gamma * lam * not_done[t] * advantage
        advantages[t] = advantage
        next_values = values[t]
    return advantages, advantages + values


class RolloutStorage:
    """One rollout of ``steps`` control steps in ``num_envs`` worlds, preallocated on ``device``."""

    def __init__(self, steps: int, num_envs: int, device: torch.device):
        def buf(*shape: int) -> torch.Tensor:
            return torch.zeros((steps, num_envs, *shape), device=device)

        self.steps, self.num_envs = steps, num_envs
        self.obs = buf(OBS_DIM)
        self.actions = buf(ACTION_DIM)
        self.means = buf(ACTION_DIM)
        self.log_probs = buf()
        self.values = buf()
        self.bootstrap_values = buf()
        self.rewards = buf()
        self.dones = buf()
        self.time_outs = buf()
        self.advantages = buf()
        self.returns = buf()
        self.teacher_actions = buf(ACTION_DIM)
        """A teacher's label of each observation, for the behaviour-cloning term (``train --teacher``)."""
        self.std = torch.ones(ACTION_DIM, device=device)
        """The policy std during the rollout (state-independent, so one vector), for the KL."""
        self.step = 0


class PPO:
    """The algorithm: ``act`` and ``record`` each control step, then ``compute_returns`` and ``update``."""

    def __init__(self, cfg: PPOConfig, num_envs: int, device: torch.device | str, dist: Distributed | None = None):
        self.cfg = cfg
        self.device = torch.device(device)
        self.dist = dist or Distributed()
        self.spec = NetworkSpec.from_config(cfg)
        self.policy = ActorCritic(self.spec, cfg.init_std, cfg.std_bounds).to(self.device)
        self.optimizer = torch.optim.Adam(self.policy.parameters(), lr=cfg.learning_rate)
        self.learning_rate = cfg.learning_rate
        self.entropy_coef = entropy_coefficient(cfg.init_std, 0, cfg)
        self.storage = RolloutStorage(cfg.steps_per_env, num_envs, self.device)
        self.skipped_updates = 0
        """Minibatch updates skipped for a non-finite loss, gradient or std, over the whole run."""
        self.nonfinite = torch.zeros(2, device=self.device)
        """Non-finite observations (worlds) and rewards seen and zeroed since the last ``update``."""
        self._actions_out = torch.zeros(num_envs, ACTION_DIM, device=self.device)

    # --- rollout ---------------------------------------------------------------------------------------------

    @torch.inference_mode()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """Sample actions for ``obs`` and store the transition's first half. Returns a buffer that the env may
        clip in place; the stored log-prob is that of the unclipped sample."""
        s = self.storage
        if s.step == 0:
            s.std.copy_(self.policy.std)
        obs = self._finite(obs, 0)
        action, log_prob, value, mean = self.policy.act(obs)
        s.obs[s.step].copy_(obs)
        s.actions[s.step].copy_(action)
        s.log_probs[s.step].copy_(log_prob)
        s.values[s.step].copy_(value)
        s.means[s.step].copy_(mean)
        self._actions_out.copy_(action)
        return self._actions_out

    @torch.inference_mode()
    def record(
        self,
        reward: torch.Tensor,
        done: torch.Tensor,
        time_out: torch.Tensor,
        final_obs: torch.Tensor | None = None,
    ) -> None:
        """Store the env's answer to the last ``act``. ``final_obs``: the observation the time-out worlds
        ended on, if the env gives it (a better bootstrap than the observation one step earlier)."""
        s = self.storage
        s.rewards[s.step].copy_(self._finite(reward, 1))
        s.dones[s.step].copy_(done)
        s.time_outs[s.step].copy_(time_out)
        if final_obs is None:
            s.bootstrap_values[s.step].copy_(s.values[s.step])
        else:
            s.bootstrap_values[s.step].copy_(self.policy.value(self._finite(final_obs, 0)))
        s.step += 1

    def _finite(self, x: torch.Tensor, counter: int | None = None) -> torch.Tensor:
        """``x`` with non-finite values set to 0, counted (per world) on the device, no sync. The env resets such
        worlds; one NaN left in the batch would poison the advantage normalization of all of them."""
        if counter is not None:
            bad = ~torch.isfinite(x)
            self.nonfinite[counter] += (bad if x.dim() == 1 else bad.any(-1)).sum()
        return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)

    @torch.inference_mode()
    def compute_returns(self, last_obs: torch.Tensor) -> None:
        s = self.storage
        if s.step != s.steps:
            raise RuntimeError(f"rollout holds {s.step} of {s.steps} steps")
        last_values = self.policy.value(self._finite(last_obs))  # counted when it is acted on
        adv, ret = compute_gae(
            s.rewards,
            s.values,
            s.dones,
            s.time_outs,
            last_values,
            self.cfg.gamma,
            self.cfg.lam,
            s.bootstrap_values,
        )
        s.advantages.copy_(adv)
        s.returns.copy_(ret)

    # --- learning --------------------------------------------------------------------------------------------

    def update(
        self,
        iteration: int,
        *,
        value_only: bool = False,
        bc_coef: float = 0.0,
        bc_stage_weights: torch.Tensor | None = None,
    ) -> dict[str, float]:
        """Epochs × minibatches of PPO on the stored rollout; ``iteration`` (from 0) sets the entropy bonus.
        ``value_only``: the critic's loss alone (the actor and its std held, the learning rate not adapted: a critic's
        warm-up). ``bc_coef``: weight of a behaviour-cloning term, the ``imitation_loss`` of the actor's mean to
        ``storage.teacher_actions`` (kickstarting), its samples weighted by stage with ``bc_stage_weights`` (the
        distillation's). Returns the mean losses and the state of the schedules."""
        cfg, s, policy = self.cfg, self.storage, self.policy
        mean_std = float(policy.std.detach().mean())
        self.entropy_coef = entropy_coefficient(mean_std, iteration, cfg)

        obs, actions, old_log_probs, old_values, old_means, returns, advantages, teacher = self._flat_rollout()
        old_std = s.std
        batch = obs.shape[0]
        mb_size = max(1, batch // cfg.num_minibatches)
        sums = torch.zeros(6, device=self.device)  # surrogate, value, entropy, kl, clip fraction, behaviour cloning
        done_steps, skipped = 0, 0
        params = list(policy.parameters())
        for _ in range(cfg.num_epochs):
            perm = torch.randperm(batch, device=self.device)
            for k in range(cfg.num_minibatches):
                idx = perm[k * mb_size : (k + 1) * mb_size]
                log_prob, entropy, value, mean, std = policy.evaluate(obs[idx], actions[idx])

                with torch.no_grad():
                    kl = gaussian_kl(old_means[idx], old_std, mean, std)

                ratio = torch.exp(log_prob - old_log_probs[idx])
                adv = advantages[idx]
                surrogate = torch.max(-adv * ratio, -adv * ratio.clamp(1.0 - cfg.clip_ratio, 1.0 + cfg.clip_ratio))
                surrogate_loss = surrogate.mean()
                value_loss = (value - returns[idx]).square()
                if cfg.clip_value_loss:
                    clipped = old_values[idx] + (value - old_values[idx]).clamp(-cfg.clip_ratio, cfg.clip_ratio)
                    value_loss = torch.max(value_loss, (clipped - returns[idx]).square())
                value_loss = value_loss.mean()
                entropy_mean = entropy.mean()
                bc_loss = imitation_loss(mean, teacher[idx], obs[idx], bc_stage_weights)
                if value_only:
                    loss = cfg.value_coef * value_loss
                else:
                    loss = surrogate_loss + cfg.value_coef * value_loss - self.entropy_coef * entropy_mean
                    if bc_coef > 0.0:
                        loss = loss + bc_coef * bc_loss

                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                loss_finite = torch.isfinite(loss)
                if self.dist.enabled:  # one all-reduce: the rank-mean gradient, KL and share of non-finite losses
                    kl, loss_bad = self.dist.average_gradients_(params, kl, (~loss_finite).float()).unbind()
                    loss_finite = loss_bad == 0.0
                grad_norm = nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                finite = loss_finite & torch.isfinite(grad_norm) & torch.isfinite(std).all()
                kl_value, ok = torch.stack((kl, finite.float())).tolist()  # the one sync per minibatch
                if ok < 1.0:
                    self.optimizer.zero_grad(set_to_none=True)
                    skipped += 1
                    continue
                if cfg.adaptive_lr and math.isfinite(kl_value) and not value_only:
                    self._adapt_learning_rate(kl_value)
                self.optimizer.step()
                policy.clamp_log_std_()
                done_steps += 1
                with torch.no_grad():
                    clip_frac = ((ratio - 1.0).abs() > cfg.clip_ratio).float().mean()
                    sums += torch.stack((surrogate_loss, value_loss, entropy_mean, kl, clip_frac, bc_loss)).detach()

        self.skipped_updates += skipped
        n = max(done_steps, 1)
        surrogate_m, value_m, entropy_m, kl_m, clip_m, bc_m = (sums / n).tolist()
        nonfinite_obs, nonfinite_reward = self.nonfinite.tolist()
        self.nonfinite.zero_()
        s.step = 0
        return {
            "loss/surrogate": surrogate_m,
            "loss/value": value_m,
            "loss/entropy": entropy_m,
            "policy/kl": kl_m,
            "policy/clip_fraction": clip_m,
            "policy/mean_std": float(policy.std.detach().mean()),
            "policy/learning_rate": self.learning_rate,
            "policy/entropy_coef": self.entropy_coef,
            "loss/behaviour_cloning": bc_m,
            "policy/bc_coef": bc_coef,
            "robustness/skipped_updates": float(skipped),
            "robustness/nonfinite_obs": nonfinite_obs,
            "robustness/nonfinite_reward": nonfinite_reward,
        }

    def _flat_rollout(self) -> tuple[torch.Tensor, ...]:
        """The stored rollout with steps and worlds in one batch dimension: observations, actions, log-probabilities,
        values, means, returns, advantages (normalized over every rank's worlds when configured) and the teacher's
        actions."""
        s = self.storage
        advantages = s.advantages.flatten(0, 1)
        if self.cfg.normalize_advantages:
            if self.dist.enabled:
                adv_mean, adv_std = self.dist.mean_std(advantages)
            else:
                adv_mean, adv_std = advantages.mean(), advantages.std()
            advantages = (advantages - adv_mean) / (adv_std + 1e-8)
        flat = (s.obs, s.actions, s.log_probs, s.values, s.means, s.returns)
        return (*(t.flatten(0, 1) for t in flat), advantages, s.teacher_actions.flatten(0, 1))

    def _adapt_learning_rate(self, kl: float) -> None:
        """rsl_rl's rule: KL above twice the target → lr / 1.5, below half of it → lr × 1.5, within bounds."""
        lo, hi = self.cfg.lr_bounds
        if kl > 2.0 * self.cfg.desired_kl:
            self.set_learning_rate(max(lo, self.learning_rate / 1.5))
        elif 0.0 < kl < 0.5 * self.cfg.desired_kl:
            self.set_learning_rate(min(hi, self.learning_rate * 1.5))

    # --- state -----------------------------------------------------------------------------------------------

    def set_learning_rate(self, lr: float) -> None:
        """The rate of every later optimizer step (the schedule's state)."""
        self.learning_rate = float(lr)
        for group in self.optimizer.param_groups:
            group["lr"] = self.learning_rate

    def state_dict(self) -> dict:
        return {
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "learning_rate": self.learning_rate,
            "entropy_coef": self.entropy_coef,
            "skipped_updates": self.skipped_updates,
        }

    def load_state_dict(self, state: dict) -> None:
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.set_learning_rate(state["learning_rate"])
        self.entropy_coef = float(state["entropy_coef"])
        self.skipped_updates = int(state.get("skipped_updates", 0))
