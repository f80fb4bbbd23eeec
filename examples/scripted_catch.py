"""A scripted catcher: how many of the training throws a simple planner catches, as a bar for the policy.

    python examples/scripted_catch.py --worlds 64 --device cpu

Per world, at reset: the ball's free flight (launch point, velocity, gravity of that world's draw) is
sampled every control step; the intercept is the flight point closest to the home tray position while
the ball descends, and the tray is sent, level, to ``--below`` m under that ball centre by inverse
kinematics (``throws.solve_tray_ik``). With ``--retreat D`` it waits instead D m up the ball's flight line
from the intercept (towards where the ball comes from) and leaves for the intercept ``--lead`` s before
the ball gets there, so that it moves with the ball at impact (a "soft" catch: a lower impact speed
relative to the tray).

The action drives each joint towards its goal at the law's top speed: the impedance law sets the target
to q + k_a·Δt·a, so a = (q* − q) / (k_a·Δt), clipped to [−1, 1].
Reported: the share of throws that reached S (ball on the tray), H (ball stable on it), and their ends.
It shows what the arm, the control law and the impact law allow, not what PPO will find.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
import warp as wp

from nonprehensile import throws
from nonprehensile.env import EnvConfig, make_env
from nonprehensile.layout import STAGE_LABELS, Stage


def plan(env, below: float, retreat: float, lead: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
        hit = path[k] - [0.0, 0.0, env.cfg.task.ball_radius + below]
        q_goal[w] = throws.solve_tray_ik(sc.robot, hit).q
        if retreat > 0.0:
            early = hit - retreat * vel[k] / np.linalg.norm(vel[k])
            q_early[w] = throws.solve_tray_ik(sc.robot, early, q_start=q_goal[w]).q
            switch[w] = max(k - int(round(lead / dt)), 0)
        else:
            q_early[w] = q_goal[w]
    return q_goal, q_early, switch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--worlds", type=int, default=64)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--below", type=float, default=0.0, help="tray this far below the intercept, m")
    parser.add_argument("--retreat", type=float, default=0.0, help="wait this far up the flight line, m")
    parser.add_argument("--lead", type=float, default=0.1, help="leave for the intercept this long before the ball, s")
    parser.add_argument("--steps", type=int, default=500, help="control steps (episodes end on their own)")
    args = parser.parse_args()
    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)  # no module-load lines in the report

    env = make_env(args.worlds, args.device, args.seed, EnvConfig(mid_task_share=0.0))
    env.reset()
    q_goal, q_early, switch = plan(env, args.below, args.retreat, args.lead)
    step_rad = env.cfg.control.action_scale * env.control_dt
    reached = np.zeros((args.worlds, len(STAGE_LABELS)), dtype=bool)
    ended = np.full(args.worlds, -1)
    views = env.scene.views
    for k in range(args.steps):
        q = views.joint_pos.cpu().numpy()
        goal = np.where((k < switch)[:, None], q_early, q_goal)
        action = torch.as_tensor(np.clip((goal - q) / step_rad, -1.0, 1.0), dtype=torch.float32, device=env.device)
        stage = env.stage_t.cpu().numpy()
        live = ended < 0
        reached[live, stage[live]] = True
        _, _, done, _, _ = env.step(action)
        done = done.cpu().numpy()
        cause = env.cause_t.cpu().numpy()
        ended[live & done] = cause[live & done]
        if (ended >= 0).all():
            break
    print(f"{args.worlds} throws, below {args.below} m, retreat {args.retreat} m, lead {args.lead} s")
    for s in (Stage.STABILIZE, Stage.HOVER):
        print(f"  reached {STAGE_LABELS[s]}: {reached[:, s].mean():.3f}")
    from nonprehensile.kernels.terminations import Termination

    causes, counts = np.unique(ended, return_counts=True)
    names = {int(c): c.name.lower() for c in Termination} | {int(Termination.NONE): "time_out"}
    print("  ends: " + ", ".join(f"{names.get(int(c), 'running')} {n}" for c, n in zip(causes, counts, strict=True)))


if __name__ == "__main__":
    main()
