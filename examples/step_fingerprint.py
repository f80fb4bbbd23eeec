"""Record one env trajectory (observations, rewards, dones, stages, reward terms, episode counters) for a fixed
action sequence, to check that a refactor leaves the step bit-identical: run it on two versions of the code and
compare the files.

    python examples/step_fingerprint.py before.npz      # e.g. with PYTHONPATH pointing at an older wheel
    python examples/step_fingerprint.py after.npz
    python examples/step_fingerprint.py --compare before.npz after.npz

16 CPU worlds, training noise, a curriculum share of 0.6 (so resets, throws and mid-task starts all happen),
400 control steps.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def record(out: str, steps: int = 400, worlds: int = 16) -> None:
    import torch

    from nonprehensile.config import training_config
    from nonprehensile.task.env import make_env

    env = make_env(worlds, "cpu", 3, training_config("iiwa7", mid_task_share=0.6))
    env.reset()
    rng = np.random.default_rng(0)
    rec: dict[str, list] = {"obs": [], "reward": [], "done": [], "stage": [], "terms": []}
    phase = np.arange(worlds)[:, None] + np.arange(7)[None]
    for k in range(steps):
        a = 0.3 * np.sin(0.05 * k + phase) + 0.2 * rng.normal(size=(worlds, 7))
        obs, reward, done, _, info = env.step(torch.as_tensor(a, dtype=torch.float32))
        for key, value in (("obs", obs), ("reward", reward), ("done", done), ("stage", env.views.stage),
                           ("terms", info["reward_terms"])):  # fmt: skip
            rec[key].append(value.clone().numpy())
    counters = {f"c_{k}": v.numpy() for k, v in env.episode_counters().items()}
    np.savez(out, **{k: np.stack(v) for k, v in rec.items()}, **counters)
    ends = int(np.stack(rec["done"]).sum())
    print(f"{out}: {steps} steps, reward sum {np.stack(rec['reward']).sum():.6f}, {ends} episode ends")


def compare(a_path: str, b_path: str) -> int:
    a, b = np.load(a_path), np.load(b_path)
    differ = [k for k in a.files if k not in b.files or not np.array_equal(a[k], b[k], equal_nan=True)]
    print("bit-identical" if not differ else f"differ: {', '.join(differ)}")
    return 1 if differ else 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("files", nargs="+")
    parser.add_argument("--compare", action="store_true", help="compare two recorded files")
    args = parser.parse_args()
    if args.compare:
        if len(args.files) != 2:
            parser.error("--compare takes two files")
        sys.exit(compare(*args.files))
    record(args.files[0])
