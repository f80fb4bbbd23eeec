"""The scripted expert (nonprehensile/policies/expert.py) and its batched kinematics (nonprehensile/sim/kinematics.py):
the chain against MuJoCo, the inverse kinematics, and the expert's episodes: it catches, and from TB starts it throws
the ball back with success (the feasibility of the throw-back, kept in CI)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nonprehensile.config import training_config
from nonprehensile.layout import Stage
from nonprehensile.policies.expert import CARRY, CARRY_WAYPOINTS, SETTLE, Expert
from nonprehensile.sim import throws
from nonprehensile.sim.kinematics import ArmKinematics
from nonprehensile.sim.robots import IIWA7, IIWA14
from nonprehensile.task.env import make_env
from nonprehensile.tools.evaluate import EVAL_SEED_OFFSET, env_config, run_episodes, summarize


@pytest.mark.parametrize("robot", [IIWA7, IIWA14], ids=lambda r: r.name)
def test_kinematics_match_mujoco(robot):
    arm = ArmKinematics(robot, dtype=torch.float64)
    q = np.random.default_rng(0).uniform(-1.5, 1.5, (6, 7))
    jp, jr, pos, rot = arm.jacobian(torch.tensor(q))
    for i in range(len(q)):
        p, r = throws.tray_pose(robot, q[i])
        np.testing.assert_allclose(pos[i].numpy(), p, atol=1e-10)
        np.testing.assert_allclose(rot[i].numpy(), r, atol=1e-10)
        np.testing.assert_allclose(jp[i].numpy(), throws.tray_jacobian(robot, q[i]), atol=1e-10)


@pytest.mark.parametrize("robot", [IIWA7, IIWA14], ids=lambda r: r.name)
def test_the_chain_in_one_warp_launch_is_the_chain_in_pytorch(robot, device):
    # the expert's every-step kinematics (float32, no gradient) runs in kernels/kinematics.py's chain_frames
    arm = ArmKinematics(robot, device=device)
    q = torch.tensor(np.random.default_rng(1).uniform(-2.0, 2.0, (64, 7)), dtype=torch.float32, device=device)
    for fast, slow in zip(arm.forward(q), arm.torch_forward(q), strict=True):
        torch.testing.assert_close(fast, slow, rtol=0, atol=2e-6)
    assert all(x.shape[0] == 0 for x in arm.forward(q[:0]))
    q.requires_grad_(True)
    pos = arm.forward(q)[2]  # a gradient asked for: the PyTorch chain
    pos.sum().backward()
    assert q.grad is not None and q.grad.abs().sum() > 0


def test_masked_plans_change_only_their_rows_in_one_launch(device):
    # the expert plans every step for the worlds whose episode or TB begins, without a host test of which ones
    arm = ArmKinematics(IIWA7, device=device)
    rng = np.random.default_rng(2)
    n = 6
    rows = torch.tensor([True, False, True, False, False, True], device=device)
    q_from = torch.tensor(np.asarray(IIWA7.home) + rng.uniform(-0.2, 0.2, (n, 7)), dtype=torch.float32,
                          device=device)  # fmt: skip
    q_to = np.asarray(IIWA7.home, dtype=np.float32) + 0.3
    out = torch.full((n, 9, 7), 7.0, device=device)
    arm.level_path(q_from, q_to, 8, rows=rows, out=out)
    assert (out[~rows] == 7.0).all()
    torch.testing.assert_close(out[rows], arm.level_path(q_from[rows], q_to, 8), rtol=0, atol=0)
    goal = torch.full((n, 7), 7.0, device=device)
    launch = torch.tensor([[-3.0, 0.2 * i, 1.2] for i in range(n)], device=device)
    vel = torch.tensor([[5.0, 0.0, 2.5]] * n, device=device)
    gravity = torch.tensor([[0.0, 0.0, -9.81]] * n, device=device)
    aim = arm.forward(torch.tensor([IIWA7.home], device=device))[2][0] + torch.tensor([0, 0, 0.02], device=device)
    arm.plan_catches(rows, launch, vel, gravity, aim=tuple(float(x) for x in aim), radius=0.02, face=0.5,
                     q_home=tuple(IIWA7.home), dt=0.004, flight_steps=400, out=goal)  # fmt: skip
    assert (goal[~rows] == 7.0).all() and (goal[rows].abs() < 3.0).all()
    # the flight search and the pose as the expert planned them in PyTorch
    t = torch.arange(1, 400, device=device, dtype=torch.float32)[None, :, None] * 0.004
    p0, v0, g = launch[rows], vel[rows], gravity[rows]
    path, v = p0[:, None] + v0[:, None] * t + 0.5 * g[:, None] * t**2, v0[:, None] + g[:, None] * t
    k = torch.where(v[..., 2] < 0.0, (path - aim).norm(dim=-1), torch.inf).argmin(dim=1)
    picked = torch.arange(len(k), device=device)
    incoming = -v[picked, k] / v[picked, k].norm(dim=1, keepdim=True)
    angle = 0.5 * torch.acos(incoming[:, 2].clamp(-1.0, 1.0))
    horizontal = incoming[:, :2] / incoming[:, :2].norm(dim=1, keepdim=True).clamp(min=1e-9)
    normal = torch.cat((torch.sin(angle)[:, None] * horizontal, torch.cos(angle)[:, None]), dim=1)
    hit = path[picked, k] - 0.02 * normal
    start = torch.tensor([IIWA7.home] * len(k), device=device)
    start[:, 0] = torch.atan2(hit[:, 1], hit[:, 0])
    torch.testing.assert_close(goal[rows], arm.solve_tray_pose(hit, normal, start), rtol=0, atol=1e-4)


@pytest.mark.parametrize("posture", [True, False])
def test_the_tracking_law_in_one_launch_is_the_pytorch_law(device, posture):
    arm = ArmKinematics(IIWA7, device=device)
    rng = np.random.default_rng(3)
    n = 32
    f32 = {"dtype": torch.float32, "device": device}
    q = torch.tensor(np.asarray(IIWA7.home) + rng.uniform(-0.4, 0.4, (n, 7)), **f32)
    tray_ref = arm.forward(q)[2] + torch.tensor(rng.uniform(-0.05, 0.05, (n, 3)), **f32)
    normal = torch.tensor(rng.normal((0, 0, 5), 1.0, (n, 3)), **f32)
    normal = normal / normal.norm(dim=1, keepdim=True)
    v_ref = torch.tensor(rng.uniform(-0.5, 0.5, (n, 3)), **f32)
    top = torch.tensor(rng.uniform(1.0, 2.0, 7), **f32)
    home = torch.tensor(IIWA7.home, **f32)
    gp, gt, damping, gpost = 8.0, 6.0, 1e-3, 0.5
    action = arm.track(q, tray_ref, normal, v_ref, position_gain=gp, tilt_gain=gt, damping=damping,
                       top=tuple(top.tolist()), posture_to=tuple(home.tolist()) if posture else None,
                       posture_gain=gpost)  # fmt: skip
    # the law as the expert computed it in PyTorch
    jp, jr, pos, rot = arm.jacobian(q)
    frame = rot[:, :, :2].transpose(1, 2)
    omega = gt * torch.cross(rot[:, :, 2], normal, dim=-1)
    twist = torch.cat((gp * (tray_ref - pos) + v_ref, (frame @ omega[:, :, None])[:, :, 0]), dim=1)
    jac = torch.cat((jp, frame @ jr), dim=1)
    pinv = jac.transpose(1, 2) @ torch.linalg.inv(jac @ jac.transpose(1, 2) + damping * torch.eye(5, **f32))
    qd = (pinv @ twist[:, :, None])[:, :, 0]
    if posture:
        qd = qd + ((torch.eye(7, **f32) - pinv @ jac) @ (gpost * (home - q))[:, :, None])[:, :, 0]
        want = (qd / top) / (qd / top).abs().amax(dim=1, keepdim=True).clamp(min=1.0)
    else:
        want = (qd / top).clamp(-1.0, 1.0)
    torch.testing.assert_close(action, want, rtol=1e-4, atol=1e-4)


def test_batched_ik_reaches_tray_poses():
    arm = ArmKinematics(IIWA7, dtype=torch.float64)
    points = torch.tensor([[0.55, 0.0, 0.9], [0.6, 0.1, 0.85], [0.45, -0.15, 1.0]], dtype=torch.float64)
    normals = torch.tensor([[0.0, 0.0, 1.0], [0.3, 0.0, 0.954], [-0.2, 0.2, 0.96]], dtype=torch.float64)
    normals = normals / normals.norm(dim=1, keepdim=True)
    q = arm.solve_tray_pose(points, normals, torch.tensor([IIWA7.home] * 3, dtype=torch.float64))
    _, _, pos, rot = arm.forward(q)
    assert (pos - points).norm(dim=1).max() < 1e-3
    assert ((rot[:, :, 2] * normals).sum(1) > np.cos(np.radians(0.5))).all()


def test_level_path_keeps_the_tray_level_without_jumps(device):
    """The carry's plan (one Warp launch per plan): every inner waypoint puts the tray level where the straight
    joint path puts it, each is the waypoint before's solve (the kernel chains them as ``solve_tray_pose`` would),
    and the levelled waypoints follow each other in small steps."""
    arm = ArmKinematics(IIWA7, device)
    rng = np.random.default_rng(1)
    q_to = np.asarray(IIWA7.home, dtype=np.float32) + np.float32(0.4)
    q_from = torch.tensor(np.asarray(IIWA7.home) + rng.uniform(-0.3, 0.3, (5, 7)), dtype=torch.float32, device=device)
    k = 8
    path = arm.level_path(q_from, q_to, k)
    assert path.shape == (5, k + 1, 7)
    torch.testing.assert_close(path[:, 0], q_from)
    torch.testing.assert_close(path[:, k], torch.tensor(q_to, device=device).expand(5, 7))
    up = torch.tensor([0.0, 0.0, 1.0], device=device).expand(5, 3)
    prev = q_from
    for j in range(1, k):
        straight = q_from + (j / k) * (torch.tensor(q_to, device=device) - q_from)
        _, _, pos, rot = arm.forward(path[:, j])
        assert float((pos - arm.forward(straight)[2]).norm(dim=1).max()) < 5e-3  # 30 damped iterations: mm
        assert float(rot[:, 2, 2].min()) > np.cos(np.radians(0.5))
        chained = arm.solve_tray_pose(arm.forward(straight)[2], up, prev, iterations=30, q_rest=straight)
        torch.testing.assert_close(path[:, j], chained, atol=1e-5, rtol=0.0)
        prev = path[:, j]
    inner = path[:, 1:k]  # the ends here are not level, so the first and last steps turn the wrist as well
    assert float((inner[:, 1:] - inner[:, :-1]).abs().max()) < 0.2  # no jumps: the straight path's steps are 0.1 rad


def _episodes(start: Stage, worlds: int, episodes: int, noise: bool = False) -> dict:
    env = make_env(worlds, "cpu", EVAL_SEED_OFFSET, env_config(training_config("iiwa7"), start, noise))
    records, _ = run_episodes(env, Expert(env), episodes)
    return summarize(records, env.control_dt)


def test_the_expert_throws_back_from_tb_starts():
    """The throw-back can succeed: the expert carries the ball from the TB start to its wind-up and throws it, and
    the balls land well beyond 0.3 m towards the thrower."""
    s = _episodes(Stage.THROW_BACK, 8, 8)
    assert s["success"]["count"] >= 6, s["ends"]
    assert s["throw_back"]["distance_m"]["median"] > 0.35


def test_the_expert_catches_and_holds():
    s = _episodes(Stage.CATCH, 32, 32)
    assert s["stages"]["S"]["reached"] == 32  # every throw caught
    assert s["stages"]["H"]["reached"] >= 20, s["ends"]  # and most stabilized (83% of 128 in docs/results.md)


def test_the_push_label_is_a_function_of_the_state():
    """At the settled wind-up the label is the push for as long as the arm stays there (a student that holds still is
    told to push, never told by a timer that the throw is over), and a student's half push is told to push fully."""
    env = make_env(4, "cpu", EVAL_SEED_OFFSET, env_config(training_config("iiwa7"), Stage.THROW_BACK))
    expert = Expert(env)
    obs = env.reset()
    push = expert.push_action.expand(4, -1)
    for _ in range(2000):
        action = expert(obs)
        if bool(torch.allclose(action[0], push[0])):
            break
        obs = env.step(action)[0]
    else:
        pytest.fail("the expert never began its push")
    still = torch.zeros_like(action)
    for _ in range(expert.push_steps + 30):  # longer than the push and its retry
        obs = env.step(still)[0]
        assert torch.allclose(expert(obs)[0], push[0])
    obs = env.step(0.5 * push)[0]  # a hesitant start: half the push
    assert torch.allclose(expert(obs)[0], push[0])


def test_a_student_that_leans_into_the_push_off_its_path_is_told_to_hold():
    """The push's label is given on its path only: a student that stopped 0.1 rad short of the wind-up and leans
    towards the push (half of it) is told to hold there, not to push from there (at a 0.15 rad path tolerance it was
    told to push, and one seed's student threw half its balls from 0.25-0.3 m before the release point)."""
    env = make_env(4, "cpu", EVAL_SEED_OFFSET, env_config(training_config("iiwa7"), Stage.THROW_BACK))
    expert = Expert(env)
    obs = env.reset()
    for _ in range(2000):
        action = expert(obs)
        if int(expert.phase[0]) == SETTLE:
            break
        obs = env.step(action)[0]
    else:
        pytest.fail("the expert never reached its wind-up")
    push = expert.push_action.expand(4, -1)
    env.step(action + 0.5 * (push - action))  # the last action (observed) leans half-way into the push
    expert.observe()
    short = expert.windup - 0.1 * expert.push_span / expert.push_span.abs().max()
    stage = env.views.stage.long()

    def push_share(q: torch.Tensor) -> float:
        """World 0's label at joint positions q: its share of the way from the hold to the push."""
        label = expert._throw(stage, q.expand(4, -1).clone())
        towards = push[0] - action[0]
        return float(((label[0] - action[0]) * towards).sum() / towards.square().sum())

    assert push_share(short) < 0.25
    assert int(expert.phase[0]) == SETTLE
    assert push_share(expert.windup) > 0.5  # the same lean at the wind-up itself, the path's start, is told to push


def test_a_student_that_stalls_on_the_carry_is_told_to_go_on():
    """The carry's label does not ramp from the last action alone: an arm stopped late on the carry's path (the
    last action 0) is told to go on towards the wind-up at a good share of the top speed, not to creep on at the
    ramp's 0.7 % per step (a PPO fine-tune stalled 0.4 s short of the wind-up so)."""
    env = make_env(4, "cpu", EVAL_SEED_OFFSET, env_config(training_config("iiwa7"), Stage.THROW_BACK))
    expert = Expert(env)
    obs = env.reset()
    q = env.scene.views.arm_q
    for _ in range(2000):
        action = expert(obs)
        away = ((expert.carry_path[0] - q[0]) / expert.top).abs().amax(dim=1)
        if int(expert.phase[0]) == CARRY and int(away.argmin()) >= CARRY_WAYPOINTS - 6:
            break
        obs = env.step(action)[0]
    else:
        pytest.fail("the expert's carry never came near the wind-up")
    for _ in range(100):  # the student stops: the law brakes the arm to rest
        obs = env.step(torch.zeros_like(action))[0]
    assert float(env.scene.views.arm_qd[0].abs().max()) < 0.05
    label = expert(obs)
    assert int(expert.phase[0]) == CARRY
    assert float(label[0, :4].abs().max()) > 0.3  # the carry's joints (the wrist's label has the tilt's part too)


def test_the_hold_label_in_h_is_a_function_of_what_the_student_sees():
    """In H the tray is held under the hover point (observed), not at the height where the ball first touched it
    (not observed): the label does not change with that height."""
    env = make_env(4, "cpu", EVAL_SEED_OFFSET, env_config(training_config("iiwa7"), Stage.STABILIZE))
    expert = Expert(env)
    obs = env.reset()
    for _ in range(100):
        if bool((env.views.stage == Stage.HOVER).all()):
            break
        obs = env.step(expert(obs))[0]
    else:
        pytest.fail("the expert's worlds did not all reach H")
    label = expert(obs)
    expert.hold_z += 0.03
    assert torch.allclose(expert(obs), label)


def test_bench_times_the_teacher_rollout(device):
    """``bench --teacher-envs``: the expert's rollout is timed apart from the env step (its share, not 0 or 1)."""
    from nonprehensile.sim.scene import warp_device
    from nonprehensile.tools.bench import time_teacher_steps

    row = time_teacher_steps(8, warp_device(device), "iiwa7", steps=5, warmup=2)
    assert row["worlds"] == 8 and row["steps_per_s"] > 0.0
    assert 0.0 < row["teacher_share"] < 1.0
