"""The stage machine: every forward transition, every reversion, the throw-back test (kernels/stages.py)."""

import numpy as np
import pytest
from task_twin import RELEASE_POINT, TRAY_POS, Task, World, quat_from_axis_angle, quat_rotate

from nonprehensile.config import TaskConfig
from nonprehensile.kernels import stages
from nonprehensile.layout import Stage, ThrowResult
from nonprehensile.sim.throwback import floor_landing, min_speed_velocity, thrown_distance
from nonprehensile.task.task_np import judge_throw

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
        "distance": float(t.throw_distance.numpy()[0]),
        "short": float(t.throw_short.numpy()[0]),
        "landing": t.throw_landing.numpy()[0],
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
RELEASE = RELEASE_POINT
LAUNCH = np.array([2.8, 0.1, 1.2])
TASK = TaskConfig()
UNIT = min_speed_velocity(RELEASE, LAUNCH, G) / np.linalg.norm(min_speed_velocity(RELEASE, LAUNCH, G))
V_REQ = 1.1 * UNIT  # what κ of a reference throw asks for


def _throw(ball_pos, ball_vel, gap=0.006, v_req=V_REQ, tray_shift=(0.0, 0.0, 0.0)):
    # The ball ``gap`` clear of the level tray (the release gap is 5 mm): it has been released.
    return _step(
        TB,
        ball_pos=ball_pos,
        ball_vel=ball_vel,
        tray_pos=np.asarray(ball_pos) - [0.0, 0.0, R_BALL + gap] + np.asarray(tray_shift),
        tray_vel=ball_vel,
        v_req=v_req,
        launch_point=LAUNCH,
    )


def _turned(v, degrees):
    """v turned by ``degrees`` in its vertical plane (its elevation raised by that angle)."""
    axis = np.cross(v, [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    a = np.radians(degrees)
    return v * np.cos(a) + np.cross(axis, v) * np.sin(a) + axis * (axis @ v) * (1.0 - np.cos(a))


def test_throw_success_and_where_it_lands():
    out = _throw(RELEASE, V_REQ)
    assert (out["stage"], out["throw"], out["completed"], out["first"]) == (TB, ThrowResult.SUCCESS, TB, 1)
    landing = floor_landing(RELEASE, V_REQ, G)
    np.testing.assert_allclose(out["landing"], landing, atol=1e-4)
    assert abs(out["landing"][2]) < 1e-4  # on the floor
    distance, short = thrown_distance(landing, RELEASE, LAUNCH)
    assert out["distance"] == pytest.approx(distance, abs=1e-4) and distance > TASK.throw_min_distance
    assert out["short"] == pytest.approx(short, abs=1e-4)
    # the two add up to the horizontal distance from the release point to the thrower
    assert distance + short == pytest.approx(np.linalg.norm((LAUNCH - RELEASE)[:2]), abs=1e-4)


def test_a_ball_still_in_contact_is_not_thrown():
    out = _throw(RELEASE, V_REQ, gap=0.004)  # within the 5 mm release gap
    assert (out["throw"], out["stage"], out["completed"]) == (ThrowResult.NONE, TB, -1)


def test_a_small_gap_is_a_release_though_the_ball_is_still_on_the_tray_for_the_catch_test():
    """The release is contact lost (5 mm), not the 2 cm that counts as on the tray: a throw of 0.6 m/s along the
    normal would never rise 2 cm above a tray that stops."""
    assert TASK.release_gap < TASK.catch_gap
    out = _throw(RELEASE, V_REQ, gap=0.01)
    assert out["throw"] == ThrowResult.SUCCESS


def test_throw_failed_too_slow():
    out = _throw(RELEASE, 0.75 * V_REQ)  # below 0.8 |v_req|
    assert (out["throw"], out["completed"]) == (ThrowResult.FAILED, -1)
    assert _throw(RELEASE, 0.85 * V_REQ)["throw"] == ThrowResult.SUCCESS


def _swung(v, degrees):
    """v turned by ``degrees`` about the vertical (its azimuth changed, its elevation kept)."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def test_throw_failed_off_direction():
    """The aim is judged in the horizontal plane, towards the thrower: 25° to the side fails, 15° passes."""
    assert _throw(RELEASE, _swung(V_REQ, 25.0))["throw"] == ThrowResult.FAILED
    assert _throw(RELEASE, _swung(V_REQ, -25.0))["throw"] == ThrowResult.FAILED
    assert _throw(RELEASE, _swung(V_REQ, 15.0))["throw"] == ThrowResult.SUCCESS


def test_a_flatter_throw_towards_the_thrower_succeeds_and_a_steep_one_falls_short():
    """v_req's elevation (the slowest throw that would reach the thrower) is not asked for: a throw 40° flatter
    lands farther towards the thrower and succeeds; one 35° steeper does not carry the 0.3 m."""
    flat = _throw(RELEASE, _turned(V_REQ, -40.0))
    assert flat["throw"] == ThrowResult.SUCCESS
    assert flat["distance"] > _throw(RELEASE, V_REQ)["distance"]
    steep = _throw(RELEASE, _turned(V_REQ, 35.0))
    assert steep["distance"] < TASK.throw_min_distance and steep["throw"] == ThrowResult.FAILED


def test_throw_failed_wrong_place():
    assert _throw(RELEASE + [0.0, 0.16, 0.0], V_REQ)["throw"] == ThrowResult.FAILED
    assert _throw(RELEASE + [0.0, 0.14, 0.0], V_REQ)["throw"] == ThrowResult.SUCCESS


def test_throw_must_land_far_enough_towards_the_thrower():
    """A ball on v_req's line but too slow to carry 0.3 m fails, even where v_req itself asks for that little."""
    slow = 0.5 * UNIT
    out = _throw(RELEASE, slow, v_req=slow)
    assert out["distance"] < TASK.throw_min_distance
    assert (out["throw"], out["completed"]) == (ThrowResult.FAILED, -1)


def test_release_detection_follows_the_tray_normal():
    """On a tilted tray the gap is measured along its normal: a ball 3 mm off a tray tilted by 0.5 rad is in contact."""
    tilt = quat_from_axis_angle([1.0, 0.3, 0.0], 0.5)
    n = quat_rotate(tilt, np.array([0.0, 0.0, 1.0]))
    ball = TRAY_POS + n * (R_BALL + 0.003)
    assert _step(TB, tray_quat=tilt, ball_pos=ball, ball_vel=V_REQ, v_req=V_REQ)["throw"] == ThrowResult.NONE
    ball = TRAY_POS + n * (R_BALL + 0.008)
    assert _step(TB, tray_quat=tilt, ball_pos=ball, ball_vel=V_REQ, v_req=V_REQ)["throw"] != ThrowResult.NONE


def test_throw_judgement_matches_the_host_twin_with_per_world_gravity():
    rng = np.random.default_rng(3)
    n = 32
    p0 = RELEASE + rng.normal(scale=0.08, size=(n, 3))
    v0 = V_REQ + rng.normal(scale=0.3, size=(n, 3))
    goal = LAUNCH + rng.normal(scale=0.3, size=(n, 3))
    gravity = np.tile(G, (n + 1, 1)) + rng.uniform(-0.05, 0.05, size=(n + 1, 3))  # Newton's N + 1 layout
    w = World(n=n, ball_pos=p0, ball_vel=v0, tray_pos=p0 - [0, 0, 0.1], launch_point=goal, gravity=gravity,
              v_req=np.tile(V_REQ, (n, 1)))  # fmt: skip
    t = Task(n)
    t.set_stage(TB)
    t.update_stages(w.device())
    twins = [judge_throw(TASK, RELEASE, p0[i], v0[i], V_REQ, goal[i], gravity[i]) for i in range(n)]
    np.testing.assert_allclose(t.throw_landing.numpy(), [tw[1] for tw in twins], atol=2e-4)
    np.testing.assert_allclose(t.throw_distance.numpy(), [tw[2] for tw in twins], atol=2e-4)
    np.testing.assert_allclose(t.throw_short.numpy(), [tw[3] for tw in twins], atol=2e-4)
    expected = [ThrowResult.SUCCESS if tw[0] else ThrowResult.FAILED for tw in twins]
    assert t.throw_result.numpy().tolist() == expected
    assert 0 < expected.count(ThrowResult.SUCCESS) < n  # both outcomes are exercised


def test_reset_starts_selected_worlds_in_catch():
    w = World(n=2)
    d = w.device()
    t = Task(2)
    t.set_stage([HT, MT], hold=[7, 0], completed_mask=[0b1111, 0b111])
    t.throw_distance.assign(np.array([0.3, 0.4], dtype=np.float32))
    t.reset_stages(np.array([1, 0]), d)
    assert t.stage.numpy().tolist() == [C, MT]
    assert t.hold_steps.numpy().tolist() == [0, 0]
    assert t.completed_mask.numpy().tolist() == [0, 0b111]
    np.testing.assert_allclose(t.throw_distance.numpy(), [0.0, 0.4])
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
