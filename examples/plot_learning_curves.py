"""Learning curves of one training run as a PNG, read from the run's TensorBoard events.

    python examples/plot_learning_curves.py runs/<run-name> --out docs/learning_curves.png

Needs matplotlib (``pip install -e .[plots]``). The panels: mean episode return and mean step reward, the share
of finished episodes that reached each stage (C…TB) and the full sequence, episode ends by cause, the dynamic
entropy coefficient (with ``--teacher``: the imitation loss), the mean action std (and the teacher's share β), the
learning rate and env steps per second; against env steps (default),
iterations or wall-clock minutes (``--x``). During training a share of episodes starts mid-task
(``EnvConfig.mid_task_share``), so the training reach rates are not the evaluation's: ``nonprehensile eval``
measures those on episodes that start with a throw (or, with ``--start-stage``, in one stage).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import NoReturn

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from nonprehensile.layout import STAGE_LABELS

PANELS = (
    ("Return", ("episode/return",), "per episode", False),
    ("Step reward", ("train/mean_step_reward",), "per control step", False),
    ("Stages reached (training episodes)", (*(f"stage_reached/{s}" for s in STAGE_LABELS), "success"), "share", False),
    ("Episode ends", ("termination/ball_missed", "termination/ball_dropped", "termination/stage_timeout",
                      "termination/throw_failed", "termination/tray_too_low", "termination/joint_pos_limit"),
     "per iteration", False),
    ("Entropy coefficient; imitation loss (--teacher)", ("policy/entropy_coef", "distill/imitation_loss"), "", False),
    ("Mean action std; the teacher's share β (--teacher)", ("policy/mean_std", "distill/beta"), "", False),
    ("Learning rate", ("policy/learning_rate",), "", True),
    ("Throughput", ("perf/steps_per_s",), "env steps / s", False),
)  # fmt: skip
X_AXES = {"iteration": "iteration", "env_steps": "env steps", "minutes": "wall-clock minutes"}


def fail(message: str) -> NoReturn:
    """One line on stderr and exit code 2, as the nonprehensile command line does."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(2)


def load_scalars(run_dir: Path) -> dict[str, dict[int, tuple[float, float]]]:
    """Every scalar of every event file under ``run_dir`` as {tag: {iteration: (value, wall time)}}, merged by step
    (a resumed run adds files)."""
    series: dict[str, dict[int, tuple[float, float]]] = {}
    files = sorted(run_dir.rglob("events.out.tfevents.*"))
    if not files:
        fail(f"no TensorBoard event files under {run_dir}")
    for f in files:
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            for ev in acc.Scalars(tag):
                series.setdefault(tag, {})[ev.step] = (ev.value, ev.wall_time)
    return series


def x_values(scalars: dict, axis: str) -> dict[int, float]:
    """The x of each iteration: itself, the env steps done by then, or the training minutes (wall time less the
    pauses between resumed segments longer than a minute)."""
    steps = sorted(scalars["perf/env_steps"]) if "perf/env_steps" in scalars else []
    if axis == "iteration" or not steps:
        return {}
    if axis == "env_steps":
        return {it: scalars["perf/env_steps"][it][0] for it in steps}
    out, t, last = {}, 0.0, None
    for it in steps:
        wall = scalars["perf/env_steps"][it][1]
        if last is not None:
            t += min(wall - last, 60.0)
        out[it], last = t / 60.0, wall
    return out


def smooth(values: list[float], window: int) -> list[float]:
    out, acc = [], 0.0
    for i, v in enumerate(values):
        acc += v
        if i >= window:
            acc -= values[i - window]
        out.append(acc / min(i + 1, window))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path, help="run folder (holds the TensorBoard event files)")
    parser.add_argument("--out", type=Path, default=Path("learning_curves.png"), help="PNG to write")
    parser.add_argument("--smooth", type=int, default=10, help="moving-average window, iterations")
    parser.add_argument("--title", default=None, help="figure title (default: the run folder's name)")
    parser.add_argument("--x", choices=sorted(X_AXES), default="env_steps", help="x axis (default: env steps)")
    args = parser.parse_args()

    try:
        import matplotlib
    except ImportError:
        fail("this example needs matplotlib, which is not installed: pip install -e '.[plots]'")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scalars = load_scalars(args.run_dir)
    xs = x_values(scalars, args.x)
    fig, axes = plt.subplots(2, 4, figsize=(19, 8), constrained_layout=True)
    for ax, (title, tags, ylabel, log) in zip(axes.flat, PANELS, strict=True):
        for tag in tags:
            if tag not in scalars:
                continue
            its = sorted(scalars[tag])
            x = [xs.get(it, it) for it in its]
            ax.plot(x, smooth([scalars[tag][it][0] for it in its], args.smooth), label=tag.rsplit("/", 1)[-1], lw=1.2)
        ax.set_title(title)
        ax.set_xlabel(X_AXES[args.x] if xs or args.x == "iteration" else "iteration")
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
        if len(tags) > 1 and ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, ncol=2)
    fig.suptitle(args.title or args.run_dir.name)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
