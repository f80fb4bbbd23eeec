"""Deployment (nonprehensile/deploy/, task_np.py, deploy_sim.py): estimators, the host stage twin, the runner
against the simulator's own observation, the deploy-sim evaluation and the FRI dry run."""

from __future__ import annotations

import io
import math
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import mujoco
import numpy as np
import pytest
import torch
from rich.console import Console
from task_twin import Task, World, quat_from_axis_angle, quat_rotate

from nonprehensile import deploy
from nonprehensile.config import ConfigError, TaskConfig, TerminationConfig
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, OBS, OBS_DIM, STAGE_LABELS, Stage, ThrowResult
from nonprehensile.sim.robots import IIWA7
from nonprehensile.tools import deploy_sim
from nonprehensile.tools.export import ONNX_OPSET, export_untrained_policy

REPO = Path(__file__).resolve().parents[1]
DT = 0.004


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory) -> Path:
    return export_untrained_policy(tmp_path_factory.mktemp("policy") / "untrained.onnx", seed=3)


@pytest.fixture(scope="module")
def policy(policy_path) -> deploy.OnnxPolicy:
    return deploy.OnnxPolicy(policy_path)


# --- estimators ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("cutoff_hz", [0.0, 50.0])
def test_velocity_estimate_of_a_sinusoid_lags_only_by_the_filter_delay(cutoff_hz):
    amp, omega = 0.5, 2.0 * math.pi * 1.5
    est = deploy.JointVelocityEstimator(cutoff_hz, num_joints=1)
    t = np.arange(500) * DT
    est.reset(amp * np.sin(omega * t[:1]), t[0], qd=np.array([amp * omega]))
    errors = []
    for tk in t[1:]:
        qd = est.update(np.array([amp * np.sin(omega * tk)]), tk)
        errors.append(abs(qd[0] - amp * omega * math.cos(omega * tk)))
    # finite difference: delay dt/2; first-order filter: (1 - α)/α · dt for slow signals
    alpha = 1.0 if cutoff_hz == 0.0 else 1.0 - math.exp(-2.0 * math.pi * cutoff_hz * DT)
    delay = DT / 2.0 + (1.0 - alpha) / alpha * DT
    bound = 1.15 * amp * omega * omega * delay
    after_transient = np.asarray(errors[50:])
    assert after_transient.max() < bound
    assert after_transient.max() > 0.5 * bound  # the delay is real, the bound is not loose


def test_velocity_filter_reduces_encoder_noise():
    rng = np.random.default_rng(0)
    q = 0.3 + rng.normal(0.0, 1e-4, (400, 7))  # at rest, noisy
    raw = deploy.JointVelocityEstimator(0.0)
    filt = deploy.JointVelocityEstimator(20.0)
    raw.reset(q[0], 0.0)
    filt.reset(q[0], 0.0)
    e_raw = np.std([raw.update(qk, k * DT) for k, qk in enumerate(q[1:], 1)])
    e_filt = np.std([filt.update(qk, k * DT) for k, qk in enumerate(q[1:], 1)])
    assert e_filt < 0.6 * e_raw


def _far_tray(history: deploy.TrayHistory, t: float) -> None:
    history.push(deploy.TrayState(t, np.array([0.5, 0.0, -5.0]), np.array([0.0, 0.0, 1.0]), np.zeros(3)))


def test_ball_filter_beats_the_raw_tracker_in_flight_with_noise_and_latency():
    sensing = deploy.SensingConfig()  # 100 Hz, 5 mm, 10 ms
    g = np.array(deploy.DEFAULT_GRAVITY)
    p0, v0 = np.array([2.8, 0.1, 1.2]), np.array([-3.6, -0.1, 3.0])
    truth = lambda t: p0 + v0 * t + 0.5 * g * t * t  # noqa: E731
    rng = np.random.default_rng(1)
    tracker = deploy_sim.TrackerSim(1, sensing, rng)
    tracker.reset(0, truth(0.0))
    ball = deploy.BallFilter(sensing, TaskConfig(), g)
    ball.reset(p0, 0.0)
    history = deploy.TrayHistory()
    err_p, err_v, err_raw = [], [], []
    latest = None
    for k in range(200):  # 0.8 s
        t = k * DT
        _far_tray(history, t)
        for ts, p in tracker.advance(0, t, truth(t)):
            ball.update(p, ts, history)
            latest = p
        p_est, v_est = ball.estimate(t, history)
        if t >= 0.2:
            err_p.append(p_est - truth(t))
            err_v.append(v_est - (v0 + g * t))
            err_raw.append(latest - truth(t))
    rms_p = np.sqrt(np.mean(np.square(err_p)))  # per axis
    rms_v = np.sqrt(np.mean(np.square(err_v)))
    rms_raw = np.sqrt(np.mean(np.square(err_raw)))
    # ~2.6 mm per axis against 5 mm of noise (the default process noise leaves room for drag, which the
    # simulator lacks); the latest raw sample is ~40 mm off: 10 ms of latency at 4 m/s, plus its age
    assert rms_p < 0.6 * sensing.tracker_noise_m
    assert rms_v < 0.06
    assert rms_raw > 10.0 * rms_p
    assert ball.impacts == 0


def test_ball_filter_detects_a_bounce_and_follows_a_resting_ball_on_a_moving_tray():
    """A ball bouncing off a static tray re-learns its velocity; resting on a tray that moves, it follows it."""
    sensing = deploy.SensingConfig()
    task = TaskConfig()
    g = np.array(deploy.DEFAULT_GRAVITY)
    rng = np.random.default_rng(2)
    tray_z = 0.9
    ball = deploy.BallFilter(sensing, task, g)
    history = deploy.TrayHistory()
    # falls 0.5 m onto the tray (lands at 3.1 m/s), bounces back with restitution 0.3, lands again, rests
    z0, v_land = tray_z + task.ball_radius + 0.5, -math.sqrt(2 * 9.81 * 0.5)
    t_land = math.sqrt(2 * 0.5 / 9.81)
    up = -0.3 * v_land
    t_rest = t_land + 2 * up / 9.81

    def truth(t):
        if t < t_land:
            return np.array([0.5, 0.0, z0 - 0.5 * 9.81 * t * t]), np.array([0.0, 0.0, -9.81 * t])
        if t < t_rest:
            s = t - t_land
            return np.array([0.5, 0.0, tray_z + task.ball_radius + up * s - 0.5 * 9.81 * s * s]), np.array(
                [0.0, 0.0, up - 9.81 * s]
            )
        s = t - t_rest  # resting on the tray, which moves along +y at 0.5 m/s after 0.2 s of rest
        vy = 0.5 if s > 0.2 else 0.0
        return np.array([0.5, vy * max(s - 0.2, 0.0), tray_z + task.ball_radius]), np.array([0.0, vy, 0.0])

    def tray(t):
        s = t - t_rest
        vy = 0.5 if s > 0.2 else 0.0
        return deploy.TrayState(t, np.array([0.5, vy * max(s - 0.2, 0.0), tray_z]), np.array([0.0, 0.0, 1.0]),
                                np.array([0.0, vy, 0.0]))  # fmt: skip

    p_true0, v_true0 = truth(0.0)
    ball.reset(p_true0, 0.0, vel=v_true0, pos_std=0.01, vel_std=0.1)
    next_sample, queue, late_errors, latest = 0.0, [], [], None
    for k in range(int((t_rest + 0.6) / DT)):
        t = k * DT
        history.push(tray(t))
        while next_sample <= t + 1e-9:
            queue.append((next_sample + sensing.tracker_latency_s, next_sample,
                          truth(next_sample)[0] + rng.normal(0, sensing.tracker_noise_m, 3)))  # fmt: skip
            next_sample += 1.0 / sensing.tracker_rate_hz
        for _arrival, ts, p in [s for s in queue if s[0] <= t + 1e-9]:
            ball.update(p, ts, history)
            latest = p
        queue = [s for s in queue if s[0] > t + 1e-9]
        if t > t_rest + 0.4:  # resting on the moving tray
            p_est, v_est = ball.estimate(t, history)
            p_t, v_t = truth(t)
            late_errors.append((np.linalg.norm(p_est - p_t), np.linalg.norm(v_est - v_t), np.linalg.norm(latest - p_t)))
            assert ball.contact
    assert ball.impacts >= 1  # the bounce
    p_err, v_err, raw_err = np.median(late_errors, axis=0)
    assert p_err < 0.6 * raw_err and v_err < 0.1


# --- the stage machine --------------------------------------------------------------------------------------------


def test_stage_tracker_matches_the_stage_kernel_on_random_sequences():
    """The host twin against kernels/stages.py update_stages, step by step on 64 worlds: tilted trays, the ball
    resting, moving, lifted off or thrown; short hovers so that the sequences reach TB and throw."""
    rng = np.random.default_rng(4)
    n, steps = 64, 80
    task = replace(TaskConfig(), hover_steps=3, target_hover_steps=2)
    release = np.array([0.55, 0.0, 0.9])
    harness = Task(n, task=task, release_point=release)
    base = World(n=n)
    twins = [deploy.StageTracker(task, release) for _ in range(n)]
    starts = np.where(np.arange(n) % 8 == 7, Stage.MOVE_TO_TARGET, Stage.CATCH)  # a few curriculum starts
    harness.reset_stages(np.ones(n, dtype=np.int32), base.device(), start_stage=starts)
    for w in range(n):
        twins[w].reset(base.ball_pos[w], starts[w])
    target = base.tray_pos + np.where(rng.random((n, 1)) < 0.7, rng.uniform(-0.02, 0.02, (n, 3)), 0.3)
    target[:, 2] = base.tray_pos[:, 2] + 0.04
    v_req = rng.normal(0.0, 1.0, (n, 3)) + np.array([2.0, 0.0, 2.0])
    # a throw: from 5 cm above the tray with 1.05 v_req (a success where it reaches) or 0.5 v_req (too slow);
    # the launch point lies on the good flight, or 1 m off it
    throw_pos = base.tray_pos + np.array([0.0, 0.0, 0.095])
    good_throw = rng.random(n) < 0.6
    throw_vel = np.where(good_throw[:, None], 1.05, 0.5) * v_req
    launch = throw_pos + 1.05 * v_req * 0.6 + 0.5 * np.array([0.0, 0.0, -9.81]) * 0.36
    launch[rng.random(n) < 0.3] += np.array([0.0, 1.0, 0.0])
    done = np.zeros(n, dtype=bool)
    for _ in range(steps):
        kind = rng.choice(4, size=n, p=[0.65, 0.1, 0.1, 0.15])  # resting, on but moving, lifted off, thrown
        tilts = zip(rng.normal(size=(n, 3)), rng.uniform(0.0, 0.1, n), strict=True)
        quat = np.stack([quat_from_axis_angle(axis, angle) for axis, angle in tilts])
        normal = quat_rotate(quat, np.array([0.0, 0.0, 1.0]))
        offset = rng.uniform(-0.01, 0.01, (n, 3))
        offset -= np.sum(offset * normal, axis=1, keepdims=True) * normal
        ball_pos = base.tray_pos + offset + 0.043 * normal  # 3 mm: in contact (the release gap is 5 mm)
        ball_vel = rng.normal(0.0, 0.03, (n, 3))
        ball_vel[kind == 1] += 0.8
        ball_pos[kind == 2] += np.array([0.0, 0.0, 0.2])
        thrown = kind == 3
        ball_pos[thrown], ball_vel[thrown] = throw_pos[thrown], throw_vel[thrown]
        state = World(n=n, tray_quat=quat, ball_pos=ball_pos, ball_vel=ball_vel, target=target, launch_point=launch,
                      v_req=v_req)  # fmt: skip
        harness.update_stages(state.device())
        k_stage, k_hold = harness.stage.numpy(), harness.hold_steps.numpy()
        k_throw, k_distance = harness.throw_result.numpy(), harness.throw_distance.numpy()
        k_hover, k_mask = harness.hover_point.numpy(), harness.completed_mask.numpy()
        for w in np.flatnonzero(~done):
            tw = twins[w]
            tw.update(ball_pos[w], ball_vel[w], base.tray_pos[w], normal[w], base.tray_vel[w], target[w], launch[w],
                      v_req[w])  # fmt: skip
            assert (tw.stage, tw.hold, tw.throw_result) == (k_stage[w], k_hold[w], k_throw[w]), f"world {w}"
            assert tw.completed_mask == k_mask[w], f"world {w}"
            np.testing.assert_allclose(tw.hover_point, k_hover[w], atol=1e-5)
            if tw.throw_result != ThrowResult.NONE:
                assert tw.throw_distance == pytest.approx(k_distance[w], abs=1e-4)
                done[w] = True  # the simulator ends the episode here
    assert any(tw.completed_mask & (1 << Stage.HOVER_AT_TARGET) for tw in twins)  # some reached TB
    assert any(tw.throw_result == ThrowResult.SUCCESS for tw in twins)
    assert any(tw.throw_result == ThrowResult.FAILED for tw in twins)


# --- the runner against the simulator -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def sim():
    from nonprehensile.config import EnvConfig
    from nonprehensile.task.env import make_env

    cfg = EnvConfig(termination=replace(TerminationConfig(), time_out_steps=400))
    return make_env(4, device="cpu", seed=1, config=cfg)


def test_runner_observation_and_stage_equal_the_simulators_with_ideal_inputs(sim, policy):
    """Fed the simulator's true joint velocities and ball state (no noise, no latency), the runner builds the
    simulator's 52 values and tracks its stage; fed joint positions only, everything but the velocity-derived
    parts is still exact. Also: the runner's q_target is the simulator's joint target."""
    env, n = sim, sim.num_envs
    v = env.scene.views
    cfg = env.cfg
    ideal = [deploy.PolicyRunner(policy, target=np.zeros(3), launch_point=np.zeros(3), v_req=np.zeros(3),
                                 task=cfg.task, control=cfg.control) for _ in range(n)]  # fmt: skip
    estimating = [deploy.PolicyRunner(policy, target=np.zeros(3), launch_point=np.zeros(3), v_req=np.zeros(3),
                                      task=cfg.task, control=cfg.control) for _ in range(n)]  # fmt: skip
    rng = np.random.default_rng(0)
    obs = env.reset()
    left_catch, resets, steps = 0, 0, 230
    vel_parts = np.r_[np.arange(OBS_DIM)[OBS["joint_vel"]], np.arange(OBS_DIM)[OBS["tray_vel"]]]
    exact_parts = np.setdiff1d(np.arange(OBS_DIM), vel_parts)
    for k in range(steps):
        step = env.views.episode_step.numpy()
        q = v.arm_q.numpy().astype(np.float64)
        qd = v.arm_qd.numpy().astype(np.float64)
        bp, bv = v.ball_pos.numpy().astype(np.float64), v.ball_vel.numpy().astype(np.float64)
        sim_obs = obs.numpy()
        actions = np.zeros((n, ACTION_DIM)) if k > 60 else rng.uniform(-0.3, 0.3, (n, ACTION_DIM))
        targets = np.zeros((n, ACTION_DIM))
        for w in range(n):
            r, e = ideal[w], estimating[w]
            if step[w] == 0:
                resets += k > 0
                task = dict(target=env.views.target.numpy()[w], launch_point=env.views.launch_point.numpy()[w],
                            v_req=env.views.v_req.numpy()[w])  # fmt: skip
                for runner in (r, e):
                    runner.reset(q[w], 0.0, **task)
            t = step[w] * DT
            o_ideal = r.observe(t, q[w], qd=qd[w], ball_pos=bp[w], ball_vel=bv[w])
            o_est = e.observe(t, q[w], ball_pos=bp[w], ball_vel=bv[w])
            np.testing.assert_allclose(o_ideal, sim_obs[w], atol=2e-5, err_msg=f"step {k} world {w}")
            np.testing.assert_allclose(o_est[exact_parts], sim_obs[w][exact_parts], atol=2e-5)
            assert np.abs(o_est[vel_parts] - sim_obs[w][vel_parts]).max() < 0.15  # FD + low-pass lag
            assert r.stage == env.views.stage.numpy()[w] == e.stage
            left_catch += r.stage != Stage.CATCH
            targets[w] = r.command(actions[w])
            e.command(actions[w])
        obs, _, done, _, _ = env.step(torch.as_tensor(actions, dtype=torch.float32))
        kept = ~done.numpy()
        np.testing.assert_allclose(v.joint_target.numpy()[kept], targets[kept], atol=1e-5)
    assert left_catch > 0  # some ball was caught: the stage comparison saw a transition
    assert resets > 0  # and some episode ended: the runners restarted with the world's new draws


def test_throw_back_velocity_is_the_simulators(sim):
    gravity = sim.data.draws.gravity.numpy()
    for w in range(sim.num_envs):
        v_req, capped = deploy.throw_back_velocity(sim.views.launch_point.numpy()[w], robot=IIWA7, gravity=gravity[w])
        np.testing.assert_allclose(v_req, sim.views.v_req.numpy()[w], rtol=1e-4, atol=1e-4)
        assert capped == bool(sim.data.draws.v_req_capped.numpy()[w])


def test_q_target_is_the_control_law_clamped_to_98_percent_of_the_limits(policy):
    r = deploy.PolicyRunner(policy, target=np.zeros(3), launch_point=np.zeros(3), v_req=np.zeros(3))
    lim = policy.q_limit  # the export's float32 limits, as the simulator's
    np.testing.assert_allclose(lim, IIWA7.q_limit, rtol=1e-6)
    q = np.array([0.97, -0.975, 0.0, 0.5, -0.5, 0.979, -0.3]) * lim
    r.observe(0.0, q)
    a = np.array([1.0, -1.0, 0.5, -0.5, 2.0, 1.0, np.nan])
    q_target = r.command(a)
    expected = q + DT * 18.0 * np.array([1.0, -1.0, 0.5, -0.5, 1.0, 1.0, 0.0])
    expected = np.clip(expected, -0.98 * lim, 0.98 * lim)
    np.testing.assert_allclose(q_target, expected)
    assert np.all(np.abs(q_target) <= 0.98 * lim)
    assert q_target[0] == pytest.approx(0.98 * lim[0]) and q_target[1] == pytest.approx(-0.98 * lim[1])
    np.testing.assert_array_equal(r.prev_action, [1.0, -1.0, 0.5, -0.5, 1.0, 1.0, 0.0])


def test_torque_holds_the_arm_against_gravity(policy):
    r = deploy.PolicyRunner(policy, target=np.zeros(3), launch_point=np.zeros(3), v_req=np.zeros(3))
    q = np.asarray(IIWA7.home) + 0.1
    model = mujoco.MjModel.from_xml_path(IIWA7.mjcf_path)
    data = mujoco.MjData(model)
    data.qpos[:7] = q
    mujoco.mj_forward(model, data)
    tau = r.torque(q, q=q, qd=np.zeros(7))
    np.testing.assert_allclose(tau, data.qfrc_bias[:7], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(r.torque(q, q=q, qd=np.zeros(7), include_gravity=False), 0.0, atol=1e-9)
    mass = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, mass)
    step = np.full(7, 1e-3)
    stiffness = np.array([400.0] * 5 + [100.0] * 2)
    expected = mass[:7, :7] @ (stiffness * step) + data.qfrc_bias[:7]
    np.testing.assert_allclose(r.torque(q + step, q=q, qd=np.zeros(7)), expected, rtol=1e-6, atol=1e-6)


def test_policy_files_are_checked(tmp_path, policy):
    import onnx
    from onnx import TensorProto, helper

    assert policy.metadata["layout_version"] == LAYOUT_VERSION
    assert policy.control_dt == pytest.approx(DT) and policy.action_scale == pytest.approx(18.0)
    assert policy(np.zeros((3, OBS_DIM), np.float32)).shape == (3, ACTION_DIM)
    graph = helper.make_graph(
        [helper.make_node("Identity", ["obs"], ["action"])],
        "bare",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [None, OBS_DIM])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, [None, OBS_DIM])],
    )
    bare = tmp_path / "bare.onnx"
    # the export's opset: onnx stamps its newest by default, which onnxruntime may not load yet (onnx 1.24: 29)
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)]), str(bare))
    with pytest.raises(deploy.DeployError, match="metadata"):
        deploy.OnnxPolicy(bare)
    with pytest.raises(deploy.DeployError, match="no policy file"):
        deploy.OnnxPolicy(tmp_path / "missing.onnx")
    with pytest.raises(ConfigError, match="tracker_rate_hz"):
        deploy.SensingConfig(tracker_rate_hz=0.0).validate()
    with pytest.raises(ConfigError, match="tracker_latency_s"):
        deploy.SensingConfig(tracker_latency_s=-0.01).validate()


# --- deploy-sim, timing, the FRI example --------------------------------------------------------------------------


def test_deploy_sim_evaluation_reports_both_runs(tmp_path):
    """From a training checkpoint (exported to ONNX on the fly), 2 worlds, short episodes."""
    from nonprehensile.config import EnvConfig, NetworkSpec
    from nonprehensile.policies.network import ActorCritic
    from nonprehensile.train import CHECKPOINT_FORMAT, CHECKPOINT_VERSION, save_atomic

    spec = NetworkSpec()
    torch.manual_seed(0)
    ckpt = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "layout_version": LAYOUT_VERSION,
        "obs_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "stage_labels": list(STAGE_LABELS),
        "network": spec.to_dict(),
        "model": ActorCritic(spec).state_dict(),
        "iteration": 0,
        "run": {"robot": "iiwa7"},
        "saved_at": "test",
    }
    path = tmp_path / "model_000000.pt"
    save_atomic(ckpt, path)
    cfg = EnvConfig(termination=replace(TerminationConfig(), time_out_steps=20))
    sensing = deploy.SensingConfig(encoder_noise_rad=1e-5)
    out = tmp_path / "deploy.json"
    printed = io.StringIO()
    r = deploy_sim.evaluate_deploy_sim(path, episodes=3, seed=0, sensing=sensing, num_envs=2, device="cpu", config=cfg,
                                       json_out=out, console=Console(file=printed, width=200))  # fmt: skip
    assert out.is_file()
    # the table printed is the deploy run's, and says so (the ideal run's is in the comparison beside it)
    text = " ".join(printed.getvalue().split())  # a title wraps at the table's width
    assert text.startswith("the deployment runner (tracker and encoders, state estimated): 3 episodes")
    for key in ("stages", "success", "ends", "throw_back", "episode_length_s", "ideal", "success_drop",
                "stage_drop", "estimation", "sensing", "runner_us_per_world_step"):  # fmt: skip
        assert key in r
    assert r["episodes"] == 3 and r["worlds"] == 2 and r["sensing"]["encoder_noise_rad"] == 1e-5
    for run in (r, r["ideal"]):
        assert set(run["stages"]) == set(STAGE_LABELS)
        assert all(0.0 <= s["rate"] <= 1.0 for s in run["stages"].values())
        assert run["stages"]["C"]["rate"] == 1.0
        assert 0.0 <= run["success"]["rate"] <= 1.0
        assert sum(e["count"] for e in run["ends"].values()) == 3
    assert -1.0 <= r["success_drop"] <= 1.0
    assert r["success_drop"] == pytest.approx(r["ideal"]["success"]["rate"] - r["success"]["rate"])
    assert 0.0 <= r["estimation"]["stage_agreement"] <= 1.0
    assert r["estimation"]["ball_pos_m"]["median"] < 0.05  # the tracker saw the balls in flight


def test_runner_cycle_timing_reports_percentiles(policy_path):
    t = deploy.time_runner_cycle(policy_path, cycles=300, core=None)
    assert 0.0 < t["median_us"] <= t["p99_us"] <= t["max_us"]
    assert t["cycles"] == 300


def test_fri_client_dry_run_exits_cleanly():
    result = subprocess.run([sys.executable, str(REPO / "examples" / "fri_client.py"), "--dry-run"],
                            capture_output=True, text=True, timeout=120, cwd=REPO)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    assert "dry run:" in result.stdout
