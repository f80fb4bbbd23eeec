"""DAgger in rounds from one curriculum start, outside the trainer: the experiment behind the round schedule of
``train --teacher expert`` (docs/results.md, "Distillation: session 7's policy").

The project's env, expert and actor (the paper's network), a plain loop: each round the worlds run ``--steps`` steps
with the round's β (per world and step the expert's action with probability β, else the student's mean), every step
is labelled by the expert and aggregated, then the student is fit to all of it (``--updates`` Adam steps, batch 512,
the rate falling from 1e-3 to 1e-4 by a cosine) and evaluated alone on 64 episodes of other seeds.

    python examples/dagger_rounds.py --start S --worlds 64 --steps 800 --betas 1,0.5,0.25,0.1,0,0
"""

from __future__ import annotations

import argparse
import time

import torch

from nonprehensile.config import NetworkSpec, PPOConfig, training_config
from nonprehensile.layout import STAGE_LABELS, Stage
from nonprehensile.policies.expert import Expert
from nonprehensile.policies.network import ActorCritic
from nonprehensile.startup import configure_cpu_threads
from nonprehensile.task.env import make_env
from nonprehensile.tools.evaluate import env_config, run_episodes, summarize


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--start", default="S", choices=[s for s in STAGE_LABELS if s != "H"])
    p.add_argument("--worlds", type=int, default=64)
    p.add_argument("--steps", type=int, default=800, help="control steps per world per round")
    p.add_argument("--betas", default="1,0.5,0.25,0.1,0,0", help="the teacher's share of each round")
    p.add_argument("--updates", type=int, default=2000, help="Adam steps per round")
    p.add_argument("--device", default="cpu")
    p.add_argument("--robot", default="iiwa7")
    p.add_argument("--save", default=None, help="write the student's state dict here after each round")
    args = p.parse_args()
    configure_cpu_threads(args.device)
    torch.manual_seed(0)
    cfg = env_config(training_config(args.robot), Stage(STAGE_LABELS.index(args.start)))
    env = make_env(args.worlds, args.device, 1, cfg)
    test_env = make_env(64, args.device, 10**6, cfg)  # the eval's seeds
    expert = Expert(env)
    actor = ActorCritic(NetworkSpec.from_config(PPOConfig())).actor.to(args.device)
    observations, labels = [], []
    t0 = time.perf_counter()
    obs = env.reset()
    for r, beta in enumerate(float(b) for b in args.betas.split(",")):
        with torch.inference_mode():
            for _ in range(args.steps):
                label = expert(obs).clamp(-0.999, 0.999)
                take = torch.rand(args.worlds, 1, device=obs.device) < beta
                observations.append(obs.clone())
                labels.append(label)
                obs = env.step(torch.where(take, label, actor(obs)))[0]
        x, y = torch.cat(observations), torch.cat(labels)
        opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
        schedule = torch.optim.lr_scheduler.CosineAnnealingLR(opt, args.updates, eta_min=1e-4)
        for _ in range(args.updates):
            idx = torch.randint(0, len(x), (512,), device=x.device)
            loss = (actor(x[idx]) - y[idx]).square().mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            schedule.step()
        wall = time.perf_counter() - t0
        with torch.no_grad():
            s = summarize(run_episodes(test_env, actor, 64)[0], test_env.control_dt)
        reached = " ".join(f"{k} {v['rate']:.3f}" for k, v in s["stages"].items())
        ends = {k: v["count"] for k, v in s["ends"].items() if v["count"]}
        print(f"round {r} β {beta:g}: {len(x):,} labelled steps, loss {loss.item():.4f}, {wall:.0f} s | reached "
              f"{reached} | success {s['success']['rate']:.3f} | {ends}", flush=True)  # fmt: skip
        if args.save:
            torch.save(actor.state_dict(), args.save)


if __name__ == "__main__":
    main()
