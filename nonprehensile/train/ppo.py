"""PPO for the six-stage task: the network of paper Table II, rollout storage on the env's device, GAE with
time-out bootstrapping, the clipped surrogate and value losses, the KL-adaptive learning rate and the dynamic
entropy coefficient of paper IV-G.

The rollout (``act`` / ``record``) never reads a device value back to the host, and ``update`` reads its statistics
once at its end: the KL adapts the learning rate on the device and a non-finite step is skipped there. On a GPU
each piece is a CUDA graph (``PPO``'s docstring).

With several ranks (``nonprehensile.train.distributed``) each holds the same network and its own rollout; the advantage
normalization uses the statistics of all rollouts, and each minibatch's gradients, KL and non-finite flag are
averaged over the ranks in one all-reduce before clipping, so every rank takes the same step.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from nonprehensile.config import NetworkSpec, PPOConfig
from nonprehensile.layout import ACTION_DIM, NUM_STAGES, OBS, OBS_DIM
from nonprehensile.policies.network import ActorCritic
from nonprehensile.train.distributed import Distributed
from nonprehensile.train.graphs import GraphCache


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
    """One rollout of ``steps`` control steps in ``num_envs`` worlds, preallocated on ``device``; ``critic_obs`` is
    ``obs`` itself unless the critic reads more (``critic_obs_dim``)."""

    def __init__(self, steps: int, num_envs: int, device: torch.device, critic_obs_dim: int = OBS_DIM):
        def buf(*shape: int) -> torch.Tensor:
            return torch.zeros((steps, num_envs, *shape), device=device)

        self.steps, self.num_envs = steps, num_envs
        self.obs = buf(OBS_DIM)
        self.critic_obs = buf(critic_obs_dim) if critic_obs_dim != OBS_DIM else self.obs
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
    """The algorithm: ``act`` and ``record`` each control step, then ``compute_returns`` and ``update``.

    Its device work has fixed shapes and no host sync inside a rollout or an update: the adaptive learning rate lives
    in a device tensor that each minibatch step adapts to its KL, a non-finite step is skipped by the fused Adam's
    ``found_inf`` flag, and the update reads its statistics back once. On a GPU, each rollout step's policy work, the
    returns and each minibatch step are CUDA graphs (``train/graphs.py``; ``ppo.cuda_graphs``), replayed as one
    launch each. ``tests/ppo_reference.py`` is the same algorithm written plainly (a host sync per minibatch, the rate
    as a Python float); a test holds the two to the same losses and parameters."""

    def __init__(self, cfg: PPOConfig, num_envs: int, device: torch.device | str, dist: Distributed | None = None):
        self.cfg = cfg
        self.device = torch.device(device)
        self.dist = dist or Distributed()
        self.spec = NetworkSpec.from_config(cfg)
        if self.device.type == "cuda":
            torch.set_float32_matmul_precision("high" if cfg.tf32 else "highest")
        self.policy = ActorCritic(self.spec, cfg.init_std, cfg.std_bounds).to(self.device)
        # All-reduces stay outside graphs: with several ranks every step runs eagerly (still without host syncs).
        self.graphs = GraphCache(self.device, cfg.cuda_graphs and not self.dist.enabled)
        self._lr = torch.tensor(float(cfg.learning_rate), device=self.device)
        """The actor's (and, by default, the critic's) learning rate, adapted on the device by each minibatch's KL."""
        self._critic_lr = self._lr if cfg.critic_learning_rate is None else torch.tensor(
            float(cfg.critic_learning_rate), device=self.device
        )  # fmt: skip
        self.actor_optimizer = self._adam(self.policy.actor_parameters(), self._lr)
        self.critic_optimizer = self._adam(self.policy.critic.parameters(), self._critic_lr)
        self.entropy_coef = entropy_coefficient(cfg.init_std, 0, cfg)
        self.privileged = self.spec.critic_obs_dim != OBS_DIM
        """The critic reads the env's critic observation (``ppo.critic_obs``), passed to ``act`` and the rest."""
        self.storage = RolloutStorage(cfg.steps_per_env, num_envs, self.device, self.spec.critic_obs_dim)
        self.skipped_updates = 0
        """Minibatch updates skipped for a non-finite loss, gradient or std, over the whole run."""
        self.nonfinite = torch.zeros(2, device=self.device)
        """Non-finite observations (worlds) and rewards seen and zeroed since the last ``update``."""
        self._actions_out = torch.zeros(num_envs, ACTION_DIM, device=self.device)
        self._allocate_update_buffers(num_envs)

    def _adam(self, params, lr: torch.Tensor) -> torch.optim.Adam:
        # fused: one kernel for all parameters, a tensor rate and the found_inf skip; capturable inside a graph
        return torch.optim.Adam(list(params), lr=lr, fused=True, capturable=self.graphs.enabled)

    @property
    def optimizers(self) -> tuple[torch.optim.Adam, torch.optim.Adam]:
        return self.actor_optimizer, self.critic_optimizer

    def _allocate_update_buffers(self, num_envs: int) -> None:
        """The inputs and outputs the captured steps read and write, allocated once."""
        s, dev = self.storage, self.device
        batch = s.steps * num_envs
        self._mb_size = max(1, batch // self.cfg.num_minibatches)
        self._idx = torch.zeros(self._mb_size, dtype=torch.long, device=dev)
        self._advantages = torch.zeros(batch, device=dev)
        """The rollout's advantages, normalized for the update."""
        self._obs_in = torch.zeros(num_envs, OBS_DIM, device=dev)
        self._critic_obs_in = torch.zeros(num_envs, self.spec.critic_obs_dim, device=dev)
        self._record_in = torch.zeros(3, num_envs, device=dev)  # reward, done, time-out
        self._final_obs_in = torch.zeros(num_envs, self.spec.critic_obs_dim, device=dev)
        self._entropy_coef_t = torch.zeros((), device=dev)
        self._bc_coef_t = torch.zeros((), device=dev)
        self._bc_weights = torch.ones(NUM_STAGES, device=dev)
        self._allow = torch.ones((), device=dev)
        """0 while a graph's warm-up runs a minibatch step: it then changes nothing."""
        self._found_inf = torch.zeros((), device=dev)
        self._sums = torch.zeros(8, device=dev)
        """surrogate, value, entropy, kl, clip fraction, behaviour cloning, steps taken, steps skipped."""
        for opt in self.optimizers:
            opt.found_inf = self._found_inf  # what the fused step reads (torch.amp.GradScaler's hook)

    # --- rollout ---------------------------------------------------------------------------------------------

    @torch.inference_mode()
    def act(self, obs: torch.Tensor, critic_obs: torch.Tensor | None = None) -> torch.Tensor:
        """Sample actions for ``obs`` and store the transition's first half (with ``critic_obs``, the env's
        ``critic_obs``, where the critic is privileged). Returns a buffer that the env may clip in place; the stored
        log-prob is that of the unclipped sample."""
        t = self.storage.step
        critic_obs = self._critic_input(obs, critic_obs) if self.privileged else None
        if self.graphs.enabled:  # the graph reads its inputs from buffers of its own
            obs = self._obs_in.copy_(obs)
            critic_obs = None if critic_obs is None else self._critic_obs_in.copy_(critic_obs)
            self.graphs.run(("act", t), lambda: self._act(t, obs, critic_obs))
        else:
            self._act(t, obs, critic_obs)
        return self._actions_out

    def _critic_input(self, obs: torch.Tensor, critic_obs: torch.Tensor | None) -> torch.Tensor:
        if not self.privileged:
            return obs
        if critic_obs is None or critic_obs.shape[-1] != self.spec.critic_obs_dim:
            got = "none" if critic_obs is None else f"{critic_obs.shape[-1]} values"
            raise ValueError(f"the critic reads {self.spec.critic_obs_dim} values (ppo.critic_obs), got {got}")
        return critic_obs

    def _act(self, t: int, obs: torch.Tensor, critic_obs: torch.Tensor | None) -> None:
        s = self.storage
        if t == 0:
            s.std.copy_(self.policy.std)
        obs = self._finite(obs, 0)
        if critic_obs is not None:
            critic_obs = self._finite(critic_obs)
            s.critic_obs[t].copy_(critic_obs)
        action, log_prob, value, mean = self.policy.act(obs, critic_obs)
        s.obs[t].copy_(obs)
        s.actions[t].copy_(action)
        s.log_probs[t].copy_(log_prob)
        s.values[t].copy_(value)
        s.means[t].copy_(mean)
        self._actions_out.copy_(action)

    @torch.inference_mode()
    def record(self, reward: torch.Tensor, done: torch.Tensor, time_out: torch.Tensor, final_obs=None) -> torch.Tensor:
        """Store the env's answer to the last ``act``. ``final_obs``: the critic's observation the time-out worlds
        ended on, if the env gives it (a better bootstrap than the observation one step earlier). Returns the reward as
        stored (a non-finite one zeroed), a view of the rollout's row."""
        s, t = self.storage, self.storage.step
        if self.graphs.enabled:
            for row, x in zip(self._record_in, (reward, done, time_out), strict=True):
                row.copy_(x)
            final = None if final_obs is None else self._final_obs_in.copy_(final_obs)
            reward_in, done_in, time_out_in = self._record_in.unbind()
            record = lambda: self._record(t, reward_in, done_in, time_out_in, final)  # noqa: E731
            self.graphs.run(("record", t, final is None), record)
        else:
            self._record(t, reward, done, time_out, final_obs)
        s.step += 1
        return s.rewards[t]

    def _record(self, t: int, reward, done, time_out, final_obs) -> None:
        s = self.storage
        s.rewards[t].copy_(self._finite(reward, 1))
        s.dones[t].copy_(done)
        s.time_outs[t].copy_(time_out)
        if final_obs is None:
            s.bootstrap_values[t].copy_(s.values[t])
        else:
            s.bootstrap_values[t].copy_(self.policy.value(self._finite(final_obs, 0)))

    def _finite(self, x: torch.Tensor, counter: int | None = None) -> torch.Tensor:
        """``x`` with non-finite values set to 0, counted (per world) on the device, no sync. The env resets such
        worlds; one NaN left in the batch would poison the advantage normalization of all of them."""
        if counter is not None:
            bad = ~torch.isfinite(x)
            self.nonfinite[counter] += (bad if x.dim() == 1 else bad.any(-1)).sum()
        return torch.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)

    @torch.inference_mode()
    def compute_returns(self, last_obs: torch.Tensor, last_critic_obs: torch.Tensor | None = None) -> None:
        s = self.storage
        if s.step != s.steps:
            raise RuntimeError(f"rollout holds {s.step} of {s.steps} steps")
        last = self._critic_input(last_obs, last_critic_obs)  # what the critic reads
        if self.graphs.enabled:
            last = self._critic_obs_in.copy_(last)
        self.graphs.run("returns", lambda: self._returns(last))

    def _returns(self, last_critic_obs: torch.Tensor) -> None:
        s = self.storage
        last_values = self.policy.value(self._finite(last_critic_obs))  # counted when it is acted on
        adv, ret = compute_gae(
            s.rewards, s.values, s.dones, s.time_outs, last_values, self.cfg.gamma, self.cfg.lam, s.bootstrap_values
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
        distillation's). Returns the mean losses and the state of the schedules (one host sync)."""
        cfg, s, policy = self.cfg, self.storage, self.policy
        mean_std = float(policy.std.detach().mean())
        self.entropy_coef = entropy_coefficient(mean_std, iteration, cfg)
        self._entropy_coef_t.fill_(self.entropy_coef)
        self._bc_coef_t.fill_(bc_coef)
        if bc_stage_weights is not None:
            self._bc_weights.copy_(bc_stage_weights)
        self._normalize_advantages()
        self._sums.zero_()
        # value_only / with BC / BC weighted: each variant is its own graph (its loss and the optimizers it steps)
        variant = ("critic" if value_only else "ppo", bc_coef > 0.0 and not value_only, bc_stage_weights is not None)
        step = lambda: self._minibatch_step(*variant)  # noqa: E731
        batch = s.steps * s.num_envs
        for _ in range(cfg.num_epochs):
            perm = torch.randperm(batch, device=self.device)
            for k in range(cfg.num_minibatches):
                self._idx.copy_(perm[k * self._mb_size : (k + 1) * self._mb_size])
                self.graphs.run(("update", *variant), step, warmup=2, warm=self._warming)
        *sums, explained = torch.cat((self._sums, self._explained_variance()[None])).tolist()  # the update's one sync
        surrogate_m, value_m, entropy_m, kl_m, clip_m, bc_m = (x / max(sums[6], 1.0) for x in sums[:6])
        skipped = int(sums[7])
        self.skipped_updates += skipped
        nonfinite_obs, nonfinite_reward = self.nonfinite.tolist()
        self.nonfinite.zero_()
        s.step = 0
        return {
            "loss/surrogate": surrogate_m,
            "loss/value": value_m,
            "loss/entropy": entropy_m,
            "loss/explained_variance": explained,
            "policy/kl": kl_m,
            "policy/clip_fraction": clip_m,
            "policy/mean_std": float(policy.std.detach().mean()),
            "policy/learning_rate": self.learning_rate,
            "policy/critic_learning_rate": self.critic_learning_rate,
            "policy/entropy_coef": self.entropy_coef,
            "loss/behaviour_cloning": bc_m,
            "policy/bc_coef": bc_coef,
            "robustness/skipped_updates": float(skipped),
            "robustness/nonfinite_obs": nonfinite_obs,
            "robustness/nonfinite_reward": nonfinite_reward,
        }

    def _explained_variance(self) -> torch.Tensor:
        """1 - Var(returns - values) / Var(returns) over the rollout, the values as the critic gave them while acting:
        how much of the returns' spread the critic foresaw (1: all, 0: no better than their mean)."""
        s = self.storage
        return 1.0 - (s.returns - s.values).var() / s.returns.var().clamp(min=1e-8)

    def _warming(self, on: bool) -> None:
        self._allow.fill_(0.0 if on else 1.0)
        if not on:
            self._sums.zero_()

    def _normalize_advantages(self) -> None:
        """The rollout's advantages into the update's buffer, normalized over every rank's worlds when configured."""
        advantages = self.storage.advantages.flatten()
        if self.cfg.normalize_advantages:
            if self.dist.enabled:
                adv_mean, adv_std = self.dist.mean_std(advantages)
            else:
                adv_mean, adv_std = advantages.mean(), advantages.std()
            advantages = (advantages - adv_mean) / (adv_std + 1e-8)
        self._advantages.copy_(advantages)

    def _minibatch_step(self, variant: str, use_bc: bool = False, weighted: bool = False) -> None:
        """One minibatch of PPO at the indices ``_idx``: losses, gradients (averaged over the ranks), the global-norm
        clip, the KL's learning-rate step and the Adam step, skipped as a whole when anything is non-finite. Device
        work only, with fixed shapes: capturable."""
        cfg, s, policy, idx = self.cfg, self.storage, self.policy, self._idx
        value_only = variant == "critic"
        obs = s.obs.flatten(0, 1)[idx]
        critic_obs = s.critic_obs.flatten(0, 1)[idx] if self.privileged else None
        actions = s.actions.flatten(0, 1)[idx]
        old_values = s.values.flatten()[idx]
        returns = s.returns.flatten()[idx]
        adv = self._advantages[idx]
        log_prob, entropy, value, mean, std = policy.evaluate(obs, actions, critic_obs)
        with torch.no_grad():
            kl = gaussian_kl(s.means.flatten(0, 1)[idx], s.std, mean, std)
        ratio = torch.exp(log_prob - s.log_probs.flatten()[idx])
        surrogate_loss = torch.max(-adv * ratio, -adv * ratio.clamp(1.0 - cfg.clip_ratio, 1.0 + cfg.clip_ratio)).mean()
        value_loss = (value - returns).square()
        if cfg.clip_value_loss and not value_only:  # a warm-up's targets must be reachable: no clip there
            clipped = old_values + (value - old_values).clamp(-cfg.clip_ratio, cfg.clip_ratio)
            value_loss = torch.max(value_loss, (clipped - returns).square())
        value_loss = value_loss.mean()
        entropy_mean = entropy.mean()
        weights = self._bc_weights if weighted else None
        bc_loss = imitation_loss(mean, s.teacher_actions.flatten(0, 1)[idx], obs, weights)
        if value_only:
            loss = cfg.value_coef * value_loss
            params = list(policy.critic.parameters())
            optimizers = (self.critic_optimizer,)
        else:
            loss = surrogate_loss + cfg.value_coef * value_loss - self._entropy_coef_t * entropy_mean
            if use_bc:
                loss = loss + self._bc_coef_t * bc_loss
            params = list(policy.parameters())
            optimizers = self.optimizers

        for opt in optimizers:
            opt.zero_grad(set_to_none=True)
        loss.backward()
        loss_finite = torch.isfinite(loss)
        if self.dist.enabled:  # one all-reduce: the rank-mean gradient, KL and share of non-finite losses
            kl, loss_bad = self.dist.average_gradients_(params, kl, (~loss_finite).float()).unbind()
            loss_finite = loss_bad == 0.0
        grad_norm = nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        finite = loss_finite & torch.isfinite(grad_norm) & torch.isfinite(std).all() & (self._allow > 0.0)
        with torch.no_grad():
            if cfg.adaptive_lr and not value_only:
                self._adapt_learning_rate(kl, finite & torch.isfinite(kl))
            self._found_inf.copy_((~finite).float())
            for opt in optimizers:
                opt.step()
            policy.clamp_log_std_()
            clip_frac = ((ratio - 1.0).abs() > cfg.clip_ratio).float().mean()
            stats = torch.stack((surrogate_loss, value_loss, entropy_mean, kl, clip_frac, bc_loss)).detach()
            ok = finite.float()
            self._sums[:6] += torch.where(finite, stats, torch.zeros_like(stats))
            self._sums[6] += ok
            self._sums[7] += (1.0 - ok) * self._allow

    def _adapt_learning_rate(self, kl: torch.Tensor, apply: torch.Tensor | bool = True) -> None:
        """rsl_rl's rule, on the device: KL above twice the target → lr / 1.5, below half of it → lr × 1.5, within
        bounds; where ``apply`` is false the rate stays."""
        lo, hi = self.cfg.lr_bounds
        target = self.cfg.desired_kl
        lr = self._lr
        new = torch.where(
            kl > 2.0 * target,
            torch.clamp(lr / 1.5, min=lo),
            torch.where((kl > 0.0) & (kl < 0.5 * target), torch.clamp(lr * 1.5, max=hi), lr),
        )
        lr.copy_(torch.where(torch.as_tensor(apply, device=lr.device), new, lr))

    # --- state -----------------------------------------------------------------------------------------------

    @property
    def learning_rate(self) -> float:
        """The actor's current learning rate (a host read of the device value)."""
        return float(self._lr)

    @property
    def critic_learning_rate(self) -> float:
        return float(self._critic_lr)

    def set_learning_rate(self, lr: float) -> None:
        """The rate of every later optimizer step (the schedule's state); the critic's too unless it has its own."""
        self._lr.fill_(float(lr))

    def state_dict(self) -> dict:
        return {
            "model": self.policy.state_dict(),
            "optimizer": {"actor": self.actor_optimizer.state_dict(), "critic": self.critic_optimizer.state_dict()},
            "learning_rate": self.learning_rate,
            **({"critic_learning_rate": self.critic_learning_rate} if self._critic_lr is not self._lr else {}),
            "entropy_coef": self.entropy_coef,
            "skipped_updates": self.skipped_updates,
        }

    def load_state_dict(self, state: dict, critic: bool = True) -> None:
        """``critic`` False: the actor, the std and the actor's optimizer only (a checkpoint whose critic reads other
        inputs); the critic stays as it is."""
        model = state["model"]
        if not critic:
            model = {**{f"critic.{k}": v for k, v in self.policy.critic.state_dict().items()},
                     **{k: v for k, v in model.items() if not k.startswith("critic.")}}  # fmt: skip
        self.policy.load_state_dict(model)
        optimizer = state["optimizer"]
        if "state" in optimizer:  # one Adam over every parameter (before the actor and the critic had one each)
            optimizer = _split_optimizer_state(optimizer, list(self.policy.parameters()), self.optimizers)
        pairs = [("actor", self.actor_optimizer, self._lr), ("critic", self.critic_optimizer, self._critic_lr)]
        for name, opt, lr in pairs[: 2 if critic else 1]:
            _load_optimizer(opt, optimizer[name], lr, capturable=self.graphs.enabled)
        self.graphs.clear()  # the graphs read the optimizer state just replaced
        self.set_learning_rate(state["learning_rate"])
        if self._critic_lr is not self._lr and "critic_learning_rate" in state:
            self._critic_lr.fill_(float(state["critic_learning_rate"]))
        self.entropy_coef = float(state["entropy_coef"])
        self.skipped_updates = int(state.get("skipped_updates", 0))


def _split_optimizer_state(saved: dict, old_order: list[nn.Parameter], optimizers) -> dict:
    """An Adam state over ``old_order`` (all of the policy's parameters) as the states of ``optimizers``, each over
    some of the same parameters."""
    index = {id(p): i for i, p in enumerate(old_order)}
    group = saved["param_groups"][0]
    out = {}
    for name, opt in zip(("actor", "critic"), optimizers, strict=True):
        params = opt.param_groups[0]["params"]
        old_ids = [group["params"][index[id(p)]] for p in params]
        out[name] = {
            "state": {new: saved["state"][old] for new, old in enumerate(old_ids) if old in saved["state"]},
            "param_groups": [{**group, "params": list(range(len(params)))}],
        }
    return out


def _load_optimizer(opt: torch.optim.Adam, saved: dict, lr: torch.Tensor, capturable: bool) -> None:
    """Load ``saved`` into ``opt`` and keep ``opt``'s own settings: a saved group's flags and rate would replace them
    (and decide where Adam's step counts live: on the device, as the fused step needs)."""
    groups = [{**g, "fused": True, "foreach": None, "capturable": capturable} for g in saved["param_groups"]]
    opt.load_state_dict({"state": saved["state"], "param_groups": groups})
    for g in opt.param_groups:
        g["lr"] = lr
