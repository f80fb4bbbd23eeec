"""The stage machine: every forward transition, every reversion, the throw-back test (kernels/stages.py)."""

import numpy as np
import pytest
from task_twin import TRAY_POS, Task, World, quat_from_axis_angle, quat_rotate

from nonprehensile.config import TaskConfig
from nonprehensile.kernels import stages
from nonprehensile.layout import Stage, ThrowResult
from nonprehensile.task_np import flight_closest_approach

C, S, H, MT, HT, TB = list(Stage)
R_BALL = 0.04
TARGET = np.array([0.6, 0.25, 1.0])
REST = TRAY_POS + [0.0, 0.0, R_BALL]  # ball resting on the level default tray
AT_TARGET = {"tray_pos": TARGET - [0.0, 0.0, R_BALL], "ball_pos": TARGET}


def test_stage_constants_mirror_layout():
    consts = {
        Stage.CATCH: stages.STAGE_CATCH,
        Stage.STABILIZE: stages.STAGE_STABILIZE,
        Stage.HOVER: stages.STAGE_HOVER,
        Stage.MOVE_TO_TARGET: stages.STAGE_MOVE_TO_TARGET,
        Stage.HOVER_AT_TARGET: stages.STAGE_HOVER_AT_TARGET,
        Stage.THROW_BACK: stages.STAGE_THROW_BACK,
    }
    assert {int(k): int(v) for k, v in consts.items()} == {int(s): int(s) for s in Stage}
    assert int(stages.NUM_STAGES) == len(Stage)
    assert [int(stages.THROW_NONE), int(stages.THROW_SUCCESS), int(stages.THROW_FAILED)] == [
        int(r) for r in ThrowResult
    ]


def _one_world(**overrides) -> World:
    w = World(n=1)
    for name, value in overrides.items():
        setattr(w, name, np.asarray(value, dtype=np.float64).reshape(getattr(w, name).shape))
    return w


def _step(stage, hold=0, hover_point=None, completed_mask=0, task=None, **overrides):
    w = _one_world(**overrides)
    t = Task(1, task=task)
    t.set_stage(stage, hold, REST if hover_point is None else hover_point, completed_mask)
    d = w.device()
    t.update_stages(d)
    return {
        "stage": int(t.stage.numpy()[0]),
        "prev": int(t.stage_prev.numpy()[0]),
        "completed": int(t.completed.numpy()[0]),
        "first": int(t.first_completion.numpy()[0]),
        "reverted": int(t.reverted.numpy()[0]),
        "hold": int(t.hold_steps.numpy()[0]),
        "hover_point": t.hover_point.numpy()[0],
        "throw": int(t.throw_result.numpy()[0]),
        "miss": float(t.throw_miss.numpy()[0]),
        "mask": int(t.completed_mask.numpy()[0]),
    }


TILT = quat_from_axis_angle([1.0, 0.3, 0.0], 0.5)
TILT_N = quat_rotate(TILT, np.array([0.0, 0.0, 1.0]))
TILT_IN_PLANE = np.cross(TILT_N, [0.0, 1.0, 0.0])
TILT_IN_PLANE /= np.linalg.norm(TILT_IN_PLANE)

# (id, start stage, hold, hover point, world overrides, expected (stage, completed, reverted, hold))
CASES = [
    ("C caught: gap 1 cm", C, 0, None, {"ball_pos": REST + [0, 0, 0.01]}, (S, C, 0, 0)),
    (
        "C caught on a tilted tray, off centre",
        C,
        0,
        None,
        {"tray_quat": TILT, "ball_pos": TRAY_POS + TILT_N * (R_BALL + 0.015) + 0.12 * TILT_IN_PLANE},
        (S, C, 0, 0),
    ),
    ("C not caught: gap 3 cm", C, 0, None, {"ball_pos": REST + [0, 0, 0.03]}, (C, -1, 0, 0)),
    ("C not caught: outside the radius", C, 0, None, {"ball_pos": REST + [0.16, 0, 0]}, (C, -1, 0, 0)),
    ("C not caught: under the tray", C, 0, None, {"ball_pos": TRAY_POS - [0, 0, 0.05]}, (C, -1, 0, 0)),
    ("S stabilized", S, 0, None, {}, (H, S, 0, 1)),
    (
        "S moving with the tray: not stable",
        S,
        0,
        None,
        {"ball_vel": [0.35, 0, 0], "tray_vel": [0.35, 0, 0]},
        (S, -1, 0, 0),
    ),
    ("S sliding: not stable", S, 0, None, {"ball_vel": [0.2, 0, 0], "tray_vel": [-0.15, 0, 0]}, (S, -1, 0, 0)),
    ("S ball left the tray", S, 0, None, {"ball_pos": REST + [0, 0, 0.05]}, (C, -1, 1, 0)),
    ("H holding", H, 10, None, {}, (H, -1, 0, 11)),
    ("H hover done", H, 249, None, {}, (MT, H, 0, 0)),
    ("H ball left the tray", H, 10, None, {"ball_pos": REST + [0.2, 0, 0]}, (S, -1, 1, 0)),
    ("H drifted 6 cm from the hover point", H, 10, REST + [0.06, 0, 0], {}, (S, -1, 1, 0)),
    ("H within 5 cm of the hover point", H, 10, REST + [0.045, 0, 0], {}, (H, -1, 0, 11)),
    ("H unstable after being stable", H, 5, None, {"ball_vel": [0.5, 0, 0], "tray_vel": [0.5, 0, 0]}, (S, -1, 1, 0)),
    (
        "H unstable, not yet stable (after MT->H)",
        H,
        0,
        None,
        {"ball_vel": [0.5, 0, 0], "tray_vel": [0.5, 0, 0]},
        (H, -1, 0, 0),
    ),
    ("MT carrying", MT, 0, None, {"ball_vel": [0.5, 0, 0], "tray_vel": [0.5, 0, 0]}, (MT, -1, 0, 0)),
    ("MT target reached, stable", MT, 0, None, AT_TARGET, (HT, MT, 0, 1)),
    (
        "MT target reached, moving",
        MT,
        0,
        None,
        {**AT_TARGET, "ball_vel": [0.5, 0, 0], "tray_vel": [0.5, 0, 0]},
        (HT, MT, 0, 0),
    ),
    ("MT ball left the tray", MT, 0, None, {"ball_pos": REST + [0, 0, 0.1]}, (H, -1, 1, 0)),
    ("HT holding", HT, 10, None, AT_TARGET, (HT, -1, 0, 11)),
    ("HT hover at target done", HT, 59, None, AT_TARGET, (TB, HT, 0, 0)),
    ("HT ball left the tray", HT, 10, None, {**AT_TARGET, "ball_pos": TARGET + [0, 0, 0.04]}, (MT, -1, 1, 0)),
    (
        "HT drifted 6 cm from the target",
        HT,
        10,
        None,
        {"tray_pos": TARGET - [0.06, 0, R_BALL], "ball_pos": TARGET - [0.06, 0, 0]},
        (MT, -1, 1, 0),
    ),
    (
        "HT unstable after being stable",
        HT,
        3,
        None,
        {**AT_TARGET, "ball_vel": [0.4, 0, 0], "tray_vel": [0.4, 0, 0]},
        (MT, -1, 1, 0),
    ),
    (
        "HT unstable, not yet stable",
        HT,
        0,
        None,
        {**AT_TARGET, "ball_vel": [0.4, 0, 0], "tray_vel": [0.4, 0, 0]},
        (HT, -1, 0, 0),
    ),
    ("TB ball still on the tray", TB, 0, None, {"ball_vel": [1.0, 0, 1.0], "tray_vel": [1.0, 0, 1.0]}, (TB, -1, 0, 0)),
]


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_transition(case):
    _, start, hold, hover, overrides, (stage, completed, reverted, hold_after) = case
    out = _step(start, hold, hover, **overrides)
    assert out["prev"] == start
    assert (out["stage"], out["completed"], out["reverted"], out["hold"]) == (stage, completed, reverted, hold_after)
    assert out["throw"] == ThrowResult.NONE


def test_hover_point_is_recorded_when_s_ends():
    ball = REST + [0.05, -0.03, 0.005]
    out = _step(S, 0, None, ball_pos=ball)
    assert out["stage"] == H
    np.testing.assert_allclose(out["hover_point"], ball, atol=1e-6)


def test_completion_is_first_only_once():
    out = _step(C, ball_pos=REST)
    assert (out["completed"], out["first"], out["mask"]) == (C, 1, 0b1)
    out = _step(C, completed_mask=0b1, ball_pos=REST)  # caught again after a reversion
    assert (out["completed"], out["first"], out["mask"]) == (C, 0, 0b1)
    out = _step(H, 249, completed_mask=0b11)
    assert (out["completed"], out["first"], out["mask"]) == (H, 1, 0b111)


def _run_consecutive(t: Task, d, steps: int):
    for _ in range(steps):
        t.update_stages(d)


def test_hover_needs_250_consecutive_stable_steps_counting_the_s_to_h_step():
    w = World(n=1)
    d = w.device()
    t = Task(1)
    t.set_stage(S)
    _run_consecutive(t, d, 249)  # S→H, then 248 more stable steps
    assert (t.stage.numpy()[0], t.hold_steps.numpy()[0]) == (H, 249)
    _run_consecutive(t, d, 1)
    assert (t.stage.numpy()[0], t.completed.numpy()[0]) == (MT, H)


def test_hover_at_target_needs_60_consecutive_stable_steps():
    w = World(n=1, tray_pos=(TARGET - [0, 0, R_BALL])[None], ball_pos=TARGET[None])
    d = w.device()
    t = Task(1)
    t.set_stage(MT)
    _run_consecutive(t, d, 59)
    assert (t.stage.numpy()[0], t.hold_steps.numpy()[0]) == (HT, 59)
    _run_consecutive(t, d, 1)
    assert (t.stage.numpy()[0], t.completed.numpy()[0]) == (TB, HT)


def test_leaving_the_tray_in_mt_drops_one_stage_per_step():
    w = World(n=1, ball_pos=(REST + [0, 0, 0.3])[None])
    d = w.device()
    t = Task(1)
    t.set_stage(MT)
    seen = []
    for _ in range(4):
        t.update_stages(d)
        seen.append((int(t.stage.numpy()[0]), int(t.reverted.numpy()[0])))
    assert seen == [(H, 1), (S, 1), (C, 1), (C, 0)]


# --- throw back -------------------------------------------------------------------------------------

G = np.array([0.0, 0.0, -9.81])
RELEASE = np.array(TaskConfig().release_point)
LAUNCH = np.array([2.8, 0.1, 1.2])


def _ballistic_velocity(p, goal, flight_time):
    return (goal - p - 0.5 * G * flight_time**2) / flight_time


V_REQ = _ballistic_velocity(RELEASE, LAUNCH, 0.8)


def _throw(ball_pos, ball_vel, capped=0, v_req=V_REQ):
    # The ball just above the release point, 3 cm clear of the tray: it has left the tray.
    return _step(
        TB,
        ball_pos=ball_pos,
        ball_vel=ball_vel,
        tray_pos=np.asarray(ball_pos) - [0.0, 0.0, R_BALL + 0.03],
        tray_vel=ball_vel,
        v_req=v_req,
        launch_point=LAUNCH,
        v_req_capped=capped,
    )


def test_throw_success():
    out = _throw(RELEASE, V_REQ)
    assert (out["stage"], out["throw"], out["completed"], out["first"]) == (TB, ThrowResult.SUCCESS, TB, 1)
    assert out["miss"] < 2e-3


def test_throw_failed_wrong_speed():
    out = _throw(RELEASE, 0.7 * V_REQ)  # |v - v_req| = 0.3 |v_req|
    assert (out["throw"], out["completed"]) == (ThrowResult.FAILED, -1)
    assert out["miss"] > 0.15


def test_throw_failed_wrong_place():
    start = RELEASE + [0.0, 0.16, 0.0]
    out = _throw(start, _ballistic_velocity(start, LAUNCH, 0.8))  # would reach the launch point
    assert out["miss"] < 2e-3
    assert (out["throw"], out["completed"]) == (ThrowResult.FAILED, -1)


def test_throw_near_release_point_counts():
    start = RELEASE + [0.0, 0.14, 0.0]
    out = _throw(start, _ballistic_velocity(start, LAUNCH, 0.8))
    assert out["throw"] == ThrowResult.SUCCESS


def test_throw_must_reach_the_launch_point_unless_capped():
    v = 1.15 * V_REQ  # within the 25% speed tolerance, but flies too far
    expected_miss = flight_closest_approach(RELEASE, v, G, LAUNCH, TaskConfig().throw_horizon)
    assert expected_miss > 0.15
    out = _throw(RELEASE, v, capped=0)
    assert out["throw"] == ThrowResult.FAILED
    np.testing.assert_allclose(out["miss"], expected_miss, atol=1e-3)
    out = _throw(RELEASE, v, capped=1)
    assert out["throw"] == ThrowResult.SUCCESS
    np.testing.assert_allclose(out["miss"], expected_miss, atol=1e-3)


def test_closest_approach_matches_brute_force_with_per_world_gravity():
    rng = np.random.default_rng(3)
    n = 16
    p0 = RELEASE + rng.normal(scale=0.05, size=(n, 3))
    v0 = rng.normal(scale=2.0, size=(n, 3)) + [3.0, 0.0, 2.0]
    goal = LAUNCH + rng.normal(scale=0.5, size=(n, 3))
    gravity = np.tile(G, (n + 1, 1)) + rng.uniform(-0.05, 0.05, size=(n + 1, 3))  # Newton's N + 1 layout
    w = World(n=n, ball_pos=p0, ball_vel=v0, tray_pos=p0 - [0, 0, 0.1], launch_point=goal, gravity=gravity)
    t = Task(n)
    t.set_stage(TB)
    t.update_stages(w.device())
    horizon = TaskConfig().throw_horizon
    expected = [flight_closest_approach(p0[i], v0[i], gravity[i], goal[i], horizon) for i in range(n)]
    np.testing.assert_allclose(t.throw_miss.numpy(), expected, atol=1e-3)
    assert np.all(t.throw_result.numpy() != ThrowResult.NONE)


def test_reset_starts_selected_worlds_in_catch():
    w = World(n=2)
    d = w.device()
    t = Task(2)
    t.set_stage([HT, MT], hold=[7, 0], completed_mask=[0b1111, 0b111])
    t.throw_miss.assign(np.array([0.3, 0.4], dtype=np.float32))
    t.reset_stages(np.array([1, 0]), d)
    assert t.stage.numpy().tolist() == [C, MT]
    assert t.hold_steps.numpy().tolist() == [0, 0]
    assert t.completed_mask.numpy().tolist() == [0, 0b111]
    np.testing.assert_allclose(t.throw_miss.numpy(), [-1.0, 0.4])
    np.testing.assert_allclose(t.hover_point.numpy()[0], REST, atol=1e-6)


def test_a_curriculum_start_counts_the_stages_before_it_as_completed():
    """An episode started in S (MT, HT, TB) has done C (C…H, …): a drop back and a re-catch pays no catch bonus."""
    w = World(n=4)
    t = Task(4)
    t.reset_stages(np.ones(4), w.device(), start_stage=[S, MT, HT, TB])
    assert t.stage.numpy().tolist() == [S, MT, HT, TB]
    assert t.completed_mask.numpy().tolist() == [0b1, 0b111, 0b1111, 0b11111]
    assert t.frontier.numpy().tolist() == [S, MT, HT, TB]
    out = _step(C, completed_mask=0b1, ball_pos=REST)  # the S start's ball, dropped and caught again
    assert out["completed"] == C and out["first"] == 0


def test_stage_update_is_per_world():
    """Worlds in different stages and states, in one launch, each follow their own case."""
    n = len(CASES)
    w = World(n=n)
    t = Task(n)
    hover = []
    for i, (_, _start, _hold, hp, overrides, _) in enumerate(CASES):
        for name, value in overrides.items():
            getattr(w, name)[i] = value
        hover.append(REST if hp is None else hp)
    t.set_stage([c[1] for c in CASES], hold=[c[2] for c in CASES], hover_point=np.array(hover))
    t.update_stages(w.device())
    assert t.stage.numpy().tolist() == [c[5][0] for c in CASES]
    assert t.reverted.numpy().tolist() == [c[5][2] for c in CASES]
