"""The chain's kinematics, one thread per row: the scripted expert's plans (inverse kinematics of the tray frame) and
its every-step forward kinematics.

The expert (``nonprehensile.policies.expert``) plans a catch pose when an episode begins and a levelled carry path
when TB begins: damped least squares iterated 60 times, and 32 waypoints × 30 iterations. In PyTorch each iteration is
about 150 small tensor operations, so a carry plan was 142,000 of them: on an H100 a distillation of 4096 worlds
stepped 190 × slower than PPO, launch-bound (docs/performance.md). Here each plan is one launch that iterates in
registers. The chain is ``nonprehensile.sim.kinematics.ArmKinematics``'s (read from the MJCF; every joint turns about
its local +z), whose torch ``forward``/``jacobian`` the tests compare with MuJoCo's and these kernels with.
"""

import warp as wp

from nonprehensile.layout import NUM_JOINTS

from .control import mat73, vec7

mat57 = wp.types.matrix(shape=(5, 7), dtype=wp.float32)
mat55 = wp.types.matrix(shape=(5, 5), dtype=wp.float32)
vec5 = wp.types.vector(length=5, dtype=wp.float32)


@wp.struct
class Chain:
    """The serial chain link1 … link7 → tray."""

    offset: wp.array(dtype=wp.vec3)
    """(8,) each body's origin in its parent's frame, m."""
    rotation: wp.array(dtype=wp.mat33)
    """(8,) each body's frame in its parent's frame, before its joint turns."""
    q_limit: wp.array(dtype=wp.float32)
    """(7,) symmetric position limit, rad."""


@wp.func
def _rot_z(c: float, s: float):
    return wp.mat33(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)


@wp.func
def forward(chain: Chain, q: vec7):
    """(joint origins (7, 3), joint axes (7, 3), tray position, tray rotation) at q, base frame."""
    rot = wp.identity(n=3, dtype=wp.float32)
    pos = wp.vec3(0.0)
    origin = mat73()
    axis = mat73()
    for i in range(NUM_JOINTS):
        pos = pos + rot * chain.offset[i]
        rot = rot * chain.rotation[i]
        origin[i] = pos
        axis[i] = wp.vec3(rot[0, 2], rot[1, 2], rot[2, 2])
        rot = rot * _rot_z(wp.cos(q[i]), wp.sin(q[i]))
    return origin, axis, pos + rot * chain.offset[7], rot * chain.rotation[7]


@wp.func
def tray_jacobian(chain: Chain, q: vec7, normal: wp.vec3, point: wp.vec3):
    """The 5 rows of the tray task at q: (Jacobian (5, 7), error (5,)). Rows 0–2: the tray frame's origin towards
    ``point``; rows 3–4: its tilt about its own x and y axes towards ``normal`` (its yaw is free)."""
    origin, axis, pos, rot = forward(chain, q)
    fx = wp.vec3(rot[0, 0], rot[1, 0], rot[2, 0])
    fy = wp.vec3(rot[0, 1], rot[1, 1], rot[2, 1])
    fz = wp.vec3(rot[0, 2], rot[1, 2], rot[2, 2])
    jac = mat57()
    for i in range(NUM_JOINTS):
        lin = wp.cross(axis[i], pos - origin[i])
        jac[0, i] = lin[0]
        jac[1, i] = lin[1]
        jac[2, i] = lin[2]
        jac[3, i] = wp.dot(fx, axis[i])
        jac[4, i] = wp.dot(fy, axis[i])
    tilt = wp.cross(fz, normal)
    d = point - pos
    err = vec5(d[0], d[1], d[2], wp.dot(fx, tilt), wp.dot(fy, tilt))
    return jac, err


@wp.func
def _solve_spd5(a: mat55, b: vec5):
    """x with a·x = b, a symmetric positive definite (Cholesky)."""
    lo = mat55()
    for i in range(5):
        for j in range(i + 1):
            acc = a[i, j]
            for k in range(j):
                acc -= lo[i, k] * lo[j, k]
            if i == j:
                lo[i, i] = wp.sqrt(wp.max(acc, 1.0e-20))
            else:
                lo[i, j] = acc / lo[j, j]
    y = vec5()
    for i in range(5):
        acc = b[i]
        for k in range(i):
            acc -= lo[i, k] * y[k]
        y[i] = acc / lo[i, i]
    x = vec5()
    for ii in range(5):
        i = 4 - ii
        acc = y[i]
        for k in range(i + 1, 5):
            acc -= lo[k, i] * x[k]
        x[i] = acc / lo[i, i]
    return x


@wp.func
def solve_pose(
    chain: Chain, point: wp.vec3, normal: wp.vec3, q_start: vec7, q_rest: vec7, iterations: int,
    limit_fraction: float, damping: float, max_step: float,
):  # fmt: skip
    """Damped least squares from ``q_start`` on the tray task's 5 rows, the null space pulled towards ``q_rest``:
    dq = r + Jᵀ(JJᵀ + λI)⁻¹(e − J r) with r = 0.1 (q_rest − q), the same step as Jᵀ(JJᵀ + λI)⁻¹e + (I − J⁺J) r;
    the step's norm at most ``max_step``; joints inside ``limit_fraction`` of their limits."""
    q = q_start
    for _ in range(iterations):
        jac, err = tray_jacobian(chain, q, normal, point)
        r = 0.1 * (q_rest - q)
        a = jac * wp.transpose(jac)
        for i in range(5):
            a[i, i] = a[i, i] + damping
        dq = r + wp.transpose(jac) * _solve_spd5(a, err - jac * r)
        scale = wp.min(max_step / wp.max(wp.length(dq), 1.0e-9), 1.0)
        q = q + scale * dq
        for i in range(NUM_JOINTS):
            lim = limit_fraction * chain.q_limit[i]
            q[i] = wp.clamp(q[i], -lim, lim)
    return q


@wp.kernel(enable_backward=False)
def solve_tray_poses(
    # In:
    chain: Chain,
    rows: wp.array(dtype=wp.bool),
    point: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
    q_start: wp.array(dtype=vec7),
    q_rest: wp.array(dtype=vec7),
    iterations: int,
    limit_fraction: float,
    damping: float,
    max_step: float,
    # Out:
    q_out: wp.array(dtype=vec7),
):
    """Row i where ``rows[i]``: the joint positions that put the tray at ``point[i]`` with its normal along
    ``normal[i]``; other rows keep what they hold."""
    i = wp.tid()
    if not rows[i]:
        return
    q_out[i] = solve_pose(chain, point[i], normal[i], q_start[i], q_rest[i], iterations, limit_fraction, damping,
                          max_step)  # fmt: skip


@wp.kernel(enable_backward=False)
def plan_level_paths(
    # In:
    chain: Chain,
    rows: wp.array(dtype=wp.bool),
    q_from: wp.array(dtype=vec7),
    q_to: vec7,
    iterations: int,
    limit_fraction: float,
    damping: float,
    max_step: float,
    # Out:
    path_out: wp.array2d(dtype=vec7),
):
    """Row i: the straight joint-space path from ``q_from[i]`` to ``q_to`` in ``path_out.shape[1] − 1`` steps, each
    waypoint levelled (tray normal +z) where the straight path puts the tray, solved from the waypoint before (no
    jumps) with the null space pulled to the straight path's joints; both ends as given. Rows where ``rows[i]`` is
    false keep what they hold."""
    i = wp.tid()
    if not rows[i]:
        return
    k = path_out.shape[1] - 1
    q0 = q_from[i]
    path_out[i, 0] = q0
    prev = q0
    up = wp.vec3(0.0, 0.0, 1.0)
    for j in range(1, k):
        straight = q0 + (float(j) / float(k)) * (q_to - q0)
        origin, axis, pos, rot = forward(chain, straight)  # where the straight path puts the tray
        prev = solve_pose(chain, pos, up, prev, straight, iterations, limit_fraction, damping, max_step)
        path_out[i, j] = prev
    path_out[i, k] = q_to


@wp.kernel(enable_backward=False)
def chain_frames(
    # In:
    chain: Chain,
    q: wp.array(dtype=vec7),
    # Out:
    origin_out: wp.array(dtype=mat73),
    axis_out: wp.array(dtype=mat73),
    tray_pos_out: wp.array(dtype=wp.vec3),
    tray_rot_out: wp.array(dtype=wp.mat33),
):
    """Row i: ``forward`` at ``q[i]``, the expert's every-step kinematics: in PyTorch the chain took 160 small tensor
    operations a call, two thirds of the expert's step (each a kernel launch on a GPU)."""
    i = wp.tid()
    origin, axis, pos, rot = forward(chain, q[i])
    origin_out[i] = origin
    axis_out[i] = axis
    tray_pos_out[i] = pos
    tray_rot_out[i] = rot


@wp.kernel(enable_backward=False)
def plan_catches(
    # In:
    chain: Chain,
    rows: wp.array(dtype=wp.bool),
    launch_point: wp.array(dtype=wp.vec3),
    ball_vel: wp.array(dtype=wp.vec3),
    gravity: wp.array(dtype=wp.vec3),
    aim: wp.vec3,
    radius: float,
    face: float,
    q_home: vec7,
    dt: float,
    flight_steps: int,
    iterations: int,
    limit_fraction: float,
    damping: float,
    max_step: float,
    # Out:
    q_goal_out: wp.array(dtype=vec7),
):
    """Row i where ``rows[i]`` (an episode that begins): the expert's catch pose. On the ball's known flight from
    its launch, the point nearest ``aim`` (the ball's centre on the home tray) while it descends, searched over
    ``flight_steps`` control steps; the tray's normal there turned ``face`` of the way from +z towards the incoming
    ball; the pose by ``solve_pose`` from home with the base turned towards it. Other rows keep what they hold: one
    launch a step for every world, no host test of whether one begins."""
    i = wp.tid()
    if not rows[i]:
        return
    p0 = launch_point[i]
    v0 = ball_vel[i]
    g = gravity[i]
    t = dt
    hit_ball = p0 + v0 * t + 0.5 * g * (t * t)
    hit_vel = v0 + g * t
    best = float(1.0e30)  # noqa: UP018 (Warp: a loop may change only a variable made by a constructor)
    if hit_vel[2] < 0.0:
        best = wp.length(hit_ball - aim)
    for k in range(2, flight_steps):
        t = float(k) * dt
        p = p0 + v0 * t + 0.5 * g * (t * t)
        v = v0 + g * t
        if v[2] < 0.0:
            d = wp.length(p - aim)
            if d < best:
                best = d
                hit_ball = p
                hit_vel = v
    incoming = -hit_vel / wp.length(hit_vel)
    angle = face * wp.acos(wp.clamp(incoming[2], -1.0, 1.0))
    across = wp.max(wp.sqrt(incoming[0] * incoming[0] + incoming[1] * incoming[1]), 1.0e-9)
    normal = wp.vec3(wp.sin(angle) * (incoming[0] / across), wp.sin(angle) * (incoming[1] / across), wp.cos(angle))
    hit = hit_ball - radius * normal
    start = q_home
    start[0] = wp.atan2(hit[1], hit[0])
    q_goal_out[i] = solve_pose(chain, hit, normal, start, start, iterations, limit_fraction, damping, max_step)


@wp.kernel(enable_backward=False)
def track_tray(
    # In:
    chain: Chain,
    q: wp.array(dtype=vec7),
    tray_ref: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
    v_ref: wp.array(dtype=wp.vec3),
    position_gain: float,
    tilt_gain: float,
    damping: float,
    top: vec7,
    posture: int,
    posture_to: vec7,
    posture_gain: float,
    # Out:
    action_out: wp.array(dtype=vec7),
):
    """Row i: the scripted expert's tracking law. The tray frame's twist towards ``tray_ref[i]`` with the
    feed-forward ``v_ref[i]`` (gain ``position_gain``) and its normal towards ``normal[i]`` (``tilt_gain``), through
    the damped pseudo-inverse of the 5-row tray Jacobian, Jᵀ(JJᵀ + λI)⁻¹, as joint velocities over the law's top
    speeds. With ``posture``, plus the null-space pull (I − J⁺J)·``posture_gain``·(``posture_to`` − q), every joint
    scaled down together where one would exceed 1; without, each clamped to [−1, 1]. In PyTorch this was 36
    operations a call, three calls a step."""
    i = wp.tid()
    qi = q[i]
    jac, err = tray_jacobian(chain, qi, normal[i], tray_ref[i])
    v = v_ref[i]
    twist = vec5(position_gain * err[0] + v[0], position_gain * err[1] + v[1], position_gain * err[2] + v[2],
                 tilt_gain * err[3], tilt_gain * err[4])  # fmt: skip
    a = jac * wp.transpose(jac)
    for k in range(5):
        a[k, k] = a[k, k] + damping
    qd = wp.transpose(jac) * _solve_spd5(a, twist)
    out = vec7()
    if posture == 0:
        for j in range(NUM_JOINTS):
            out[j] = wp.clamp(qd[j] / top[j], -1.0, 1.0)
        action_out[i] = out
        return
    pull = posture_gain * (posture_to - qi)
    qd = qd + pull - wp.transpose(jac) * _solve_spd5(a, jac * pull)
    biggest = float(1.0)  # noqa: UP018 (Warp: a loop may change only a variable made by a constructor)
    for j in range(NUM_JOINTS):
        out[j] = qd[j] / top[j]
        biggest = wp.max(biggest, wp.abs(out[j]))
    action_out[i] = out / biggest
