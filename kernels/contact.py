"""Ball–tray impacts with restitution, and the per-step read-out of each world's state.

MuJoCo has no restitution, and at a 2 ms step a ball at 8 m/s moves 16 mm per step, further than the
tray is thick: a calibrated ``solref`` bounce depends on where in the step the ball arrives (measured
spread ±0.1 and more of the coefficient, 15–20 mm sink at 8 m/s; docs/physics.md). So impacts are
resolved here, as the rigid-body impact law, before each physics step:

- the contact is with the point of the disc nearest the ball's centre: its top face, or its rim for a ball
  that hits the edge; if the ball closes faster than ``min_impact_speed`` and, under its world's gravity,
  reaches the disc within this step, the impact happens inside the step at t*;
- normal impulse P_n = m (1 + e) v_n (Newton's law of restitution, e sampled per world); tangential
  Coulomb impulse |P_t| ≤ μ P_n, at most what stops the slip of a solid sphere (2/7 m v_slip), which
  also spins the ball;
- the ball's velocity and position are set so that the solver's integration over the step (gravity
  included) lands it where, and as fast as, the event-driven bounce would be at the end of the step;
- MuJoCo's friction between ball and tray is nearly off in that step (the geoms' friction is this world's
  value in every other step, written here from ``friction``, the one place it is set), so that
  MuJoCo's contact, which still keeps the ball out of the tray, cannot add to the bounce;
- the reaction goes to the tray as a force over the step (Newton ``body_f`` → MuJoCo xfrc_applied),
  so the arm feels the catch.

MuJoCo's soft contact handles everything else: a ball resting, rolling or sliding on the tray, slow
touches (inelastic below ``min_impact_speed``), and the ball against the arm's links.
"""

from typing import TYPE_CHECKING

import warp as wp

from nonprehensile.layout import NUM_JOINTS

from .task_math import tray_normal
from .world import WorldKinematics, WorldLayout, ball_state, tray_frame

if TYPE_CHECKING:
    import newton

# No wp.Tape runs through these kernels (only control, rewards and observations are taped, in the tests),
# so their adjoints are not compiled.
wp.set_module_options({"enable_backward": False})

CONTACT_ITERATIONS = wp.constant(4)
"""Fixed-point steps that find where (and when) the ball meets the disc within a physics step."""
IMPACT_STEP_FRICTION = wp.constant(0.05)
"""MuJoCo's friction of ball and tray in a step the impact law resolves: a tenth of the lowest drawn value, so that
MuJoCo's contact adds next to nothing to the bounce (at full friction a ball at 85° came back with 0.69 of its
normal speed for e = 0.3; now 0.31). Not less: at 1e-3 MuJoCo's pyramidal friction cone is nearly degenerate and
a ball resting or rolling on a moving tray turned non-finite in 22 of 128 worlds over 6 s (none at 0.01 or 0.05)."""


@wp.struct
class ImpactParams:
    ball_radius: float
    tray_radius: float
    tray_thickness: float
    """The disc spans from its top face (the tray frame) this far down along the normal, m."""
    min_impact_speed: float
    """Closing speeds below this (m/s) are left to MuJoCo's contact (inelastic)."""
    penetration_tolerance: float
    """A ball up to this deep (m) in the tray still counts as arriving on its surface."""
    dt: float
    """Physics step, s."""
    mjc_ball_geom: int
    """MuJoCo Warp's geom index of the ball (the same in every world)."""
    mjc_tray_geom: int
    """MuJoCo Warp's geom index of the tray."""


@wp.func
def closest_point_on_disc(p: wp.vec3, centre: wp.vec3, n: wp.vec3, radius: float, thickness: float) -> wp.vec3:
    """The point of the solid disc (top face centre ``centre``, normal ``n``) closest to ``p``: on the face, the
    rim or the side, whichever ``p`` is nearest to."""
    rel = p - centre
    h = wp.dot(rel, n)
    radial = rel - h * n
    r = wp.length(radial)
    on_disc = radial
    if r > radius:
        on_disc = radial * (radius / r)
    return centre + wp.clamp(h, -thickness, 0.0) * n + on_disc


@wp.func
def arrival_time(gap: float, vn: float, an: float) -> float:
    """First t ≥ 0 at which gap + vn·t + an·t²/2 = 0 (an: the acceleration along the contact normal), or −1 if
    the gap never closes; 0 for a ball already touching."""
    if gap <= 0.0:
        return 0.0
    disc = vn * vn - 2.0 * an * gap
    if disc < 0.0:
        return -1.0
    den = -vn + wp.sqrt(disc)
    if den <= 0.0:
        return -1.0
    return 2.0 * gap / den  # the stable form of the smaller root


@wp.kernel
def apply_ball_tray_impacts(
    # In:
    p: ImpactParams,
    layout: WorldLayout,
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    body_com: wp.array(dtype=wp.vec3),
    restitution: wp.array(dtype=wp.float32),
    friction: wp.array(dtype=wp.float32),
    ball_mass: wp.array(dtype=wp.float32),
    gravity: wp.array(dtype=wp.vec3),
    # In/Out:
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    # Out:
    body_f_out: wp.array(dtype=wp.spatial_vector),
    mjw_geom_friction_out: wp.array2d(dtype=wp.vec3),
):
    worldid = wp.tid()
    tb = worldid * layout.bodies_per_world + layout.tray_body
    body_f_out[tb] = wp.spatial_vector(wp.vec3(0.0), wp.vec3(0.0))
    mu = friction[worldid]
    # MuJoCo's friction of the pair is the max of the two geoms; both get this world's value, or nearly none in
    # a step that the impact law resolves (below): MuJoCo's own contact then only keeps the ball out of the
    # tray, while its friction, acting on the sliding ball, would push it along the normal too.
    mu_solver = mu

    x_tray, com, v_com, omega_tray = tray_frame(layout, body_q, body_qd, body_com, worldid)
    n = tray_normal(wp.transform_get_rotation(x_tray))
    p_s = wp.transform_get_translation(x_tray)
    p_b, v_b, w_b = ball_state(layout, joint_q, joint_qd, worldid)
    g = gravity[worldid]

    # Contact with the nearest point of the disc: its face, or its rim for a ball over the edge. The rim's normal
    # turns as the ball approaches it, so the contact is found where the ball will be at the impact: a few
    # fixed-point steps on t* (relative to the tray, which moves on with its current velocity).
    c = closest_point_on_disc(p_b, p_s, n, p.tray_radius, p.tray_thickness)
    v_c = v_com + wp.cross(omega_tray, c - com)
    t_hit = wp.float32(0.0)  # dynamic variables: reassigned in the loop
    m_n = n
    gap = wp.float32(0.0)
    vn = wp.float32(0.0)
    dist = wp.float32(0.0)
    for _k in range(CONTACT_ITERATIONS):
        p_rel = p_b + (v_b - v_c) * t_hit + (0.5 * t_hit * t_hit) * g  # the ball at t_hit, in the tray's frame
        c = closest_point_on_disc(p_rel, p_s, n, p.tray_radius, p.tray_thickness)
        d = p_rel - c
        dist = wp.length(d)
        if dist > 1.0e-6:
            m_n = d / dist  # over the face this is n; off it, it points from the rim to the ball
        gap = dist - p.ball_radius
        vn = wp.dot(v_b + g * t_hit - v_c, m_n)
        step = arrival_time(gap, vn, wp.dot(g, m_n))
        if step < 0.0:
            t_hit = -1.0
            break
        t_hit = t_hit + step
    hit = dist > 1.0e-6 and gap >= -p.penetration_tolerance and vn < -p.min_impact_speed
    hit = hit and t_hit >= 0.0 and t_hit <= p.dt

    if hit:
        mu_solver = IMPACT_STEP_FRICTION
        m = ball_mass[worldid]
        e = restitution[worldid]
        # the state at the moment of impact: gravity has acted for t_hit
        v_hit = v_b + g * t_hit
        v_rel = v_hit - v_c
        vn_hit = wp.min(vn, 0.0)
        p_n = m * (1.0 + e) * (-vn_hit)
        r_c = -p.ball_radius * m_n
        slip = v_rel - vn_hit * m_n + wp.cross(w_b, r_c)
        slip_speed = wp.length(slip)
        impulse = p_n * m_n
        if slip_speed > 1.0e-6:
            p_t = wp.min(mu * p_n, 2.0 / 7.0 * m * slip_speed)
            impulse = impulse - p_t * (slip / slip_speed)
        inertia = 0.4 * m * p.ball_radius * p.ball_radius
        v_post = v_hit + impulse / m
        w_new = w_b + wp.cross(r_c, impulse - p_n * m_n) / inertia
        # The solver's step (semi-implicit: v ← v + g dt, then p ← p + v dt) must land the ball where the
        # event-driven bounce is at the end of the step: moving with v_post + g (dt − t_hit), at
        # p + v t_hit + g t_hit²/2 + v_post (dt − t_hit) + g (dt − t_hit)²/2.
        rest = p.dt - t_hit
        v_new = v_post - g * t_hit
        p_touch = p_b + v_b * t_hit + (0.5 * t_hit * t_hit) * g
        p_end = p_touch + v_post * rest + (0.5 * rest * rest) * g
        p_new = p_end - (v_new + g * p.dt) * p.dt

        qo = worldid * layout.coords_per_world + layout.ball_coord
        do = worldid * layout.dofs_per_world + layout.ball_dof
        for k in range(3):
            joint_q[qo + k] = p_new[k]
            joint_qd[do + k] = v_new[k]
            joint_qd[do + 3 + k] = w_new[k]
        force = -impulse / p.dt
        body_f_out[tb] = wp.spatial_vector(force, wp.cross(c - com, force))

    fb = mjw_geom_friction_out[worldid, p.mjc_ball_geom]
    ft = mjw_geom_friction_out[worldid, p.mjc_tray_geom]
    mjw_geom_friction_out[worldid, p.mjc_ball_geom] = wp.vec3(mu_solver, fb[1], fb[2])
    mjw_geom_friction_out[worldid, p.mjc_tray_geom] = wp.vec3(mu_solver, ft[1], ft[2])


@wp.kernel
def read_world_state(
    # In:
    layout: WorldLayout,
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    body_com: wp.array(dtype=wp.vec3),
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    # Out:
    arm_q_out: wp.array2d(dtype=wp.float32),
    arm_qd_out: wp.array2d(dtype=wp.float32),
    tray_pos_out: wp.array(dtype=wp.vec3),
    tray_quat_out: wp.array(dtype=wp.quat),
    tray_vel_out: wp.array(dtype=wp.vec3),
    tray_omega_out: wp.array(dtype=wp.vec3),
    ball_pos_out: wp.array(dtype=wp.vec3),
    ball_vel_out: wp.array(dtype=wp.vec3),
):
    """Copies the current state into fixed per-world buffers, so that the views PyTorch holds stay
    valid whichever of Newton's two State objects is current."""
    worldid = wp.tid()
    for i in range(NUM_JOINTS):
        arm_q_out[worldid, i] = joint_q[worldid * layout.coords_per_world + i]
        arm_qd_out[worldid, i] = joint_qd[worldid * layout.dofs_per_world + i]
    x, com, v_com, omega = tray_frame(layout, body_q, body_qd, body_com, worldid)
    p_s = wp.transform_get_translation(x)
    tray_pos_out[worldid] = p_s
    tray_quat_out[worldid] = wp.transform_get_rotation(x)
    # body_qd holds the velocity of the centre of mass; the tray frame (top face centre) is offset from it
    tray_vel_out[worldid] = v_com + wp.cross(omega, p_s - com)
    tray_omega_out[worldid] = omega
    p_b, v_b, w_b = ball_state(layout, joint_q, joint_qd, worldid)
    ball_pos_out[worldid] = p_b
    ball_vel_out[worldid] = v_b


def launch_read_world_state(
    layout: WorldLayout, state: "newton.State", body_com: wp.array, kin: WorldKinematics
) -> None:
    """Copy Newton's ``state`` (body_q, body_qd, joint_q, joint_qd) into ``kin``, one thread per world."""
    wp.launch(
        read_world_state,
        dim=kin.ball_pos.shape[0],
        inputs=[layout, state.body_q, state.body_qd, body_com, state.joint_q, state.joint_qd],
        outputs=[kin.arm_q, kin.arm_qd, kin.tray_pos, kin.tray_quat, kin.tray_vel, kin.tray_omega, kin.ball_pos,
                 kin.ball_vel],
    )  # fmt: skip
