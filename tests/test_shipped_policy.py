"""The shipped policy (``assets/policy.pt`` and ``assets/policy.json``, made by ``examples/ship_policy.py``): it loads
with the current layout, says how it was made, its JSON agrees with it, and eval, play and export take it when
``--checkpoint`` is left out."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from rich.console import Console
from test_export import invoke

from nonprehensile import inputs
from nonprehensile.layout import LAYOUT_VERSION, OBS_DIM
from nonprehensile.policies import file_sha256, load_policy, read_checkpoint
from nonprehensile.tools import evaluate

SHIPPED = inputs.shipped_policy()
pytestmark = pytest.mark.skipif(SHIPPED is None, reason="no policy ships with this install")


def test_the_shipped_policy_loads_and_says_how_it_was_made():
    ckpt = read_checkpoint(SHIPPED)
    assert ckpt["layout_version"] == LAYOUT_VERSION
    record = ckpt["record"]
    for key in ("command", "iterations", "env_steps", "wall_time_s", "machine", "robot"):
        assert record[key], key
    assert record["iterations"] == ckpt["iteration"] and record["env_steps"] == ckpt["env_steps"]
    actor = load_policy(SHIPPED)
    action = actor(torch.zeros(3, OBS_DIM))
    assert action.shape == (3, 7) and bool((action.abs() < 1).all())
    info = json.loads((Path(SHIPPED).parent / "policy.json").read_text())
    assert info["record"] == json.loads(json.dumps(record))  # the JSON says what the checkpoint says
    throws = info["eval"]["throws"]
    assert throws["episodes"] >= 1000 and throws["start_stage"] == "C" and not throws["noise"]


def test_the_shipped_policys_teacher_is_in_the_repository():
    """A policy taught by students names their files from the checkout's root, as it was shipped; they are there, the
    same files (the hashes a resume checks), and the run's record agrees."""
    ckpt = read_checkpoint(SHIPPED)
    teacher = ckpt["record"]["teacher"]
    if teacher == "expert":
        pytest.skip("the shipped policy was taught by the scripted expert")
    root = Path(__file__).resolve().parent.parent
    paths = [root / p for p in teacher.split(",")]
    assert (
        ckpt["distill"]["teacher"] == teacher and ckpt["distill"]["teacher_sha256"] == ckpt["record"]["teacher_sha256"]
    )
    assert [file_sha256(p) for p in paths] == ckpt["record"]["teacher_sha256"]
    assert len(paths) >= 2 and all(read_checkpoint(p)["layout_version"] == LAYOUT_VERSION for p in paths)


def test_eval_reports_how_the_policy_was_trained():
    record = read_checkpoint(SHIPPED)["record"]
    console = Console(record=True, width=200)
    result = json.loads((Path(SHIPPED).parent / "policy.json").read_text())["eval"]["throws"]
    evaluate.print_report({**result, "trained": record}, console)
    text = console.export_text()
    assert f"{record['env_steps']:,} env steps" in text and record["machine"] in text


def test_eval_without_a_checkpoint_runs_the_shipped_policy(tmp_path):
    out = tmp_path / "e.json"
    result = invoke("eval", "--device", "cpu", "--episodes", "2", "--envs", "2", "--json", str(out),
                    "--set", "env.termination.time_out_steps=40")  # fmt: skip
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert Path(data["checkpoint"]).name == "policy.pt" and data["trained"]["iterations"] >= 1


def test_the_shipped_files_hold_no_path_of_the_machine_that_made_them(tmp_path, monkeypatch):
    from test_export import absolute_paths

    ckpt = read_checkpoint(SHIPPED)
    assert not absolute_paths({k: ckpt[k] for k in ("run", "record", "distill") if k in ckpt})
    data = json.loads((Path(SHIPPED).parent / "policy.json").read_text())
    assert not absolute_paths(data), absolute_paths(data)
    # export without --out writes the shipped policy into the working folder, not into the package
    monkeypatch.chdir(tmp_path)
    result = invoke("export", "--format", "onnx")
    assert result.exit_code == 0, result.output
    assert (tmp_path / "policy.onnx").is_file() and not (Path(SHIPPED).parent / "policy.onnx").exists()
