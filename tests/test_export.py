"""`nonprehensile export`: ONNX (run by onnxruntime) and TorchScript give the actor's actions on the same inputs and
carry the observation layout, action scaling and robot as metadata; bad input is one line and a non-zero exit.

``make_checkpoint`` / ``make_bad_layout_checkpoint`` also serve test_viz.py and test_eval.py."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from nonprehensile import train
from nonprehensile.cli import app
from nonprehensile.config import PPOConfig, RunnerConfig
from nonprehensile.layout import LAYOUT_VERSION, OBS_DIM, OBS_PARTS
from nonprehensile.robots import IIWA7


def make_checkpoint(path: Path, robot: str = "iiwa7") -> Path:
    """A randomly initialised policy saved in the training checkpoint format (train.Runner.save)."""
    torch.manual_seed(0)
    stub_env = SimpleNamespace(num_envs=1, device=torch.device("cpu"))
    run_info = {"name": "test", "seed": 1, "num_envs": 1, "device": "cpu", "robot": robot}
    r = train.Runner(stub_env, PPOConfig(), RunnerConfig(), path.parent, run_info=run_info)
    return r.save(path)


def make_bad_layout_checkpoint(path: Path) -> Path:
    """A checkpoint made for another observation layout."""
    make_checkpoint(path)
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    ckpt["layout_version"], ckpt["obs_dim"] = "v0-48", 48
    train.save_atomic(ckpt, path)
    return path


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


def assert_one_line_error(result, *words: str) -> None:
    assert result.exit_code != 0, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for w in words:
        assert w in lines[0], lines[0]
    assert "Traceback" not in result.output


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "model_000007.pt")


def random_obs(n: int = 64) -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(n, OBS_DIM, generator=g)
    obs[:, -6:] = torch.nn.functional.one_hot(torch.randint(0, 6, (n,), generator=g), 6).float()
    return obs


def check_metadata(meta: dict) -> None:
    assert meta["format"] == "nonprehensile-policy" and meta["layout_version"] == LAYOUT_VERSION
    parts = meta["observation"]["parts"]
    assert [(p["name"], p["size"], p["scale"]) for p in parts] == list(OBS_PARTS)
    assert parts[0]["start"] == 0 and parts[-1]["stop"] == OBS_DIM
    assert all(a["stop"] == b["start"] for a, b in zip(parts, parts[1:], strict=False))
    action = meta["action"]
    assert action["action_scale"] == 18.0 and action["clip"] == [-1.0, 1.0]
    assert action["control_rate_hz"] == pytest.approx(250.0) and action["control_dt"] == pytest.approx(0.004)
    assert "q_target" in action["law"]
    assert meta["robot"]["name"] == "iiwa7"
    np.testing.assert_allclose(meta["robot"]["joint_pos_limit"], IIWA7.q_limit, rtol=1e-6)
    np.testing.assert_allclose(meta["robot"]["joint_vel_limit"], IIWA7.qd_limit, rtol=1e-6)
    assert meta["source"]["iteration"] == 0 and meta["source"]["run"]["robot"] == "iiwa7"


def test_onnx_matches_the_torch_policy_and_carries_metadata(checkpoint):
    import onnx
    import onnxruntime as ort

    result = invoke("export", "--checkpoint", str(checkpoint), "--format", "onnx")
    assert result.exit_code == 0, result.output
    out = checkpoint.with_name("model_000007.onnx")  # default: next to the checkpoint
    assert out.is_file() and str(out) in result.output
    obs = random_obs()
    session = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
    got = session.run(["action"], {"obs": obs.numpy()})[0]
    with torch.no_grad():
        want = train.load_policy(checkpoint)(obs).numpy()
    assert got.shape == (64, 7)
    np.testing.assert_allclose(got, want, atol=1e-5)
    assert np.abs(got).max() < 1.0  # the Softsign is part of the exported graph
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    assert props["layout_version"] == LAYOUT_VERSION and props["robot"] == "iiwa7"
    assert float(props["control_rate_hz"]) == pytest.approx(250.0) and float(props["action_scale"]) == 18.0
    check_metadata(json.loads(props["nonprehensile"]))


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated")
def test_torchscript_matches_the_torch_policy_and_carries_metadata(checkpoint, tmp_path):
    out = tmp_path / "policy.pt"
    result = invoke("export", "--checkpoint", str(checkpoint), "--format", "torchscript", "--out", str(out))
    assert result.exit_code == 0, result.output
    extra = {"metadata.json": ""}
    module = torch.jit.load(str(out), _extra_files=extra)
    obs = random_obs()
    with torch.no_grad():
        np.testing.assert_allclose(module(obs).numpy(), train.load_policy(checkpoint)(obs).numpy(), atol=1e-5)
        assert module(obs[:3]).shape == (3, 7)  # scripted, not traced for one batch size
    check_metadata(json.loads(extra["metadata.json"]))


def test_export_bad_input_is_one_line(checkpoint, tmp_path):
    assert_one_line_error(invoke("export", "--checkpoint", str(checkpoint), "--format", "tflite"), "onnx")
    missing = tmp_path / "nope.pt"
    assert_one_line_error(invoke("export", "--checkpoint", str(missing), "--format", "onnx"), "no checkpoint")
    bad = make_bad_layout_checkpoint(tmp_path / "other" / "model_000001.pt")
    assert_one_line_error(invoke("export", "--checkpoint", str(bad), "--format", "onnx"), "layout", "v0-48")
    unwritable = tmp_path / "no_such_folder" / "p.onnx"
    assert_one_line_error(
        invoke("export", "--checkpoint", str(checkpoint), "--format", "onnx", "--out", str(unwritable)),
        "--out",
        "does not exist",
    )
    assert not unwritable.parent.exists()
