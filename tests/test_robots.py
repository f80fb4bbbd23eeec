"""The robot models in assets/ against the public numbers of shared/robots/ (as the scene loads them)."""

import math

import mujoco
import newton
import numpy as np
import pytest
import warp as wp

from nonprehensile.sim.robots import IIWA7, IIWA14, ROBOTS, get_robot

# datasheet tables (shared/robots/iiwa7.md, iiwa14.md)
DEG = math.pi / 180
TABLES = {
    "iiwa7": {
        "q": [170, 120, 170, 120, 170, 120, 175],
        "qd": [98, 98, 100, 130, 140, 180, 180],
        "tau": [176, 176, 110, 110, 110, 40, 40],
        "mass": 23.9,
        "flange": 1.266,
    },
    "iiwa14": {
        "q": [170, 120, 170, 120, 170, 120, 175],
        "qd": [85, 85, 100, 75, 130, 135, 135],
        "tau": [320, 320, 176, 176, 110, 40, 40],
        "mass": 30.61,
        "flange": 1.306,
    },
}
AXES = [(0, 0, 1), (0, 1, 0), (0, 0, 1), (0, -1, 0), (0, 0, 1), (0, 1, 0), (0, 0, 1)]


def _model(name: str, q: np.ndarray) -> tuple[newton.Model, newton.State, list[str]]:
    b = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(b)
    b.add_mjcf(get_robot(name).mjcf_path, collapse_fixed_joints=False)
    b.joint_q[:7] = list(q)
    labels = [s.rsplit("/", 1)[-1] for s in b.body_label]
    m = b.finalize(device="cpu")
    s = m.state()
    newton.eval_fk(m, m.joint_q, m.joint_qd, s)
    return m, s, labels


@pytest.mark.parametrize("name", ["iiwa7", "iiwa14"])
def test_flange_height_and_axes_at_zero(name):
    m, s, labels = _model(name, np.zeros(7))
    body_q = s.body_q.numpy()
    link7 = body_q[labels.index("link7")]
    tray = body_q[labels.index("tray")]
    flange_z = link7[2] + 0.045
    assert flange_z == pytest.approx(TABLES[name]["flange"], abs=1e-4)
    # the tray's frame is the centre of its top face, 0.02 m above the flange
    assert tray[2] == pytest.approx(TABLES[name]["flange"] + 0.02, abs=1e-4)
    axis = m.joint_axis.numpy()
    child = m.joint_child.numpy()
    qd_start = m.joint_qd_start.numpy()
    types = m.joint_type.numpy()
    revolute = [j for j in range(len(types)) if types[j] == int(newton.JointType.REVOLUTE)]
    assert len(revolute) == 7
    for k, j in enumerate(revolute):
        rot = wp.quat(*body_q[child[j]][3:])
        world_axis = np.array(wp.quat_rotate(rot, wp.vec3(*axis[qd_start[j]])))
        np.testing.assert_allclose(world_axis, AXES[k], atol=1e-5, err_msg=f"{name} joint {k + 1}")


@pytest.mark.parametrize("name", ["iiwa7", "iiwa14"])
def test_limits_and_mass_match_tables(name):
    spec = get_robot(name)
    table = TABLES[name]
    q_lim, qd_lim, tau_lim = spec.limits()
    np.testing.assert_allclose(q_lim, np.array(table["q"]) * DEG, rtol=1e-5)
    np.testing.assert_allclose(qd_lim, np.array(table["qd"]) * DEG, rtol=1e-5)
    np.testing.assert_allclose(tau_lim, table["tau"], rtol=1e-6)
    m, _, labels = _model(name, np.zeros(7))
    # what the simulator uses: limits and efforts parsed from the MJCF
    lo, hi = m.joint_limit_lower.numpy()[:7], m.joint_limit_upper.numpy()[:7]
    np.testing.assert_allclose(hi, q_lim, rtol=1e-5)
    np.testing.assert_allclose(lo, -q_lim, rtol=1e-5)
    np.testing.assert_allclose(m.joint_effort_limit.numpy()[:7], tau_lim, rtol=1e-6)
    mass = m.body_mass.numpy()
    links = sum(mass[labels.index(f"link{i}")] for i in range(8))
    assert links == pytest.approx(table["mass"], abs=0.02)
    assert mass[labels.index("tray")] == pytest.approx(0.4)
    assert mass[labels.index("ball")] == pytest.approx(0.1)


def test_home_pose_holds_the_tray_level_in_front():
    for name in ROBOTS:
        _, s, labels = _model(name, np.asarray(get_robot(name).home))
        tray = s.body_q.numpy()[labels.index("tray")]
        normal = np.array(wp.quat_rotate(wp.quat(*tray[3:]), wp.vec3(0.0, 0.0, 1.0)))
        assert normal[2] > 0.999
        assert 0.4 < tray[0] < 0.7 and abs(tray[1]) < 1e-4 and 0.8 < tray[2] < 1.1


def test_unknown_robot_names_the_known_ones():
    with pytest.raises(ValueError, match="iiwa7, iiwa14"):
        get_robot("ur5")


@pytest.mark.parametrize("robot", [IIWA7, IIWA14], ids=lambda r: r.name)
def test_a_ball_resting_on_the_tray_touches_nothing_else(robot):
    """A ball at rest anywhere on the tray's face (within 0.11 m of its centre) is clear of every other geom of the
    arm: the iiwa 14's published link-6 envelope stood 3 cm above the tray and lifted a ball resting on its centre."""
    model = mujoco.MjModel.from_xml_path(robot.mjcf_path)
    data = mujoco.MjData(model)
    data.qpos[:7] = robot.home
    mujoco.mj_kinematics(model, data)
    tray = model.body("tray").id
    centre, rot = data.xpos[tray].copy(), data.xmat[tray].reshape(3, 3).copy()
    ball = model.geom("ball").id
    others = [g for g in range(model.ngeom) if g != ball and model.geom(g).name != "tray"]
    closest = np.inf
    for angle in np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False):
        for r in (0.0, 0.05, 0.11):
            data.qpos[7:10] = centre + rot @ np.array([r * np.cos(angle), r * np.sin(angle), 0.0405])
            data.qpos[10:14] = (1.0, 0.0, 0.0, 0.0)
            mujoco.mj_kinematics(model, data)
            for g in others:
                closest = min(closest, mujoco.mj_geomDistance(model, data, ball, g, 0.2, np.zeros(6)))
    assert closest > 0.01, closest
