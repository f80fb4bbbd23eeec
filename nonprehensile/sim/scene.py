"""N worlds of robot + tray + ball in one Newton model, stepped by SolverMuJoCo.

One control step (4 ms) = 2 physics steps (2 ms); each physics step resolves ball–tray impacts
(``kernels/contact.py``), computes the joint torques of the impedance law (``kernels/control.py``) and
steps the solver. Worlds share the origin (no offsets) and never touch each other: MuJoCo Warp keeps
each world separate. After every control step the state is copied into fixed buffers with torch
views (``Scene.views``), so what PyTorch holds stays valid across Newton's state swap.
On CUDA, ``capture()`` records the control step as one CUDA graph.
"""

from __future__ import annotations

from dataclasses import dataclass

import newton
import numpy as np
import torch
import warp as wp

from nonprehensile.config import ContactConfig, ControlConfig, SimConfig
from nonprehensile.kernels import contact as contact_k
from nonprehensile.kernels import control as control_k
from nonprehensile.kernels import world as world_k
from nonprehensile.layout import NUM_JOINTS
from nonprehensile.sim.robots import RobotSpec, get_robot

MIN_IMPACT_SPEED = 0.15
"""Closing speeds (m/s) below which the ball–tray contact is left to MuJoCo (inelastic)."""


def warp_device(device: str | None) -> wp.context.Device:
    """The Warp device called ``device`` (default: Warp's default device, cuda:0 where present, else cpu);
    ValueError if unknown."""
    if device is None or device == "auto":
        return wp.get_device()
    try:
        return wp.get_device(device)
    except (RuntimeError, ValueError, KeyError):
        known = ", ".join(str(d) for d in wp.get_devices())
        raise ValueError(f"device {device!r} does not exist here; available: {known}") from None


@dataclass
class WorldViews:
    """Zero-copy torch views (N, …) of the per-world buffers, valid after every step: ``Scene.kin``
    (``kernels/world.py:WorldKinematics`` says what each is) and the arm's action, joint target and torque."""

    arm_q: torch.Tensor
    arm_qd: torch.Tensor
    tray_pos: torch.Tensor
    tray_quat: torch.Tensor
    tray_vel: torch.Tensor
    tray_omega: torch.Tensor
    ball_pos: torch.Tensor
    ball_vel: torch.Tensor
    action: torch.Tensor
    joint_target: torch.Tensor
    joint_torque: torch.Tensor


class Scene:
    def __init__(
        self,
        num_worlds: int,
        device: str | None = None,
        sim: SimConfig | None = None,
        control: ControlConfig | None = None,
        contact: ContactConfig | None = None,
        requires_grad: bool = False,
    ):
        self.sim_cfg = sim or SimConfig()
        self.control_cfg = control or ControlConfig()
        self.contact_cfg = contact or ContactConfig()
        if int(num_worlds) < 1:
            raise ValueError(f"the number of worlds must be at least 1, got {num_worlds}")
        self.num_worlds = n = int(num_worlds)
        self.robot: RobotSpec = get_robot(self.sim_cfg.robot)
        self.device = warp_device(device)

        with wp.ScopedDevice(self.device):
            self._build_model(requires_grad)
            self._build_solver()
            self._allocate(n)
        self.graph = None

    # --- construction -------------------------------------------------------------------------------

    def _build_model(self, requires_grad: bool) -> None:
        robot = newton.ModelBuilder()
        newton.solvers.SolverMuJoCo.register_custom_attributes(robot)
        robot.rigid_gap = self.sim_cfg.contact_gap
        robot.add_mjcf(self.robot.mjcf_path, collapse_fixed_joints=False, enable_self_collisions=True)
        labels = [label.rsplit("/", 1)[-1] for label in robot.body_label]
        self.tray_body = labels.index("tray")
        self.ball_body = labels.index("ball")
        self.bodies_per_world = robot.body_count
        # the sizes the MJCF gives (sphere radius; cylinder radius, half height) are the ones the kernels use
        shapes = [label.rsplit("/", 1)[-1] for label in robot.shape_label]
        self.ball_radius = float(robot.shape_scale[shapes.index("ball")][0])
        self.tray_radius = float(robot.shape_scale[shapes.index("tray")][0])
        self.tray_thickness = 2.0 * float(robot.shape_scale[shapes.index("tray")][1])
        robot.joint_q[:7] = list(self.robot.home)
        self._arm_params_np = _chain_from_builder(robot, labels, self.tray_body)

        builder = newton.ModelBuilder()
        builder.replicate(robot, self.num_worlds, spacing=(0.0, 0.0, 0.0))
        self.model = builder.finalize(requires_grad=requires_grad)
        m = self.model
        self.coords_per_world = m.joint_coord_count // self.num_worlds
        self.dofs_per_world = m.joint_dof_count // self.num_worlds
        # ball free joint after the 7 arm joints: position (3) + quaternion (4); linear + angular rate
        self.ball_coord, self.ball_dof = 7, 7
        assert self.coords_per_world == 14 and self.dofs_per_world == 13, "unexpected joint layout"

    def _build_solver(self) -> None:
        if self.sim_cfg.solver == "mujoco":
            self.solver = newton.solvers.SolverMuJoCo(
                self.model, njmax=self.sim_cfg.njmax, nconmax=self.sim_cfg.nconmax, integrator="implicitfast"
            )
            # MuJoCo Warp's indices of the ball and the tray (the same in every world)
            body_map = self.solver.mjc_body_to_newton.numpy()[0]
            geom_map = self.solver.mjc_geom_to_newton_shape.numpy()[0]
            labels = [s.rsplit("/", 1)[-1] for s in self.model.shape_label]
            self.mjc_ball_body = int(np.where(body_map == self.ball_body)[0][0])
            self.mjc_ball_geom = int(np.where(geom_map == labels.index("ball"))[0][0])
            self.mjc_tray_geom = int(np.where(geom_map == labels.index("tray"))[0][0])
        else:
            self.solver = newton.solvers.SolverFeatherstone(self.model)
            self.mjc_ball_body = self.mjc_ball_geom = self.mjc_tray_geom = -1
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state_0)
        newton.eval_fk(self.model, self.model.joint_q, self.model.joint_qd, self.state_1)

    def _allocate(self, n: int) -> None:
        f32 = wp.float32
        self.action = wp.zeros((n, NUM_JOINTS), dtype=f32)
        self.joint_target = wp.array(np.tile(np.asarray(self.robot.home, np.float32), (n, 1)), dtype=f32)
        self.joint_torque = wp.zeros((n, NUM_JOINTS), dtype=f32)
        self.kin = world_k.WorldKinematics.allocate(n)
        """Arm, tray and ball of every world after the last control step (``read_state``)."""
        # per-world physics parameters (the randomization writes them at reset)
        g = self.model.gravity.numpy()[0] if self.model.gravity.shape[0] else np.array([0.0, 0.0, -9.81])
        self.gravity = wp.array(np.tile(g.astype(np.float32), (n, 1)), dtype=wp.vec3)
        cc = self.contact_cfg
        self.restitution = wp.full(n, 0.5 * (cc.restitution[0] + cc.restitution[1]), dtype=f32)
        self.friction = wp.full(n, 0.5 * (cc.friction[0] + cc.friction[1]), dtype=f32)
        self.ball_mass = wp.full(n, float(self.model.body_mass.numpy()[self.ball_body]), dtype=f32)

        a = self._arm_params_np
        c = self.control_cfg
        q_lim, _, tau_lim = self.robot.limits()
        p = control_k.ArmParams()
        p.base = a["base"]
        p.joint_x = wp.array(a["joint_x"], dtype=wp.transform)
        p.joint_axis = wp.array(a["joint_axis"], dtype=wp.vec3)
        p.body_mass = wp.array(a["body_mass"], dtype=f32)
        p.body_com = wp.array(a["body_com"], dtype=wp.vec3)
        p.body_inertia = wp.array(a["body_inertia"], dtype=wp.mat33)
        p.armature = wp.array(a["armature"], dtype=f32)
        p.q_limit = wp.array(q_lim, dtype=f32)
        p.tau_limit = wp.array(tau_lim, dtype=f32)
        p.stiffness = wp.array(np.asarray(c.stiffness, np.float32), dtype=f32)
        p.damping = wp.array(np.asarray(c.damping, np.float32), dtype=f32)
        p.action_scale = c.action_scale
        p.target_fraction = c.target_limit_fraction
        p.control_dt = self.sim_cfg.control_dt
        self.arm_params = p

        lay = world_k.WorldLayout()
        lay.bodies_per_world = self.bodies_per_world
        lay.tray_body = self.tray_body
        lay.coords_per_world = self.coords_per_world
        lay.dofs_per_world = self.dofs_per_world
        lay.ball_coord = self.ball_coord
        lay.ball_dof = self.ball_dof
        self.layout = lay

        ip = contact_k.ImpactParams()
        ip.ball_radius = self.ball_radius
        ip.tray_radius = self.tray_radius
        ip.tray_thickness = self.tray_thickness
        ip.min_impact_speed = MIN_IMPACT_SPEED
        ip.penetration_tolerance = 0.005
        ip.dt = self.sim_cfg.physics_dt
        ip.mjc_ball_geom = self.mjc_ball_geom
        ip.mjc_tray_geom = self.mjc_tray_geom
        self.impact_params = ip
        self.read_state()

        t = wp.to_torch
        k = self.kin
        self.views = WorldViews(
            arm_q=t(k.arm_q),
            arm_qd=t(k.arm_qd),
            tray_pos=t(k.tray_pos),
            tray_quat=t(k.tray_quat),
            tray_vel=t(k.tray_vel),
            tray_omega=t(k.tray_omega),
            ball_pos=t(k.ball_pos),
            ball_vel=t(k.ball_vel),
            action=t(self.action),
            joint_target=t(self.joint_target),
            joint_torque=t(self.joint_torque),
        )

    # --- stepping -----------------------------------------------------------------------------------

    def physics_step(self, set_target: bool, with_control: bool = True) -> None:
        """One 2 ms step: impacts, joint torques, solver; swaps the states. ``with_control=False`` is the
        bare solver step (the benchmark's baseline; joint torques stay as they were)."""
        m, s = self.model, self.state_0
        if with_control and self.sim_cfg.solver == "mujoco":
            wp.launch(
                contact_k.apply_ball_tray_impacts,
                dim=self.num_worlds,
                inputs=[self.impact_params, self.layout, s.body_q, s.body_qd, m.body_com, self.restitution,
                        self.friction, self.ball_mass, self.gravity, s.joint_q, s.joint_qd],
                outputs=[s.body_f, self.solver.mjw_model.geom_friction],
            )  # fmt: skip
        if with_control:
            wp.launch(
                control_k.compute_joint_torques,
                dim=self.num_worlds,
                inputs=[self.arm_params, self.layout, s.joint_q, s.joint_qd, self.action, self.gravity,
                        int(set_target)],
                outputs=[self.joint_target, self.control.joint_f, self.joint_torque],
            )  # fmt: skip
        self.solver.step(self.state_0, self.state_1, self.control, None, self.sim_cfg.physics_dt)
        self.state_0, self.state_1 = self.state_1, self.state_0

    def read_state(self) -> None:
        contact_k.launch_read_world_state(self.layout, self.state_0, self.model.body_com, self.kin)

    def simulate(self, with_control: bool = True, hold_target: bool = False) -> None:
        """One control step (``decimation`` physics steps), then the state read-out. The joint target
        is set from ``action`` at the first physics step, unless ``hold_target`` (tests drive it)."""
        for k in range(self.sim_cfg.decimation):
            self.physics_step(set_target=(k == 0 and not hold_target), with_control=with_control)
        if with_control:
            self.read_state()

    def capture(self, with_control: bool = True) -> None:
        """Record one control step as a graph (CUDA, or Warp's CPU graph on the CPU); the capture itself does not
        run it. Run one step first so modules load."""
        with wp.ScopedDevice(self.device):
            self.simulate(with_control)
            with wp.ScopedCapture() as cap:
                self.simulate(with_control)
            self.graph = cap.graph
            self._graph_with_control = with_control

    def step(self) -> None:
        """One control step with the current ``action`` buffer (replays the graph where captured)."""
        with wp.ScopedDevice(self.device):
            if self.graph is not None:
                wp.capture_launch(self.graph)
            else:
                self.simulate()

    # --- state writes (eager, outside the graph) ------------------------------------------------------

    def set_joint_state(self, arm_q: np.ndarray, ball_pos: np.ndarray, ball_vel: np.ndarray) -> None:
        """Set arm joint positions (N, 7) at rest and the ball's position and velocity (N, 3) in every
        world; the joint targets follow the arm. Host path for tests and tools (the env resets in-graph)."""
        n = self.num_worlds
        q = self.state_0.joint_q.numpy().reshape(n, self.coords_per_world)
        qd = np.zeros((n, self.dofs_per_world), np.float32)
        q[:, :7] = arm_q
        q[:, 7:10] = ball_pos
        q[:, 10:14] = (0.0, 0.0, 0.0, 1.0)
        qd[:, 7:10] = ball_vel
        with wp.ScopedDevice(self.device):
            for s in (self.state_0, self.state_1):
                s.joint_q.assign(q.reshape(-1))
                s.joint_qd.assign(qd.reshape(-1))
                newton.eval_fk(self.model, s.joint_q, s.joint_qd, s)
            self.joint_target.assign(np.asarray(arm_q, np.float32))
            if self.sim_cfg.solver == "mujoco":
                self.solver.reset(self.state_0, flags=newton.StateFlags.NONE)
            self.read_state()


def _chain_from_builder(robot: newton.ModelBuilder, labels: list[str], tray_body: int) -> dict:
    """The 7-joint chain of the robot builder as arrays for ``ArmParams``; the tray folded into link 7."""
    jt = list(robot.joint_type)
    revolute = [j for j, t in enumerate(jt) if t == newton.JointType.REVOLUTE]
    assert len(revolute) == NUM_JOINTS, f"expected {NUM_JOINTS} revolute joints, found {len(revolute)}"

    def tf(x) -> np.ndarray:
        return np.asarray(x, dtype=np.float64).reshape(7)

    def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.asarray(wp.transform_multiply(wp.transform(*_split(a)), wp.transform(*_split(b))), np.float64)

    def inv(a: np.ndarray) -> np.ndarray:
        return np.asarray(wp.transform_inverse(wp.transform(*_split(a))), np.float64)

    base_joint = robot.joint_child.index(labels.index("link0"))
    base = mul(tf(robot.joint_X_p[base_joint]), inv(tf(robot.joint_X_c[base_joint])))
    joint_x, axes, masses, coms, inertias, armature = [], [], [], [], [], []
    for j in revolute:
        joint_x.append(mul(tf(robot.joint_X_p[j]), inv(tf(robot.joint_X_c[j]))))
        qd0 = robot.joint_qd_start[j]
        axes.append(np.asarray(robot.joint_axis[qd0], np.float64))
        b = robot.joint_child[j]
        masses.append(float(robot.body_mass[b]))
        coms.append(np.asarray(robot.body_com[b], np.float64))
        inertias.append(np.asarray(robot.body_inertia[b], np.float64).reshape(3, 3))
        armature.append(float(robot.joint_armature[qd0]))
        assert np.allclose(tf(robot.joint_X_c[j])[:3], 0.0), "child frame offsets are not supported"

    # fold the tray (welded to link 7) into link 7: combined mass, COM and inertia in link 7's frame
    tray_joint = robot.joint_child.index(tray_body)
    x_tray = mul(tf(robot.joint_X_p[tray_joint]), inv(tf(robot.joint_X_c[tray_joint])))
    rot = np.asarray(wp.quat_to_matrix(wp.quat(*x_tray[3:])), np.float64).reshape(3, 3)
    m_t = float(robot.body_mass[tray_body])
    c_t = x_tray[:3] + rot @ np.asarray(robot.body_com[tray_body], np.float64)
    i_t = rot @ np.asarray(robot.body_inertia[tray_body], np.float64).reshape(3, 3) @ rot.T
    m_l, c_l, i_l = masses[-1], coms[-1], inertias[-1]
    m = m_l + m_t
    c = (m_l * c_l + m_t * c_t) / m

    def shift(i_cm: np.ndarray, mass: float, d: np.ndarray) -> np.ndarray:
        return i_cm + mass * (d @ d * np.eye(3) - np.outer(d, d))

    masses[-1], coms[-1] = m, c
    inertias[-1] = shift(i_l, m_l, c_l - c) + shift(i_t, m_t, c_t - c)
    return {
        "base": wp.transform(*_split(base)),
        "joint_x": np.asarray(joint_x, np.float32),
        "joint_axis": np.asarray(axes, np.float32),
        "body_mass": np.asarray(masses, np.float32),
        "body_com": np.asarray(coms, np.float32),
        "body_inertia": np.asarray(inertias, np.float32),
        "armature": np.asarray(armature, np.float32),
    }


def _split(x: np.ndarray) -> tuple[wp.vec3, wp.quat]:
    x = np.asarray(x, dtype=np.float64).reshape(7)
    return wp.vec3(*x[:3]), wp.quat(*x[3:])
