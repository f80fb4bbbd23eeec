"""Computed-torque joint impedance law (paper IV-F, Eq. 1–7), one thread per world.

    q_target = clamp(q + Δt·a·k_a, 0.98·q_lower, 0.98·q_upper)       once per control step
    qdd_des  = Ks·(q_target − q) + Kd·(0 − q̇)                        every physics step
    τ        = clip(M(q)·qdd_des + g(q), −τ_max, τ_max)

M(q) and g(q) come from a kernel specialised for one serial chain of 7 revolute joints (forward
kinematics, composite rigid bodies, O(7²) work in registers). Newton's generic
``eval_mass_matrix`` + ``eval_inverse_dynamics_passive`` cost +70% of a bare physics step (docs/performance.md);
this one costs a few percent (docs/performance.md). M includes the joint armature, as MuJoCo's does;
the tray, welded to link 7, is folded into link 7's mass properties on the host. Tests compare M and g
with MuJoCo's own ``qM`` and ``qfrc_bias``.
"""

import warp as wp

from nonprehensile.layout import NUM_JOINTS

from .world import WorldLayout

mat73 = wp.types.matrix(shape=(7, 3), dtype=wp.float32)
mat74 = wp.types.matrix(shape=(7, 4), dtype=wp.float32)
mat77 = wp.types.matrix(shape=(7, 7), dtype=wp.float32)
vec7 = wp.types.vector(length=7, dtype=wp.float32)


@wp.struct
class ArmParams:
    """The arm's kinematic chain and gains; the same for every world."""

    base: wp.transform
    """Pose of link 0 in the world."""
    joint_x: wp.array(dtype=wp.transform)
    """(7,) pose of joint i's frame in the frame of body i−1 (body −1 = link 0)."""
    joint_axis: wp.array(dtype=wp.vec3)
    """(7,) joint axis in the joint frame."""
    body_mass: wp.array(dtype=wp.float32)
    """(7,) mass of links 1–7 (link 7 with the tray), kg."""
    body_com: wp.array(dtype=wp.vec3)
    """(7,) centre of mass in the body frame, m."""
    body_inertia: wp.array(dtype=wp.mat33)
    """(7,) rotational inertia about the centre of mass, body frame, kg·m²."""
    armature: wp.array(dtype=wp.float32)
    """(7,) reflected rotor inertia added to M's diagonal, kg·m²."""
    q_limit: wp.array(dtype=wp.float32)
    """(7,) symmetric position limit, rad."""
    tau_limit: wp.array(dtype=wp.float32)
    """(7,) torque limit, N·m."""
    stiffness: wp.array(dtype=wp.float32)
    """(7,) Ks, 1/s²."""
    damping: wp.array(dtype=wp.float32)
    """(7,) Kd, 1/s."""
    action_scale: float
    """k_a."""
    target_fraction: float
    """Targets are clamped to this fraction of the limits (0.98)."""
    control_dt: float
    """Δt of one control step, s."""


@wp.func
def eval_mass_and_gravity(p: ArmParams, q: vec7, gravity: wp.vec3):
    """M(q) (with armature) and g(q), the joint torques that hold the arm against gravity."""
    origin = mat73()
    axis = mat73()
    com = mat73()
    rot = mat74()
    x = p.base
    for i in range(NUM_JOINTS):
        x = wp.transform_multiply(x, p.joint_x[i])
        origin[i] = wp.transform_get_translation(x)
        axis[i] = wp.quat_rotate(wp.transform_get_rotation(x), p.joint_axis[i])
        x = wp.transform_multiply(x, wp.transform(wp.vec3(0.0), wp.quat_from_axis_angle(p.joint_axis[i], q[i])))
        com[i] = wp.transform_point(x, p.body_com[i])
        r = wp.transform_get_rotation(x)
        rot[i] = wp.vec4(r[0], r[1], r[2], r[3])
    # From the tip: composite mass m_c, first moment h_c and inertia about the world origin j_c of bodies
    # j..6; column j of M and g[j] follow from the composite of body j.
    m_c = 0.0
    h_c = wp.vec3(0.0)
    j_c = wp.mat33(0.0)
    mass = mat77()
    g = vec7()
    eye = wp.identity(n=3, dtype=wp.float32)
    for jj in range(NUM_JOINTS):
        j = 6 - jj
        r4 = rot[j]
        rq = wp.quat(r4[0], r4[1], r4[2], r4[3])
        rm = wp.quat_to_matrix(rq)
        mj = p.body_mass[j]
        cj = com[j]
        m_c += mj
        h_c += mj * cj
        j_c += rm * p.body_inertia[j] * wp.transpose(rm) + mj * (wp.dot(cj, cj) * eye - wp.outer(cj, cj))
        c = h_c / m_c
        i_cm = j_c - m_c * (wp.dot(c, c) * eye - wp.outer(c, c))
        aj = axis[j]
        oj = origin[j]
        lin = m_c * wp.cross(aj, c - oj)  # linear momentum of the composite for a unit rate of joint j
        ang_c = i_cm * aj  # angular momentum about the composite COM
        for i in range(NUM_JOINTS):
            if i <= j:
                oi = origin[i]
                mij = wp.dot(axis[i], ang_c + wp.cross(c - oi, lin))
                mass[i, j] = mij
                mass[j, i] = mij
        # generalized gravity force: torque needed at joint j to hold the composite
        g[j] = -wp.dot(aj, wp.cross(c - oj, m_c * gravity))
    for i in range(NUM_JOINTS):
        mass[i, i] = mass[i, i] + p.armature[i]
    return mass, g


@wp.kernel
def compute_joint_torques(
    # In:
    p: ArmParams,
    layout: WorldLayout,
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    actions: wp.array2d(dtype=wp.float32),
    gravity: wp.array(dtype=wp.vec3),
    set_target: int,
    # Out:
    q_target_out: wp.array2d(dtype=wp.float32),
    joint_f_out: wp.array(dtype=wp.float32),
    tau_out: wp.array2d(dtype=wp.float32),
):
    """One physics step of the law for world ``tid``; ``set_target`` = 1 on the first physics step of a
    control step, where the target is taken from the action and the q of that moment."""
    worldid = wp.tid()
    q = vec7()
    qd = vec7()
    for i in range(NUM_JOINTS):
        q[i] = joint_q[worldid * layout.coords_per_world + i]
        qd[i] = joint_qd[worldid * layout.dofs_per_world + i]
    # the target lives in a register: reading back what this kernel wrote would break its adjoint
    qt = vec7()
    for i in range(NUM_JOINTS):
        if set_target != 0:
            lim = p.target_fraction * p.q_limit[i]
            a = wp.clamp(actions[worldid, i], -1.0, 1.0)
            qt[i] = wp.clamp(q[i] + p.control_dt * a * p.action_scale, -lim, lim)
            q_target_out[worldid, i] = qt[i]
        else:
            qt[i] = q_target_out[worldid, i]
    qdd = vec7()
    for i in range(NUM_JOINTS):
        qdd[i] = p.stiffness[i] * (qt[i] - q[i]) - p.damping[i] * qd[i]
    mass, g = eval_mass_and_gravity(p, q, gravity[worldid % gravity.shape[0]])
    tau = mass * qdd + g
    for i in range(NUM_JOINTS):
        t = wp.clamp(tau[i], -p.tau_limit[i], p.tau_limit[i])
        joint_f_out[worldid * layout.dofs_per_world + i] = t
        tau_out[worldid, i] = t


@wp.kernel(enable_backward=False)
def eval_arm_dynamics(
    # In:
    p: ArmParams,
    joint_q: wp.array2d(dtype=wp.float32),
    gravity: wp.array(dtype=wp.vec3),
    # Out:
    mass_out: wp.array(dtype=mat77),
    gravity_force_out: wp.array2d(dtype=wp.float32),
):
    """M(q) and g(q) for arbitrary joint positions (N, 7): for tests and tools."""
    worldid = wp.tid()
    q = vec7()
    for i in range(NUM_JOINTS):
        q[i] = joint_q[worldid, i]
    mass, g = eval_mass_and_gravity(p, q, gravity[worldid % gravity.shape[0]])
    mass_out[worldid] = mass
    for i in range(NUM_JOINTS):
        gravity_force_out[worldid, i] = g[i]


@wp.kernel(enable_backward=False)
def prepare_actions(
    # In:
    actions_in: wp.array2d(dtype=wp.float32),
    noise_std: float,
    seed: int,
    counter: wp.array(dtype=wp.int32),
    # In/Out:
    action: wp.array2d(dtype=wp.float32),
    episode_step: wp.array(dtype=wp.int32),
    # Out:
    prev_action_out: wp.array2d(dtype=wp.float32),
):
    """One thread per (world, joint), first in every control step: keep the last action as the previous one,
    add Gaussian action noise (std ``noise_std`` in action units; 0 disables; step t's draws come from a key
    hashed from (seed, counter), as the observation noise's), zero non-finite actions, clip to [-1, 1], and
    count the step in ``episode_step``."""
    worldid, j = wp.tid()
    prev_action_out[worldid, j] = action[worldid, j]
    a = actions_in[worldid, j]
    if noise_std > 0.0:
        rng = wp.rand_init(int(wp.rand_init(seed, counter[0])), worldid * 7 + j)
        a = a + noise_std * wp.randn(rng)
    # non-finite actions are zeroed, not propagated into the physics
    if not wp.isfinite(a):
        a = 0.0
    action[worldid, j] = wp.clamp(a, -1.0, 1.0)
    if j == 0:
        episode_step[worldid] = episode_step[worldid] + 1
