"""The reset draws of kernels/randomize.py: seeding, ranges, the NumPy twins, the v_req cap, config checks."""

import dataclasses

import numpy as np
import pytest
import warp as wp

from nonprehensile.config import ConfigError, ContactConfig, RandomizationConfig, ThrowConfig
from nonprehensile.kernels import randomize
from nonprehensile.sim import throwback, throws
from nonprehensile.sim.robots import IIWA7
from nonprehensile.sim.throwback import release_reference, required_velocity

N = 256


def draw(sampler: throws.ResetSampler, mask=None) -> dict[str, np.ndarray]:
    out = throws.ResetDraws.allocate(sampler.num_worlds)
    mask = np.ones(sampler.num_worlds, dtype=np.int32) if mask is None else mask
    sampler.launch(wp.array(mask, dtype=wp.int32), out)
    return {f.name: getattr(out, f.name).numpy() for f in dataclasses.fields(out)}


@pytest.fixture(scope="module")
def sampler() -> throws.ResetSampler:
    return throws.ResetSampler(IIWA7, N, seed=11)


@pytest.fixture(scope="module")
def draws(sampler) -> dict[str, np.ndarray]:
    return draw(sampler)


def test_same_seed_same_draw_other_seed_other_draw(draws):
    again = draw(throws.ResetSampler(IIWA7, N, seed=11))
    other = draw(throws.ResetSampler(IIWA7, N, seed=12))
    for name, value in draws.items():
        np.testing.assert_array_equal(value, again[name], err_msg=name)
    for name in ("restitution", "catch_point", "ball_vel", "target", "joint_q0"):
        assert not np.allclose(draws[name], other[name]), name


def test_worlds_differ(draws):
    for name in ("restitution", "friction", "ball_mass_scale", "flight_time"):
        assert len(np.unique(draws[name])) == N, name
    for name in ("gravity", "catch_point", "launch_nominal", "launch_point", "ball_vel", "target", "joint_q0"):
        assert len(np.unique(draws[name], axis=0)) == N, name


def test_only_masked_worlds_draw_and_each_reset_is_new():
    sampler = throws.ResetSampler(IIWA7, 8, seed=5)
    first = draw(sampler)
    mask = np.array([1, 0, 1, 0, 0, 0, 0, 1], dtype=np.int32)
    out = throws.ResetDraws.allocate(8)
    sampler.launch(wp.array(mask, dtype=wp.int32), out)
    np.testing.assert_array_equal(sampler.reset_count.numpy(), 1 + mask)
    catch = out.catch_point.numpy()
    np.testing.assert_array_equal(catch[mask == 0], 0.0)  # rows of other worlds are left alone
    assert np.all(np.abs(catch[mask == 1] - first["catch_point"][mask == 1]).max(axis=1) > 0.0)
    # A world's k-th draw does not depend on the other worlds: a fresh sampler that resets world 2 twice
    # repeats it.
    lone = throws.ResetSampler(IIWA7, 8, seed=5)
    only2 = np.zeros(8, dtype=np.int32)
    only2[2] = 1
    draw(lone, only2)
    np.testing.assert_array_equal(draw(lone, only2)["catch_point"][2], catch[2])


def test_draws_lie_in_their_ranges(draws):
    contact, rnd, thr = ContactConfig(), RandomizationConfig(), ThrowConfig()

    def inside(name, value, lo, hi):
        value = np.asarray(value)
        assert np.all(value >= np.asarray(lo) - 1e-6) and np.all(value <= np.asarray(hi) + 1e-6), name

    inside("restitution", draws["restitution"], *contact.restitution)
    inside("friction", draws["friction"], *contact.friction)
    inside("ball_mass_scale", draws["ball_mass_scale"], *rnd.ball_mass_scale)
    g0 = np.asarray(rnd.gravity)
    inside("gravity", draws["gravity"], g0 - rnd.gravity_noise, g0 + rnd.gravity_noise)
    home = np.asarray(IIWA7.home)
    inside("joint_q0", draws["joint_q0"], home - rnd.joint_q_noise, home + rnd.joint_q_noise)
    inside("catch_point", draws["catch_point"], thr.catch_lo, thr.catch_hi)
    inside("flight_time", draws["flight_time"], *thr.flight_time)
    inside("launch_nominal", draws["launch_nominal"], thr.launch_lo, thr.launch_hi)
    dp = draws["launch_point"] - draws["launch_nominal"]
    inside("launch position perturbation", dp, -np.asarray(rnd.launch_pos_noise), rnd.launch_pos_noise)
    v0 = throws.ballistic_velocity(
        draws["catch_point"], draws["launch_nominal"], draws["flight_time"], draws["gravity"]
    )
    dv = draws["ball_vel"] - v0
    inside("launch velocity perturbation", dv, -np.asarray(rnd.launch_vel_noise), rnd.launch_vel_noise)
    inside("target", draws["target"], thr.target_lo, thr.target_hi)
    distance = np.linalg.norm(draws["target"] - draws["catch_point"], axis=1)
    assert np.all(distance >= thr.target_min_distance - 1e-6)
    # Uniform draws fill their ranges: each perturbation reaches into the outer fifth of its range.
    for value, half in ((dp, np.asarray(rnd.launch_pos_noise)), (dv, np.asarray(rnd.launch_vel_noise))):
        assert np.all(value.max(axis=0) > 0.8 * half) and np.all(value.min(axis=0) < -0.8 * half)


def test_v_req_matches_the_numpy_twin(draws):
    ref = release_reference("iiwa7")
    cap = ThrowConfig().release_speed_share * ref.speed
    for i in range(0, N, 8):
        v, capped = required_velocity(ref.point, draws["launch_point"][i], draws["gravity"][i], cap)
        np.testing.assert_allclose(draws["v_req"][i], v, rtol=1e-4, atol=1e-5)
        assert draws["v_req_capped"][i] == int(capped)


def test_an_uncapped_v_req_lands_on_the_launch_point():
    """Where the cap is above the slowest throw (here: the kernel's cap raised past any throw; no launch box in front
    of the workspace is within the iiwa's reach) v_req is the ballistic velocity that lands on the launch point."""
    ref = release_reference("iiwa7")
    p = np.asarray(ref.point)
    sampler = throws.ResetSampler(IIWA7, 64, seed=3)
    sampler.params.release_speed = 100.0
    d = draw(sampler)
    assert not np.any(d["v_req_capped"])
    flight = np.sqrt(2.0 * np.linalg.norm(d["launch_point"] - p, axis=1) / np.linalg.norm(d["gravity"], axis=1))
    landing = throws.ballistic_position(p, d["v_req"], d["gravity"], flight)
    np.testing.assert_allclose(landing, d["launch_point"], atol=5e-5)


def test_target_fallback_keeps_its_distance():
    # A minimum distance of half the target box's diagonal makes rejection fail often, so the
    # farthest-corner fallback is exercised; every target still lies in the box and far enough away.
    base = ThrowConfig()
    half = 0.5 * np.linalg.norm(np.subtract(base.catch_hi, base.catch_lo))
    throw = dataclasses.replace(base, target_lo=base.catch_lo, target_hi=base.catch_hi, target_min_distance=half)
    d = draw(throws.ResetSampler(IIWA7, 512, seed=2, throw=throw))
    distance = np.linalg.norm(d["target"] - d["catch_point"], axis=1)
    assert np.all(distance >= half - 1e-5)
    assert np.all(d["target"] >= np.asarray(base.catch_lo) - 1e-6) and np.all(d["target"] <= base.catch_hi)
    is_corner = np.all(np.isclose(d["target"], base.catch_lo) | np.isclose(d["target"], base.catch_hi), axis=1)
    assert is_corner.any()


@wp.kernel
def eval_throw_funcs(
    catch_point: wp.array(dtype=wp.vec3),
    launch_point: wp.array(dtype=wp.vec3),
    flight_time: wp.array(dtype=float),
    gravity: wp.array(dtype=wp.vec3),
    v0_out: wp.array(dtype=wp.vec3),
    v_min_out: wp.array(dtype=wp.vec3),
):
    i = wp.tid()
    v0_out[i] = randomize.ballistic_velocity(catch_point[i], launch_point[i], flight_time[i], gravity[i])
    v_min_out[i] = randomize.min_speed_velocity(catch_point[i], launch_point[i], gravity[i])


def test_kernel_funcs_match_their_numpy_twins():
    rng = np.random.default_rng(0)
    n = 64
    c = rng.uniform(-1.0, 1.0, (n, 3)).astype(np.float32)
    p0 = rng.uniform(-3.0, 3.0, (n, 3)).astype(np.float32)
    t = rng.uniform(0.2, 1.5, n).astype(np.float32)
    g = (np.array([0.0, 0.0, -9.81]) + rng.uniform(-0.5, 0.5, (n, 3))).astype(np.float32)
    outs = [wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=wp.vec3)]
    wp.launch(
        eval_throw_funcs,
        dim=n,
        inputs=[
            wp.array(c, dtype=wp.vec3),
            wp.array(p0, dtype=wp.vec3),
            wp.array(t, dtype=wp.float32),
            wp.array(g, dtype=wp.vec3),
        ],
        outputs=outs,
    )
    v_min = throwback.min_speed_velocity(c, p0, g)
    np.testing.assert_allclose(outs[0].numpy(), throws.ballistic_velocity(c, p0, t, g), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(outs[1].numpy(), v_min, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize(
    ("make", "field"),
    [
        (lambda: RandomizationConfig(ball_mass_scale=(1.2, 0.8)), "randomization.ball_mass_scale"),
        (lambda: RandomizationConfig(ball_mass_scale=(-0.5, 1.0)), "randomization.ball_mass_scale"),
        (lambda: RandomizationConfig(ball_mass_scale=(0.0, 1.0)), "randomization.ball_mass_scale"),
        (lambda: RandomizationConfig(gravity_noise=-0.1), "randomization.gravity_noise"),
        (lambda: RandomizationConfig(gravity=(0.0, 0.0, 0.0)), "randomization.gravity"),
        (lambda: RandomizationConfig(joint_q_noise=float("nan")), "randomization.joint_q_noise"),
        (lambda: RandomizationConfig(launch_vel_noise=(0.1, -0.1, 0.1)), "randomization.launch_vel_noise y"),
        (lambda: ContactConfig(restitution=(0.2, 1.4)), "contact.restitution"),
        (lambda: ContactConfig(restitution=(-0.1, 0.4)), "contact.restitution"),
        (lambda: ThrowConfig(flight_time=(0.9, 0.6)), "throw.flight_time"),
        (lambda: ThrowConfig(flight_time=(0.0, 0.6)), "throw.flight_time min"),
        (
            lambda: ThrowConfig(launch_lo=(2.5, -0.25, 0.2), flight_time=(0.3, 0.9)),
            "throw.flight_time",
        ),  # arrives rising
        (lambda: ThrowConfig(catch_lo=(0.7, -0.12, 0.84)), "throw.catch x"),
        (lambda: ThrowConfig(catch_hi=(0.64, 0.12, 1.2)), "throw.catch_lo/hi"),  # outside the workspace
        (lambda: ThrowConfig(target_lo=(0.30, -0.20, 0.94)), "throw.target_lo/hi"),
        (lambda: ThrowConfig(target_min_distance=0.0), "throw.target_min_distance"),
        (lambda: ThrowConfig(target_min_distance=1.0), "throw.target_min_distance"),
        (lambda: ThrowConfig(workspace_reach=-1.0), "throw.workspace_reach"),
        (lambda: ThrowConfig(launch_lo=(0.5, -0.25, 1.0)), "throw.launch_lo"),
        (lambda: ThrowConfig(release_speed_share=0.0), "throw.release_speed_share"),
        (lambda: ThrowConfig(release_speed_share=1.5), "throw.release_speed_share"),
    ],
)
def test_configs_refuse_impossible_values_when_made_naming_the_field(make, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        make()


def test_replace_is_checked_too():
    with pytest.raises(ConfigError, match=r"randomization\.ball_mass_scale"):
        dataclasses.replace(RandomizationConfig(), ball_mass_scale=(1.2, 0.8))


def test_default_configs_validate():
    for cfg in (RandomizationConfig(), ThrowConfig()):
        cfg.validate()
