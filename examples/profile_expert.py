"""What the scripted expert's step costs: its PyTorch operations per step by the method that issues them (each one a
kernel launch on a GPU, where the expert is launch-bound), and its step time with the arm's chain in one Warp launch
against the chain in PyTorch, alternating in one process.

    python examples/profile_expert.py --device cpu --worlds 64

docs/performance.md quotes it."""

from __future__ import annotations

import argparse
import collections
import functools
import time

import torch
import warp as wp
from torch.profiler import ProfilerActivity, profile, record_function

from nonprehensile.config import EnvConfig
from nonprehensile.policies import expert as expert_module
from nonprehensile.sim import kinematics
from nonprehensile.task.env import make_env
from nonprehensile.tools.evaluate import env_config


def _label_methods(cls) -> None:
    """Every method of ``cls`` inside a profiler range named after it."""
    for name, f in list(vars(cls).items()):
        if callable(f) and (not name.startswith("__") or name == "__call__"):

            @functools.wraps(f)
            def labelled(*args, _f=f, _label=f"{cls.__name__}.{name}", **kwargs):
                with record_function(_label):
                    return _f(*args, **kwargs)

            setattr(cls, name, labelled)


def count_ops(env, expert, obs, steps: int):
    """Top-level aten operations per step, by the two innermost labelled methods around them."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            obs, *_ = env.step(expert(obs))
    by, total = collections.Counter(), 0
    for ev in prof.events():
        parent = ev.cpu_parent
        if not ev.name.startswith("aten::") or (parent is not None and parent.name.startswith("aten::")):
            continue
        total += 1
        chain = []
        while parent is not None:
            if not parent.name.startswith("aten::"):
                chain.append(parent.name)
            parent = parent.cpu_parent
        by[" < ".join(chain[:2]) or "outside the expert"] += 1
    print(f"PyTorch operations per expert step: {total / steps:.1f}")
    for where, count in by.most_common(12):
        print(f"  {count / steps:8.1f}  {where}")
    return obs


def time_steps(env, expert, obs, steps: int, label: str):
    t_expert = t_env = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        action = expert(obs)
        if env.device.type == "cuda":
            torch.cuda.synchronize(env.device)
        t1 = time.perf_counter()
        obs, *_ = env.step(action)
        if env.device.type == "cuda":
            torch.cuda.synchronize(env.device)
        t_expert += t1 - t0
        t_env += time.perf_counter() - t1
    print(f"{label}: expert {1e3 * t_expert / steps:.2f} ms a step, env {1e3 * t_env / steps:.2f} ms")
    return obs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--worlds", type=int, default=64)
    p.add_argument("--warmup", type=int, default=300, help="steps first, past the catch (default 300)")
    p.add_argument("--steps", type=int, default=100)
    args = p.parse_args()
    wp.config.quiet = True
    wp.config.log_level = wp.LOG_WARNING  # as the command line sets it: no line per module loaded
    torch.set_num_threads(1)
    _label_methods(expert_module.Expert)
    _label_methods(kinematics.ArmKinematics)
    env = make_env(args.worlds, args.device, 1_000_000, env_config(EnvConfig()))
    expert = expert_module.Expert(env)
    obs = env.reset()
    for _ in range(args.warmup):
        obs, *_ = env.step(expert(obs))
    obs = count_ops(env, expert, obs, args.steps)
    warp_chain = expert.arm.forward
    for _ in range(2):
        expert.arm.forward = warp_chain
        obs = time_steps(env, expert, obs, args.steps, "the chain in Warp   ")
        expert.arm.forward = expert.arm.torch_forward
        obs = time_steps(env, expert, obs, args.steps, "the chain in PyTorch")


if __name__ == "__main__":
    main()
