"""Terminations by cause, success and time-out (kernels/terminations.py)."""

import numpy as np
import pytest
from task_twin import Q_LIMIT, QD_LIMIT, TRAY_POS, Task, World, quat_from_axis_angle

from nonprehensile.config import TerminationConfig
from nonprehensile.kernels import terminations
from nonprehensile.kernels.terminations import END_COUNT_LABELS, NUM_END_COUNTS, Termination
from nonprehensile.layout import Stage, ThrowResult

C, S, H, MT, HT, TB = list(Stage)
REST = TRAY_POS + [0.0, 0.0, 0.04]
Q_AT_98 = np.concatenate([[0.981 * Q_LIMIT[0]], np.zeros(6)])
QD_AT_98 = np.concatenate([np.zeros(3), [-0.981 * QD_LIMIT[3]], np.zeros(3)])
TILT_40 = quat_from_axis_angle([0, 1, 0], np.radians(40.0))


def test_cause_constants_mirror_the_enum():
    for cause in Termination:
        assert int(getattr(terminations, f"CAUSE_{cause.name}")) == int(cause)
    assert len(END_COUNT_LABELS) == NUM_END_COUNTS
    assert END_COUNT_LABELS[int(terminations.END_COUNT_SUCCESS)] == "success"
    assert END_COUNT_LABELS[int(terminations.END_COUNT_TIME_OUT)] == "time_out"
    assert END_COUNT_LABELS[int(Termination.BALL_MISSED)] == "ball_missed"


# (id, stage after the update, stage at the start, throw result, world overrides, expected cause)
CASES = [
    ("nothing: ball resting in H", H, H, 0, {}, Termination.NONE),
    ("nothing: ball in flight in C", C, C, 0, {"ball_pos": [2.0, 0, 1.3], "ball_vel": [-4, 0, -1]}, Termination.NONE),
    ("nothing: joint at 97%", H, H, 0, {"arm_q": 0.97 * Q_LIMIT}, Termination.NONE),
    ("non-finite ball position", H, H, 0, {"ball_pos": [np.nan, 0, 1]}, Termination.NON_FINITE),
    ("non-finite joint velocity", H, H, 0, {"arm_qd": [0, 0, 0, np.inf, 0, 0, 0]}, Termination.NON_FINITE),
    ("non-finite tray quaternion", C, C, 0, {"tray_quat": [0, 0, np.nan, 1]}, Termination.NON_FINITE),
    (
        "non-finite outranks a joint limit",
        H,
        H,
        0,
        {"arm_q": Q_AT_98, "tray_vel": [np.nan] * 3},
        Termination.NON_FINITE,
    ),
    ("joint at 98% of position limit", S, S, 0, {"arm_q": Q_AT_98}, Termination.JOINT_POS_LIMIT),
    ("joint at 98% of velocity limit", MT, MT, 0, {"arm_qd": QD_AT_98}, Termination.JOINT_VEL_LIMIT),
    (
        "tray below 30 cm",
        H,
        H,
        0,
        {"tray_pos": [0.5, 0, 0.29], "ball_pos": [0.5, 0, 0.33]},
        Termination.TRAY_TOO_LOW,
    ),
    (
        "ball through the tray after the catch",
        C,
        S,
        0,
        {"ball_pos": TRAY_POS - [0, 0, 0.01]},
        Termination.BALL_THROUGH_TRAY,
    ),
    (
        "ball under the tray in C is a miss, not through the tray",
        C,
        C,
        0,
        {"ball_pos": TRAY_POS + [0.05, 0, -0.03], "ball_vel": [0, 0, -1]},
        Termination.BALL_MISSED,
    ),
    (
        "ball 11 cm below the tray after the catch",
        S,
        H,
        0,
        {"ball_pos": TRAY_POS + [0.3, 0, -0.11]},
        Termination.BALL_DROPPED,
    ),
    ("ball 9 cm below the tray after the catch", S, H, 0, {"ball_pos": TRAY_POS + [0.3, 0, -0.09]}, Termination.NONE),
    (
        "C: ball falls below the tray height",
        C,
        C,
        0,
        {"ball_pos": [1.0, 0, 0.85], "ball_vel": [-3, 0, -2]},
        Termination.BALL_MISSED,
    ),
    (
        "C: ball rising below the tray height",
        C,
        C,
        0,
        {"ball_pos": [1.0, 0, 0.85], "ball_vel": [-3, 0, 2]},
        Termination.NONE,
    ),
    (
        "C: caught this step at a low point of a tilted tray",
        S,
        C,
        0,
        {"ball_pos": TRAY_POS + [0, 0, -0.02], "ball_vel": [0, 0, -1], "tray_quat": [0, 0.38, 0, 0.925]},
        Termination.NONE,
    ),
    ("failed throw", TB, TB, ThrowResult.FAILED, {"ball_pos": REST + [0, 0, 0.1]}, Termination.THROW_FAILED),
    # A tray tilted 40° about y (normal towards +x, the thrower): its +x half is the low one.
    (
        "C: ball 4 cm above the low half of a tilted tray, below its centre, is not missed",
        C,
        C,
        0,
        {"ball_pos": TRAY_POS + [0.102, 0, -0.034], "ball_vel": [-3, 0, -2], "tray_quat": TILT_40},
        Termination.NONE,
    ),
    (
        "C: ball behind the face of a tilted tray is missed",
        C,
        C,
        0,
        {"ball_pos": TRAY_POS + [-0.05, 0, 0.03], "ball_vel": [-3, 0, -2], "tray_quat": TILT_40},
        Termination.BALL_MISSED,
    ),
    (
        "C: ball in front of a tilted tray's face but below its rim is missed",
        C,
        C,
        0,
        {"ball_pos": TRAY_POS + [0.4, 0, -0.25], "ball_vel": [-3, 0, -2], "tray_quat": TILT_40},
        Termination.BALL_MISSED,
    ),
    (
        "C: ball in front of a tilted tray's face, above its rim, is not missed",
        C,
        C,
        0,
        {"ball_pos": TRAY_POS + [0.4, 0, -0.05], "ball_vel": [-3, 0, -2], "tray_quat": TILT_40},
        Termination.NONE,
    ),
]


def _evaluate(stage, stage_prev, throw, episode_step=1, n=1, w=None, frontier=None, frontier_steps=0):
    w = w or World(n=n)
    w.episode_step = np.broadcast_to(np.asarray(episode_step, dtype=np.int32), (w.n,)).copy()
    t = Task(w.n)
    t.set_stage(stage, frontier=frontier, frontier_steps=frontier_steps)
    t.stage_prev.assign(np.broadcast_to(np.asarray(stage_prev, dtype=np.int32), (w.n,)).copy())
    t.throw_result.assign(np.broadcast_to(np.asarray(throw, dtype=np.int32), (w.n,)).copy())
    t.evaluate_terminations(w.device())
    return t


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_cause(case):
    _, stage, stage_prev, throw, overrides, cause = case
    w = World(n=1)
    for name, value in overrides.items():
        setattr(w, name, np.asarray(value, dtype=np.float64).reshape(getattr(w, name).shape))
    t = _evaluate(stage, stage_prev, throw, w=w)
    assert Termination(int(t.cause.numpy()[0])) == cause
    terminated = int(cause != Termination.NONE)
    assert (t.terminated.numpy()[0], t.done.numpy()[0], t.time_out.numpy()[0]) == (terminated, terminated, 0)


def test_all_causes_in_one_launch_and_counted():
    n = len(CASES)
    w = World(n=n)
    for i, (_, _, _, _, overrides, _) in enumerate(CASES):
        for name, value in overrides.items():
            getattr(w, name)[i] = value
    t = _evaluate([c[1] for c in CASES], [c[2] for c in CASES], [c[3] for c in CASES], w=w)
    expected = [int(c[5]) for c in CASES]
    assert t.cause.numpy().tolist() == expected
    counts = t.end_count.numpy().copy()  # on the CPU, .numpy() aliases the array
    for cause in list(Termination)[1:]:
        assert counts[int(cause)] == expected.count(int(cause)), cause.name
    assert counts[0] == sum(1 for c in expected if c != 0)
    # Counts accumulate over launches until the caller zeroes them.
    t.evaluate_terminations(w.device())
    assert t.end_count.numpy()[0] == 2 * counts[0]


def test_time_out_is_not_a_failure():
    limit = TerminationConfig().time_out_steps
    t = _evaluate(H, H, 0, episode_step=[limit - 1, limit, limit + 100], n=3)
    assert t.time_out.numpy().tolist() == [0, 1, 1]
    assert t.terminated.numpy().tolist() == [0, 0, 0]
    assert t.done.numpy().tolist() == [0, 1, 1]
    assert t.cause.numpy().tolist() == [0, 0, 0]
    assert t.end_count.numpy()[int(terminations.END_COUNT_TIME_OUT)] == 2


def test_termination_outranks_time_out():
    w = World(n=1, arm_q=Q_AT_98[None])
    t = _evaluate(H, H, 0, episode_step=TerminationConfig().time_out_steps, w=w)
    assert (t.terminated.numpy()[0], t.time_out.numpy()[0], t.done.numpy()[0]) == (1, 0, 1)


def test_success():
    w = World(n=2, ball_pos=np.tile(REST + [0, 0, 0.1], (2, 1)))
    w.arm_q[1] = Q_AT_98  # a joint limit at the release step: the termination wins
    t = _evaluate(TB, TB, ThrowResult.SUCCESS, episode_step=TerminationConfig().time_out_steps, w=w)
    assert t.success.numpy().tolist() == [1, 0]
    assert t.terminated.numpy().tolist() == [0, 1]
    assert t.time_out.numpy().tolist() == [0, 0]
    assert t.done.numpy().tolist() == [1, 1]
    assert t.end_count.numpy()[int(terminations.END_COUNT_SUCCESS)] == 1


def test_stage_timeout_counts_from_the_frontier():
    """A stage not completed within its budget since the episode first reached it ends the episode; the budget is
    the frontier's (the highest stage reached), also while the world has dropped back below it."""
    budget = TerminationConfig().stage_budget_steps
    stage = [MT, MT, S, S, S, TB, TB]
    frontier = [MT, MT, S, H, H, TB, TB]
    steps = [budget[MT] - 1, budget[MT], budget[S], budget[S], budget[H], budget[TB], budget[TB]]
    throw = [0, 0, 0, 0, 0, ThrowResult.SUCCESS, 0]
    t = _evaluate(stage, stage, throw, n=len(stage), frontier=frontier, frontier_steps=steps)
    timeout = int(Termination.STAGE_TIMEOUT)
    assert t.cause.numpy().tolist() == [0, timeout, timeout, 0, timeout, 0, timeout]
    assert t.success.numpy().tolist() == [0, 0, 0, 0, 0, 1, 0]  # a success in the budget's last step counts


def test_stage_budget_is_counted_by_the_stage_machine():
    """update_stages: the frontier moves up with the stage and its clock restarts; a reversion keeps both."""
    w = World(n=3)
    t = Task(3)
    # S → H (stable ball), H → S (ball off the tray: reversion), C stays C (ball in flight)
    t.set_stage([S, H, C], hold=[0, 5, 0], frontier=[S, H, C], frontier_steps=[10, 20, 30])
    w.ball_pos[1] = REST + [0, 0, 0.1]
    w.ball_pos[2] = [2.0, 0, 1.3]
    w.ball_vel[2] = [-4, 0, -1]
    t.update_stages(w.device())
    assert t.stage.numpy().tolist() == [H, S, C]
    assert t.frontier.numpy().tolist() == [H, H, C]
    assert t.frontier_steps.numpy().tolist() == [0, 21, 31]
