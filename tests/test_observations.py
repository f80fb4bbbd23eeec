"""The 52-value observation against its NumPy twin, stage masking and noise (kernels/observations.py)."""

import numpy as np
import warp as wp
from task_twin import Q_LIMIT, Task, World, observation_twin, random_world

from nonprehensile.config import ObservationConfig
from nonprehensile.kernels import observations
from nonprehensile.layout import NUM_STAGES, OBS, OBS_DIM, OBS_PARTS, OBS_SCALE, Stage

PER_STAGE = 64
MASKED = ("target_minus_ball", "release_minus_ball", "vreq_minus_ball_vel")


HOVER_POINT = np.array([0.55, -0.05, 0.95])


def _observe(w: World, stage, obs_cfg=None, counter=0, hover_point=HOVER_POINT):
    t = Task(w.n, obs=obs_cfg)
    t.set_stage(stage, hover_point=hover_point)
    t.noise_counter.assign(np.array([counter], dtype=np.int32))
    t.compute_observations(w.device())
    return t.obs.numpy().copy()


def _stages(n):
    return np.repeat(np.arange(NUM_STAGES), n // NUM_STAGES).astype(np.int32)


def test_kernel_offsets_follow_the_layout():
    assert int(observations.NUM_OBS) == OBS_DIM == 52
    starts = {name: OBS[name].start for name, _, _ in OBS_PARTS}
    assert int(observations.O_PREV_ACTION) == starts["prev_action"]
    assert int(observations.O_TARGET) == starts["target_minus_ball"]
    assert int(observations.O_VREQ) == starts["vreq_minus_ball_vel"]
    assert int(observations.O_STAGE) == starts["stage_onehot"] == OBS_DIM - NUM_STAGES


def test_kernel_matches_twin_in_every_stage():
    rng = np.random.default_rng(7)
    n = PER_STAGE * NUM_STAGES
    w = random_world(n, rng)
    stage = _stages(n)
    got = _observe(w, stage)
    hover = np.broadcast_to(HOVER_POINT, (n, 3))
    np.testing.assert_allclose(got, observation_twin(w, stage, hover_point=hover), rtol=1e-5, atol=1e-6)


def test_target_part_shows_the_hover_point_in_h_and_the_target_from_mt():
    """H's condition is a 5 cm radius around the hover point: the policy sees it in the target part (layout v2)."""
    w = World(n=3)
    w.ball_pos[:] = [0.5, 0.0, 1.0]
    w.target[:] = [0.3, 0.2, 0.9]
    got = _observe(w, np.array([Stage.STABILIZE, Stage.HOVER, Stage.MOVE_TO_TARGET], dtype=np.int32))
    scale = OBS_SCALE["target_minus_ball"]
    np.testing.assert_allclose(got[0, OBS["target_minus_ball"]], 0.0)
    np.testing.assert_allclose(got[1, OBS["target_minus_ball"]], (HOVER_POINT - w.ball_pos[1]) * scale, atol=1e-6)
    np.testing.assert_allclose(got[2, OBS["target_minus_ball"]], (w.target[2] - w.ball_pos[2]) * scale, atol=1e-6)


def test_parts_zeroed_by_stage_and_one_hot():
    rng = np.random.default_rng(8)
    n = 2 * NUM_STAGES
    w = random_world(n, rng)
    stage = _stages(n)
    got = _observe(w, stage)
    target_on = np.any(got[:, OBS["target_minus_ball"]] != 0, axis=1)
    throw_on = np.any(got[:, OBS["release_minus_ball"]] != 0, axis=1)
    vreq_on = np.any(got[:, OBS["vreq_minus_ball_vel"]] != 0, axis=1)
    assert target_on.tolist() == (stage >= Stage.HOVER).tolist()
    assert throw_on.tolist() == vreq_on.tolist() == (stage == Stage.THROW_BACK).tolist()
    np.testing.assert_array_equal(got[:, OBS["stage_onehot"]], np.eye(NUM_STAGES)[stage])


def test_joint_positions_scaled_to_unit_range_by_the_limits():
    w = World(n=2)
    w.arm_q[0] = Q_LIMIT
    w.arm_q[1] = -0.5 * Q_LIMIT
    got = _observe(w, Stage.CATCH)
    np.testing.assert_allclose(got[:, OBS["joint_pos"]], [[1.0] * 7, [-0.5] * 7], rtol=1e-6)


def test_non_finite_values_are_written_as_zero():
    w = World(n=1)
    w.ball_pos[0] = [np.nan, 1.0, np.inf]
    got = _observe(w, Stage.THROW_BACK)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got[0, OBS["ball_pos"]], [0.0, 0.25, 0.0])


NOISY = ObservationConfig(noise_scale=1.0, noise_seed=123)


def test_noise_std_per_value_is_physical_times_scale():
    std = observations.noise_std_per_value(NOISY, Q_LIMIT)
    np.testing.assert_allclose(std[OBS["ball_pos"]], NOISY.ball_pos_noise * OBS_SCALE["ball_pos"])
    np.testing.assert_allclose(std[OBS["joint_vel"]], NOISY.joint_vel_noise * OBS_SCALE["joint_vel"])
    np.testing.assert_allclose(std[OBS["joint_pos"]], NOISY.joint_pos_noise / Q_LIMIT, rtol=1e-6)
    np.testing.assert_allclose(std[OBS["vreq_minus_ball_vel"]], NOISY.ball_vel_noise * OBS_SCALE["vreq_minus_ball_vel"])
    assert np.all(std[OBS["prev_action"]] == 0.0) and np.all(std[OBS["stage_onehot"]] == 0.0)
    assert np.all(observations.noise_std_per_value(ObservationConfig(), Q_LIMIT) == 0.0)  # off by default


def test_noise_is_seeded_per_world_and_step_and_spares_fixed_parts():
    rng = np.random.default_rng(9)
    n = PER_STAGE * NUM_STAGES
    w = random_world(n, rng)
    stage = _stages(n)
    clean = observation_twin(w, stage, hover_point=np.broadcast_to(HOVER_POINT, (n, 3)))
    a = _observe(w, stage, NOISY, counter=4)
    b = _observe(w, stage, NOISY, counter=4)
    c = _observe(w, stage, NOISY, counter=5)
    np.testing.assert_array_equal(a, b)
    assert np.mean(a != c) > 0.5
    noise = a - clean
    # Untouched: previous action, stage one-hot, and the parts the stage zeroes.
    np.testing.assert_allclose(noise[:, OBS["prev_action"]], 0.0, atol=1e-6)
    np.testing.assert_allclose(noise[:, OBS["stage_onehot"]], 0.0, atol=0)
    for name in MASKED:
        np.testing.assert_array_equal(a[clean[:, OBS[name]].any(axis=1) == 0, OBS[name]], 0.0)
    # Noisy: everything measured, with the configured std per value; worlds differ.
    std = observations.noise_std_per_value(NOISY, Q_LIMIT)
    measured = slice(OBS["joint_pos"].start, OBS["tray_quat"].stop)
    unit = noise[:, measured] / std[measured]
    np.testing.assert_allclose(unit.std(), 1.0, rtol=0.05)
    assert abs(unit.mean()) < 0.05
    assert not np.allclose(noise[0, measured], noise[1, measured])
    active = stage >= Stage.HOVER
    target = noise[active][:, OBS["target_minus_ball"]] / std[OBS["target_minus_ball"]]
    np.testing.assert_allclose(target.std(), 1.0, rtol=0.15)


def test_noise_streams_do_not_repeat_when_the_step_counter_is_large():
    """The per-step key is hashed: counters far past 2^31 / (N · 7), where an offset counter·N + w wrapped, still
    give fresh draws, and draws of steps t and t + 2^32 / N (the old wrap period) differ."""
    rng = np.random.default_rng(1)
    n = 64  # a power of two: the old offset repeated exactly after 2^32 / n steps
    w = random_world(n, rng)
    stage = (np.arange(n) % NUM_STAGES).astype(np.int32)
    period = 2**32 // n
    a = _observe(w, stage, NOISY, counter=1000)
    b = _observe(w, stage, NOISY, counter=1000 + period)
    assert np.mean(a != b) > 0.5


@wp.kernel
def _weighted_sum(obs: wp.array2d(dtype=wp.float32), weight: wp.array2d(dtype=wp.float32), loss: wp.array(dtype=float)):
    w, i = wp.tid()
    wp.atomic_add(loss, 0, obs[w, i] * weight[w, i])


def test_gradient_through_the_observation_kernels_matches_finite_differences():
    """wp.Tape through compute_observations and the additive noise (differentiable observations)."""
    n = 6
    rng = np.random.default_rng(5)
    w = random_world(n, rng)
    t = Task(n, obs=ObservationConfig(noise_scale=1.0, noise_seed=9))
    t.set_stage(Stage.THROW_BACK)  # every part shown
    t.data.obs = wp.zeros((n, OBS_DIM), dtype=wp.float32, requires_grad=True)
    weight = wp.array(rng.normal(size=(n, OBS_DIM)).astype(np.float32), dtype=wp.float32)

    def loss_of(d):
        loss = wp.zeros(1, dtype=float, requires_grad=True)
        t.noise_counter.zero_()  # the same noise draw every call (the launch moves the counter on)
        t.compute_observations(d)
        wp.launch(_weighted_sum, dim=(n, OBS_DIM), inputs=[t.obs, weight], outputs=[loss])
        return loss

    d = w.device()
    for name in ("ball_pos", "arm_q"):
        d[name].requires_grad = True
    tape = wp.Tape()
    with tape:
        loss = loss_of(d)
    tape.backward(loss)
    h = 1e-2
    for name in ("ball_pos", "arm_q"):
        grad = d[name].grad.numpy().reshape(n, -1)
        assert np.abs(grad).max() > 0.1, name
        base = getattr(w, name)
        fd = np.zeros(grad.shape[1])
        for c in range(grad.shape[1]):  # column c moved in every world: the loss changes by the column's sum
            values = []
            for sign in (1.0, -1.0):
                moved = base.copy()
                moved[:, c] += sign * h
                setattr(w, name, moved)
                values.append(loss_of(w.device()).numpy()[0])
            setattr(w, name, base)
            fd[c] = (values[0] - values[1]) / (2.0 * h)
        np.testing.assert_allclose(grad.sum(axis=0), fd, rtol=2e-2, atol=2e-3, err_msg=name)
