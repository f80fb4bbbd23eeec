"""The throw-back (nonprehensile/sim/throwback.py, docs/paper_map.md IV-C): the release reference of each robot against
its MJCF, v_req as the reset kernel draws it, and the tray-speed programme that SPEC section 3 asked for."""

import numpy as np
import pytest
import warp as wp

from nonprehensile.config import ContactConfig, RandomizationConfig, ThrowConfig
from nonprehensile.sim import throwback, throws
from nonprehensile.sim.robots import IIWA7, IIWA14, ROBOTS

G = np.array([0.0, 0.0, -9.81])


@pytest.mark.parametrize("robot", [IIWA7, IIWA14], ids=lambda r: r.name)
def test_the_release_reference_fits_the_robot_model(robot):
    ref = throwback.release_reference(robot.name)
    q_max = 0.97 * np.asarray(robot.q_limit)
    for q in (ref.release_q, ref.windup_q):
        assert np.all(np.abs(q) < q_max)
    np.testing.assert_allclose(ref.jacobian_array, throws.tray_jacobian(robot, ref.release_q), atol=1e-5)
    # the ball is released off a tray that is there: within a tray radius of its centre, above its face
    position, rotation = throws.tray_pose(robot, ref.release_q)
    offset = np.asarray(ref.point) - position
    assert np.linalg.norm(offset - (offset @ rotation[:, 2]) * rotation[:, 2]) < 0.16
    assert offset @ rotation[:, 2] > 0.0
    # the throw starts from a level tray (the ball at rest on it), and its action is an action
    assert throws.tray_pose(robot, ref.windup_q)[1][2, 2] > np.cos(np.radians(1.0))
    assert np.all(np.abs(ref.push_action) <= 1.0) and 0 < ref.push_steps < 500
    # a real throw: fast enough to land ≥ 0.3 m towards the thrower, measured by the script
    assert ref.speed > 0.8
    assert ref.measured["distance_m"] >= 0.3


def test_every_robot_has_a_release_reference():
    for name in ROBOTS:
        assert throwback.release_reference(name).robot == name


def test_v_req_of_the_reset_kernel():
    """The drawn v_req points along the slowest ballistic throw from the release point to the world's launch point,
    with κ times the reference throw's speed (that throw could not reach the launch point)."""
    n = 256
    sampler = throws.ResetSampler(IIWA7, n, seed=4)
    out = throws.ResetDraws.allocate(n)
    sampler.launch(wp.ones(n, dtype=wp.int32), out)
    ref = throwback.release_reference("iiwa7")
    launch, gravity = out.launch_point.numpy().astype(np.float64), out.gravity.numpy().astype(np.float64)
    v_req = out.v_req.numpy().astype(np.float64)
    cap = ThrowConfig().release_speed_share * ref.speed
    for i in range(n):
        expected, capped = throwback.required_velocity(ref.point, launch[i], gravity[i], cap)
        np.testing.assert_allclose(v_req[i], expected, rtol=1e-4, atol=1e-5)
        assert capped and out.v_req_capped.numpy()[i] == 1
    np.testing.assert_allclose(np.linalg.norm(v_req, axis=1), cap, rtol=1e-5)


def test_required_velocity_keeps_a_reachable_throw():
    slow = throwback.min_speed_velocity([0.0, 0.0, 1.0], [0.2, 0.0, 1.0], G)
    v, capped = throwback.required_velocity([0.0, 0.0, 1.0], [0.2, 0.0, 1.0], G, 10.0)
    np.testing.assert_allclose(v, slow)
    assert not capped


def _random_jacobian(rng):
    return rng.normal(scale=0.4, size=(3, 7))


def test_max_speed_along_is_feasible_and_optimal():
    """The vertex enumeration solves max s: J q̇ = s u, |q̇| ≤ b: its q̇ is feasible and gives s u, and no w with
    w·u = 1 bounds it below (LP duality: s ≤ Σ_i b_i |w·J_i| for every such w, with equality at the optimum)."""
    rng = np.random.default_rng(0)
    for _ in range(10):
        jac = _random_jacobian(rng)
        b = rng.uniform(0.3, 1.5, 7)
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        s, qd = throwback.max_speed_along(jac, u, b)
        assert np.all(np.abs(qd) <= b + 1e-9)
        np.testing.assert_allclose(jac @ qd, s * u, atol=1e-9)
        best_bound = np.inf
        for _ in range(4000):
            w = rng.normal(size=3)
            w = w / (w @ u) if abs(w @ u) > 1e-3 else u
            bound = np.abs(w @ jac) @ b
            assert bound >= s - 1e-9
            best_bound = min(best_bound, bound)
        # a local search on the bound closes the gap to the programme's value
        w = u.copy()
        step = 0.1
        for _ in range(3000):
            trial = w + step * rng.normal(size=3)
            trial /= trial @ u
            if np.abs(trial @ jac) @ b < np.abs(w @ jac) @ b:
                w = trial
            else:
                step *= 0.995
        assert np.abs(w @ jac) @ b == pytest.approx(s, rel=1e-3)


def test_the_tray_speed_programme_understates_the_reference_throw():
    """SPEC section 3's v_max (the tray frame's top speed exactly towards the thrower at the release pose) against the
    reference throw's ball: a fifth of it, which is why v_req is κ times the throw's speed (throwback's docstring)."""
    ref = throwback.release_reference("iiwa7")
    u = throwback.min_speed_velocity(ref.point, 0.5 * (np.asarray(ThrowConfig().launch_lo)
                                                       + np.asarray(ThrowConfig().launch_hi)), G)  # fmt: skip
    v_max, _ = throwback.max_speed_along(
        ref.jacobian_array, u / np.linalg.norm(u), throwback.release_joint_speeds(IIWA7)
    )
    assert v_max < 0.5 * ref.speed


def test_reset_params_carry_the_reference():
    ref = throwback.release_reference("iiwa7")
    p = throws.make_reset_params(ContactConfig(), RandomizationConfig(), ThrowConfig(release_speed_share=0.5), ref)
    np.testing.assert_allclose(np.array(p.release_point), ref.point, rtol=1e-6)
    assert p.release_speed == pytest.approx(0.5 * ref.speed, rel=1e-6)
