"""The scene's torch views stay correct across Newton's state swap."""

import numpy as np

from nonprehensile.sim.scene import Scene


def test_views_match_the_current_state_after_every_step():
    sc = Scene(3)
    views = sc.views
    ids = {name: id(getattr(views, name)) for name in ("arm_q", "ball_pos", "tray_pos")}
    rng = np.random.default_rng(0)
    for _ in range(3):
        views.action.copy_(views.action.new_tensor(rng.uniform(-1, 1, (3, 7))))
        sc.step()
        q = sc.state_0.joint_q.numpy().reshape(3, -1)
        qd = sc.state_0.joint_qd.numpy().reshape(3, -1)
        body_q = sc.state_0.body_q.numpy().reshape(3, sc.bodies_per_world, 7)
        np.testing.assert_allclose(views.arm_q.cpu().numpy(), q[:, :7])
        np.testing.assert_allclose(views.arm_qd.cpu().numpy(), qd[:, :7])
        np.testing.assert_allclose(views.ball_pos.cpu().numpy(), q[:, 7:10])
        np.testing.assert_allclose(views.ball_vel.cpu().numpy(), qd[:, 7:10])
        np.testing.assert_allclose(views.tray_pos.cpu().numpy(), body_q[:, sc.tray_body, :3])
        np.testing.assert_allclose(views.tray_quat.cpu().numpy(), body_q[:, sc.tray_body, 3:])
    # the same tensors throughout: PyTorch may hold on to them
    assert ids == {name: id(getattr(views, name)) for name in ids}
    # the tray frame's velocity from a finite difference of its position
    p0 = views.tray_pos.clone()
    sc.step()
    fd = (views.tray_pos - p0) / sc.sim_cfg.control_dt
    np.testing.assert_allclose(views.tray_vel.cpu().numpy(), fd.cpu().numpy(), atol=0.05)
