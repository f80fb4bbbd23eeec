"""A scripted catcher: how many of the training throws a simple planner catches, as a bar for the policy.

    python examples/scripted_catch.py --worlds 64 --device cpu

Per world, at reset: the ball's free flight (launch point, velocity, gravity of that world's draw) is
sampled every control step; the intercept is the flight point closest to the home tray position while
the ball descends, and the tray is sent, level, to ``--below`` m under that ball centre by inverse
kinematics (``throws.solve_tray_ik``). With ``--retreat D`` it waits instead D m up the ball's flight line
from the intercept (towards where the ball comes from) and leaves for the intercept ``--lead`` s before
the ball gets there, so that it moves with the ball at impact (a "soft" catch: a lower impact speed
relative to the tray).

With ``--track``, once the ball has touched the tray the planner switches to closed-loop tracking: the
tray is driven (through the 5-row tray Jacobian: position and tilt) to sit under the ball's predicted
landing point, moving with the ball's horizontal velocity, and tilted against the ball's velocity
relative to the tray so that rolling slows down.

Before that, the action drives each joint towards its goal at the law's top speed: the impedance law sets the target
to q + k_a·Δt·a, so a = (q* − q) / (k_a·Δt), clipped to [−1, 1].
Reported, for each world's first episode (``evaluate.EpisodeTracker``): the share of throws that reached S
(ball on the tray) and H (ball stable on it), and how the episodes ended ("running": not yet).
It shows what the arm, the control law and the impact law allow, not what PPO will find.
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np
import torch
import warp as wp

from nonprehensile import throws
from nonprehensile.env import EnvConfig, make_env
from nonprehensile.evaluate import EpisodeTracker
from nonprehensile.kernels.terminations import Termination
from nonprehensile.layout import STAGE_LABELS, Stage


def plan(env, below: float, retreat: float, lead: float, face: float = 0.0) -> tuple[np.ndarray, ...]:
    """(q_goal (N, 7), q_early (N, 7), switch step (N,)): the pose to be in at the intercept, the pose to
    wait in before it, and the control step at which to go from the second to the first."""
    d, sc, dt = env.draws, env.scene, env.control_dt
    p0, v0, g = d.ball_pos.numpy(), d.ball_vel.numpy(), d.gravity.numpy()
    home = throws.tray_pose(sc.robot, sc.robot.home)[0]
    t = np.arange(1, 400) * dt
    n = env.num_envs
    q_goal, q_early, switch = np.zeros((n, 7)), np.zeros((n, 7)), np.zeros(n, dtype=np.int64)
    for w in range(n):
        path = p0[w] + v0[w] * t[:, None] + 0.5 * g[w] * t[:, None] ** 2
        vel = v0[w] + g[w] * t[:, None]
        descending = vel[:, 2] < 0.0
        dist = np.linalg.norm(path - (home + [0.0, 0.0, env.cfg.task.ball_radius]), axis=1)
        k = int(np.argmin(np.where(descending, dist, np.inf)))
        if face > 0.0:  # tilt the normal from +z towards the incoming ball by this share of the angle between them
            incoming = -vel[k] / np.linalg.norm(vel[k])
            angle = face * np.arccos(np.clip(incoming[2], -1.0, 1.0))
            horizontal = incoming[:2] / max(np.linalg.norm(incoming[:2]), 1e-9)
            normal = np.array([*(np.sin(angle) * horizontal), np.cos(angle)])
        else:
            normal = np.array([0.0, 0.0, 1.0])
        hit = path[k] - (env.cfg.task.ball_radius + below) * normal
        q_goal[w] = throws.solve_tray_ik(sc.robot, hit, normal=normal).q
        if retreat > 0.0:
            early = hit - retreat * vel[k] / np.linalg.norm(vel[k])
            q_early[w] = throws.solve_tray_ik(sc.robot, early, q_start=q_goal[w], normal=normal).q
            switch[w] = max(k - int(round(lead / dt)), 0)
        else:
            q_early[w] = q_goal[w]
    return q_goal, q_early, switch


class Tracker:
    """Closed-loop tray control after the first contact: joint velocities from the tray's desired linear
    velocity and tilt rate by damped least squares, as actions of the law (q̇ ≈ a · top joint speed)."""

    def __init__(self, env, gain: float = 8.0, tilt_gain: float = 0.25, max_tilt: float = 0.35):
        self.model = mujoco.MjModel.from_xml_path(env.scene.robot.mjcf_path)
        self.data = mujoco.MjData(self.model)
        self.body = self.model.body(throws.TRAY_BODY).id
        self.top = env.cfg.control.top_joint_speed(env.control_dt)
        self.g = env.draws.gravity.numpy()
        self.radius = env.cfg.task.ball_radius
        self.gain, self.tilt_gain, self.max_tilt = gain, tilt_gain, max_tilt
        self.jacp, self.jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))

    def action(self, w: int, q, tray_pos, tray_vel, ball_pos, ball_vel, hold_z: float) -> np.ndarray:
        d = self.data
        d.qpos[:7] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_jacBody(self.model, d, self.jacp, self.jacr, self.body)
        rot = d.xmat[self.body].reshape(3, 3)
        # where the ball comes down to the tray's height (now, if it is lower already)
        g = self.g[w][2]
        dz = ball_pos[2] - (tray_pos[2] + self.radius)
        disc = ball_vel[2] ** 2 + 2.0 * (-g) * max(dz, 0.0)
        t_land = (ball_vel[2] + np.sqrt(disc)) / (-g) if dz > 0.0 else 0.0
        land = ball_pos[:2] + ball_vel[:2] * t_land
        v_des = np.zeros(3)
        v_des[:2] = ball_vel[:2] + self.gain * (land - tray_pos[:2])
        v_des[2] = self.gain * (hold_z - tray_pos[2])
        # tilt the face against the ball's motion relative to the tray: rolling climbs and slows
        rel = ball_vel[:2] - tray_vel[:2]
        tilt = min(self.tilt_gain * np.linalg.norm(rel), self.max_tilt)
        normal = np.array([0.0, 0.0, 1.0])
        if np.linalg.norm(rel) > 1e-6:
            normal[:2] = -np.sin(tilt) * rel / np.linalg.norm(rel)
            normal[2] = np.cos(tilt)
        omega = self.gain * np.cross(rot[:, 2], normal)
        jac = np.vstack([self.jacp[:, :7], rot[:, :2].T @ self.jacr[:, :7]])
        twist = np.concatenate([v_des, rot[:, :2].T @ omega])
        qd = jac.T @ np.linalg.solve(jac @ jac.T + 1e-3 * np.eye(5), twist)
        return np.clip(qd / self.top, -1.0, 1.0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, default=64)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--below", type=float, default=0.0, help="tray this far below the intercept, m")
    parser.add_argument("--retreat", type=float, default=0.0, help="wait this far up the flight line, m")
    parser.add_argument("--lead", type=float, default=0.1, help="leave for the intercept this long before the ball, s")
    parser.add_argument("--steps", type=int, default=500, help="control steps (episodes end on their own)")
    parser.add_argument("--track", action="store_true", help="closed-loop tracking after the first contact")
    parser.add_argument(
        "--face",
        type=float,
        default=0.0,
        help="tilt the tray at the intercept this share of the way from level to facing the ball",
    )
    args = parser.parse_args()
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no module-load lines in the report

    env = make_env(args.worlds, args.device, args.seed, EnvConfig(mid_task_share=0.0))
    env.reset()
    q_goal, q_early, switch = plan(env, args.below, args.retreat, args.lead, args.face)
    step_rad = env.cfg.control.action_scale * env.control_dt
    episodes = EpisodeTracker(env)
    reached = np.full(args.worlds, -1)  # the highest stage of each world's first episode; -1 while it runs
    ends = np.full(args.worlds, "running", dtype=object)
    views = env.scene.views
    tracker = Tracker(env) if args.track else None
    touched = np.zeros(args.worlds, dtype=bool)
    hold_z = np.zeros(args.worlds)
    for k in range(args.steps):
        q = views.joint_pos.cpu().numpy()
        goal = np.where((k < switch)[:, None], q_early, q_goal)
        act = np.clip((goal - q) / step_rad, -1.0, 1.0)
        live = reached < 0
        if tracker is not None:
            tray_pos, tray_vel = views.tray_pos.cpu().numpy(), views.tray_vel.cpu().numpy()
            ball_pos, ball_vel = views.ball_pos.cpu().numpy(), views.ball_vel.cpu().numpy()
            first = (env.stage_t.cpu().numpy() >= Stage.STABILIZE) & ~touched
            hold_z[first] = tray_pos[first, 2]
            touched |= first
            for w in np.flatnonzero(touched & live):
                act[w] = tracker.action(w, q[w], tray_pos[w], tray_vel[w], ball_pos[w], ball_vel[w], hold_z[w])
        _, _, done, time_out, _ = env.step(torch.as_tensor(act, dtype=torch.float32, device=env.device))
        ended = {key: value.cpu().numpy() for key, value in episodes.update(done, time_out).items()}
        for w in np.flatnonzero(done.cpu().numpy() & live):
            reached[w] = ended["reached"][w]
            cause = Termination(int(ended["cause"][w]))
            ends[w] = (
                cause.name.lower() if cause != Termination.NONE else "success" if ended["success"][w] else "time_out"
            )
        if (reached >= 0).all():
            break
    running = reached < 0
    reached[running] = episodes.max_reached.cpu().numpy()[running]
    print(
        f"{args.worlds} throws, below {args.below} m, retreat {args.retreat} m, lead {args.lead} s, "
        f"face {args.face}, tracking {'on' if args.track else 'off'}"
    )
    for stage in (Stage.STABILIZE, Stage.HOVER):
        print(f"  reached {STAGE_LABELS[stage]}: {(reached >= stage).mean():.3f}")
    labels, counts = np.unique(ends.astype(str), return_counts=True)
    print("  ends: " + ", ".join(f"{label} {n}" for label, n in zip(labels, counts, strict=True)))


if __name__ == "__main__":
    main()
