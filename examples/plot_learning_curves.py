"""Learning curves of one training run as a PNG, read from the run's TensorBoard events.

    python examples/plot_learning_curves.py runs/<run-name> --out docs/learning_curves.png

Needs matplotlib (``pip install -e .[plots]``). The panels: mean episode return and mean step reward, the share
of finished episodes that reached each stage (C…TB) and the full sequence, the dynamic entropy coefficient, the
mean action std, and env steps per second. During training a share of episodes starts mid-task
(``RunnerConfig.mid_task_share``), so the training reach rates are not the evaluation's: ``nonprehensile eval``
measures those on episodes that start with a throw.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from nonprehensile.layout import STAGE_LABELS

PANELS = (
    ("Return", ("episode/return",), "per episode"),
    ("Step reward", ("train/mean_step_reward",), "per control step"),
    ("Stages reached (training episodes)", (*(f"stage_reached/{s}" for s in STAGE_LABELS), "success"), "share"),
    ("Entropy coefficient", ("policy/entropy_coef",), ""),
    ("Mean action std", ("policy/mean_std",), ""),
    ("Throughput", ("perf/steps_per_s",), "env steps / s"),
)


def load_scalars(run_dir: Path) -> dict[str, tuple[list[int], list[float]]]:
    """Every scalar of every event file under ``run_dir``, merged by step (a resumed run adds files)."""
    series: dict[str, dict[int, float]] = {}
    files = sorted(run_dir.rglob("events.out.tfevents.*"))
    if not files:
        raise SystemExit(f"error: no TensorBoard event files under {run_dir}")
    for f in files:
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            for ev in acc.Scalars(tag):
                series.setdefault(tag, {})[ev.step] = ev.value
    return {tag: (sorted(v), [v[s] for s in sorted(v)]) for tag, v in series.items()}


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
    args = parser.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scalars = load_scalars(args.run_dir)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), constrained_layout=True)
    for ax, (title, tags, ylabel) in zip(axes.flat, PANELS, strict=True):
        for tag in tags:
            if tag not in scalars:
                continue
            steps, values = scalars[tag]
            ax.plot(steps, smooth(values, args.smooth), label=tag.rsplit("/", 1)[-1], lw=1.2)
        ax.set_title(title)
        ax.set_xlabel("iteration")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if len(tags) > 1 and ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, ncol=2)
    fig.suptitle(args.title or args.run_dir.name)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
