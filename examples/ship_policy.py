"""Make a checkpoint the shipped policy: ``assets/policy.pt`` (what play, eval and export load when ``--checkpoint``
is left out) and ``assets/policy.json`` (how it was trained and what it achieves).

The checkpoint is copied whole (resume works from it) with a ``record``: the run's command and commit, teacher,
iterations, env steps, wall time and machine; a teacher of students in this checkout is named from its root
(``docs/checkpoints/teachers/…``, where a resume from a clone's root finds them). The JSON holds that record, the
env config it was trained with and the eval JSONs given (``nonprehensile eval --json``), by name.

    python examples/ship_policy.py runs/distill4/checkpoints/model_000256.pt --wall-time 1234 \\
        --machine "2-core CPU" --eval throws=docs/evals/policy_C.json --eval S=docs/evals/policy_S.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from nonprehensile.train.checkpoint import read_checkpoint, save_atomic, write_json_atomic

ASSETS = Path(__file__).resolve().parent.parent / "assets"


def _from_root(path: str) -> str:
    p = Path(path)
    return str(p.relative_to(ASSETS.parent)) if p.is_relative_to(ASSETS.parent) else path


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint")
    p.add_argument("--wall-time", type=float, required=True, help="seconds the run took, all its phases")
    p.add_argument("--machine", required=True, help="what it ran on, e.g. '2-core CPU, 256 worlds'")
    p.add_argument("--eval", action="append", default=[], metavar="NAME=JSON", help="an eval JSON of it (repeatable)")
    args = p.parse_args()
    ckpt = read_checkpoint(args.checkpoint)
    run = ckpt.get("run") or {}
    distill = ckpt.get("distill") or {}
    # the command the run started with, from its run folder (the checkpoint keeps the configs, not the argv)
    config_json = Path(args.checkpoint).resolve().parent.parent / "config.json"
    started = json.loads(config_json.read_text())["run"] if config_json.is_file() else {}
    argv = started.get("command")
    teacher = distill.get("teacher")
    if teacher not in (None, "expert"):  # students in this checkout are named from its root, as a clone has them
        teacher = ",".join(_from_root(p) for p in teacher.split(","))
        ckpt["distill"] = {**distill, "teacher": teacher}
    record = {
        "source": f"{run.get('name')}/checkpoints/{Path(args.checkpoint).name}",
        "command": " ".join(["nonprehensile", *argv[1:]]) if argv else None,
        "commit": started.get("commit"),  # the code the run started with (runs before session 11 did not record it)
        "teacher": teacher,
        "teacher_sha256": distill.get("teacher_sha256"),  # students: their files' hashes (a resume checks them)
        "distill_iterations": (distill.get("config") or {}).get("iterations"),
        "iterations": ckpt["iteration"],
        "env_steps": ckpt["env_steps"],
        "worlds": run.get("num_envs"),
        "robot": run.get("robot"),
        "wall_time_s": args.wall_time,
        "machine": args.machine,
        "saved_at": ckpt.get("saved_at"),
    }
    evals = {}
    for item in args.eval:
        name, _, path = item.partition("=")
        evals[name] = json.loads(Path(path).read_text())
    ckpt["record"] = record
    save_atomic(ckpt, ASSETS / "policy.pt")
    write_json_atomic({"record": record, "env_config": ckpt.get("env_config"), "eval": evals}, ASSETS / "policy.json")
    steps = f"{ckpt['iteration']} iterations, {ckpt['env_steps']:,} env steps"
    print(f"wrote {ASSETS / 'policy.pt'} and policy.json ({steps})")


if __name__ == "__main__":
    main()
