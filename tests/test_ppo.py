"""PPO: GAE with time-outs against hand-computed numbers, the entropy schedule, the network of Table II, the
adaptive learning rate, non-finite robustness, and learning a toy task."""

from __future__ import annotations

import copy
import dataclasses
import math

import pytest
import torch
from ppo_reference import ReferenceUpdate
from test_runner import ToyReachEnv, one_torch_thread  # noqa: F401 (an autouse fixture)

from nonprehensile.config import ConfigError, NetworkSpec, PPOConfig
from nonprehensile.layout import ACTION_DIM, CRITIC_OBS, CRITIC_OBS_DIM, NUM_STAGES, OBS, OBS_DIM
from nonprehensile.policies.network import ActorCritic
from nonprehensile.train.ppo import PPO, compute_gae, entropy_coefficient


def test_gae_hand_computed_with_time_out():
    # γ = 0.9, λ = 0.5. World 0 times out after step 1 (bootstrapped with γ·V(obs_1) = 0.9 · 1.0), then a new
    # episode runs into the end of the rollout (bootstrapped with last_values = 2.0). World 1 terminates at the
    # last step (no bootstrap).
    rewards = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 1.0]])
    values = torch.tensor([[0.5, 1.0], [1.0, 1.0], [1.5, 1.0]])
    dones = torch.tensor([[0, 0], [1, 0], [0, 1]], dtype=torch.bool)
    time_outs = torch.tensor([[0, 0], [1, 0], [0, 0]], dtype=torch.bool)
    last_values = torch.tensor([2.0, 5.0])
    adv, ret = compute_gae(rewards, values, dones, time_outs, last_values, gamma=0.9, lam=0.5)
    # World 0: δ2 = 3 + 0.9·2.0 − 1.5 = 3.3;  δ1 = (2 + 0.9·1.0) − 1.0 = 1.9 (cut);  δ0 = 1 + 0.9·1.0 − 0.5 = 1.4
    #          A2 = 3.3, A1 = 1.9, A0 = 1.4 + 0.9·0.5·1.9 = 2.255.
    # World 1: δ2 = 1 − 1 = 0;  δ1 = 0 + 0.9·1 − 1 = −0.1;  δ0 = −0.1;  A1 = −0.1, A0 = −0.1 + 0.45·(−0.1) = −0.145.
    want_adv = torch.tensor([[2.255, -0.145], [1.9, -0.1], [3.3, 0.0]])
    torch.testing.assert_close(adv, want_adv)
    torch.testing.assert_close(ret, want_adv + values)

    # With the value of the observation the episode was cut off on (2.0 instead of 1.0): δ1 = 2 + 1.8 − 1 = 2.8.
    boot = values.clone()
    boot[1, 0] = 2.0
    adv, _ = compute_gae(rewards, values, dones, time_outs, last_values, 0.9, 0.5, bootstrap_values=boot)
    assert adv[1, 0].item() == pytest.approx(2.8)
    assert adv[0, 0].item() == pytest.approx(1.4 + 0.45 * 2.8)


def test_entropy_coefficient_follows_std_and_stops_after_cutoff():
    cfg = PPOConfig()  # c_min 0.001, c_max 0.01, centre 0.75, slope 10, cut-off 3500
    assert entropy_coefficient(0.75, 0, cfg) == pytest.approx(0.0055)
    assert entropy_coefficient(1.5, 10, cfg) == pytest.approx(0.001 + 0.009 / (1.0 + math.exp(7.5)))
    assert entropy_coefficient(0.05, 10, cfg) == pytest.approx(0.001 + 0.009 / (1.0 + math.exp(-7.0)))
    assert entropy_coefficient(0.5, 3500, cfg) == pytest.approx(0.001 + 0.009 / (1.0 + math.exp(-2.5)))
    assert entropy_coefficient(0.5, 3501, cfg) == 0.0
    assert entropy_coefficient(100.0, 0, cfg) == pytest.approx(0.001)  # no overflow far from the centre
    custom = dataclasses.replace(cfg, entropy_coef_min=0.0, entropy_coef_max=1.0, entropy_std_center=0.3)
    assert entropy_coefficient(0.3, 0, custom) == pytest.approx(0.5)


def test_network_shapes_and_softsign_bounds():
    torch.manual_seed(0)
    policy = ActorCritic(NetworkSpec())
    for net in (policy.actor, policy.critic):
        assert (net.stage_embedding.in_features, net.stage_embedding.out_features) == (NUM_STAGES, 9)
        linears = [m for m in net.mlp if isinstance(m, torch.nn.Linear)]
        assert linears[0].in_features == OBS_DIM - NUM_STAGES + 9
        assert [m.out_features for m in linears[:-1]] == [256, 128, 64, 64]
        assert sum(isinstance(m, torch.nn.ELU) for m in net.mlp) == 4
    assert isinstance(policy.actor.mlp[-1], torch.nn.Softsign)
    assert {id(p) for p in policy.actor.parameters()}.isdisjoint(id(p) for p in policy.critic.parameters())

    obs = torch.randn(64, OBS_DIM) * 1e4
    obs[:, OBS["stage_onehot"]] = torch.nn.functional.one_hot(torch.arange(64) % NUM_STAGES, NUM_STAGES).float()
    action, log_prob, value, mean = policy.act(obs)
    assert action.shape == mean.shape == (64, ACTION_DIM) and log_prob.shape == value.shape == (64,)
    assert mean.abs().max() < 1.0  # Softsign keeps the mean inside (-1, 1); the sample may leave it
    assert not torch.allclose(action, mean)

    # The stage one-hot goes through the embedding: changing only the stage changes the output.
    a, b = obs[:1].clone(), obs[:1].clone()
    a[:, OBS["stage_onehot"]] = torch.eye(NUM_STAGES)[0]
    b[:, OBS["stage_onehot"]] = torch.eye(NUM_STAGES)[5]
    assert not torch.allclose(policy.actor(a / 1e4), policy.actor(b / 1e4))


def test_log_std_stays_within_bounds():
    policy = ActorCritic(NetworkSpec(), init_std=1.0, std_bounds=(0.05, 1.5))
    with torch.no_grad():
        policy.log_std.fill_(10.0)
    assert torch.allclose(policy.std, torch.full((ACTION_DIM,), 1.5))
    policy.clamp_log_std_()
    assert policy.log_std.max().item() == pytest.approx(math.log(1.5))
    with torch.no_grad():
        policy.log_std.fill_(-10.0)
    assert torch.allclose(policy.std, torch.full((ACTION_DIM,), 0.05))


def test_gaussian_log_prob_matches_torch_distributions():
    mean, std, x = torch.randn(5, ACTION_DIM), torch.rand(ACTION_DIM) + 0.1, torch.randn(5, ACTION_DIM)
    from nonprehensile.policies.network import gaussian_log_prob

    want = torch.distributions.Normal(mean, std).log_prob(x).sum(-1)
    torch.testing.assert_close(gaussian_log_prob(x, mean, std), want)


def test_adaptive_learning_rate_rule():
    algo = PPO(PPOConfig(), num_envs=2, device="cpu")
    algo._adapt_learning_rate(torch.tensor(0.05))  # > 2 · 0.01
    assert algo.learning_rate == pytest.approx(1e-3 / 1.5)
    algo._adapt_learning_rate(torch.tensor(0.001))  # < 0.01 / 2
    assert algo.learning_rate == pytest.approx(1e-3)
    algo._adapt_learning_rate(torch.tensor(0.015))  # inside the band: unchanged
    assert algo.learning_rate == pytest.approx(1e-3)
    for _ in range(50):
        algo._adapt_learning_rate(torch.tensor(1.0))
    assert algo.learning_rate == pytest.approx(1e-5)
    assert algo.actor_optimizer.param_groups[0]["lr"].item() == pytest.approx(1e-5)
    for _ in range(50):
        algo._adapt_learning_rate(torch.tensor(1e-6))
    assert algo.learning_rate == pytest.approx(1e-2)


def test_config_refuses_impossible_values():
    with pytest.raises(ConfigError, match="ppo.gamma"):
        PPOConfig(gamma=1.5).validate()
    with pytest.raises(ConfigError, match="ppo.init_std"):
        PPOConfig(init_std=3.0).validate()


def collect(algo: PPO, env: ToyReachEnv, obs: torch.Tensor) -> torch.Tensor:
    for _ in range(algo.cfg.steps_per_env):
        obs, reward, done, time_out, _ = env.step(algo.act(obs, env.critic_obs))
        algo.record(reward, done, time_out)
    algo.compute_returns(obs, env.critic_obs)
    return obs


def test_non_finite_loss_skips_the_update():
    torch.manual_seed(0)
    cfg = PPOConfig(steps_per_env=8)
    env = ToyReachEnv(16)
    algo = PPO(cfg, env.num_envs, "cpu")
    collect(algo, env, env.reset())
    algo.storage.rewards[3, 5] = float("nan")
    algo.compute_returns(env.obs, env.critic_obs)  # the NaN reaches every advantage through the normalization
    before = [p.detach().clone() for p in algo.policy.parameters()]
    stats = algo.update(0)
    assert stats["robustness/skipped_updates"] == cfg.num_epochs * cfg.num_minibatches
    assert algo.skipped_updates == cfg.num_epochs * cfg.num_minibatches
    for p, q in zip(before, algo.policy.parameters(), strict=True):
        assert torch.equal(p, q)
    assert all(st["step"].item() == 0 for opt in algo.optimizers for st in opt.state.values())  # no Adam step

    # The next (finite) rollout trains normally.
    collect(algo, env, env.obs)
    stats = algo.update(1)
    assert stats["robustness/skipped_updates"] == 0.0
    assert any(not torch.equal(p, q) for p, q in zip(before, algo.policy.parameters(), strict=True))


def test_non_finite_observations_and_rewards_are_zeroed_and_counted():
    algo = PPO(PPOConfig(steps_per_env=1, critic_obs="policy"), num_envs=4, device="cpu")
    obs = torch.zeros(4, OBS_DIM)
    obs[2, 10] = float("inf")
    obs[3, 0] = float("nan")
    actions = algo.act(obs)
    assert torch.isfinite(actions).all()
    algo.record(torch.tensor([0.0, float("nan"), 1.0, 1.0]), torch.zeros(4, dtype=torch.bool), torch.zeros(4))
    algo.compute_returns(torch.zeros(4, OBS_DIM))
    stats = algo.update(0)
    assert stats["robustness/nonfinite_obs"] == 2.0 and stats["robustness/nonfinite_reward"] == 1.0
    assert stats["robustness/skipped_updates"] == 0.0


def test_ppo_improves_the_toy_task():
    # The return of the stochastic policy (the one PPO optimizes) per step rises by 0.05-0.08 in 20 iterations for
    # seeds 0-4, with either critic (the privileged one sees the toy's clock; measured 2026-12-25). The mean alone
    # is not a fair measure while the std is large: with the env's clipping, the best mean lies beyond the target.
    torch.manual_seed(0)
    env = ToyReachEnv(32, seed=0)
    # the std and γ the numbers above were measured with: the task's default std (0.3) starts the toy close to its
    # best, and its γ (0.999, for a multi-second task) suits an 8-step toy less
    cfg = PPOConfig(steps_per_env=16, init_std=0.5, std_bounds=(0.05, 1.0), gamma=0.995)
    algo = PPO(cfg, env.num_envs, "cpu")
    obs, rewards = env.reset(), []
    for it in range(20):
        obs = collect(algo, env, obs)
        rewards.append(algo.storage.rewards.mean().item())
        algo.update(it)
    first, last = sum(rewards[:3]) / 3, sum(rewards[-3:]) / 3
    assert last > first + 0.04, rewards
    assert algo.policy.std.mean().item() < 0.95


def _rollout_pair(device: str, cfg: PPOConfig, seed: int = 0):
    """A PPO with one toy rollout stored, and a deep copy of it for the reference update."""
    torch.manual_seed(seed)
    env = ToyReachEnv(16, device=device, seed=seed)
    algo = PPO(cfg, env.num_envs, device)
    obs = collect(algo, env, env.reset())
    algo.storage.teacher_actions.copy_(torch.rand_like(algo.storage.teacher_actions) * 2.0 - 1.0)
    return algo, copy.deepcopy(algo), env, obs


def _assert_same_update(algo: PPO, ref: ReferenceUpdate, seed: int, **kwargs) -> None:
    torch.manual_seed(seed)  # the same minibatch permutations for both
    got = algo.update(0, **kwargs)
    torch.manual_seed(seed)
    want = ref(0, **kwargs)
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-4, abs=1e-6), key
    for name, p in algo.policy.named_parameters():
        q = dict(ref.algo.policy.named_parameters())[name]
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-6, msg=name)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"value_only": True}, {"bc_coef": 0.5, "bc_stage_weights": torch.tensor([8.0, 1, 1, 1, 1, 6])}],
    ids=["ppo", "critic-warm-up", "behaviour-cloning"],
)
@pytest.mark.parametrize("critic_obs", ["privileged", "policy"])
def test_update_equals_the_plain_reference(device, kwargs, critic_obs):
    # The update as it runs (device-side adaptive rate, fused Adam with its found_inf skip, no host sync; CUDA graphs
    # with --cuda) against the algorithm written plainly: the same losses, rate and parameters after two updates
    # (the second from Adam's state of the first), one of its minibatches poisoned so that it is skipped.
    # a small KL target: the rate moves at almost every minibatch
    # full float32 products (ppo.tf32 off): the two paths order their sums differently, and TF32 rounds each term
    cfg = PPOConfig(steps_per_env=8, desired_kl=0.002, critic_obs=critic_obs, tf32=False)
    algo, twin, env, obs = _rollout_pair(device, cfg)
    ref = ReferenceUpdate(twin)
    kwargs = {k: v.to(device) if isinstance(v, torch.Tensor) else v for k, v in kwargs.items()}
    _assert_same_update(algo, ref, seed=1, **kwargs)
    assert algo.learning_rate != cfg.learning_rate or kwargs.get("value_only")  # the rate did move
    collect(algo, env, obs)
    twin.storage.__dict__.update({k: v.clone() for k, v in algo.storage.__dict__.items() if torch.is_tensor(v)})
    for a in (algo, twin):
        a.storage.actions[3, 2, 0] = float("inf")  # one sample's log-prob is -inf: its minibatch is skipped
    _assert_same_update(algo, ref, seed=3, **kwargs)


def test_checkpoint_with_one_adam_loads_into_the_actor_and_critic_adams():
    # Checkpoints before the split hold one Adam over every parameter (the shipped policy's among them).
    algo, twin, _, _ = _rollout_pair("cpu", PPOConfig(steps_per_env=4))
    ref = ReferenceUpdate(twin)
    torch.manual_seed(0)
    ref(0)
    old = {**twin.state_dict(), "optimizer": ref.optimizer.state_dict()}
    algo.load_state_dict(old)
    moments = {id(p): ref.optimizer.state[p]["exp_avg"] for p in twin.policy.parameters()}
    for opt in algo.optimizers:
        for p in opt.param_groups[0]["params"]:
            name = next(n for n, q in algo.policy.named_parameters() if q is p)
            want = moments[id(dict(twin.policy.named_parameters())[name])]
            torch.testing.assert_close(opt.state[p]["exp_avg"], want)
            assert opt.state[p]["step"].item() == cfg_steps(algo.cfg)
    assert algo.actor_optimizer.param_groups[0]["lr"] is algo._lr  # the device rate, not the saved float


def cfg_steps(cfg: PPOConfig) -> int:
    return cfg.num_epochs * cfg.num_minibatches


def test_a_privileged_critic_reads_the_critic_observation_and_the_actor_does_not():
    algo = PPO(PPOConfig(steps_per_env=2), num_envs=4, device="cpu")
    assert algo.privileged and algo.spec.critic_obs_dim == CRITIC_OBS_DIM
    obs = torch.zeros(4, OBS_DIM)
    with pytest.raises(ValueError, match="critic reads 67 values"):
        algo.act(obs)
    critic_obs = torch.cat((obs, torch.zeros(4, CRITIC_OBS_DIM - OBS_DIM)), dim=1)
    clock = critic_obs.clone()
    clock[:, CRITIC_OBS["stage_time_left"]] = 1.0
    with torch.no_grad():
        policy = algo.policy
        assert not torch.allclose(policy.value(critic_obs), policy.value(clock))  # the extras reach the value
    torch.manual_seed(0)
    a = algo.act(obs, critic_obs).clone()
    algo.storage.step = 0
    torch.manual_seed(0)
    b = algo.act(obs, clock).clone()
    torch.testing.assert_close(a, b, rtol=0, atol=0)  # ... and not the action
    assert torch.equal(algo.storage.critic_obs[0], clock)
