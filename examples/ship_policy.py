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

from nonprehensile.policies import Teacher, read_checkpoint
from nonprehensile.train.checkpoint import save_atomic, write_json_atomic

ASSETS = Path(__file__).resolve().parent.parent / "assets"


def _from_root(path: str) -> str:
    p = Path(path)
    return str(p.relative_to(ASSETS.parent)) if p.is_relative_to(ASSETS.parent) else path


def portable(text: str) -> str:
    """An absolute path as the shipped files may hold it: from the checkout's root inside it, else its last part
    (``/work/runs`` -> ``runs``); anything else as it is. The files leave the machine that made them."""
    p = Path(text)
    if not p.is_absolute():
        return text
    return _from_root(text) if p.is_relative_to(ASSETS.parent) else p.name


def portable_record(obj):
    """``obj`` (a JSON-like record) with every absolute path in it made ``portable``, lists of them included."""
    if isinstance(obj, dict):
        return {k: portable_record(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [portable_record(v) for v in obj]
    if isinstance(obj, str) and obj.startswith("/"):
        return " ".join(",".join(portable(p) for p in word.split(",")) for word in obj.split(" "))
    return obj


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
    students = Teacher.from_record(distill, Path(args.checkpoint).resolve().parent.parent)  # the run folder
    if students is not None and not students.scripted:  # named from this checkout's root, as a clone has them
        teacher = ",".join(_from_root(str(p)) for p in students.files)
        ckpt["distill"] = {**distill, "teacher": teacher}
    record = {
        "source": f"{run.get('name')}/checkpoints/{Path(args.checkpoint).name}",
        "command": " ".join(["nonprehensile", *(portable(a) for a in argv[1:])]) if argv else None,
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
        evals[name] = portable_record(json.loads(Path(path).read_text()))
    ckpt["record"] = record
    ckpt["run"] = portable_record(run)
    save_atomic(ckpt, ASSETS / "policy.pt")
    write_json_atomic({"record": record, "env_config": ckpt.get("env_config"), "eval": evals}, ASSETS / "policy.json")
    steps = f"{ckpt['iteration']} iterations, {ckpt['env_steps']:,} env steps"
    print(f"wrote {ASSETS / 'policy.pt'} and policy.json ({steps})")


if __name__ == "__main__":
    main()
