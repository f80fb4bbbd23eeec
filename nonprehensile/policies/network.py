"""The network of paper Table II: the stage one-hot embedded and concatenated with the other observations, an ELU
MLP for the actor (its Softsign head the action's mean) and one for the critic, and the state-independent log std;
``gaussian_log_prob`` of the actions it draws. PPO (``nonprehensile.train.ppo``) trains it; eval, play, export and
the distillation's students read it from checkpoints (``nonprehensile.policies``)."""

from __future__ import annotations

import math

import torch
from torch import nn

from nonprehensile.config import NetworkSpec, PPOConfig
from nonprehensile.layout import OBS, OBS_DIM

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


class StageMLP(nn.Module):
    """Stage one-hot → linear embedding, concatenated with the other observations → ELU MLP → head.

    The stage one-hot is the last ``num_stages`` of the policy's 52 values (``OBS["stage_onehot"]``); a privileged
    critic's further inputs (``layout.CRITIC_OBS``, ``in_dim`` > 52) follow them and join the other values."""

    def __init__(self, spec: NetworkSpec, out_dim: int, out_activation: nn.Module | None = None, in_dim: int = OBS_DIM):
        super().__init__()
        stage = OBS["stage_onehot"]
        fits = spec.obs_dim == OBS_DIM and stage.stop == OBS_DIM and stage.stop - stage.start == spec.num_stages
        if not fits or in_dim < OBS_DIM:
            raise ValueError(f"network spec {spec} does not fit the observation layout (stage one-hot last)")
        self.num_other, self.stage_stop, self.num_extra = stage.start, stage.stop, in_dim - OBS_DIM
        self.stage_embedding = nn.Linear(spec.num_stages, spec.stage_embedding_size)
        layers: list[nn.Module] = []
        width = self.num_other + self.num_extra + spec.stage_embedding_size
        for h in spec.hidden_sizes:
            layers += [nn.Linear(width, h), nn.ELU()]
            width = h
        layers.append(nn.Linear(width, out_dim))
        if out_activation is not None:
            layers.append(out_activation)
        self.mlp = nn.Sequential(*layers)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        stage = self.stage_embedding(obs[..., self.num_other : self.stage_stop])
        if self.num_extra > 0:
            return self.mlp(torch.cat((obs[..., : self.num_other], obs[..., self.stage_stop :], stage), dim=-1))
        return self.mlp(torch.cat((obs[..., : self.num_other], stage), dim=-1))


class ActorCritic(nn.Module):
    """Separate actor (Softsign mean in (-1, 1)) and critic of the same trunk, and a state-independent log-std
    clamped to ``std_bounds``. The actor reads the policy's 52 values; the critic reads ``spec.critic_obs_dim`` (the
    52, or the privileged 67 of ``layout.CRITIC_OBS``), passed as ``critic_obs`` where they differ."""

    def __init__(
        self,
        spec: NetworkSpec,
        init_std: float = PPOConfig.init_std,
        std_bounds: tuple[float, float] = PPOConfig.std_bounds,
    ):
        super().__init__()
        self.spec = spec
        self.actor = StageMLP(spec, spec.action_dim, nn.Softsign())
        self.critic = StageMLP(spec, 1, in_dim=spec.critic_obs_dim)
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

    def actor_parameters(self) -> list[nn.Parameter]:
        """What the actor's optimizer steps: the actor's weights and the log-std."""
        return [*self.actor.parameters(), self.log_std]

    def act(self, obs: torch.Tensor, critic_obs: torch.Tensor | None = None):
        """(sampled action, its log-prob, value, mean) for a batch of observations (the critic's: ``critic_obs``,
        default ``obs``)."""
        mean = self.actor(obs)
        std = self.std
        action = mean + std * torch.randn_like(mean)
        return action, gaussian_log_prob(action, mean, std), self.value(obs if critic_obs is None else critic_obs), mean

    def evaluate(self, obs: torch.Tensor, actions: torch.Tensor, critic_obs: torch.Tensor | None = None):
        """(log-prob of ``actions``, entropy, value, mean, std) under the current parameters."""
        mean = self.actor(obs)
        std = self.std
        entropy = (0.5 + _LOG_SQRT_2PI + std.log()).sum().expand(obs.shape[:-1])
        value = self.value(obs if critic_obs is None else critic_obs)
        return gaussian_log_prob(actions, mean, std), entropy, value, mean, std


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Log-density of a diagonal Gaussian, summed over the last axis. Written out (not torch.distributions) so
    that a non-finite value flows through to the loss check instead of raising in argument validation."""
    return (-0.5 * ((x - mean) / std).square() - std.log() - _LOG_SQRT_2PI).sum(-1)
