"""The computed-torque impedance law (kernels/control.py) against MuJoCo's own M and g, and in closed loop."""

import mujoco
import numpy as np
import pytest
import torch
import warp as wp

from nonprehensile.config import ControlConfig
from nonprehensile.kernels import control as ck
from nonprehensile.sim.scene import Scene


@pytest.fixture(scope="module")
def scene():
    return Scene(4)


def _mujoco_m_g(path: str, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    m = mujoco.MjModel.from_xml_path(path)
    d = mujoco.MjData(m)
    d.qpos[:7] = q
    mujoco.mj_forward(m, d)
    full = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, full)
    return full[:7, :7], d.qfrc_bias[:7].copy()


@pytest.mark.parametrize("robot", ["iiwa7", "iiwa14"])
def test_mass_matrix_and_gravity_match_mujoco(robot):
    from nonprehensile.config import SimConfig

    sc = Scene(2, sim=SimConfig(robot=robot))
    rng = np.random.default_rng(1)
    q = rng.uniform(-0.9, 0.9, (64, 7)).astype(np.float32) * sc.robot.limits()[0]
    mass = wp.zeros(64, dtype=ck.mat77)
    grav = wp.zeros((64, 7), dtype=wp.float32)
    wp.launch(ck.eval_arm_dynamics, dim=64, inputs=[sc.arm_params, wp.array(q, dtype=wp.float32), sc.gravity],
              outputs=[mass, grav])  # fmt: skip
    for w in range(0, 64, 4):
        m_ref, g_ref = _mujoco_m_g(sc.robot.mjcf_path, q[w])
        np.testing.assert_allclose(mass.numpy()[w], m_ref, atol=1e-4 * np.abs(m_ref).max())
        np.testing.assert_allclose(grav.numpy()[w], g_ref, atol=2e-4 * max(1.0, np.abs(g_ref).max()))


def test_torques_match_numpy_twin_on_random_states(scene):
    """τ = clip(M(q)·(Ks(q_t − q) − Kd q̇) + g(q)), q_t = clamp(q + Δt a k_a, ±0.98 limit)."""
    rng = np.random.default_rng(2)
    n, cfg = 64, ControlConfig()
    q_lim, _, tau_lim = scene.robot.limits()
    q = (rng.uniform(-1, 1, (n, 7)) * q_lim * 0.97).astype(np.float32)
    qd = rng.normal(0, 0.5, (n, 7)).astype(np.float32)
    a = rng.uniform(-1.3, 1.3, (n, 7)).astype(np.float32)  # outside [-1, 1] too: the law clips
    joint_q = np.zeros((n, 14), np.float32)
    joint_qd = np.zeros((n, 13), np.float32)
    joint_q[:, :7], joint_qd[:, :7] = q, qd
    target = wp.zeros((n, 7), dtype=wp.float32)
    joint_f = wp.zeros(n * 13, dtype=wp.float32)
    tau = wp.zeros((n, 7), dtype=wp.float32)
    gravity = wp.array(np.tile([0.0, 0.0, -9.81], (n, 1)).astype(np.float32), dtype=wp.vec3)
    wp.launch(ck.compute_joint_torques, dim=n,
              inputs=[scene.arm_params, scene.layout, wp.array(joint_q.ravel(), dtype=wp.float32),
                      wp.array(joint_qd.ravel(), dtype=wp.float32), wp.array(a, dtype=wp.float32), gravity, 1],
              outputs=[target, joint_f, tau])  # fmt: skip
    ks, kd = np.array(cfg.stiffness), np.array(cfg.damping)
    q_t = np.clip(q + 0.004 * np.clip(a, -1, 1) * cfg.action_scale, -0.98 * q_lim, 0.98 * q_lim)
    np.testing.assert_allclose(target.numpy(), q_t, atol=1e-6)
    for w in range(n):
        m_ref, g_ref = _mujoco_m_g(scene.robot.mjcf_path, q[w])
        expected = np.clip(m_ref @ (ks * (q_t[w] - q[w]) - kd * qd[w]) + g_ref, -tau_lim, tau_lim)
        np.testing.assert_allclose(tau.numpy()[w], expected, rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(joint_f.numpy()[w * 13 : w * 13 + 7], tau.numpy()[w])
        assert np.all(joint_f.numpy()[w * 13 + 7 : w * 13 + 13] == 0.0)  # nothing pushes the ball
    assert np.all(np.abs(tau.numpy()) <= tau_lim + 1e-4)
    assert np.any(np.isclose(np.abs(tau.numpy()), tau_lim)), "the random states should saturate some torques"


def test_zero_action_holds_the_pose_under_gravity(scene):
    scene.set_joint_state(np.tile(scene.robot.home, (4, 1)), np.tile([3.0, 0.0, 3.0], (4, 1)), np.zeros((4, 3)))
    scene.views.action.zero_()
    p0 = scene.views.tray_pos.clone()
    for _ in range(500):  # 2 s
        scene.step()
    drift = (scene.views.tray_pos - p0).norm(dim=1)
    assert float(drift.max()) < 1e-3


@pytest.mark.parametrize("joint", [1, 5])
def test_step_in_the_target_is_tracked_with_the_implied_damping(scene, joint):
    """A 0.05 rad step: second-order response with ω = √Ks and ζ = Kd / (2√Ks) (0.7 for both gain sets)."""
    cfg = ControlConfig()
    home = np.asarray(scene.robot.home, np.float32)
    scene.set_joint_state(np.tile(home, (4, 1)), np.tile([3.0, 0.0, 3.0], (4, 1)), np.zeros((4, 3)))
    step = 0.05
    target = np.tile(home, (4, 1))
    target[:, joint] += step
    scene.joint_target.assign(target)
    ts, qs = [], []
    for k in range(150):  # 0.6 s
        scene.simulate(hold_target=True)
        ts.append((k + 1) * 0.004)
        qs.append(float(scene.views.arm_q[0, joint]) - home[joint])
    t, y = np.array(ts), np.array(qs) / step
    w0 = np.sqrt(cfg.stiffness[joint])
    zeta = cfg.damping[joint] / (2 * w0)
    wd = w0 * np.sqrt(1 - zeta**2)
    ideal = 1 - np.exp(-zeta * w0 * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
    assert np.abs(y - ideal).max() < 0.06
    overshoot = y.max() - 1.0
    expected = np.exp(-zeta * np.pi / np.sqrt(1 - zeta**2))
    assert abs(overshoot - expected) < 0.02
    assert abs(y[-1] - ideal[-1]) < 0.01


def test_a_full_action_settles_at_the_laws_top_joint_speed(scene):
    """a = ±1 re-sets the target k_a·Δt ahead of q every control step: the joints settle at Ks·k_a·Δt / Kd
    (ControlConfig.top_joint_speed), which is what the throw-back budget is computed from."""
    cfg = ControlConfig()
    home = np.asarray(scene.robot.home, np.float32)
    scene.set_joint_state(np.tile(home, (4, 1)), np.tile([3.0, 0.0, 3.0], (4, 1)), np.zeros((4, 3)))
    actions = np.zeros((4, 7), np.float32)
    actions[0, [1, 5]] = 1.0
    actions[1, [0, 3, 6]] = (-1.0, 1.0, 1.0)
    actions[2, [2, 4]] = 1.0
    scene.views.action.copy_(torch.from_numpy(actions))
    for _ in range(100):  # 0.4 s: more than ten time constants (1/Kd)
        scene.step()
    qd = scene.views.arm_qd.cpu().numpy()[:3]
    top = cfg.top_joint_speed(0.004)
    moving = actions[:3] != 0.0
    np.testing.assert_allclose(qd[moving], (actions[:3] * top)[moving], rtol=0.03)
    assert np.all(top < np.asarray(scene.robot.qd_limit))  # below the velocity limits with the spec's gains
