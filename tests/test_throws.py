"""Throws (paper III-A.1, IV-C): ballistics, the catch workspace on the MJCF, and that every sampled throw can be
caught (the throw-back is tests/test_throwback.py)."""

import numpy as np
import pytest
import warp as wp

from nonprehensile.config import ThrowConfig
from nonprehensile.sim import throwback, throws
from nonprehensile.sim.robots import IIWA7, IIWA14

G = np.array([0.0, 0.0, -9.81])
BALL_RADIUS = 0.04  # the MJCF: the tray frame sits this far below the centre of a ball lying on it
TRAY_RADIUS = 0.15


def test_ballistic_velocity_passes_through_the_catch_point():
    rng = np.random.default_rng(0)
    c = rng.uniform(0.4, 0.7, (100, 3))
    p0 = rng.uniform(2.0, 3.0, (100, 3))
    t = rng.uniform(0.5, 1.0, 100)
    g = G + rng.uniform(-0.05, 0.05, (100, 3))
    v0 = throws.ballistic_velocity(c, p0, t, g)
    np.testing.assert_allclose(throws.ballistic_position(p0, v0, g, t), c, atol=1e-12)


def test_min_speed_velocity_lands_on_the_goal_under_tilted_gravity():
    rng = np.random.default_rng(1)
    start = rng.uniform(-1.0, 1.0, (200, 3))
    goal = rng.uniform(-3.0, 3.0, (200, 3))
    g = G + rng.uniform(-0.5, 0.5, (200, 3))
    v = throwback.min_speed_velocity(start, goal, g)
    flight = np.sqrt(2.0 * np.linalg.norm(goal - start, axis=1) / np.linalg.norm(g, axis=1))
    np.testing.assert_allclose(throws.ballistic_position(start, v, g, flight), goal, atol=1e-12)
    np.testing.assert_array_equal(throwback.min_speed_velocity(start[0], start[0], G), 0.0)


@pytest.mark.parametrize(
    ("start", "goal"),
    [((0.2, -0.35, 0.9), (2.75, 0.0, 1.25)), ((0.2, -0.35, 0.9), (2.5, 0.25, 1.0)), ((0.0, 0.0, 1.0), (1.0, 2.0, 0.2))],
)
def test_min_speed_velocity_is_the_slowest_over_launch_angles(start, goal):
    start, goal = np.asarray(start), np.asarray(goal)
    d = goal - start
    horizontal, h, g = np.hypot(d[0], d[1]), d[2], 9.81
    # Brute force: the speed that reaches the goal at each elevation, v² = g x² / (2 cos²θ (x tanθ - h)).
    theta = np.linspace(-np.pi / 2 + 1e-4, np.pi / 2 - 1e-4, 400_001)
    reach = horizontal * np.tan(theta) - h
    theta, reach = theta[reach > 0], reach[reach > 0]
    speed = np.sqrt(g * horizontal**2 / (2.0 * np.cos(theta) ** 2 * reach))
    best = np.argmin(speed)
    v = throwback.min_speed_velocity(start, goal, G)
    assert np.linalg.norm(v) <= speed[best] * (1 + 1e-9)
    np.testing.assert_allclose(np.linalg.norm(v), speed[best], rtol=1e-6)
    np.testing.assert_allclose(np.arctan2(v[2], np.hypot(v[0], v[1])), theta[best], atol=1e-4)
    # The launch direction lies in the vertical plane through the goal.
    assert v[0] * d[1] - v[1] * d[0] == pytest.approx(0.0, abs=1e-12)


def test_min_speed_velocity_is_the_slowest_over_flight_times_with_tilted_gravity():
    # Every ballistic path from start to goal has a flight time t and v(t) = (d - g t²/2) / t.
    start, goal, g = np.array([0.2, -0.35, 0.9]), np.array([2.6, 0.2, 1.4]), np.array([0.04, -0.03, -9.79])
    t = np.linspace(0.01, 3.0, 300_000)
    speed = np.linalg.norm(((goal - start)[None] - 0.5 * g[None] * t[:, None] ** 2) / t[:, None], axis=1)
    np.testing.assert_allclose(np.linalg.norm(throwback.min_speed_velocity(start, goal, g)), speed.min(), rtol=1e-8)


def test_tray_jacobian_matches_finite_differences():
    q = np.asarray(IIWA7.home) + 0.1
    jac = throws.tray_jacobian(IIWA7, q)

    def tray_position(q):
        return throws.tray_pose(IIWA7, q)[0]

    eps = 1e-6
    fd = np.stack([(tray_position(q + eps * e) - tray_position(q - eps * e)) / (2 * eps) for e in np.eye(7)], axis=1)
    np.testing.assert_allclose(jac, fd, atol=1e-7)


def workspace_probe_points(cfg: ThrowConfig) -> np.ndarray:
    """Boundary points of the workspace in 40 directions, 12 random inner points, and the corners of the catch
    and target boxes with the tray under the ball."""
    rng = np.random.default_rng(0)
    inside = np.array([0.59, 0.0, 0.82])
    directions = rng.normal(size=(40, 3))
    boundary = throws.workspace_boundary(cfg, inside, directions / np.linalg.norm(directions, axis=1, keepdims=True))
    random = rng.uniform(cfg.workspace_lo, cfg.workspace_hi, (200, 3))
    random = random[throws.in_workspace(random, cfg)][:12]
    boxes = []
    for lo, hi in ((cfg.catch_lo, cfg.catch_hi), (cfg.target_lo, cfg.target_hi)):
        corners = np.array([[(lo, hi)[(k >> a) & 1][a] for a in range(3)] for k in range(8)])
        boxes.append(corners - (0.0, 0.0, BALL_RADIUS))
    points = np.concatenate([boundary, random, *boxes])
    assert np.all(throws.in_workspace(points, cfg))
    assert len(random) == 12
    return points


@pytest.mark.parametrize("robot", [IIWA7, IIWA14], ids=lambda r: r.name)
def test_workspace_is_reachable_with_a_level_tray(robot):
    cfg = ThrowConfig()
    q_max = 0.95 * np.asarray(robot.q_limit)
    for p in workspace_probe_points(cfg):
        ik = throws.solve_tray_ik(robot, p)
        assert ik.converged, (tuple(p), ik)
        assert np.all(np.abs(ik.q) <= q_max + 1e-12)


def test_every_sampled_throw_is_catchable():
    cfg = ThrowConfig()
    n = 10_000
    sampler = throws.ResetSampler(IIWA7, n, seed=1)
    out = throws.ResetDraws.allocate(n)
    sampler.launch(wp.ones(n, dtype=wp.int32), out)
    c, t_catch = out.catch_point.numpy().astype(np.float64), out.flight_time.numpy().astype(np.float64)
    g, p0 = out.gravity.numpy().astype(np.float64), out.launch_nominal.numpy().astype(np.float64)
    p1, v1 = out.launch_point.numpy().astype(np.float64), out.ball_vel.numpy().astype(np.float64)

    # Unperturbed: through the catch point, coming down, not faster than the contact is built for (8 m/s).
    v0 = throws.ballistic_velocity(c, p0, t_catch, g)
    np.testing.assert_allclose(throws.ballistic_position(p0, v0, g, t_catch), c, atol=1e-4)
    v_catch = v0 + g * t_catch[:, None]
    assert np.all(v_catch[:, 2] < -1.0)
    assert np.all(np.linalg.norm(v_catch, axis=1) < 8.0)

    # Perturbed: the flight comes down through the workspace, so a level tray placed in it under the ball
    # (within 0.1 m of the tray centre, two thirds of its radius) catches it.
    s = np.linspace(-0.4, 0.3, 701)
    offsets = [np.zeros(3)] + [
        r * np.array([np.cos(a), np.sin(a), 0.0]) for r in (0.05, 0.1) for a in np.arange(12) * np.pi / 6
    ]
    caught = np.zeros(n, dtype=bool)
    for chunk in np.array_split(np.arange(n), 8):
        t = t_catch[chunk, None] + s[None]
        ball = throws.ballistic_position(p1[chunk, None], v1[chunk, None], g[chunk, None], t)
        falling = (v1[chunk, None, 2] + g[chunk, None, 2] * t) < 0.0
        tray = ball - (0.0, 0.0, BALL_RADIUS)
        for offset in offsets:
            todo = ~caught[chunk]
            if not todo.any():
                break
            hit = (throws.in_workspace(tray[todo] + offset, cfg) & falling[todo]).any(axis=1)
            caught[chunk[todo]] |= hit
    assert np.all(caught), f"{np.count_nonzero(~caught)} of {n} throws miss the workspace"
    assert np.linalg.norm(offsets[-1]) < TRAY_RADIUS


def test_ik_turns_the_tray_to_a_given_normal():
    normal = np.array([0.6, 0.0, 0.8])  # 37° towards the thrower: how a catch meets the ball
    point = np.array([0.58, 0.05, 0.88])
    ik = throws.solve_tray_ik(IIWA7, point, normal=normal)
    assert ik.converged, ik
    position, rotation = throws.tray_pose(IIWA7, ik.q)
    np.testing.assert_allclose(position, point, atol=1e-3)
    assert rotation[:, 2] @ normal > np.cos(2e-3)
    level = throws.solve_tray_ik(IIWA7, point)
    assert throws.tray_pose(IIWA7, level.q)[1][2, 2] > np.cos(2e-3)  # the default stays level
