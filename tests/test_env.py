"""The environment contract (nonprehensile/task/env.py) on Warp's CPU device."""

import re
from dataclasses import replace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from nonprehensile.config import (
    ConfigError,
    ContactConfig,
    EnvConfig,
    ObservationConfig,
    RandomizationConfig,
    SimConfig,
    TaskConfig,
    TerminationConfig,
    apply_overrides,
    training_config,
)
from nonprehensile.kernels.terminations import Termination
from nonprehensile.layout import ACTION_DIM, OBS, OBS_DIM, TEACHER_OBS, TEACHER_OBS_DIM, Stage
from nonprehensile.sim.scene import Scene
from nonprehensile.task.env import make_env
from nonprehensile.task.vec_env import VecEnv

N = 6


@pytest.fixture(scope="module")
def env():
    cfg = EnvConfig(termination=replace(TerminationConfig(), time_out_steps=40))
    return make_env(N, seed=3, config=cfg)


def test_reset_and_step_follow_the_contract(env):
    assert isinstance(env, VecEnv)
    obs = env.reset()
    assert obs.shape == (N, OBS_DIM) and obs.dtype == torch.float32
    assert torch.isfinite(obs).all()
    assert torch.all(obs[:, OBS["stage_onehot"]].argmax(dim=1) == Stage.CATCH)
    assert torch.all(obs[:, OBS["prev_action"]] == 0)
    actions = torch.full((N, ACTION_DIM), 0.3, device=env.device)
    obs, reward, done, time_out, info = env.step(actions)
    assert reward.shape == (N,) and done.dtype == torch.bool and time_out.dtype == torch.bool
    assert info["reward_terms"].shape == (len(env.term_names),)
    np.testing.assert_allclose(obs[:, OBS["prev_action"]].cpu().numpy(), 0.3, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(N, 3, device=env.device))


def test_time_out_resets_the_world_and_is_counted_apart(env):
    env.reset()
    before = env.episode_counters()["end_count"].clone()
    labels = env.end_count_labels
    saw_time_out = False
    for _ in range(45):
        obs, _, done, time_out, _ = env.step(torch.zeros(N, ACTION_DIM, device=env.device))
        if time_out.any():
            saw_time_out = True
            # the world was reset inside the step: its new episode has just begun
            assert torch.all(env.views.episode_step[time_out] == 0)
            assert torch.all(obs[time_out][:, OBS["stage_onehot"]].argmax(dim=1) == Stage.CATCH)
    assert saw_time_out or env.episode_counters()["end_count"][labels.index("ball_missed")] > before[7]
    delta = env.episode_counters()["end_count"] - before
    assert delta[labels.index("episodes")] == delta[1:].sum()  # every ended episode has exactly one cause


def test_non_finite_world_is_reset_counted_and_the_run_goes_on(env):
    env.reset()
    labels = env.end_count_labels
    before = int(env.episode_counters()["end_count"][labels.index("non_finite")])
    qd = env.scene.state_0.joint_qd.numpy()
    qd[2 * env.scene.dofs_per_world + 7] = np.nan  # world 2's ball velocity
    env.scene.state_0.joint_qd.assign(qd)
    obs, reward, done, _, _ = env.step(torch.zeros(N, ACTION_DIM, device=env.device))
    assert bool(done[2])
    assert int(env.episode_counters()["end_count"][labels.index("non_finite")]) == before + 1
    assert int(env.views.cause[2]) == Termination.NON_FINITE
    assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
    obs, reward, done, _, _ = env.step(torch.zeros(N, ACTION_DIM, device=env.device))
    assert torch.isfinite(obs).all() and not bool(done[2])


def test_same_seed_same_throws_and_worlds_differ():
    a = make_env(3, seed=11)
    b = make_env(3, seed=11)
    c = make_env(3, seed=12)
    oa, ob, oc = a.reset().clone(), b.reset().clone(), c.reset().clone()
    torch.testing.assert_close(oa, ob)
    assert not torch.allclose(oa, oc)
    assert not torch.allclose(oa[0], oa[1])


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: EnvConfig(contact=replace(ContactConfig(), restitution=(0.4, 0.2))), "env.contact.restitution"),
        (lambda: EnvConfig(contact=replace(ContactConfig(), restitution=(0.2, 1.5))), "env.contact.restitution"),
        (
            lambda: EnvConfig(randomization=replace(RandomizationConfig(), ball_mass_scale=(-1.0, 1.0))),
            "env.randomization.ball_mass_scale",
        ),
        (lambda: EnvConfig(task=replace(TaskConfig(), stable_speed=0.0)), "env.task.stable_speed"),
        (lambda: EnvConfig(action_noise_std=-0.1), "env.action_noise_std"),
        (lambda: EnvConfig(sim=SimConfig(solver="featherstone")), "env.sim.solver"),
        (lambda: EnvConfig(task=replace(TaskConfig(), ball_radius=0.05)), "env.task.ball_radius"),
    ],
)
def test_impossible_configs_are_refused_naming_the_field(make, field):
    with pytest.raises(ConfigError, match="^" + field.replace(".", r"\.")):
        make_env(2, device="cpu", config=make())


@pytest.mark.parametrize(
    "path, value",
    [("termination.time_out_steps", "0"), ("termination.stage_budget_steps", "(500, 375, 100, 625, 250, 1500)"),
     ("reward.gamma", "1.5"), ("observation.joint_pos_noise", "-1"), ("throw.release_speed_share", "0"),
     ("control.target_limit_fraction", "2"), ("mid_task_share", "2")],
)  # fmt: skip
def test_a_bad_set_names_the_path_the_user_typed(path, value):
    with pytest.raises(ConfigError, match="^" + re.escape(f"env.{path}: ")):
        apply_overrides(EnvConfig(), "env", [(path, value)])


def test_bad_world_count_robot_and_device_are_one_clear_error():
    with pytest.raises(ValueError, match="at least 1"):
        Scene(0, device="cpu")
    with pytest.raises(ValueError, match="unknown robot"):
        Scene(1, device="cpu", sim=SimConfig(robot="ur5"))
    with pytest.raises(ValueError, match="does not exist"):
        Scene(1, device="cuda:7")


def test_bench_bad_input_is_one_line():
    from nonprehensile.cli import app

    for args in (
        ["bench", "--envs", "0"],
        ["bench", "--envs", "-4"],
        ["bench", "--envs", "abc"],
        ["bench", "--device", "tpu"],
        ["bench", "--envs", "2", "--device", "cpu", "--robot", "ur5", "--train-envs", "0"],
        ["bench", "--envs", "2", "--device", "cpu", "--train-envs", "-1"],
        ["bench", "--envs", "2", "--device", "cpu", "--train-envs", "0", "--teacher-envs", "-5"],
        ["bench", "--envs", "2", "--device", "cpu", "--train-envs", "2", "--compare", "cuda_graphs=false"],
    ):
        result = CliRunner().invoke(app, args)
        assert result.exit_code != 0
        assert "Traceback" not in result.output
        lines = [ln for ln in result.output.strip().splitlines() if ln.startswith("error:")]
        assert len(lines) == 1, result.output


def test_mid_task_starts_put_the_ball_on_the_tray_in_the_drawn_stage():
    cfg = EnvConfig(mid_task_share=1.0, mid_task_stages=(int(Stage.THROW_BACK),))
    env = make_env(3, seed=5, config=cfg)
    obs = env.reset()
    assert torch.all(env.views.stage == Stage.THROW_BACK)
    assert torch.all(obs[:, OBS["stage_onehot"]].argmax(dim=1) == Stage.THROW_BACK)
    v = env.scene.views
    normal_gap = (v.ball_pos - v.tray_pos)[:, 2] - 0.04  # the initial tray is level
    assert torch.all(normal_gap.abs() < 0.003)
    assert torch.all(v.ball_vel.norm(dim=1) < 1e-6)
    # a plain env throws every time
    plain = make_env(3, seed=5)
    plain.reset()
    assert torch.all(plain.views.stage == Stage.CATCH)
    assert torch.all(plain.scene.views.ball_pos[:, 0] > 2.0)


def test_mid_task_targets_are_away_from_where_the_ball_starts():
    """S and MT starts get a target at least ThrowConfig.target_min_distance from the ball's actual start, so MT
    always asks for a move (the draw keeps it away from the catch point, which is not where these balls start);
    HT starts hover where they are."""
    from nonprehensile.config import ThrowConfig

    far = ThrowConfig().target_min_distance
    cfg = EnvConfig(mid_task_share=1.0, mid_task_stages=(int(Stage.STABILIZE), int(Stage.MOVE_TO_TARGET)))
    env = make_env(64, seed=9, config=cfg)
    env.reset()
    gap = (env.views.target - env.scene.views.ball_pos).norm(dim=1)
    assert float(gap.min()) >= far - 1e-5
    ht = make_env(4, seed=9, config=EnvConfig(mid_task_share=1.0, mid_task_stages=(int(Stage.HOVER_AT_TARGET),)))
    ht.reset()
    assert float((ht.views.target - ht.scene.views.ball_pos).norm(dim=1).max()) < 1e-5


def test_observation_noise_reaches_the_env_observations():
    """ObservationConfig.noise_scale: the env's observations are the clean ones plus noise of the configured
    physical stds on the measured parts (same seed, same throws), and the stage one-hot stays exact."""
    from nonprehensile.kernels.observations import noise_std_per_value

    clean = make_env(4, seed=8).reset().clone()
    noisy_cfg = EnvConfig(observation=replace(ObservationConfig(), noise_scale=1.0, noise_seed=3))
    env = make_env(4, seed=8, config=noisy_cfg)
    noisy = env.reset().clone()
    diff = (noisy - clean).cpu().numpy()
    std = noise_std_per_value(noisy_cfg.observation, env.scene.robot.limits()[0])
    measured = slice(OBS["joint_pos"].start, OBS["tray_quat"].stop)
    assert 0.75 < (diff[:, measured] / std[measured]).std() < 1.25
    np.testing.assert_array_equal(diff[:, OBS["stage_onehot"]], 0.0)
    np.testing.assert_array_equal(diff[:, OBS["prev_action"]], 0.0)


def test_training_config_turns_the_noise_on_and_eval_keeps_it_off():
    from nonprehensile.config import TRAINING_ACTION_NOISE, training_config
    from nonprehensile.tools.evaluate import env_config

    train = training_config("iiwa7", mid_task_share=0.3, gamma=0.99)
    assert train.observation.noise_scale == 1.0 and train.action_noise_std == TRAINING_ACTION_NOISE > 0.0
    assert train.reward.gamma == 0.99 and train.mid_task_share == 0.3
    quiet = env_config(train)
    assert quiet.observation.noise_scale == 0.0 and quiet.action_noise_std == 0.0 and quiet.mid_task_share == 0.0
    noisy_eval = env_config(train, noise=True)
    assert noisy_eval.observation == train.observation and noisy_eval.action_noise_std == train.action_noise_std


def test_captured_step_replays_the_eager_step():
    """Env.capture records ``_simulate`` as a graph on any device (Warp's CPU graph here) that replays exactly what the
    eager launches do: same observations, rewards and ends over 300 steps of random actions with resets."""
    cfg = training_config("iiwa7", mid_task_share=0.5)
    captured = make_env(8, seed=5, config=cfg)
    eager = make_env(8, seed=5, config=cfg)
    torch.testing.assert_close(captured.reset(), eager.reset(), rtol=0, atol=0)
    eager.graph = None  # reset() captured it too: a capture runs nothing, so both start alike
    assert captured.graph is not None
    g = torch.Generator().manual_seed(0)
    ends = 0
    for _ in range(300):
        actions = (torch.rand(8, 7, generator=g) * 2 - 1).to(captured.device)
        a = [x.clone() for x in captured.step(actions)[:4]]
        b = eager.step(actions)[:4]
        for x, y in zip(a, b, strict=True):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
        ends += int(a[2].sum())
    assert ends > 0  # resets happened inside the replayed step


def test_no_world_goes_non_finite_under_random_actions():
    """Balls resting, rolling and hopping on a tray moved at random (S starts) and thrown balls (the curriculum mix):
    no world's state turns non-finite (MuJoCo's near-zero friction in impact steps once made 22 of 128 worlds do so
    within 6 s)."""
    import dataclasses

    cfg = dataclasses.replace(training_config("iiwa7"), mid_task_share=0.7)
    env = make_env(64, seed=1, config=cfg)
    env.reset()
    g = torch.Generator().manual_seed(0)
    for _ in range(1000):
        env.step((torch.randn(64, 7, generator=g) * 0.6).clamp(-1, 1).to(env.device))
    ends = env.episode_counters()["end_count"].cpu()
    labels = env.end_count_labels
    assert int(ends[labels.index("episodes")]) > 64  # episodes did end and restart
    assert int(ends[labels.index("non_finite")]) == 0


def test_solver_pool_use_is_tracked():
    """The env keeps the peak use of MuJoCo Warp's contact pool and constraint rows: with every ball at rest on its
    tray each world holds at least the ball–tray contact, well inside the room reserved."""
    import dataclasses

    cfg = dataclasses.replace(EnvConfig(), mid_task_share=1.0, mid_task_stages=(int(Stage.STABILIZE),))
    env = make_env(4, seed=2, config=cfg)
    env.reset()
    for _ in range(10):
        env.step(torch.zeros(4, 7, device=env.device))
    contacts, rows = env.episode_counters()["solver_peak"].cpu().tolist()
    pool, max_rows = env.solver_pools
    assert 4 <= contacts < pool and 4 <= rows < max_rows  # a condim-3 contact is 4 pyramid rows


def test_the_critic_observation_is_the_policys_plus_the_clocks_and_the_true_ball():
    """``env.critic_obs`` (layout.CRITIC_OBS): the 52 as the policy saw them (noise included), then the hold's
    progress, the frontier's budget left, the episode's time, the frontier one-hot and the noise-free ball state in
    the tray's frame, each against the env's own state."""
    from nonprehensile.layout import CRITIC_OBS, CRITIC_OBS_DIM

    stages = (int(Stage.STABILIZE), int(Stage.HOVER), int(Stage.HOVER_AT_TARGET))
    cfg = EnvConfig(observation=replace(ObservationConfig(), noise_scale=1.0, noise_seed=3), mid_task_share=1.0,
                    mid_task_stages=stages)  # fmt: skip
    env = make_env(12, seed=4, config=cfg)
    obs = env.reset()
    for _ in range(40):
        obs = env.step(torch.zeros(12, ACTION_DIM))[0]
    c = env.critic_obs.numpy()
    assert c.shape == (12, CRITIC_OBS_DIM)
    np.testing.assert_array_equal(c[:, :OBS_DIM], obs.numpy())
    p = env.model.params
    st = env.data.stages
    stage, hold = st.stage.numpy(), st.hold_steps.numpy()
    frontier, since = st.frontier.numpy(), st.frontier_steps.numpy()
    assert {int(Stage.HOVER), int(Stage.HOVER_AT_TARGET)} & set(stage.tolist())  # holds are under way
    need = np.where(stage == Stage.HOVER, p.hover_steps, np.where(stage == Stage.HOVER_AT_TARGET,
                                                                  p.target_hover_steps, 0))  # fmt: skip
    want_hold = np.where(need > 0, hold / np.maximum(need, 1), 0.0)
    np.testing.assert_allclose(c[:, CRITIC_OBS["hold_progress"]][:, 0], want_hold, atol=1e-6)
    budget = np.array([p.stage_budget[int(f)] for f in frontier])
    np.testing.assert_allclose(c[:, CRITIC_OBS["stage_time_left"]][:, 0], np.clip(1 - since / budget, 0, 1), atol=1e-6)
    episode_time = env.views.episode_step.numpy() / p.time_out_steps
    np.testing.assert_allclose(c[:, CRITIC_OBS["episode_time"]][:, 0], episode_time, atol=1e-6)
    np.testing.assert_array_equal(c[:, CRITIC_OBS["frontier_onehot"]].argmax(1), frontier)
    v = env.scene.views
    x, y, z, w = v.tray_quat.numpy().T.astype(np.float64)
    rot = np.stack([  # the tray's frame in the world's, from Warp's (x, y, z, w)
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)  # fmt: skip
    rel = np.einsum("nji,nj->ni", rot, (v.ball_pos - v.tray_pos).numpy())
    np.testing.assert_allclose(c[:, CRITIC_OBS["ball_in_tray"]], np.clip(5.0 * rel, -5, 5), atol=1e-5)
    vel = np.einsum("nji,nj->ni", rot, (v.ball_vel - v.tray_vel).numpy())
    np.testing.assert_allclose(c[:, CRITIC_OBS["ball_vel_in_tray"]], np.clip(0.5 * vel, -5, 5), atol=1e-5)


def test_the_teachers_observation_is_the_true_state_and_the_task_as_they_are():
    """``env.views.teacher_obs`` (layout.TEACHER_OBS): each part exactly its source after a step, the scripted expert's
    only view of the env's state."""
    env = make_env(6, "cpu", 2, training_config("iiwa7", mid_task_share=0.5))
    env.reset()
    for _ in range(30):
        env.step(torch.rand(6, ACTION_DIM) * 2 - 1)
    g, v, w = env.views.teacher_obs, env.views, env.scene.views
    sources = {"arm_q": w.arm_q, "arm_qd": w.arm_qd, "tray_pos": w.tray_pos, "tray_vel": w.tray_vel,
               "ball_pos": w.ball_pos, "ball_vel": w.ball_vel, "action": w.action, "stage": v.stage[:, None],
               "episode_step": v.episode_step[:, None], "hover_point": v.hover_point, "target": v.target,
               "launch_point": v.launch_point, "launch_velocity": v.launch_velocity, "gravity": v.gravity}  # fmt: skip
    assert set(sources) == set(TEACHER_OBS) and g.shape == (6, TEACHER_OBS_DIM)
    for name, source in sources.items():
        torch.testing.assert_close(g[:, TEACHER_OBS[name]], source.float(), rtol=0, atol=0, msg=name)
    assert int(v.episode_step.max()) > 0 and len(set(v.stage.tolist())) > 1  # not a blank state
