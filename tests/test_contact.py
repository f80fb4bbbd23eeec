"""Ball–tray contact (kernels/contact.py + MuJoCo): restitution, no tunnelling, resting contact.

Every case is one world of the same scene, stepped together with the arm holding its home pose.
"""

import numpy as np
import pytest

from nonprehensile.scene import Scene

G = 9.81
COR_CASES = [(e, v) for e in (0.2, 0.3, 0.4) for v in (1.0, 2.5, 4.0, 6.0)]
FAST_PHASES = [0.0, 0.004, 0.009, 0.013]  # where in a 16 mm step the 8 m/s ball arrives
N_REST = 2


@pytest.fixture(scope="module")
def run():
    n_cor, n_fast = len(COR_CASES), len(FAST_PHASES)
    n = n_cor + n_fast + N_REST
    sc = Scene(n)
    r = sc.ball_radius
    home = np.tile(sc.robot.home, (n, 1))
    sc.set_joint_state(home, np.zeros((n, 3)), np.zeros((n, 3)))
    tray = sc.views.tray_pos.cpu().numpy().copy()
    pos, vel, e = tray.copy(), np.zeros((n, 3)), np.full(n, 0.3)
    for i, (ei, v) in enumerate(COR_CASES):
        pos[i, 2] += r + 0.03
        vel[i, 2], e[i] = -v, ei
    for k, ph in enumerate(FAST_PHASES):
        i = n_cor + k
        pos[i, 2] += r + 0.05 + ph
        vel[i, 2] = -8.0
    pos[n_cor + n_fast :, 2] += r  # resting on the surface
    sc.set_joint_state(home, pos, vel)
    sc.restitution.assign(e.astype(np.float32))
    sc.views.action.zero_()
    gaps, vns, xy = [], [], []
    for _ in range(150):  # 0.6 s
        sc.step()
        b, t = sc.views.ball_pos.cpu().numpy(), sc.views.tray_pos.cpu().numpy()
        vb, vt = sc.views.ball_vel.cpu().numpy(), sc.views.tray_vel.cpu().numpy()
        gaps.append(b[:, 2] - t[:, 2] - r)
        vns.append(vb[:, 2] - vt[:, 2])
        xy.append(b[:, :2] - t[:, :2])
    return np.array(gaps), np.array(vns), np.array(xy), n_cor, n_fast


def test_rebound_matches_the_restitution_asked_for(run):
    gaps, vns, _, n_cor, _ = run
    for i, (e, v) in enumerate(COR_CASES):
        k = int(np.argmax(vns[:, i] > 0))  # first sample moving up again
        assert k > 0, f"case {i} never bounced"
        pre, post = k - 1, k
        v_in = np.sqrt(vns[pre, i] ** 2 + 2 * G * max(gaps[pre, i], 0.0))
        v_out = np.sqrt(vns[post, i] ** 2 + 2 * G * max(gaps[post, i], 0.0))
        assert v_in == pytest.approx(np.sqrt(v**2 + 2 * G * 0.03), rel=0.02)
        assert v_out / v_in == pytest.approx(e, abs=0.05), f"e={e}, v={v}"


def test_fast_ball_neither_tunnels_nor_sinks(run):
    gaps, vns, _, n_cor, n_fast = run
    for k in range(n_fast):
        i = n_cor + k
        assert gaps[:, i].min() > -0.005, f"phase {FAST_PHASES[k]}: sank {-gaps[:, i].min() * 1000:.1f} mm"
        assert np.any(vns[:, i] > 1.0), "the 8 m/s ball must bounce back up"
        assert gaps[-1, i] > -0.005, "the ball ended below the tray surface"


def test_ball_at_rest_does_not_sink_or_drift(run):
    gaps, _, xy, n_cor, n_fast = run
    for i in range(n_cor + n_fast, n_cor + n_fast + N_REST):
        assert gaps[:, i].min() > -0.002
        assert np.abs(gaps[-1, i]) < 0.002
        assert np.linalg.norm(xy[-1, i] - xy[0, i]) < 1e-3
