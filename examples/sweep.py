"""A table of training variants at equal env steps and seed: each variant one `nonprehensile train` (its `--set`
overrides on a common command), then `nonprehensile eval` of its last checkpoint from throws and from S starts
(held-out seeds), and a Markdown table of what each reached: H, the hold completed (MT reached), the throw-back's
success, and the wall time. What the issue "PPO that learns" asks of its levers (the critic's fit, worlds per
update, the step size, an anchor), as one command:

    python examples/sweep.py --envs 16384 --iterations 1500 --episodes 1024 --out levers.md \\
        --variant base= \\
        --variant kl005=ppo.desired_kl=0.005 \\
        --variant fixed_lr=ppo.adaptive_lr=false,ppo.learning_rate=1e-4

`--from CKPT` fine-tunes each variant from a checkpoint (e.g. the shipped policy, `assets/policy.pt`) instead of
training from scratch; `--teacher` distils first. Runs land in `--log-dir` as `<prefix>_<variant>`; a variant whose
folder holds a checkpoint of the target is evaluated without training again, so an interrupted sweep goes on."""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import time
from pathlib import Path

from nonprehensile.policies import read_checkpoint


def _cli() -> list[str]:
    return [sys.executable, "-m", "nonprehensile.cli"]


_OVERRIDE = re.compile(r"(ppo|runner|env|distill)\.[\w.]+=")


def parse_variant(text: str) -> tuple[str, list[str]]:
    """``name=section.field=value,section.field=value`` (or ``name=`` for none) -> (name, ["section.field=value"]).
    A comma starts a new override only before ``section.field=``, so values may hold commas
    (``distill.stage_weights=8,1,8,1,1,6``)."""
    name, _, sets = text.partition("=")
    if not name or not all(c.isalnum() or c in "._-" for c in name):
        raise SystemExit(f"--variant {text!r}: start with a name of letters, digits, . _ - and '='")
    overrides: list[str] = []
    for part in (p.strip() for p in sets.split(",")) if sets else ():
        if _OVERRIDE.match(part) or not overrides:
            overrides.append(part)
        else:
            overrides[-1] += "," + part
    for s in overrides:
        if not _OVERRIDE.match(s):
            raise SystemExit(f"--variant {text!r}: {s!r} is not section.field=value (section ppo, runner, env or "
                             "distill)")  # fmt: skip
    return name, overrides


def _checkpoint(run_dir: Path, iterations: int) -> Path | None:
    path = run_dir / "checkpoints" / f"model_{iterations:06d}.pt"
    return path if path.is_file() else None


def train(args, name: str, overrides: list[str]) -> tuple[Path, float | None]:
    """The variant's run folder and its training's wall time (None: it was there already)."""
    run_dir = Path(args.log_dir) / f"{args.prefix}_{name}"
    if _checkpoint(run_dir, args.iterations) is not None:
        return run_dir, None
    cmd = [*_cli(), "train", "--envs", str(args.envs), "--iterations", str(args.iterations), "--seed", str(args.seed),
           "--log-dir", args.log_dir, "--device", args.device]  # fmt: skip
    if run_dir.exists():
        cmd += ["--resume", str(run_dir)]  # an interrupted variant goes on
    else:
        cmd += ["--run-name", run_dir.name]
        if args.from_checkpoint:
            cmd += ["--resume", args.from_checkpoint]
        if args.teacher:
            cmd += ["--teacher", args.teacher]
    for s in overrides:
        cmd += ["--set", s]
    print("$", " ".join(cmd[2:]), flush=True)
    t0 = time.perf_counter()
    done = subprocess.run(cmd)
    if done.returncode != 0:
        raise SystemExit(f"variant {name}: train exited with {done.returncode}")
    return run_dir, time.perf_counter() - t0


def evaluate(args, run_dir: Path, start: str) -> dict:
    out = run_dir / f"eval_{start}.json"
    cmd = [*_cli(), "eval", "--checkpoint", str(run_dir), "--episodes", str(args.episodes), "--start-stage", start,
           "--seed", str(args.eval_seed), "--device", args.device, "--json", str(out)]  # fmt: skip
    if args.eval_envs:
        cmd += ["--envs", str(args.eval_envs)]
    done = subprocess.run(cmd, capture_output=True, text=True)
    if done.returncode != 0:
        raise SystemExit(f"{run_dir.name}: eval exited with {done.returncode}: {done.stderr.strip()[-400:]}")
    return json.loads(out.read_text())


def _pct(r: dict, stage: str | None = None) -> str:
    s = r["success"] if stage is None else r["stages"][stage]
    lo, hi = s["ci95"]
    return f"{100 * s['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"


def table(rows: list[dict], args) -> str:
    head = (f"{args.envs} worlds, {args.iterations} iterations, seed {args.seed}; eval: {args.episodes} episodes each, "
            f"seed {args.eval_seed} (95 % Wilson intervals)\n\n")  # fmt: skip
    lines = [
        "| variant | --set | env steps | train wall s | from throws: H reached | success | from S: H done (MT) | "
        "success |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        c, s = r["C"], r["S"]
        wall = "—" if r["wall_s"] is None else f"{r['wall_s']:.0f}"
        lines.append(f"| {r['name']} | {' '.join(r['sets']) or '—'} | {r['env_steps']:,} | {wall} | {_pct(c, 'H')} | "
                     f"{_pct(c)} | {_pct(s, 'MT')} | {_pct(s)} |")  # fmt: skip
    return head + "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", action="append", required=True, metavar="NAME=SETS",
                   help="a variant: its name, '=', its --set overrides comma-separated (repeatable)")  # fmt: skip
    p.add_argument("--envs", type=int, default=4096)
    p.add_argument("--iterations", type=int, default=1000,
                   help="the total each run reaches (a fine-tune counts its checkpoint's own)")  # fmt: skip
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--device", default="cuda")
    p.add_argument("--from", dest="from_checkpoint", default=None, help="fine-tune each variant from this checkpoint")
    p.add_argument("--teacher", default=None, help="train --teacher for each variant")
    p.add_argument("--episodes", type=int, default=1024)
    p.add_argument("--eval-envs", type=int, default=None)
    p.add_argument("--eval-seed", type=int, default=1, help="eval --seed (1: the validation episodes)")
    p.add_argument("--log-dir", default="runs")
    p.add_argument("--prefix", default="sweep")
    p.add_argument("--out", default=None, help="write the table here as well")
    args = p.parse_args()
    variants = [parse_variant(v) for v in args.variant]
    if len({n for n, _ in variants}) != len(variants):
        raise SystemExit("--variant: two variants of one name")
    rows = []
    for name, sets in variants:
        run_dir, wall = train(args, name, sets)
        c, s = evaluate(args, run_dir, "C"), evaluate(args, run_dir, "S")
        env_steps = read_checkpoint(_checkpoint(run_dir, args.iterations))["env_steps"]
        rows.append({"name": name, "sets": sets, "wall_s": wall, "C": c, "S": s, "env_steps": env_steps})
        print(table(rows, args), flush=True)
    if args.out:
        Path(args.out).write_text(table(rows, args))


if __name__ == "__main__":
    main()
