"""The host reference of the task (nonprehensile/task/task_np.py and the throw-back's geometry in throwback.py) on its
own: the landing point against a fine simulation, one world against a batch, and that the deployment side imports
neither Warp nor torch. The kernels are
compared against it in test_observations.py, test_stages.py and test_deploy.py."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from nonprehensile.layout import OBS, Stage
from nonprehensile.sim.throwback import floor_landing, thrown_distance
from nonprehensile.task import task_np


def test_floor_landing_matches_a_fine_simulation():
    """throwback.floor_landing (the kernel's twin) against stepping the flight in 0.1 ms steps."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        p0 = rng.uniform(-1, 1, 3) + [0.5, 0, 1.0]
        v0 = rng.normal(0.0, 2.0, 3)
        g = np.array([0.0, 0.0, -9.81]) + rng.uniform(-0.05, 0.05, 3)
        dt, p, v = 1e-4, p0.copy(), v0.copy()
        while p[2] > 0.0:
            p, v = p + v * dt + 0.5 * g * dt * dt, v + g * dt
        np.testing.assert_allclose(floor_landing(p0, v0, g), p, atol=1e-3)  # a 0.1 ms step moves < 1 mm


def test_thrown_distance_is_measured_along_the_line_to_the_thrower():
    release, launch = np.array([0.5, 0.0, 1.0]), np.array([3.5, 4.0, 1.2])  # 5 m away horizontally
    towards = np.array([0.6, 0.8, 0.0])
    sideways = np.array([-0.8, 0.6, 0.0])
    distance, short = thrown_distance(release + 0.7 * towards + 0.3 * sideways - [0, 0, 1.0], release, launch)
    assert distance == pytest.approx(0.7) and short == pytest.approx(4.3)


def _world(rng, n: int) -> dict:
    return {
        "prev_action": rng.uniform(-1, 1, (n, 7)),
        "joint_pos": rng.uniform(-2, 2, (n, 7)),
        "joint_vel": rng.normal(0, 1, (n, 7)),
        "q_limit": np.full(7, 2.9),
        "ball_pos": rng.normal(0, 1, (n, 3)),
        "tray_pos": rng.normal(0, 1, (n, 3)),
        "ball_vel": rng.normal(0, 1, (n, 3)),
        "tray_vel": rng.normal(0, 1, (n, 3)),
        "tray_quat": rng.normal(0, 1, (n, 4)),
        "target": rng.normal(0, 1, (n, 3)),
        "release_point": np.array([0.55, 0.0, 1.0]),
        "v_req": rng.normal(0, 1, (n, 3)),
        "hover_point": rng.normal(0, 1, (n, 3)),
    }


def test_one_world_equals_its_row_of_a_batch():
    rng = np.random.default_rng(1)
    n = 12
    w = _world(rng, n)
    stage = np.arange(n) % len(Stage)
    batch = task_np.build_observation(stage=stage, **w)
    shared = ("q_limit", "release_point")
    for i in range(n):
        one = {k: (v if k in shared else v[i]) for k, v in w.items()}
        np.testing.assert_array_equal(task_np.build_observation(stage=int(stage[i]), **one), batch[i])
    # the goal part: zero in C and S, the hover point in H, the target from MT on
    goal = batch[:, OBS["target_minus_ball"]]
    np.testing.assert_array_equal(goal[stage < Stage.HOVER], 0.0)
    h = stage == Stage.HOVER
    np.testing.assert_allclose(goal[h], (w["hover_point"] - w["ball_pos"])[h], rtol=1e-6)
    later = stage >= Stage.MOVE_TO_TARGET
    np.testing.assert_allclose(goal[later], (w["target"] - w["ball_pos"])[later], rtol=1e-6)


def test_hover_stage_without_a_hover_point_is_refused():
    w = {k: v[0] if v.ndim == 2 else v for k, v in _world(np.random.default_rng(2), 1).items()}
    del w["hover_point"]
    with pytest.raises(ValueError, match="hover point"):
        task_np.build_observation(stage=int(Stage.HOVER), **w)
    assert task_np.build_observation(stage=int(Stage.STABILIZE), **w).shape == (52,)


def test_the_robot_side_imports_neither_warp_nor_torch():
    code = (
        "import sys, nonprehensile.deploy, nonprehensile.task.task_np; "
        "print(sorted(m for m in ('warp', 'torch', 'newton') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
