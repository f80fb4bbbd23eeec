"""Where each world's quantities sit in Newton's flat state arrays, named once for every kernel, and the
per-world read-out of that state (``WorldKinematics``) that the task kernels take."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import warp as wp

from nonprehensile.layout import NUM_JOINTS

if TYPE_CHECKING:
    import mujoco_warp

# No wp.Tape runs through these kernels (only control, rewards and observations are taped, in the tests),
# so their adjoints are not compiled.
wp.set_module_options({"enable_backward": False})

JOINTS = wp.constant(NUM_JOINTS)
"""The arm's joint count as a constant the kernels can loop over."""


@dataclass
class WorldKinematics:
    """Each world's arm, tray and ball after the last control step, world frame, SI: what ``read_world_state``
    (kernels/contact.py) copies out of Newton's state into fixed buffers, so that views of them stay valid
    whichever of Newton's two State objects is current. The task kernels (stages, terminations, rewards,
    observations) read these."""

    arm_q: wp.array
    """(N, 7) float32, joint positions, rad (Newton's ``joint_q`` is the flat array of all coordinates)."""
    arm_qd: wp.array
    """(N, 7) float32, joint velocities, rad/s."""
    tray_pos: wp.array
    """(N,) vec3, the tray frame's origin (the top face's centre), m."""
    tray_quat: wp.array
    """(N,) quat (x, y, z, w), the tray frame; its +z is the top face's normal."""
    tray_vel: wp.array
    """(N,) vec3, velocity of the tray frame's origin (not of the centre of mass), m/s."""
    tray_omega: wp.array
    """(N,) vec3, the tray's angular velocity, rad/s."""
    ball_pos: wp.array
    """(N,) vec3, the ball's centre, m."""
    ball_vel: wp.array
    """(N,) vec3, m/s."""

    @classmethod
    def allocate(cls, num_worlds: int, device=None) -> WorldKinematics:
        def joints():
            return wp.zeros((num_worlds, NUM_JOINTS), dtype=wp.float32, device=device)

        def vectors():
            return wp.zeros(num_worlds, dtype=wp.vec3, device=device)

        return cls(arm_q=joints(), arm_qd=joints(), tray_pos=vectors(),
                   tray_quat=wp.zeros(num_worlds, dtype=wp.quat, device=device), tray_vel=vectors(),
                   tray_omega=vectors(), ball_pos=vectors(), ball_vel=vectors())  # fmt: skip

    def task_inputs(self) -> list[wp.array]:
        """The tray and ball arguments of the task kernels, in their order."""
        return [self.tray_pos, self.tray_quat, self.tray_vel, self.ball_pos, self.ball_vel]


@wp.struct
class WorldLayout:
    """Per-world offsets into Newton's flat arrays (the same for every world)."""

    bodies_per_world: int
    tray_body: int
    """Index of the tray among a world's bodies."""
    coords_per_world: int
    """Entries of ``joint_q`` per world: 7 arm angles, then the ball's position (3) and quaternion (4)."""
    dofs_per_world: int
    """Entries of ``joint_qd`` per world: 7 arm rates, then the ball's linear and angular velocity."""
    ball_coord: int
    """Offset of the ball's position in a world's ``joint_q``."""
    ball_dof: int
    """Offset of the ball's linear velocity in a world's ``joint_qd``."""


@wp.func
def tray_frame(
    layout: WorldLayout,
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    body_com: wp.array(dtype=wp.vec3),
    w: int,
):
    """The tray of world ``w``: pose of its frame (top-face centre), its centre of mass in the world, the
    velocity of that centre of mass and the angular velocity."""
    tb = w * layout.bodies_per_world + layout.tray_body
    x = body_q[tb]
    com = wp.transform_point(x, body_com[layout.tray_body])
    return x, com, wp.spatial_top(body_qd[tb]), wp.spatial_bottom(body_qd[tb])


@wp.func
def ball_state(layout: WorldLayout, joint_q: wp.array(dtype=float), joint_qd: wp.array(dtype=float), w: int):
    """Position, linear and angular velocity of world ``w``'s ball (world frame)."""
    qo = w * layout.coords_per_world + layout.ball_coord
    do = w * layout.dofs_per_world + layout.ball_dof
    p = wp.vec3(joint_q[qo + 0], joint_q[qo + 1], joint_q[qo + 2])
    v = wp.vec3(joint_qd[do + 0], joint_qd[do + 1], joint_qd[do + 2])
    omega = wp.vec3(joint_qd[do + 3], joint_qd[do + 4], joint_qd[do + 5])
    return p, v, omega


@wp.func
def set_ball_state(
    layout: WorldLayout,
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
    w: int,
    p: wp.vec3,
    v: wp.vec3,
):
    """Put world ``w``'s ball at ``p`` with linear velocity ``v`` and no spin (its orientation is left as is)."""
    qo = w * layout.coords_per_world + layout.ball_coord
    do = w * layout.dofs_per_world + layout.ball_dof
    for i in range(3):
        joint_q[qo + i] = p[i]
        joint_qd[do + i] = v[i]
        joint_qd[do + 3 + i] = 0.0


@wp.kernel
def track_solver_pools(
    # In:
    nacon: wp.array(dtype=wp.int32),
    nefc: wp.array(dtype=wp.int32),
    # In/Out:
    peak: wp.array(dtype=wp.int32),
):
    """One thread per world, after the solver: the most contacts MuJoCo Warp held at once (all worlds share one
    pool; a full pool drops contacts) and the most constraint rows of any world, since the buffer was zeroed."""
    worldid = wp.tid()
    if worldid == 0:
        wp.atomic_max(peak, 0, nacon[0])
    wp.atomic_max(peak, 1, nefc[worldid])


def launch_track_solver_pools(mjw_data: mujoco_warp.Data, peak: wp.array) -> None:
    """``track_solver_pools`` after the solver's step (``mjw_data``: MuJoCo Warp's Data, its nacon and nefc)."""
    wp.launch(track_solver_pools, dim=mjw_data.nefc.shape[0], inputs=[mjw_data.nacon, mjw_data.nefc],
              outputs=[peak])  # fmt: skip
