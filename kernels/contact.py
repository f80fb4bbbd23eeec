"""Ball–tray impacts with restitution, and the per-step read-out of each world's state.

MuJoCo has no restitution, and at a 2 ms step a ball at 8 m/s moves 16 mm per step, further than the
tray is thick: a calibrated ``solref`` bounce depends on where in the step the ball arrives (measured
spread ±0.1 and more of the coefficient, 15–20 mm sink at 8 m/s; docs/physics.md). So impacts are
resolved here, as the rigid-body impact law, before each physics step:

- if the ball is over the tray face, closing faster than ``min_impact_speed`` and would reach the
  surface within this step, the impact happens inside the step at t* = gap / closing speed;
- normal impulse P_n = m (1 + e) v_n (Newton's law of restitution, e sampled per world); tangential
  Coulomb impulse |P_t| ≤ μ P_n, at most what stops the slip of a solid sphere (2/7 m v_slip), which
  also spins the ball;
- the ball's velocity becomes the post-impact one and its position is moved so that the solver's
  integration over the step lands it where the event-driven bounce would: p + (v − v')·t*;
- the reaction goes to the tray as a force over the step (Newton ``body_f`` → MuJoCo xfrc_applied),
  so the arm feels the catch.

MuJoCo's soft contact handles everything else: a ball resting, rolling or sliding on the tray, slow
touches (inelastic below ``min_impact_speed``), and the ball against the arm's links.
"""

import warp as wp

from .task_math import tray_normal
from .world import WorldLayout, ball_state, tray_frame


@wp.struct
class ImpactParams:
    ball_radius: float
    tray_radius: float
    min_impact_speed: float
    """Closing speeds below this (m/s) are left to MuJoCo's contact (inelastic)."""
    penetration_tolerance: float
    """A ball up to this deep (m) in the tray still counts as arriving on its face."""
    dt: float
    """Physics step, s."""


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
    # In and out:
    joint_q: wp.array(dtype=wp.float32),
    joint_qd: wp.array(dtype=wp.float32),
    # Out:
    body_f_out: wp.array(dtype=wp.spatial_vector),
):
    w = wp.tid()
    tb = w * layout.bodies_per_world + layout.tray_body
    body_f_out[tb] = wp.spatial_vector(wp.vec3(0.0), wp.vec3(0.0))

    x_tray, com, v_com, omega_tray = tray_frame(layout, body_q, body_qd, body_com, w)
    n = tray_normal(wp.transform_get_rotation(x_tray))
    p_s = wp.transform_get_translation(x_tray)
    p_b, v_b, w_b = ball_state(layout, joint_q, joint_qd, w)

    rel = p_b - p_s
    height = wp.dot(rel, n)
    gap = height - p.ball_radius
    radial = wp.length(rel - height * n)
    p_c = p_b - p.ball_radius * n
    v_c = v_com + wp.cross(omega_tray, p_c - com)
    v_rel = v_b - v_c
    vn = wp.dot(v_rel, n)
    if radial >= p.tray_radius or gap < -p.penetration_tolerance or vn > -p.min_impact_speed:
        return
    if gap + vn * p.dt > 0.0:
        return  # does not reach the tray within this step

    m = ball_mass[w]
    e = restitution[w]
    mu = friction[w]
    t_hit = wp.clamp(gap / (-vn), 0.0, p.dt)
    p_n = m * (1.0 + e) * (-vn)
    r_c = -p.ball_radius * n
    slip = v_rel - vn * n + wp.cross(w_b, r_c)
    slip_speed = wp.length(slip)
    impulse = p_n * n
    if slip_speed > 1.0e-6:
        p_t = wp.min(mu * p_n, 2.0 / 7.0 * m * slip_speed)
        impulse = impulse - p_t * (slip / slip_speed)
    inertia = 0.4 * m * p.ball_radius * p.ball_radius
    v_new = v_b + impulse / m
    w_new = w_b + wp.cross(r_c, impulse - p_n * n) / inertia
    p_new = p_b + (v_b - v_new) * t_hit

    qo = w * layout.coords_per_world + layout.ball_coord
    do = w * layout.dofs_per_world + layout.ball_dof
    for k in range(3):
        joint_q[qo + k] = p_new[k]
        joint_qd[do + k] = v_new[k]
        joint_qd[do + 3 + k] = w_new[k]
    force = -impulse / p.dt
    body_f_out[tb] = wp.spatial_vector(force, wp.cross(p_c - com, force))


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
    w = wp.tid()
    for i in range(7):
        arm_q_out[w, i] = joint_q[w * layout.coords_per_world + i]
        arm_qd_out[w, i] = joint_qd[w * layout.dofs_per_world + i]
    x, com, v_com, omega = tray_frame(layout, body_q, body_qd, body_com, w)
    p_s = wp.transform_get_translation(x)
    tray_pos_out[w] = p_s
    tray_quat_out[w] = wp.transform_get_rotation(x)
    # body_qd holds the velocity of the centre of mass; the tray frame (top face centre) is offset from it
    tray_vel_out[w] = v_com + wp.cross(omega, p_s - com)
    tray_omega_out[w] = omega
    p_b, v_b, w_b = ball_state(layout, joint_q, joint_qd, w)
    ball_pos_out[w] = p_b
    ball_vel_out[w] = v_b
