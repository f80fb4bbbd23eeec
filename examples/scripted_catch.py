"""A scripted catcher: how many of the training throws a simple planner catches, as a bar for the policy.

    python examples/scripted_catch.py --worlds 64 --device cpu

The planner is ``nonprehensile.policies.scripted.ScriptedCatcher`` (the policy ``nonprehensile play --policy scripted``
runs; its docstring tells how it plans): it intercepts each throw's known flight by inverse kinematics, level or
turned towards the ball by ``--face``, from ``--below`` m under the ball, optionally waiting ``--retreat`` m up the
flight line and leaving ``--lead`` s early (a "soft" catch), and with ``--track`` follows the ball in closed loop
after the first contact. The flags' defaults here are the plain level intercept (the first table of
docs/results.md); ``--track --face 0.7`` is the best strategy found.

Reported, for each world's first episode (``evaluate.EpisodeTracker``): the share of throws that reached S
(ball on the tray) and H (ball stable on it), and how the episodes ended ("running": not yet).
It shows what the arm, the control law and the impact law allow, not what PPO will find.
"""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp

from nonprehensile.config import EnvConfig
from nonprehensile.kernels.terminations import Termination
from nonprehensile.layout import STAGE_LABELS, Stage
from nonprehensile.policies.scripted import ScriptedCatcher
from nonprehensile.task.env import make_env
from nonprehensile.tools.evaluate import EpisodeTracker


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
    policy = ScriptedCatcher(env, below=args.below, retreat=args.retreat, lead=args.lead, face=args.face,
                             track=args.track)  # fmt: skip
    episodes = EpisodeTracker(env)
    reached = np.full(args.worlds, -1)  # the highest stage of each world's first episode; -1 while it runs
    ends = np.full(args.worlds, "running", dtype=object)
    for _ in range(args.steps):
        live = reached < 0
        _, _, done, time_out, _ = env.step(policy())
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
