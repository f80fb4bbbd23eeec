"""Runner: checkpoints (save → load, resume, refusals), Ctrl-C, the per-iteration statistics. ``ToyReachEnv``, a
tiny torch env that follows the contract of ``nonprehensile.task.env``, is shared with test_ppo and test_train_cli."""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import signal

import pytest
import torch

from nonprehensile.config import PPOConfig, RunnerConfig
from nonprehensile.layout import ACTION_DIM, CRITIC_OBS, CRITIC_OBS_DIM, NUM_STAGES, OBS, OBS_DIM, STAGE_LABELS
from nonprehensile.task.vec_env import VecEnv
from nonprehensile.train import (
    CheckpointError,
    EpisodeStats,
    IncompatibleCheckpointError,
    Runner,
    check_compatible,
    latest_checkpoint,
    load_policy,
    read_checkpoint,
)


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """These networks are small: on a shared CPU, a second torch thread makes them several times slower."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


class ToyReachEnv:
    """A learnable stand-in for the task: the action should equal the 7 target values in obs[:, :7] plus an
    offset set by the stage (-0.15 in C to +0.15 in TB, so the stage one-hot matters); obs[:, 7] is the share
    of the episode left. Reward 1 − mean squared error of the clipped action per step; episodes time out after
    ``episode_length`` steps, and end early (terminated) when the first joint's action is more than 1.5 off.
    Returned tensors are views of buffers overwritten by the next step, as in the real env."""

    def __init__(self, num_envs: int, device: str = "cpu", seed: int = 0, episode_length: int = 8, interrupt_at=None):
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.episode_length = episode_length
        self.interrupt_at = interrupt_at
        self.steps_taken = 0
        self.gen = torch.Generator(device=self.device).manual_seed(seed)
        self.target = torch.zeros(num_envs, ACTION_DIM, device=self.device)
        self.stage = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.t = torch.zeros(num_envs, dtype=torch.long, device=self.device)
        self.obs = torch.zeros(num_envs, OBS_DIM, device=self.device)
        self.critic_obs = torch.zeros(num_envs, CRITIC_OBS_DIM, device=self.device)
        """The 52 and the episode's time (the rest of the privileged parts stay 0 here)."""
        self.reward = torch.zeros(num_envs, device=self.device)
        self.done = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self.time_out = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        self.closed = False

    def _reset(self, mask: torch.Tensor) -> None:
        n = self.num_envs
        target = (torch.rand(n, ACTION_DIM, generator=self.gen, device=self.device) * 2.0 - 1.0) * 0.6
        stage = torch.randint(0, NUM_STAGES, (n,), generator=self.gen, device=self.device)
        self.target = torch.where(mask[:, None], target, self.target)
        self.stage = torch.where(mask, stage, self.stage)
        self.t = torch.where(mask, torch.zeros_like(self.t), self.t)

    def _write_obs(self) -> None:
        self.obs.zero_()
        self.obs[:, :ACTION_DIM] = self.target
        self.obs[:, ACTION_DIM] = 1.0 - self.t.float() / self.episode_length
        self.obs[:, OBS["stage_onehot"]] = torch.nn.functional.one_hot(self.stage, NUM_STAGES).float()
        self.critic_obs.zero_()
        self.critic_obs[:, :OBS_DIM] = self.obs
        self.critic_obs[:, CRITIC_OBS["episode_time"]] = self.t.float()[:, None] / self.episode_length

    def desired(self) -> torch.Tensor:
        return self.target + 0.3 * (self.stage.float()[:, None] / (NUM_STAGES - 1) - 0.5)

    def reward_of(self, actions: torch.Tensor) -> torch.Tensor:
        return 1.0 - (actions.clamp(-1.0, 1.0) - self.desired()).square().mean(-1)

    def reset(self) -> torch.Tensor:
        self._reset(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        self._write_obs()
        return self.obs

    def step(self, actions: torch.Tensor):
        self.steps_taken += 1
        if self.interrupt_at is not None and self.steps_taken >= self.interrupt_at:
            raise KeyboardInterrupt
        a = actions.clamp(-1.0, 1.0)
        self.reward.copy_(self.reward_of(a))
        terminated = (a[:, 0] - self.desired()[:, 0]).abs() > 1.5
        self.t += 1
        self.time_out.copy_((self.t >= self.episode_length) & ~terminated)
        self.done.copy_(terminated | self.time_out)
        info = {
            "reward/reach": self.reward.mean(),
            "termination/far": terminated.float().sum(),
            "success": (self.reward > 0.99).float().mean(),
            "not_a_scalar": self.reward,
        }
        for i, label in enumerate(STAGE_LABELS):
            info[f"stage_reached/{label}"] = torch.tensor(1.0 if i == 0 else 0.5 / i)
        self._reset(self.done)
        self._write_obs()
        return self.obs, self.reward, self.done, self.time_out, info

    def close(self) -> None:
        self.closed = True


SMALL = PPOConfig(steps_per_env=8, num_epochs=2, num_minibatches=2)


def make_runner(tmp_path, ppo_cfg: PPOConfig = SMALL, num_envs: int = 16, seed: int = 0, **env_kw) -> Runner:
    torch.manual_seed(seed)
    env = ToyReachEnv(num_envs, seed=seed, **env_kw)
    return Runner(env, ppo_cfg, RunnerConfig(num_iterations=2, save_interval=1), tmp_path / "run", console=None)


def test_the_toy_env_keeps_the_env_contract():
    assert isinstance(ToyReachEnv(2), VecEnv)


def test_save_load_gives_identical_outputs(tmp_path):
    runner = make_runner(tmp_path)
    result = runner.learn(2)
    assert result.checkpoint == tmp_path / "run" / "checkpoints" / "model_000002.pt"
    obs = torch.randn(32, OBS_DIM)
    obs[:, OBS["stage_onehot"]] = torch.nn.functional.one_hot(torch.arange(32) % NUM_STAGES, NUM_STAGES).float()
    critic_obs = torch.cat((obs, torch.rand(32, CRITIC_OBS_DIM - OBS_DIM)), dim=1)
    with torch.no_grad():
        want_action = runner.algo.policy.actor(obs)
        want_value = runner.algo.policy.value(critic_obs)

    other = make_runner(tmp_path / "other", seed=123)
    other.load(result.checkpoint)
    with torch.no_grad():
        torch.testing.assert_close(other.algo.policy.actor(obs), want_action, rtol=0, atol=0)
        torch.testing.assert_close(other.algo.policy.value(critic_obs), want_value, rtol=0, atol=0)
    assert other.algo.learning_rate == runner.algo.learning_rate
    assert other.iteration == 2

    actor = load_policy(result.checkpoint, "cpu")
    assert not actor.training and not any(p.requires_grad for p in actor.parameters())
    torch.testing.assert_close(actor(obs), want_action, rtol=0, atol=0)


def test_a_checkpoint_with_the_policys_critic_goes_on_with_a_new_privileged_critic(tmp_path):
    # The shipped student and every checkpoint before ppo.critic_obs have a critic of the 52 inputs: a run that asks
    # for the privileged critic keeps their actor, std and actor optimizer, and starts its critic anew.
    from nonprehensile.policies import trained_ppo_config

    old = make_runner(tmp_path / "old", dataclasses.replace(SMALL, critic_obs="policy"))
    old_path = old.learn(2).checkpoint
    ckpt = read_checkpoint(old_path)
    del ckpt["ppo_config"]["critic_obs"]  # as a record from before the field
    assert trained_ppo_config(ckpt).critic_obs == "policy"
    new = make_runner(tmp_path / "new", seed=5)
    fresh_critic = copy.deepcopy(new.algo.policy.critic.state_dict())
    with pytest.raises(IncompatibleCheckpointError):  # without the new critic's leave, the networks differ
        check_compatible(ckpt, new.algo.spec)
    new.load(ckpt)
    assert new.algo.privileged and new.iteration == 2
    for name, p in old.algo.policy.actor.state_dict().items():
        torch.testing.assert_close(new.algo.policy.actor.state_dict()[name], p, rtol=0, atol=0)
    torch.testing.assert_close(new.algo.policy.log_std, old.algo.policy.log_std, rtol=0, atol=0)
    for name, p in fresh_critic.items():
        torch.testing.assert_close(new.algo.policy.critic.state_dict()[name], p, rtol=0, atol=0)
    assert len(new.algo.actor_optimizer.state) > 0 and len(new.algo.critic_optimizer.state) == 0
    new.learn(3)  # and it trains on


def test_resume_continues_iteration_count_schedule_and_rng(tmp_path):
    cfg = dataclasses.replace(SMALL, entropy_cutoff_iteration=2)  # iterations 0..2 get a bonus, 3 and on none
    first = make_runner(tmp_path, cfg)
    first.learn(2)
    assert first.algo.entropy_coef > 0.0
    ckpt_path = latest_checkpoint(first.run_dir)
    assert ckpt_path.name == "model_000002.pt"
    ckpt = read_checkpoint(ckpt_path)
    assert ckpt["iteration"] == 2 and ckpt["env_steps"] == 2 * 8 * 16
    after_save = torch.rand(4)  # the draw that follows the saved RNG state

    resumed = make_runner(tmp_path, cfg, seed=99)
    resumed.load(ckpt_path)
    assert resumed.iteration == 2
    assert resumed.algo.learning_rate == pytest.approx(ckpt["learning_rate"])
    assert resumed.algo.entropy_coef == pytest.approx(ckpt["entropy_coef"])
    torch.testing.assert_close(torch.rand(4), after_save)

    result = resumed.learn(4)
    assert result.iteration == 4 and resumed.env_steps == 4 * 8 * 16
    assert resumed.algo.entropy_coef == 0.0  # iteration 3 is past the cut-off
    names = sorted(p.name for p in (tmp_path / "run" / "checkpoints").glob("model_*.pt"))
    assert names == ["model_000001.pt", "model_000002.pt", "model_000003.pt", "model_000004.pt"]


def test_resume_with_another_learning_rate_or_a_fixed_schedule_takes_the_configs(tmp_path):
    path = make_runner(tmp_path).learn(1).checkpoint
    ckpt = read_checkpoint(path)
    ckpt["learning_rate"] = 1e-5  # as adapted down in training
    changed = make_runner(tmp_path / "a", dataclasses.replace(SMALL, learning_rate=3e-4))
    changed.load(ckpt)
    assert changed.algo.learning_rate == pytest.approx(3e-4)  # a float32 on the device
    assert all(g["lr"].item() == pytest.approx(3e-4) for opt in changed.algo.optimizers for g in opt.param_groups)
    fixed = make_runner(tmp_path / "b", dataclasses.replace(SMALL, adaptive_lr=False))
    fixed.load(ckpt)
    assert fixed.algo.learning_rate == pytest.approx(SMALL.learning_rate)
    same = make_runner(tmp_path / "c")
    same.load(ckpt)
    assert same.algo.learning_rate == pytest.approx(1e-5)  # the adapted rate goes on


def test_checkpoint_for_another_layout_or_network_is_refused(tmp_path):
    path = make_runner(tmp_path).learn(1).checkpoint
    ckpt = torch.load(path, weights_only=True)
    ckpt["layout_version"], ckpt["obs_dim"] = "v0-48", 48
    bad = tmp_path / "old_layout.pt"
    torch.save(ckpt, bad)
    with pytest.raises(IncompatibleCheckpointError, match="layout v0-48"):
        read_checkpoint(bad)
    with pytest.raises(IncompatibleCheckpointError):
        load_policy(bad)

    small_net = dataclasses.replace(SMALL, hidden_sizes=(32, 32))
    other = make_runner(tmp_path / "small", small_net).learn(1).checkpoint
    assert load_policy(other)(torch.zeros(1, OBS_DIM)).shape == (1, ACTION_DIM)  # loads as what it is
    with pytest.raises(IncompatibleCheckpointError, match="another network"):
        make_runner(tmp_path / "default").load(other)


def test_corrupt_or_missing_checkpoint_raises_checkpoint_error(tmp_path):
    corrupt = tmp_path / "model_000001.pt"
    corrupt.write_bytes(b"not a zip file at all")
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        read_checkpoint(corrupt)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        read_checkpoint(tmp_path / "missing.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a nonprehensile"):
        read_checkpoint(tmp_path / "foreign.pt")


def test_keyboard_interrupt_writes_a_checkpoint_and_returns(tmp_path):
    runner = make_runner(tmp_path, interrupt_at=8 + 3)  # in the second iteration's rollout
    result = runner.learn(5)
    assert result.interrupted and result.iteration == 1 and result.stop_signal == signal.SIGINT
    assert result.checkpoint.name == "model_000001.pt" and result.checkpoint.is_file()
    assert read_checkpoint(result.checkpoint)["iteration"] == 1
    assert not list((tmp_path / "run" / "checkpoints").glob(".*tmp"))  # no temporary file left behind


def test_sigterm_writes_a_checkpoint_and_returns(tmp_path, monkeypatch):
    """``kill`` (a scheduler's preemption) saves like Ctrl-C, and not in the middle of an update."""
    runner = make_runner(tmp_path)
    update = runner.algo.update
    calls = []

    def update_then_terminated(it, **kwargs):
        calls.append(it)
        if len(calls) == 2:  # SIGTERM arrives inside the second update: it finishes, then training stops
            os.kill(os.getpid(), signal.SIGTERM)
        return update(it, **kwargs)

    monkeypatch.setattr(runner.algo, "update", update_then_terminated)
    result = runner.learn(5)
    assert result.interrupted and result.iteration == 2 and result.stop_signal == signal.SIGTERM  # exit code 143
    assert read_checkpoint(result.checkpoint)["iteration"] == 2
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is put back


def test_episode_stats_reduce_info_keys_by_kind():
    stats = EpisodeStats(num_envs=4, device=torch.device("cpu"))
    reward = torch.tensor([1.0, 2.0, 3.0, 4.0])
    done0 = torch.tensor([True, False, False, False])
    stats.step(reward, done0, {"stage_reached/C": torch.tensor(1.0), "termination/x": 2.0, "reward/a": 0.5})
    done1 = torch.tensor([False, True, True, False])
    stats.step(reward, done1, {"stage_reached/C": torch.tensor(0.25), "termination/x": 1.0, "reward/a": 1.5})
    stats.step(reward, torch.zeros(4, dtype=torch.bool), {"reward/a": 4.0})  # a partial info dict
    out = stats.read()
    assert out["episode/finished"] == 3.0
    assert out["episode/return"] == pytest.approx((1.0 + 4.0 + 6.0) / 3)  # world 0 after 1 step, 1 and 2 after 2
    assert out["episode/length"] == pytest.approx((1 + 2 + 2) / 3)
    assert out["stage_reached/C"] == pytest.approx((1.0 * 1 + 0.25 * 2) / 3)  # weighted by episodes finished
    assert out["termination/x"] == 3.0  # counts add up
    assert out["reward/a"] == pytest.approx((0.5 + 1.5 + 4.0) / 3)  # plain mean over the steps that had it
    assert out["train/mean_step_reward"] == pytest.approx(2.5)
    empty = stats.read()
    assert empty["episode/finished"] == 0.0 and "episode/return" not in empty


def test_runner_logs_every_scalar_info_key(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    runner = make_runner(tmp_path)
    result = runner.learn(2)
    acc = EventAccumulator(str(tmp_path / "run"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for tag in ("reward/reach", "termination/far", "success", "stage_reached/TB", "policy/entropy_coef"):
        assert tag in tags
    assert "not_a_scalar" not in tags
    assert [e.step for e in acc.Scalars("policy/mean_std")] == [0, 1]
    assert math.isfinite(result.stats["episode/return"])
