"""Compute a robot's throw-back release reference (``assets/<robot>_release.json``, ``nonprehensile.sim.throwback``).

The throw-back asks for the ball to be thrown towards the thrower as far as the arm can (docs/paper_map.md, IV-C).
Under the paper's impedance law the joints top out at Ks·k_a·Δt/Kd (1.03 rad/s, 0.51 for joints 6–7), and a ball on
a flat tray gets only 2/7 of the tray's horizontal acceleration while it rolls, so the pose of the largest tray speed
(the linear programme of ``throwback.max_speed_along``) is not by itself where a ball can be thrown from. This script
therefore searches the throw itself, in the simulator: a wind-up pose (tray level, ball at rest on its centre) and one
action held for a number of control steps, then zero (the law brakes). The cross-entropy method ranks candidates by
how far the released ball lands towards the thrower, with the direction test of the success criterion as a penalty;
the best is replayed on worlds with the contact and mass randomization, and the release reference is the pose and the
ball position at the release of the unperturbed replay, with the tray Jacobian there.

    python examples/release_reference.py --robot iiwa7 --generations 60 --seed 2

Takes about ten minutes per robot on one CPU core. Every throw it found winds up with the arm leaning back and the
wrist turned by about two radians from the home pose to keep the tray level, so the expert's carry there takes 2–4 s
(the wrist's law speed is 0.51 rad/s); the score pays ``CARRY_COST`` m of throw per second of that carry, and joint 1
stays within ``--reach`` of home. Within half a radian of the home wrist (a carry of about a second) no candidate of a
60-generation search threw the ball forwards at all.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
import warp as wp

from nonprehensile.config import ContactConfig, RandomizationConfig, SimConfig, TaskConfig, ThrowConfig
from nonprehensile.sim import throws
from nonprehensile.sim.robots import get_robot
from nonprehensile.sim.scene import Scene
from nonprehensile.sim.throwback import floor_landing, max_speed_along, min_speed_velocity, release_joint_speeds

MAX_PUSH = 150
CARRY_SPEED = np.array([0.8, 0.8, 0.8, 0.8, 0.8, 0.4, 0.4])
"""Joint speeds of the expert's carry from home to the wind-up pose, rad/s (``ExpertConfig.carry_joint_speed``)."""
CARRY_COST = 0.05
"""The search's price of a second of carry, in metres of throw."""
SETTLE = 20
HORIZON = 260


def tray_normal(quat: torch.Tensor) -> torch.Tensor:
    qx, qy, qz, qw = quat.unbind(1)
    return torch.stack([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), 1 - 2 * (qx * qx + qy * qy)], 1)


class Thrower:
    """Candidate throws on the worlds of one Scene: wind-up pose, action, push steps."""

    def __init__(self, robot: str, num_worlds: int, seed: int, reach=0.8):
        self.scene = Scene(num_worlds, device="cpu", sim=SimConfig(robot=robot))
        self.robot = self.scene.robot
        home = np.asarray(self.robot.home)
        self.lo, self.hi = home - np.asarray(reach), home + np.asarray(reach)
        self.n = num_worlds
        self.task = TaskConfig()
        self.q_limit = np.asarray(self.robot.q_limit)
        self.qd_limit = np.asarray(self.robot.qd_limit)
        throw = ThrowConfig()
        self.launch = 0.5 * (np.asarray(throw.launch_lo) + np.asarray(throw.launch_hi))
        self.gravity = np.asarray(RandomizationConfig().gravity)
        self.rng = np.random.default_rng(seed)

    def level(self, q: np.ndarray) -> tuple[np.ndarray, bool]:
        """q with the tray turned level where it is (IK from q), and whether that converged within reach of home."""
        p, _ = throws.tray_pose(self.robot, q)
        ik = throws.solve_tray_ik(self.robot, p, q_start=q, limit_fraction=0.92, iterations=100,
                                  position_tolerance=1e-3, tilt_tolerance=2e-3)  # fmt: skip
        inside = bool(np.all(ik.q >= self.lo) and np.all(ik.q <= self.hi))
        return ik.q, ik.converged and inside

    def run(self, windup: np.ndarray, action: np.ndarray, steps: np.ndarray, contact_noise: bool = False,
            offset: float = 0.0) -> list[dict | None]:  # fmt: skip
        """Throw from each world's wind-up pose; per world the release (ball state, arm pose, step) or None when the
        ball was not released, a joint came within 97% of a limit first, or the pose was not valid."""
        sc, v, n = self.scene, self.scene.views, self.n
        tray = np.array([throws.tray_pose(self.robot, q)[0] for q in windup])
        ball = tray + np.array([0.0, 0.0, self.task.ball_radius + 0.0005])
        if offset > 0.0:
            ball[:, :2] += self.rng.uniform(-offset, offset, (n, 2))
        if contact_noise:
            c = ContactConfig()
            sc.restitution.assign(self.rng.uniform(*c.restitution, n).astype(np.float32))
            sc.friction.assign(self.rng.uniform(*c.friction, n).astype(np.float32))
        sc.set_joint_state(windup.astype(np.float32), ball.astype(np.float32), np.zeros((n, 3), np.float32))
        for _ in range(SETTLE):
            v.action.zero_()
            sc.step()
        act = torch.tensor(action, dtype=torch.float32)
        push = torch.tensor(steps)
        released = torch.zeros(n, dtype=torch.bool)
        bad = torch.zeros(n, dtype=torch.bool)
        out: list[dict | None] = [None] * n
        for k in range(HORIZON):
            v.action.copy_(torch.where((k < push)[:, None], act, torch.zeros_like(act)))
            sc.step()
            d = v.ball_pos - v.tray_pos
            nrm = tray_normal(v.tray_quat)
            h = (d * nrm).sum(1)
            radial = (d - h[:, None] * nrm).norm(dim=1)
            off = (h - self.task.ball_radius > self.task.release_gap) | (radial > self.task.tray_radius) | (h < 0)
            q, qd = v.arm_q.numpy(), v.arm_qd.numpy()
            bad |= torch.tensor((np.abs(q) >= 0.97 * self.q_limit).any(1) | (np.abs(qd) >= 0.97 * self.qd_limit).any(1))
            new = off & ~released & ~bad
            for i in torch.nonzero(new)[:, 0].tolist():
                out[i] = {"ball_pos": v.ball_pos[i].double().numpy(), "ball_vel": v.ball_vel[i].double().numpy(),
                          "q": q[i].astype(np.float64), "step": k}  # fmt: skip
            released |= off
            if bool((released | bad).all()):
                break
        return out

    def judge(self, release: dict | None) -> dict | None:
        """Landing, distance towards the thrower and the angle to the slowest throw's direction of one release."""
        if release is None:
            return None
        p, vel = release["ball_pos"], release["ball_vel"]
        land = floor_landing(p, vel, self.gravity)
        ahead = self.launch[:2] - p[:2]
        ahead /= np.linalg.norm(ahead)
        u = min_speed_velocity(p, self.launch, self.gravity)
        u /= np.linalg.norm(u)
        speed = float(np.linalg.norm(vel))
        angle = float(np.degrees(np.arccos(np.clip(vel @ u / max(speed, 1e-9), -1.0, 1.0))))
        return {"distance": float((land[:2] - p[:2]) @ ahead), "angle": angle, "speed": speed, "landing": land}


def search(thrower: Thrower, generations: int, elite: int = 8, start: dict | None = None, max_action: float = 1.0):
    """The cross-entropy method over (wind-up pose, action, push steps): (wind-up, action, steps, score) of the best
    candidate seen, every action component within ±``max_action``. From the home pose and no action, or from ``start``
    (a release reference's throw, its action clipped to the bound) with half the spread."""
    n, rng, robot = thrower.n, thrower.rng, thrower.robot
    mu = np.concatenate([np.asarray(robot.home) / thrower.q_limit, np.zeros(7), [60.0]])
    sigma = np.concatenate([np.full(7, 0.4), np.full(7, 0.7), [30.0]])
    if start is not None:
        action = np.clip(start["push_action"], -max_action, max_action)
        mu = np.concatenate([np.asarray(start["windup_q"]) / thrower.q_limit, action, [start["push_steps"]]])
        sigma = 0.5 * sigma
    best = (-np.inf, None)
    t0 = time.time()
    for gen in range(generations):
        x = mu + sigma * rng.standard_normal((n, len(mu)))
        windup, valid, outside = [], [], []
        for row in x:
            q, ok = thrower.level(np.clip(row[:7] * thrower.q_limit, thrower.lo, thrower.hi))
            windup.append(q)
            valid.append(ok)
            outside.append(np.maximum(thrower.lo - q, 0.0).sum() + np.maximum(q - thrower.hi, 0.0).sum())
        windup = np.array(windup)
        action = np.clip(x[:, 7:14], -max_action, max_action)
        steps = np.clip(np.round(x[:, 14]), 3, MAX_PUSH).astype(np.int64)
        releases = thrower.run(windup, action, steps)
        scores = -1.0 - np.asarray(outside)  # an invalid candidate ranks by how far the levelled pose left the bounds
        for i, rel in enumerate(releases):
            j = thrower.judge(rel)
            if j is not None and valid[i]:
                carry = float(np.max(np.abs(windup[i] - np.asarray(robot.home)) / CARRY_SPEED))
                scores[i] = j["distance"] - 0.02 * max(j["angle"] - 15.0, 0.0) - CARRY_COST * carry
        top = np.argsort(-scores)[:elite]
        mu = 0.7 * x[top].mean(0) + 0.3 * mu
        sigma = 0.7 * x[top].std(0) + 0.3 * sigma + np.concatenate([np.full(14, 0.02), [1.0]])
        if scores[top[0]] > best[0]:
            i = top[0]
            best = (scores[i], (windup[i], action[i], int(steps[i])))
        print(f"generation {gen:3d} ({time.time() - t0:4.0f} s): best {scores[top[0]]:.3f}, elite mean "
              f"{scores[top].mean():.3f}, valid {int((scores > -1).sum())}/{n}", flush=True)  # fmt: skip
    windup, action, steps = best[1]
    return windup, action, steps, float(best[0])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robot", default="iiwa7")
    parser.add_argument("--generations", type=int, default=60)
    parser.add_argument("--worlds", type=int, default=64)
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument(
        "--reach",
        default="1.5,3,3,3,3,3,3",
        help="largest distance of each joint of the wind-up pose from home, rad (one, or seven)",
    )
    parser.add_argument("--out", default=None, help="default: nonprehensile/assets/<robot>_release.json")
    parser.add_argument("--start", default=None, help="a release reference JSON whose throw the search starts from")
    parser.add_argument(
        "--max-action",
        type=float,
        default=1.0,
        help="bound on every component of the push's action: a policy's Softsign head reaches ±1 only in the limit",
    )
    args = parser.parse_args()
    wp.config.quiet = True
    torch.set_num_threads(1)
    reach = np.broadcast_to(np.array([float(r) for r in args.reach.split(",")]), (7,))
    thrower = Thrower(args.robot, args.worlds, args.seed, reach)
    start = json.loads(Path(args.start).read_text()) if args.start else None
    windup, action, steps, score = search(thrower, args.generations, start=start, max_action=args.max_action)
    n = thrower.n
    # the release of the unperturbed throw: the reference
    rel = thrower.run(np.tile(windup, (n, 1)), np.tile(action, (n, 1)), np.full(n, steps))[0]
    if rel is None:
        raise SystemExit("the best throw did not release the ball when replayed; search longer")
    plain = thrower.judge(rel)
    # the same throw under the contact randomization and a ball up to 2 cm off the centre
    spread = [thrower.judge(r) for r in thrower.run(np.tile(windup, (n, 1)), np.tile(action, (n, 1)),
                                                    np.full(n, steps), contact_noise=True, offset=0.02)]  # fmt: skip
    got = [s for s in spread if s is not None]
    robot = get_robot(args.robot)
    jac = throws.tray_jacobian(robot, rel["q"])
    u = min_speed_velocity(rel["ball_pos"], thrower.launch, thrower.gravity)
    v_max, _ = max_speed_along(jac, u / np.linalg.norm(u), release_joint_speeds(robot))
    reference = {
        "robot": args.robot,
        "release_q": rel["q"].round(6).tolist(),
        "release_point": rel["ball_pos"].round(6).tolist(),
        "release_speed": round(plain["speed"], 4),
        "release_jacobian": jac.round(6).tolist(),
        "windup_q": np.asarray(windup).round(6).tolist(),
        "push_action": np.asarray(action).round(6).tolist(),
        "push_steps": int(steps),
        "measured": {
            "made_by": f"examples/release_reference.py --robot {args.robot} --generations {args.generations} "
            f"--worlds {args.worlds} --seed {args.seed} --reach {args.reach} --max-action {args.max_action}"
            + (f" --start {Path(args.start).name}" if args.start else ""),
            "search_score": round(score, 4),
            "distance_m": round(plain["distance"], 4),
            "speed_mps": round(plain["speed"], 4),
            "angle_deg": round(plain["angle"], 2),
            "release_step": int(rel["step"]),
            "v_max_mps": round(float(v_max), 4),
            "randomized_released": f"{len(got)}/{n}",
            "randomized_distance_min_median_m": [
                round(min(s["distance"] for s in got), 4),
                round(float(np.median([s["distance"] for s in got])), 4),
            ],
            "randomized_angle_max_deg": round(max(s["angle"] for s in got), 2),
            "randomized_speed_min_mps": round(min(s["speed"] for s in got), 4),
            "carry_from_home_s": round(
                float(np.max(np.abs(np.asarray(windup) - np.asarray(robot.home)) / CARRY_SPEED)), 2
            ),
        },
    }
    out = Path(args.out) if args.out else Path(__file__).resolve().parents[1] / "assets" / f"{args.robot}_release.json"
    out.write_text(json.dumps(reference, indent=2) + "\n")
    print(json.dumps(reference["measured"], indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
