"""Per-world draws at reset (paper Table IV): contact and mass parameters, gravity,
initial joint positions, the throw, the move-to-target point and the throw-back velocity.

One thread per world; only worlds whose ``reset_mask`` is non-zero draw. Each draw is seeded by
(seed, world, how many times that world has been reset), so a world's k-th episode is the same whatever
the other worlds do, and a run with the same seed repeats. The counter lives on the device, so the
launch can sit inside a captured graph. Host twins of the deterministic parts are in
``nonprehensile/sim/throws.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import warp as wp

from .world import JOINTS, NUM_JOINTS

# No wp.Tape runs through these kernels (only control, rewards and observations are taped, in the tests),
# so their adjoints are not compiled.
wp.set_module_options({"enable_backward": False})

TARGET_TRIES = wp.constant(16)
"""Rejection draws for a target far enough from the catch point before the farthest-corner fallback."""


@wp.struct
class ResetParams:
    """Ranges of the reset draws (paper Table IV); built from the configs by ``throws.make_reset_params``."""

    restitution: wp.vec2
    """Ball–tray coefficient of restitution range."""
    friction: wp.vec2
    """Effective ball–tray Coulomb friction range (one coefficient, written to tray and ball)."""
    ball_mass_scale: wp.vec2
    """Range of the factor on the ball's nominal mass."""
    gravity: wp.vec3
    """Nominal gravity, m/s²."""
    gravity_noise: wp.vec3
    """Gravity perturbation half-width per axis, m/s²."""
    joint_q_noise: float
    """Initial joint position half-width around home, rad."""
    catch_lo: wp.vec3
    """Catch point box, m."""
    catch_hi: wp.vec3
    flight_time: wp.vec2
    """Flight time range from launch to the catch point, s."""
    launch_lo: wp.vec3
    """Nominal launch point box, m."""
    launch_hi: wp.vec3
    launch_pos_noise: wp.vec3
    """Launch position perturbation half-width per axis, m."""
    launch_vel_noise: wp.vec3
    """Launch velocity perturbation half-width per axis, m/s."""
    target_lo: wp.vec3
    """Move-to-target box, m."""
    target_hi: wp.vec3
    target_min_distance: float
    """Least distance between the target and the catch point, m."""
    release_point: wp.vec3
    """Throw-back release point (the robot's release reference), m."""
    release_speed: float
    """The most v_req's speed may be, m/s: κ times the speed of the robot's reference throw."""


@wp.func
def box_point(lo: wp.vec3, hi: wp.vec3, u: wp.vec3) -> wp.vec3:
    """The point of the box [lo, hi] at unit coordinates u in [0, 1]^3."""
    return lo + wp.cw_mul(hi - lo, u)


@wp.func
def farthest_corner(lo: wp.vec3, hi: wp.vec3, p: wp.vec3) -> wp.vec3:
    """The corner of the box [lo, hi] farthest from p: at least half the box diagonal away."""
    c = wp.vec3()
    for i in range(3):
        if wp.abs(lo[i] - p[i]) > wp.abs(hi[i] - p[i]):
            c[i] = lo[i]
        else:
            c[i] = hi[i]
    return c


@wp.func
def ballistic_velocity(catch_point: wp.vec3, launch_point: wp.vec3, flight_time: float, gravity: wp.vec3) -> wp.vec3:
    """Launch velocity, m/s, that carries a ball from launch_point to catch_point in flight_time seconds."""
    return (catch_point - launch_point - 0.5 * flight_time * flight_time * gravity) / flight_time


@wp.func
def min_speed_velocity(start: wp.vec3, goal: wp.vec3, gravity: wp.vec3) -> wp.vec3:
    """The slowest ballistic launch velocity from start that reaches goal, m/s.

    With d = goal - start, L = |d| and up = -gravity/|g|: v = sqrt(|g| / (2L)) (d + L up), speed
    sqrt(|g| (L + d·up)), flight time sqrt(2L/|g|) (derivation in throws.min_speed_velocity).
    """
    g = wp.length(gravity)
    d = goal - start
    dist = wp.length(d)
    if dist < 1.0e-9 or g < 1.0e-9:
        return wp.vec3(0.0)
    up = -gravity / g
    return wp.sqrt(g / (2.0 * dist)) * (d + dist * up)


@wp.func
def draw_target(params: ResetParams, rng: wp.uint32, away_from: wp.vec3) -> wp.vec3:
    """A move-to-target point uniform in the target box at least target_min_distance from ``away_from`` (rejection
    draws from the stream ``rng``; the box corner farthest from it if none qualifies)."""
    state = rng
    target = farthest_corner(params.target_lo, params.target_hi, away_from)
    for _k in range(TARGET_TRIES):
        u = wp.vec3(wp.randf(state), wp.randf(state), wp.randf(state))
        t = box_point(params.target_lo, params.target_hi, u)
        if wp.length(t - away_from) >= params.target_min_distance:
            target = t
            break
    return target


class PhysicsArrays(Protocol):
    """The per-world physics the simulation reads (``nonprehensile.sim.scene.Scene`` has them): (N,) float32
    ``restitution`` and ``friction``, (N,) vec3 ``gravity``."""

    restitution: wp.array
    friction: wp.array
    gravity: wp.array


@dataclass
class ResetDraws:
    """Outputs of ``sample_resets``, one row per world; allocate once, the kernel writes reset worlds only."""

    restitution: wp.array
    """(N,) float32, coefficient of restitution ball–tray."""
    friction: wp.array
    """(N,) float32, Coulomb friction for tray and ball shapes."""
    ball_mass_scale: wp.array
    """(N,) float32, factor on the ball's nominal mass and inertia."""
    gravity: wp.array
    """(N,) vec3, m/s²."""
    joint_q0: wp.array
    """(N, 7) float32, initial joint positions, rad."""
    catch_point: wp.array
    """(N,) vec3, m: the unperturbed flight's ball centre at flight_time."""
    flight_time: wp.array
    """(N,) float32, s."""
    launch_nominal: wp.array
    """(N,) vec3, m: launch point before the perturbation."""
    launch_point: wp.array
    """(N,) vec3, m: where the ball is thrown from (perturbed), its first position; also the throw-back goal."""
    ball_vel: wp.array
    """(N,) vec3, m/s: ball launch velocity (perturbed)."""
    target: wp.array
    """(N,) vec3, m: move-to-target point for the ball centre."""
    v_req: wp.array
    """(N,) vec3, m/s: throw-back velocity the ball should leave the tray with."""
    v_req_capped: wp.array
    """(N,) int32: 1 where v_req's speed was cut to κ times the reference throw's (always, with this arm: the slowest
    throw that reaches the launch point asks for 4.9–5.9 m/s)."""

    @classmethod
    def allocate(cls, num_worlds: int, device=None, physics: PhysicsArrays | None = None) -> ResetDraws:
        """``physics``: the per-world arrays the simulation reads (the scene's), which the draws of restitution,
        friction and gravity then are, so that each is held once; None: arrays of their own."""

        def scalars(dtype=wp.float32):
            return wp.zeros(num_worlds, dtype=dtype, device=device)

        def vectors():
            return wp.zeros(num_worlds, dtype=wp.vec3, device=device)

        return cls(
            restitution=physics.restitution if physics is not None else scalars(),
            friction=physics.friction if physics is not None else scalars(),
            ball_mass_scale=scalars(),
            gravity=physics.gravity if physics is not None else vectors(),
            joint_q0=wp.zeros((num_worlds, NUM_JOINTS), dtype=wp.float32, device=device),
            catch_point=vectors(),
            flight_time=scalars(),
            launch_nominal=vectors(),
            launch_point=vectors(),
            ball_vel=vectors(),
            target=vectors(),
            v_req=vectors(),
            v_req_capped=scalars(wp.int32),
        )


@wp.kernel
def sample_resets(
    # In:
    params: ResetParams,
    seed: int,
    home_q: wp.array(dtype=float),
    reset_mask: wp.array(dtype=wp.int32),
    # In/Out:
    reset_count: wp.array(dtype=wp.int32),
    # Out:
    restitution_out: wp.array(dtype=float),
    friction_out: wp.array(dtype=float),
    ball_mass_scale_out: wp.array(dtype=float),
    gravity_out: wp.array(dtype=wp.vec3),
    joint_q0_out: wp.array2d(dtype=float),
    catch_point_out: wp.array(dtype=wp.vec3),
    flight_time_out: wp.array(dtype=float),
    launch_nominal_out: wp.array(dtype=wp.vec3),
    ball_pos_out: wp.array(dtype=wp.vec3),
    ball_vel_out: wp.array(dtype=wp.vec3),
    target_out: wp.array(dtype=wp.vec3),
    v_req_out: wp.array(dtype=wp.vec3),
    v_req_capped_out: wp.array(dtype=wp.int32),
):
    worldid = wp.tid()
    if reset_mask[worldid] == 0:
        return
    count = reset_count[worldid]
    reset_count[worldid] = count + 1
    # A distinct stream per (world, reset): offsets are unique until num_worlds * count passes 2^31.
    rng = wp.rand_init(seed, worldid + reset_mask.shape[0] * count)

    restitution_out[worldid] = wp.randf(rng, params.restitution[0], params.restitution[1])
    friction_out[worldid] = wp.randf(rng, params.friction[0], params.friction[1])
    ball_mass_scale_out[worldid] = wp.randf(rng, params.ball_mass_scale[0], params.ball_mass_scale[1])

    gn = params.gravity_noise
    gravity = params.gravity + wp.vec3(
        wp.randf(rng, -gn[0], gn[0]), wp.randf(rng, -gn[1], gn[1]), wp.randf(rng, -gn[2], gn[2])
    )
    gravity_out[worldid] = gravity

    for j in range(JOINTS):
        joint_q0_out[worldid, j] = home_q[j] + wp.randf(rng, -params.joint_q_noise, params.joint_q_noise)

    # The throw: solve the ballistic equation through a catch point for this world's gravity, then perturb
    # launch position and velocity as the paper does (the perturbed flight no longer hits the catch point).
    catch_point = box_point(params.catch_lo, params.catch_hi, wp.vec3(wp.randf(rng), wp.randf(rng), wp.randf(rng)))
    flight_time = wp.randf(rng, params.flight_time[0], params.flight_time[1])
    launch = box_point(params.launch_lo, params.launch_hi, wp.vec3(wp.randf(rng), wp.randf(rng), wp.randf(rng)))
    v0 = ballistic_velocity(catch_point, launch, flight_time, gravity)
    pn = params.launch_pos_noise
    vn = params.launch_vel_noise
    ball_pos = launch + wp.vec3(
        wp.randf(rng, -pn[0], pn[0]), wp.randf(rng, -pn[1], pn[1]), wp.randf(rng, -pn[2], pn[2])
    )
    ball_vel = v0 + wp.vec3(wp.randf(rng, -vn[0], vn[0]), wp.randf(rng, -vn[1], vn[1]), wp.randf(rng, -vn[2], vn[2]))
    catch_point_out[worldid] = catch_point
    flight_time_out[worldid] = flight_time
    launch_nominal_out[worldid] = launch
    ball_pos_out[worldid] = ball_pos
    ball_vel_out[worldid] = ball_vel

    # Target: uniform in its box, rejecting points near the catch point (where the ball will hover).
    target_out[worldid] = draw_target(params, rng, catch_point)

    # Throw back towards the ball's own (perturbed) launch point, along the slowest ballistic throw that reaches it,
    # as fast as κ times the robot's reference throw (that throw is 3-4 times slower than one that would reach).
    v_req = min_speed_velocity(params.release_point, ball_pos, gravity)
    speed = wp.length(v_req)
    capped = 0
    if speed > params.release_speed:
        v_req = v_req * (params.release_speed / speed)
        capped = 1
    v_req_out[worldid] = v_req
    v_req_capped_out[worldid] = capped
