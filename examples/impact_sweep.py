"""Rebound of the ball off the tray: oblique and glancing, slow, and rim impacts (docs/physics.md's table).

One world per case in one scene, the arm holding its home pose; the ball starts 6 ms of flight away from
the point it hits (the tray's centre, or the rim for ``rim``). Printed: the normal part of the relative
velocity leaving over that arriving (the coefficient of restitution the impact law should give).

    python examples/impact_sweep.py oblique|slow|rim [--restitution 0.3] [--friction 0.5]
"""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp

from nonprehensile.sim.scene import Scene

G = 9.81
T_PRE = 0.006
OBLIQUE = [(a, v) for a in (0, 45, 60, 75, 80, 85) for v in (1.0, 2.0, 4.0, 7.0)]
CASES = {
    "oblique": [(a, v, 0.0) for a, v in OBLIQUE if v * np.cos(np.radians(a)) >= 1.0],  # normal speed from 1 m/s
    "slow": [(0.0, v, 0.0) for v in (0.15, 0.25, 0.5, 0.75, 1.0)],
    "rim": [(0.0, v, off) for v in (4.0, 8.0) for off in (0.155, 0.16, 0.17, 0.18)],
}


def sweep(cases, e: float, mu: float, steps: int = 40) -> list[float]:
    n = len(cases)
    sc = Scene(n, device="cpu")
    r, big_r = sc.ball_radius, sc.tray_radius
    home = np.tile(sc.robot.home, (n, 1))
    sc.set_joint_state(home, np.zeros((n, 3)), np.zeros((n, 3)))
    tray = sc.views.tray_pos.cpu().numpy().copy()
    pos, vel, normals = tray.copy(), np.zeros((n, 3)), np.zeros((n, 3))
    for i, (angle, v, off) in enumerate(cases):
        a = np.radians(angle)
        vel[i] = [v * np.sin(a), 0.0, -v * np.cos(a)]
        z0 = r if off <= big_r else np.sqrt(r**2 - (off - big_r) ** 2)  # centre height at first touch
        normals[i] = [0.0, 0.0, 1.0] if off <= big_r else [(off - big_r) / r, 0.0, z0 / r]
        pos[i] = tray[i] + [off - vel[i, 0] * T_PRE, 0.0, z0 - vel[i, 2] * T_PRE]
    sc.set_joint_state(home, pos, vel)
    sc.restitution.assign(np.full(n, e, np.float32))
    sc.friction.assign(np.full(n, mu, np.float32))
    sc.views.action.zero_()
    v_rel, heights = [], []
    for _ in range(steps):
        sc.step()
        v_rel.append(sc.views.ball_vel.cpu().numpy() - sc.views.tray_vel.cpu().numpy())
        heights.append(sc.views.ball_pos.cpu().numpy()[:, 2] - sc.views.tray_pos.cpu().numpy()[:, 2])
    v_rel, heights = np.array(v_rel), np.array(heights)
    out = []
    for i, (_, _, off) in enumerate(cases):
        vn = v_rel[:, i] @ normals[i]
        v_in = -(vel[i] @ normals[i])
        k = int(np.argmax(vn > 0))
        if k == 0:
            out.append(float("nan"))
        elif off <= big_r:  # the face: take the first sample moving up back to the face by energy
            v_out = np.sqrt(vn[k] ** 2 + 2 * G * max(heights[k, i] - r, 0.0))
            out.append(v_out / np.sqrt(v_in**2 + 2 * G * v_in * T_PRE))
        else:
            out.append(vn[k] / v_in)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("set", choices=sorted(CASES))
    ap.add_argument("--restitution", type=float, default=0.3)
    ap.add_argument("--friction", type=float, default=0.5)
    args = ap.parse_args()
    wp.config.quiet = True
    cases = CASES[args.set]
    for (angle, v, off), cor in zip(cases, sweep(cases, args.restitution, args.friction), strict=True):
        where = f"rim, centre {off:.3f} m off the axis" if off else f"{angle:>2.0f}° from the normal"
        print(f"{v:4.2f} m/s, {where}: rebound {cor:.3f} (asked {args.restitution})")


if __name__ == "__main__":
    main()
