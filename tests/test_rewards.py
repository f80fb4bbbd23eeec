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
    np.testing.assert_allclose(table[:, _col("reward_awake")], [0.2, 0.4, 0.8, 1.2, 1.6, 1.8])
    np.testing.assert_allclose(table[:, _col("reward_completion")], [5, 0, 15, 25, 35, 30])
    np.testing.assert_allclose(table[:, _col("cost_termination")], [-10 * (1 + 0.5 * s) for s in range(NUM_STAGES)])
    np.testing.assert_allclose(table[:, _col("cost_reversion")], -0.4)
    # The "c" cells of SPEC's table: orientation is the constant 1 in S..HT.
    np.testing.assert_allclose(table[:, _col("reward_orientation")], [1, 0, 0, 0, 0, 0])
    np.testing.assert_allclose(table[:, _col("reward_orientation_held")], [0, 1, 1, 1, 1, 0])
    tb_only = ["reward_throw_velocity", "reward_throw_position", "reward_throw_orientation"]
    for name in NAMES:
        on = table[:, _col(name)] != 0
        if name in tb_only:
            assert on.tolist() == [False] * 5 + [True], name
    assert table[Stage.THROW_BACK, _col("reward_distance")] == 0.0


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
    terms, reward, qdd = reward_twin(w, *events, cfg=cfg)
    got = t.reward_terms.numpy()
    for k, name in enumerate(NAMES):
        rtol = 1e-3 if name in ("cost_joint_acc", "cost_joint_jerk") else 1e-5
        np.testing.assert_allclose(got[:, k], terms[:, k], rtol=rtol, atol=1e-5, err_msg=name)
    np.testing.assert_allclose(t.reward.numpy(), reward, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(t.qdd.numpy(), qdd, rtol=1e-4, atol=1e-2)
    # Every stage row is exercised, and the table row of stage_prev is the one applied.
    for s in range(NUM_STAGES):
        assert np.any(np.abs(terms[events[0] == s] @ rewards.reward_weight_table()[s]) > 0)


def test_hand_computed_joint_terms():
    w = World(n=1)
    w.action[0] = [0.5, -0.5, 0.04, 0.5, -0.06, 0.0, 0.2]
    w.prev_action[0] = [-0.5, -0.5, -0.5, 0.06, 0.06, 0.5, -0.04]
    w.joint_qd[0, 0] = 1.0  # from rest in one 4 ms step: 250 rad/s², jerk 62500 rad/s³
    w.joint_q[0, 2] = -0.975 * Q_LIMIT[2]
    t = _run(w, ([Stage.HOVER], [-1], [0], [0], [0], [0]))
    got = t.reward_terms.numpy()[0]
    assert got[_col("cost_action_sign_change")] == 2.0  # joints 0 and 4; dead-zone values don't count
    np.testing.assert_allclose(got[_col("cost_joint_acc")], 250.0, rtol=1e-4)
    np.testing.assert_allclose(got[_col("cost_joint_jerk")], 62500.0, rtol=1e-4)
    assert got[_col("cost_joint_pos_limit")] == 1.0
    assert got[_col("cost_joint_vel_limit")] == 0.0
    np.testing.assert_allclose(got[_col("reward_distance")], 1.0 / (1.0 + 0.04**2), rtol=1e-6)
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
    w.joint_qd[:, 3] = np.inf
    stages_ = list(range(NUM_STAGES))
    nf = int(Termination.NON_FINITE)
    t = _run(w, (stages_, [-1] * 6, [0] * 6, [1] * 6, [1] * 6, [nf] * 6))
    np.testing.assert_allclose(t.reward.numpy(), [-10 * (1 + 0.5 * s) for s in stages_], rtol=1e-6)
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

    def launch(bp, tp, out):
        inputs = [
            t.params,
            t.weights,
            d["joint_q"],
            d["joint_qd"],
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
            t.stage_prev,
            t.completed,
            t.first_completion,
            t.reverted,
            t.terminated,
            t.cause,
        ]
        wp.launch(rewards.compute_rewards, dim=n, inputs=inputs, outputs=[terms, out, qdd])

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
