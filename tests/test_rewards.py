"""The fused reward kernel against its NumPy twin, the weight table, and gradients (kernels/rewards.py)."""

from dataclasses import fields

import numpy as np
import pytest
import warp as wp
from task_twin import Q_LIMIT, Task, World, random_world, reward_twin

from nonprehensile.config import ConfigError, RewardConfig
from nonprehensile.kernels import rewards
from nonprehensile.kernels.terminations import Termination
from nonprehensile.layout import NUM_STAGES, Stage

NAMES = rewards.TERM_NAMES
PER_STAGE = 64


def _col(name):
    return NAMES.index(name)


def _float32(w: World) -> World:
    """The same world with every float rounded to float32, as the kernel sees it."""
    for f in fields(w):
        value = getattr(w, f.name)
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            setattr(w, f.name, value.astype(np.float32).astype(np.float64))
    return w


def _random_events(n, rng):
    stage_prev = np.repeat(np.arange(NUM_STAGES), n // NUM_STAGES).astype(np.int32)
    completed = np.where(rng.random(n) < 0.5, stage_prev, -1).astype(np.int32)
    first = (rng.random(n) < 0.5).astype(np.int32)
    reverted = (rng.random(n) < 0.3).astype(np.int32)
    terminated = (rng.random(n) < 0.3).astype(np.int32)
    cause = np.where(terminated != 0, rng.integers(2, len(Termination), size=n), 0).astype(np.int32)
    return stage_prev, completed, first, reverted, terminated, cause


def _run(w: World, events, cfg=None):
    stage_prev, completed, first, reverted, terminated, cause = events
    t = Task(w.n, reward=cfg)
    for arr, value in (
        (t.stage, stage_prev),
        (t.frontier, stage_prev),
        (t.stage_prev, stage_prev),
        (t.completed, completed),
        (t.first_completion, first),
        (t.reverted, reverted),
        (t.terminated, terminated),
        (t.cause, cause),
    ):
        arr.assign(np.asarray(value, dtype=np.int32))
    t.compute_rewards(w.device())
    return t


def test_table_matches_the_spec():
    table = rewards.reward_weight_table()
    assert table.shape == (NUM_STAGES, rewards.NUM_TERMS) and table.dtype == np.float32
    np.testing.assert_allclose(table[:, _col("reward_completion")], [5, 10, 15, 25, 35, 50])
    np.testing.assert_allclose(table[:, _col("cost_termination")], -10.0)  # the same in every stage (rewards.py)
    np.testing.assert_allclose(table[:, _col("cost_reversion")], -0.4)
    # The quality part of Φ is ≤ 1 in every stage, with 1 in the stage's ideal state: those state weights of each
    # stage sum to 1; the progress terms weigh the same in every stage and come last
    n_state = len(rewards.STATE_TERM_NAMES)
    n_quality = n_state - len(rewards.PROGRESS_TERM_NAMES)
    np.testing.assert_allclose(table[:, :n_quality].sum(axis=1), 1.0, rtol=1e-6)
    assert rewards.STATE_TERM_NAMES == NAMES[:n_state] and "reward_completion" not in rewards.STATE_TERM_NAMES
    assert rewards.STATE_TERM_NAMES[n_quality:] == rewards.PROGRESS_TERM_NAMES
    for name in rewards.PROGRESS_TERM_NAMES:
        assert np.all(table[:, _col(name)] == table[0, _col(name)]) and table[0, _col(name)] > 0, name
    # The reward table (docs/paper_map.md, IV-D/IV-E): which term is on in which stage (orientation only while
    # catching, target from MT, the throw terms in TB only, stability and gravity on while holding but not during
    # the throw)
    on = {name: (table[:, _col(name)] != 0).tolist() for name in rewards.STATE_TERM_NAMES[:n_quality]}
    assert on["reward_orientation"] == [True] + [False] * 5
    assert on["reward_target"] == [False] * 3 + [True, True, False]
    for name in ("reward_throw_velocity", "reward_throw_position", "reward_throw_orientation"):
        assert on[name] == [False] * 5 + [True], name
    for name in ("reward_stability", "reward_gravity"):
        assert on[name] == [False, True, True, True, True, False], name
    for name in ("reward_distance", "reward_relvel"):
        assert all(on[name]), name
    assert "reward_awake" not in NAMES  # a per-step constant is what made stalling pay


def test_state_weights_must_sum_to_one():
    bad = RewardConfig(weight_overrides=(("reward_distance", (1.0,) * 6),))
    with pytest.raises(ConfigError, match="sum to 1"):
        rewards.reward_weight_table(bad)
    uneven = RewardConfig(weight_overrides=(("reward_hover_progress", (0.0, 0.0, 1.0, 0.0, 0.0, 0.0)),))
    with pytest.raises(ConfigError, match="same|one weight"):
        rewards.reward_weight_table(uneven)


def test_weight_signs_are_in_the_names():
    table = rewards.reward_weight_table()
    for k, name in enumerate(NAMES):
        assert name.startswith(("reward_", "cost_")), name
        if name.startswith("cost_"):
            assert np.all(table[:, k] <= 0.0) and np.any(table[:, k] < 0.0), name
        else:
            assert np.all(table[:, k] >= 0.0), name


def test_weight_overrides():
    cfg = RewardConfig(weight_overrides=(("cost_joint_jerk", (-2.0,) * 6),))
    table = rewards.reward_weight_table(cfg)
    np.testing.assert_allclose(table[:, _col("cost_joint_jerk")], -2.0)
    np.testing.assert_allclose(
        table[:, _col("cost_joint_acc")], rewards.reward_weight_table()[:, _col("cost_joint_acc")]
    )
    with pytest.raises(ConfigError, match="unknown term"):
        rewards.reward_weight_table(RewardConfig(weight_overrides=(("cost_jerk", (0.0,) * 6),)))


@pytest.mark.parametrize("bonus_once", [True, False])
def test_kernel_matches_twin_in_every_stage(bonus_once):
    rng = np.random.default_rng(11)
    n = PER_STAGE * NUM_STAGES
    w = _float32(random_world(n, rng))
    events = _random_events(n, rng)
    cfg = RewardConfig(bonus_once=bonus_once)
    t = _run(w, events, cfg)
    terms, reward, qdd, phi_next = reward_twin(w, *events, cfg=cfg)
    got = t.reward_terms.numpy()
    for k, name in enumerate(NAMES):
        # float32: the acceleration and jerk differences, and γ^-B of a stage time-out
        rtol = 1e-3 if name in ("cost_joint_acc", "cost_joint_jerk") else (1e-4 if name == "cost_termination" else 1e-5)
        np.testing.assert_allclose(got[:, k], terms[:, k], rtol=rtol, atol=1e-5, err_msg=name)
    np.testing.assert_allclose(t.reward.numpy(), reward, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(t.qdd.numpy(), qdd, rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(t.phi_next.numpy(), phi_next, rtol=1e-5, atol=1e-5)
    # Every stage row is exercised, and the table row of stage_prev is the one applied.
    for s in range(NUM_STAGES):
        assert np.any(np.abs(terms[events[0] == s] @ rewards.reward_weight_table()[s]) > 0)


def test_shaping_uses_the_new_stage_row_and_zero_after_the_end():
    """r = c·(γΦ(s′) − Φ(s)) + step terms: Φ(s′) with the row of the stage after the update, 0 where the episode
    ends by termination or success (not at a time-out), Φ(s) as given."""
    rng = np.random.default_rng(4)
    n = 4 * NUM_STAGES
    w = _float32(random_world(n, rng))
    stage_prev = np.repeat(np.arange(NUM_STAGES), 4).astype(np.int32)
    stage = np.minimum(stage_prev + rng.integers(0, 2, size=n), NUM_STAGES - 1).astype(np.int32)
    terminated = np.tile([0, 1, 0, 0], NUM_STAGES).astype(np.int32)
    success = np.tile([0, 0, 1, 0], NUM_STAGES).astype(np.int32)
    cause = np.where(terminated != 0, int(Termination.BALL_DROPPED), 0).astype(np.int32)
    phi = rng.uniform(0.0, 1.0, size=n).astype(np.float32)
    zeros = np.zeros(n, dtype=np.int32)
    t = Task(n)
    for arr, value in ((t.stage, stage), (t.stage_prev, stage_prev), (t.completed, zeros - 1), (t.success, success),
                       (t.terminated, terminated), (t.cause, cause)):  # fmt: skip
        arr.assign(value)
    t.phi.assign(phi)
    t.compute_rewards(w.device())
    terms, reward, _, phi_next = reward_twin(w, stage_prev, zeros - 1, zeros, zeros, terminated, cause,
                                             stage=stage, phi=phi.astype(np.float64), success=success)  # fmt: skip
    np.testing.assert_allclose(t.reward.numpy(), reward, rtol=1e-4, atol=1e-3)
    cfg = RewardConfig()
    table = rewards.reward_weight_table()
    n_state = len(rewards.STATE_TERM_NAMES)
    ends = (terminated | success) != 0
    expected_phi = np.sum(table[stage, :n_state] * terms[:, :n_state], axis=1)
    np.testing.assert_allclose(phi_next, expected_phi)
    step = np.sum(table[stage_prev, n_state:] * terms[:, n_state:], axis=1)
    shaping = cfg.potential_scale * (cfg.gamma * np.where(ends, 0.0, expected_phi) - phi)
    np.testing.assert_allclose(t.reward.numpy(), shaping + step, rtol=1e-4, atol=1e-3)
    progress_max = sum(table[0, _col(name)] for name in rewards.PROGRESS_TERM_NAMES)
    assert np.all(phi_next <= 1.0 + progress_max + 1e-6)


def test_update_potentials_keeps_phi_next_and_recomputes_reset_worlds():
    rng = np.random.default_rng(6)
    n = 8
    w = _float32(random_world(n, rng))
    d = w.device()
    t = Task(n)
    t.stage.assign(np.arange(n, dtype=np.int32) % NUM_STAGES)
    t.phi_next.assign(np.full(n, 0.25, dtype=np.float32))
    reset = np.array([1, 0] * (n // 2), dtype=np.int32)
    t.update_potentials(reset, d)
    zeros = np.zeros(n, dtype=np.int32)
    stage = t.stage.numpy()
    _, _, _, phi0 = reward_twin(w, stage, zeros - 1, zeros, zeros, zeros, zeros)
    got = t.phi.numpy()
    np.testing.assert_allclose(got[reset == 0], 0.25)
    np.testing.assert_allclose(got[reset == 1], phi0[reset == 1], rtol=1e-5, atol=1e-6)


def test_hand_computed_joint_terms():
    w = World(n=1)
    w.action[0] = [0.5, -0.5, 0.04, 0.5, -0.06, 0.0, 0.2]
    w.prev_action[0] = [-0.5, -0.5, -0.5, 0.06, 0.06, 0.5, -0.04]
    w.arm_qd[0, 0] = 1.0  # from rest in one 4 ms step: 250 rad/s², jerk 62500 rad/s³
    w.arm_q[0, 2] = -0.975 * Q_LIMIT[2]
    t = _run(w, ([Stage.HOVER], [-1], [0], [0], [0], [0]))
    got = t.reward_terms.numpy()[0]
    assert got[_col("cost_action_sign_change")] == 2.0  # joints 0 and 4; dead-zone values don't count
    np.testing.assert_allclose(got[_col("cost_joint_acc")], 250.0, rtol=1e-4)
    np.testing.assert_allclose(got[_col("cost_joint_jerk")], 62500.0, rtol=1e-4)
    assert got[_col("cost_joint_pos_limit")] == 1.0
    assert got[_col("cost_joint_vel_limit")] == 0.0
    np.testing.assert_allclose(got[_col("reward_distance")], 1.0, rtol=1e-6)  # the ball rests where it should
    np.testing.assert_allclose(got[_col("reward_gravity")], 1.0)


def test_completion_bonus_paid_once_and_by_the_completed_stage_row():
    w = World(n=3)
    events = ([Stage.CATCH, Stage.CATCH, Stage.HOVER_AT_TARGET], [0, 0, 4], [1, 0, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0])
    t = _run(w, events)
    col = t.reward_terms.numpy()[:, _col("reward_completion")]
    assert col.tolist() == [1.0, 0.0, 1.0]
    base = _run(w, (events[0], [-1, -1, -1], *events[2:])).reward.numpy()
    np.testing.assert_allclose(t.reward.numpy() - base, [5.0, 0.0, 35.0], rtol=1e-5)


def test_non_finite_world_gets_only_the_termination_penalty():
    w = World(n=NUM_STAGES)
    w.ball_pos[:, 0] = np.nan
    w.arm_qd[:, 3] = np.inf
    stages_ = list(range(NUM_STAGES))
    nf = int(Termination.NON_FINITE)
    t = _run(w, (stages_, [-1] * 6, [0] * 6, [1] * 6, [1] * 6, [nf] * 6))
    penalty = rewards.reward_weight_table()[:, _col("cost_termination")]
    np.testing.assert_allclose(t.reward.numpy(), penalty[stages_], rtol=1e-6)  # and Φ(s) = 0
    assert np.all(t.phi_next.numpy() == 0.0)
    terms = t.reward_terms.numpy()
    assert np.all(np.isfinite(terms)) and np.all(np.isfinite(t.qdd.numpy()))
    assert np.count_nonzero(terms) == NUM_STAGES


def test_gradient_wrt_ball_and_tray_position_matches_finite_differences():
    rng = np.random.default_rng(5)
    n = 4 * NUM_STAGES
    w = _float32(random_world(n, rng))
    stage_prev = np.repeat(np.arange(NUM_STAGES), 4).astype(np.int32)
    zeros = np.zeros(n, dtype=np.int32)
    t = _run(w, (stage_prev, zeros - 1, zeros, zeros, zeros, zeros))
    d = w.device()
    ball_pos = wp.array(d["ball_pos"].numpy(), dtype=wp.vec3, requires_grad=True)
    tray_pos = wp.array(d["tray_pos"].numpy(), dtype=wp.vec3, requires_grad=True)
    reward = wp.zeros(n, dtype=wp.float32, requires_grad=True)
    terms = wp.zeros((n, rewards.NUM_TERMS), dtype=wp.float32, requires_grad=True)
    qdd = wp.zeros((n, 7), dtype=wp.float32, requires_grad=True)
    phi_next = wp.zeros(n, dtype=wp.float32, requires_grad=True)
    t.phi.assign(np.full(n, 0.5, dtype=np.float32))

    def launch(bp, tp, out):
        inputs = [
            t.params,
            t.weights,
            d["arm_q"],
            d["arm_qd"],
            d["qd_prev"],
            d["qdd_prev"],
            t.q_limit,
            t.qd_limit,
            d["action"],
            d["prev_action"],
            tp,
            d["tray_quat"],
            d["tray_vel"],
            bp,
            d["ball_vel"],
            d["target"],
            d["v_req"],
            t.stage,
            t.hold_steps,
            t.frontier,
            t.stage_prev,
            t.completed,
            t.first_completion,
            t.reverted,
            t.terminated,
            t.success,
            t.cause,
            t.phi,
        ]
        wp.launch(rewards.compute_rewards, dim=n, inputs=inputs, outputs=[terms, out, phi_next, qdd])

    tape = wp.Tape()
    with tape:
        launch(ball_pos, tray_pos, reward)
    tape.backward(grads={reward: wp.ones(n, dtype=wp.float32)})
    grads = {"ball": ball_pos.grad.numpy().copy(), "tray": tray_pos.grad.numpy().copy()}

    h = 1e-3
    for name, base in (("ball", ball_pos.numpy().copy()), ("tray", tray_pos.numpy().copy())):
        fd = np.zeros((n, 3))
        for c in range(3):
            values = []
            for sign in (1.0, -1.0):
                moved = base.copy()
                moved[:, c] += sign * h
                arr = wp.array(moved, dtype=wp.vec3)
                out = wp.zeros(n, dtype=wp.float32)
                launch(arr if name == "ball" else ball_pos, arr if name == "tray" else tray_pos, out)
                values.append(out.numpy().astype(np.float64))
            fd[:, c] = (values[0] - values[1]) / (2.0 * h)
        assert np.abs(grads[name]).max() > 0.05, name
        np.testing.assert_allclose(grads[name], fd, rtol=2e-2, atol=2e-3, err_msg=name)


def test_joint_history_update():
    n = 3
    rng = np.random.default_rng(2)
    qd = rng.normal(size=(n, 7)).astype(np.float32)
    qdd = rng.normal(size=(n, 7)).astype(np.float32)
    qd_prev = wp.zeros((n, 7), dtype=wp.float32)
    qdd_prev = wp.array(np.full((n, 7), 9.0, dtype=np.float32), dtype=wp.float32)
    wp.launch(
        rewards.update_joint_history,
        dim=(n, 7),
        inputs=[
            wp.array(qd, dtype=wp.float32),
            wp.array(qdd, dtype=wp.float32),
            wp.array(np.array([0, 1, 0], dtype=np.int32), dtype=wp.int32),
        ],
        outputs=[qd_prev, qdd_prev],
    )
    np.testing.assert_array_equal(qd_prev.numpy(), qd)
    np.testing.assert_array_equal(qdd_prev.numpy()[[0, 2]], qdd[[0, 2]])
    np.testing.assert_array_equal(qdd_prev.numpy()[1], 0.0)
