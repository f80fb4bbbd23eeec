"""Gradients: the impedance law and Newton's SolverFeatherstone are differentiable Warp code, so a
gradient can be taken through a short rollout (the default MuJoCo solver is not differentiable)."""

import newton
import numpy as np
import warp as wp

from nonprehensile.config import SimConfig
from nonprehensile.kernels import control as ck
from nonprehensile.sim.scene import Scene


@wp.kernel
def _tray_height(body_q: wp.array(dtype=wp.transform), tray: int, bodies: int, loss: wp.array(dtype=float)):
    w = wp.tid()
    wp.atomic_add(loss, 0, wp.transform_get_translation(body_q[w * bodies + tray])[2])


def _rollout(sc: Scene, action: wp.array, steps: int, tape: wp.Tape | None) -> wp.array:
    m, n = sc.model, sc.num_worlds
    states = [m.state(requires_grad=True) for _ in range(steps + 1)]
    controls = [m.control() for _ in range(steps)]
    targets = [wp.zeros((n, 7), dtype=wp.float32, requires_grad=True) for _ in range(steps)]
    torques = wp.zeros((n, 7), dtype=wp.float32, requires_grad=True)
    loss = wp.zeros(1, dtype=wp.float32, requires_grad=True)
    newton.eval_fk(m, m.joint_q, m.joint_qd, states[0])
    states[0].joint_q.assign(m.joint_q)
    with tape or wp.ScopedDevice(sc.device):
        for k in range(steps):
            s0 = states[k]
            wp.launch(ck.compute_joint_torques, dim=n,
                      inputs=[sc.arm_params, sc.layout, s0.joint_q, s0.joint_qd, action, sc.gravity, 1],
                      outputs=[targets[k], controls[k].joint_f, torques])  # fmt: skip
            sc.solver.step(s0, states[k + 1], controls[k], None, sc.sim_cfg.physics_dt)
        wp.launch(_tray_height, dim=n, inputs=[states[-1].body_q, sc.tray_body, sc.bodies_per_world], outputs=[loss])
    return loss


def test_gradient_through_a_short_featherstone_rollout_matches_finite_differences():
    sc = Scene(1, device="cpu", sim=SimConfig(solver="featherstone"), requires_grad=True)
    rng = np.random.default_rng(0)
    a0 = rng.uniform(-0.5, 0.5, (1, 7)).astype(np.float32)
    action = wp.array(a0, dtype=wp.float32, requires_grad=True)
    tape = wp.Tape()
    loss = _rollout(sc, action, steps=6, tape=tape)
    tape.backward(loss)
    grad = action.grad.numpy()[0]
    assert np.all(np.isfinite(grad)) and np.abs(grad).max() > 0.0
    eps = 1e-2
    for j in (1, 3, 5):  # the pitch joints move the tray up and down
        plus, minus = a0.copy(), a0.copy()
        plus[0, j] += eps
        minus[0, j] -= eps
        lp = _rollout(sc, wp.array(plus, dtype=wp.float32), 6, None).numpy()[0]
        lm = _rollout(sc, wp.array(minus, dtype=wp.float32), 6, None).numpy()[0]
        fd = (lp - lm) / (2 * eps)
        np.testing.assert_allclose(grad[j], fd, rtol=0.1, atol=1e-6)
