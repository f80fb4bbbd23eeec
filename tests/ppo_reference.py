"""PPO's update written plainly, as the algorithm reads (and as ``train/ppo.py`` ran it before its update moved onto the
device): one Adam over every parameter, the learning rate a Python float adapted after a host read of each
minibatch's KL, a non-finite minibatch skipped by a host-side ``continue``. ``test_ppo.py`` holds ``PPO.update``
(no host sync, device-side rate, fused Adam, CUDA graphs on a GPU) to the same losses and parameters."""

from __future__ import annotations

import math

import torch
from torch import nn

from nonprehensile.train.ppo import PPO, entropy_coefficient, gaussian_kl, imitation_loss


class ReferenceUpdate:
    """The update of ``algo``'s policy on ``algo``'s stored rollout, with its own plain Adam and rate."""

    def __init__(self, algo: PPO):
        self.algo = algo
        self.learning_rate = algo.cfg.learning_rate
        self.optimizer = torch.optim.Adam(algo.policy.parameters(), lr=self.learning_rate, foreach=False)

    def __call__(self, iteration: int, value_only: bool = False, bc_coef: float = 0.0, bc_stage_weights=None):
        algo = self.algo
        cfg, s, policy = algo.cfg, algo.storage, algo.policy
        entropy_coef = entropy_coefficient(float(policy.std.detach().mean()), iteration, cfg)
        obs, actions = s.obs.flatten(0, 1), s.actions.flatten(0, 1)
        critic_obs = s.critic_obs.flatten(0, 1) if algo.privileged else None
        old_log_probs, old_values = s.log_probs.flatten(), s.values.flatten()
        old_means, returns, teacher = s.means.flatten(0, 1), s.returns.flatten(), s.teacher_actions.flatten(0, 1)
        advantages = s.advantages.flatten()
        if cfg.normalize_advantages:
            advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        batch = obs.shape[0]
        mb_size = max(1, batch // cfg.num_minibatches)
        sums = torch.zeros(6)
        done_steps = skipped = 0
        params = list(policy.parameters())
        for _ in range(cfg.num_epochs):
            perm = torch.randperm(batch, device=obs.device)
            for k in range(cfg.num_minibatches):
                idx = perm[k * mb_size : (k + 1) * mb_size]
                critic_in = None if critic_obs is None else critic_obs[idx]
                log_prob, entropy, value, mean, std = policy.evaluate(obs[idx], actions[idx], critic_in)
                with torch.no_grad():
                    kl = gaussian_kl(old_means[idx], s.std, mean, std)
                ratio = torch.exp(log_prob - old_log_probs[idx])
                adv = advantages[idx]
                surrogate = torch.max(-adv * ratio, -adv * ratio.clamp(1.0 - cfg.clip_ratio, 1.0 + cfg.clip_ratio))
                surrogate_loss = surrogate.mean()
                value_loss = (value - returns[idx]).square()
                if cfg.clip_value_loss and not value_only:  # the warm-up fits the returns unclipped
                    clipped = old_values[idx] + (value - old_values[idx]).clamp(-cfg.clip_ratio, cfg.clip_ratio)
                    value_loss = torch.max(value_loss, (clipped - returns[idx]).square())
                value_loss = value_loss.mean()
                entropy_mean = entropy.mean()
                bc_loss = imitation_loss(mean, teacher[idx], obs[idx], bc_stage_weights)
                if value_only:
                    loss = cfg.value_coef * value_loss
                else:
                    loss = surrogate_loss + cfg.value_coef * value_loss - entropy_coef * entropy_mean
                    if bc_coef > 0.0:
                        loss = loss + bc_coef * bc_loss
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                grad_norm = nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                ok = bool(torch.isfinite(loss) & torch.isfinite(grad_norm) & torch.isfinite(std).all())
                if not ok:
                    self.optimizer.zero_grad(set_to_none=True)
                    skipped += 1
                    continue
                kl_value = float(kl)
                if cfg.adaptive_lr and math.isfinite(kl_value) and not value_only:
                    lo, hi = cfg.lr_bounds
                    if kl_value > 2.0 * cfg.desired_kl:
                        self.learning_rate = max(lo, self.learning_rate / 1.5)
                    elif 0.0 < kl_value < 0.5 * cfg.desired_kl:
                        self.learning_rate = min(hi, self.learning_rate * 1.5)
                    for group in self.optimizer.param_groups:
                        group["lr"] = self.learning_rate
                self.optimizer.step()
                policy.clamp_log_std_()
                done_steps += 1
                with torch.no_grad():
                    clip_frac = ((ratio - 1.0).abs() > cfg.clip_ratio).float().mean()
                    sums += torch.stack((surrogate_loss, value_loss, entropy_mean, kl, clip_frac, bc_loss)).cpu()
        s.step = 0
        means = (sums / max(done_steps, 1)).tolist()
        names = ("loss/surrogate", "loss/value", "loss/entropy", "policy/kl", "policy/clip_fraction",
                 "loss/behaviour_cloning")  # fmt: skip
        return {**dict(zip(names, means, strict=True)), "robustness/skipped_updates": float(skipped),
                "policy/learning_rate": self.learning_rate}  # fmt: skip
