"""Ball–tray contact (kernels/contact.py + MuJoCo): restitution, no tunnelling, resting contact.

Every case is one world of the same scene, stepped together with the arm holding its home pose.
"""

import numpy as np
import pytest

from nonprehensile.sim.scene import Scene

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


E_OBLIQUE, MU_OBLIQUE = 0.3, 0.5
# (angle from the normal in degrees, total speed m/s): up to 7 m/s with normal speeds from 1 m/s (81.5° at 7 m/s)
OBLIQUE_CASES = [(0, 1.0), (45, 2.0), (60, 4.0), (75, 4.0), (75, 7.0), (80, 7.0), (81.5, 7.0)]
SLOW_SPEEDS = [0.5, 0.75, 1.0]
RIM_OFFSETS = [0.155, 0.16, 0.17, 0.18]  # ball centre beyond the 0.15 m rim: it hits the edge
T_PRE = 0.006  # s of flight before the ball reaches the tray


@pytest.fixture(scope="module")
def impacts():
    """One world per case: an oblique or slow drop onto the tray centre, or an 8 m/s fall onto the rim. Returns the
    per-step ball velocity relative to the tray, ball and tray positions, and the scene."""
    cases = [("oblique", a, v, 0.0) for a, v in OBLIQUE_CASES]
    cases += [("slow", 0.0, v, 0.0) for v in SLOW_SPEEDS]
    cases += [("rim", 0.0, 8.0, off) for off in RIM_OFFSETS]
    n = len(cases)
    sc = Scene(n)
    r = sc.ball_radius
    home = np.tile(sc.robot.home, (n, 1))
    sc.set_joint_state(home, np.zeros((n, 3)), np.zeros((n, 3)))
    tray = sc.views.tray_pos.cpu().numpy().copy()
    pos, vel = tray.copy(), np.zeros((n, 3))
    for i, (_, angle, v, off) in enumerate(cases):
        a = np.radians(angle)
        vel[i] = [v * np.sin(a), 0.0, -v * np.cos(a)]
        z0 = r if off == 0.0 else np.sqrt(r**2 - (off - sc.tray_radius) ** 2)  # centre height at first touch
        pos[i] = tray[i] + [off - vel[i, 0] * T_PRE, 0.0, z0 - vel[i, 2] * T_PRE]
    sc.set_joint_state(home, pos, vel)
    sc.restitution.assign(np.full(n, E_OBLIQUE, np.float32))
    sc.friction.assign(np.full(n, MU_OBLIQUE, np.float32))
    sc.views.action.zero_()
    v_rel, ball, trays = [], [], []
    for _ in range(25):  # 0.1 s
        sc.step()
        ball.append(sc.views.ball_pos.cpu().numpy().copy())
        trays.append(sc.views.tray_pos.cpu().numpy().copy())
        v_rel.append(sc.views.ball_vel.cpu().numpy() - sc.views.tray_vel.cpu().numpy())
    return cases, np.array(v_rel), np.array(ball), np.array(trays), sc


def _face_rebound(v_rel: np.ndarray, ball: np.ndarray, trays: np.ndarray, r: float, v_in_n: float) -> float:
    """Normal speed leaving a level tray's face over the normal speed arriving, both at the face: the first sample
    moving up is brought back to the face's height by energy (free flight), the arrival speed adds the fall over
    T_PRE to the start speed."""
    vz = v_rel[:, 2]
    k = int(np.argmax(vz > 0))
    assert k > 0, "never bounced"
    gap = ball[k, 2] - trays[k, 2] - r
    v_out = np.sqrt(vz[k] ** 2 + 2 * G * max(gap, 0.0))
    v_arrive = np.sqrt(v_in_n**2 + 2 * G * v_in_n * T_PRE)
    return v_out / v_arrive


def test_oblique_and_glancing_impacts_keep_the_restitution(impacts):
    """75–85° from the normal, where MuJoCo's friction acting in the impact step used to add 0.05–0.4."""
    cases, v_rel, ball, trays, sc = impacts
    for i, (kind, angle, v, _) in enumerate(cases):
        if kind == "oblique":
            vn = v * np.cos(np.radians(angle))
            ratio = _face_rebound(v_rel[:, i], ball[:, i], trays[:, i], sc.ball_radius, vn)
            assert ratio == pytest.approx(E_OBLIQUE, abs=0.05), (angle, v, ratio)


def test_slow_impacts_keep_the_restitution(impacts):
    """0.5–1 m/s: gravity over the step no longer takes up to 0.1 off the coefficient."""
    cases, v_rel, ball, trays, sc = impacts
    for i, (kind, _, v, _) in enumerate(cases):
        if kind == "slow":
            ratio = _face_rebound(v_rel[:, i], ball[:, i], trays[:, i], sc.ball_radius, v)
            assert ratio == pytest.approx(E_OBLIQUE, abs=0.05), (v, ratio)


def test_rim_impacts_bounce_off_the_edge_without_sinking(impacts):
    """A ball falling at 8 m/s onto the disc's edge rebounds along the edge's normal with the restitution, and never
    sinks into the tray (MuJoCo alone let it overlap by 7–29 mm and stick)."""
    cases, v_rel, ball, trays, sc = impacts
    r, big_r, thick = sc.ball_radius, sc.tray_radius, sc.tray_thickness
    for i, (kind, _, v, off) in enumerate(cases):
        if kind != "rim":
            continue
        # the normal at first touch: from the rim point (R, 0, 0) to the ball centre; at 8 m/s gravity's share
        # over the sampling delay is below 1%
        normal = np.array([off - big_r, 0.0, np.sqrt(r**2 - (off - big_r) ** 2)]) / r
        vn = v_rel[:, i] @ normal
        k = int(np.argmax(vn > 0))
        assert k > 0, off
        assert vn[k] / (v * normal[2]) == pytest.approx(E_OBLIQUE, abs=0.05), off
        # distance from the ball centre to the solid disc (top face at 0, bottom at -thick), every sample
        rel = ball[:, i] - trays[:, i]
        radial = np.maximum(np.hypot(rel[:, 0], rel[:, 1]) - big_r, 0.0)
        axial = np.where(rel[:, 2] > 0.0, rel[:, 2], np.maximum(-thick - rel[:, 2], 0.0))
        dist = np.hypot(radial, axial)
        assert dist.min() > r - 0.002, (off, r - dist.min())


def test_scene_friction_is_what_mujoco_uses():
    """One setter: the scene's friction reaches MuJoCo's geom friction of ball and tray in the next physics step."""
    sc = Scene(3)
    sc.friction.assign(np.array([0.55, 0.7, 0.95], np.float32))
    sc.step()
    geom_friction = sc.solver.mjw_model.geom_friction.numpy()
    for w, mu in enumerate((0.55, 0.7, 0.95)):
        assert geom_friction[w, sc.mjc_ball_geom, 0] == pytest.approx(mu)
        assert geom_friction[w, sc.mjc_tray_geom, 0] == pytest.approx(mu)
