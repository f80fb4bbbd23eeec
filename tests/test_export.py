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
from nonprehensile.layout import CRITIC_OBS_DIM, LAYOUT_VERSION, OBS_DIM, OBS_PARTS, Stage
from nonprehensile.sim.robots import IIWA7


def make_checkpoint(path: Path, robot: str = "iiwa7") -> Path:
    """A randomly initialised policy saved in the training checkpoint format (train.Runner.save)."""
    torch.manual_seed(0)
    stub_env = SimpleNamespace(num_envs=1, device=torch.device("cpu"), critic_obs=torch.zeros(1, CRITIC_OBS_DIM))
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
    assert meta["source"]["checkpoint"] == "model_000007.pt" and len(meta["source"]["checkpoint_sha256"]) == 64
    assert not absolute_paths(meta), absolute_paths(meta)  # the file leaves the machine that made it


def absolute_paths(obj) -> list[str]:
    """Every string in a JSON-like record that holds an absolute path (of a POSIX machine)."""
    if isinstance(obj, dict):
        return [p for v in obj.values() for p in absolute_paths(v)]
    if isinstance(obj, list | tuple):
        return [p for v in obj for p in absolute_paths(v)]
    words = obj.replace(",", " ").split() if isinstance(obj, str) else []
    return [obj for w in words if w.startswith("/") and len(w) > 1][:1]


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


# --- the configuration travels with the policy ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def trained_12(tmp_path_factory) -> Path:
    """The checkpoint of a `train` run on the iiwa 14 with --set env.control.action_scale=12 and a longer hover (the
    toy env stands in for the task's: what is checked is the config that travels, not the physics)."""
    from test_runner import ToyReachEnv

    from nonprehensile.train import launch

    out = tmp_path_factory.mktemp("runs")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(launch, "create_env", lambda n, device, seed, cfg: ToyReachEnv(n, device=device, seed=seed))
        result = invoke("train", "--envs", "4", "--iterations", "1", "--device", "cpu", "--log-dir", str(out),
                        "--run-name", "a12", "--robot", "iiwa14", "--set", "env.control.action_scale=12",
                        "--set", "env.task.hover_steps=200")  # fmt: skip
    assert result.exit_code == 0, result.output
    return out / "a12" / "checkpoints" / "model_000001.pt"


def test_export_writes_the_trained_env_into_the_metadata(trained_12, tmp_path):
    import onnx

    out = tmp_path / "a12.onnx"
    assert invoke("export", "--checkpoint", str(trained_12), "--format", "onnx", "--out", str(out)).exit_code == 0
    props = {p.key: p.value for p in onnx.load(str(out)).metadata_props}
    meta = json.loads(props["nonprehensile"])
    assert float(props["action_scale"]) == 12.0 and meta["action"]["action_scale"] == 12.0
    assert props["robot"] == "iiwa14" and meta["robot"]["name"] == "iiwa14"
    assert meta["env_config"]["control"]["action_scale"] == 12.0 and meta["env_config"]["task"]["hover_steps"] == 200
    from nonprehensile import deploy

    policy = deploy.OnnxPolicy(out)
    assert policy.action_scale == 12.0 and policy.env_config.task.hover_steps == 200
    runner = deploy.PolicyRunner(policy, target=np.zeros(3), launch_point=np.zeros(3), v_req=np.zeros(3))
    assert runner.task.hover_steps == 200 and runner.control.action_scale == 12.0  # the stage machine it learned


class Built(Exception):
    """Raised by the test's make_env once it has seen the config."""


def test_eval_play_and_deploy_sim_build_the_env_the_checkpoint_trained_in(trained_12, monkeypatch):
    import nonprehensile.task.env

    built = []

    def make_env(num_envs, device, seed, cfg):
        built.append(cfg)
        raise Built

    monkeypatch.setattr(nonprehensile.task.env, "make_env", make_env)
    ck = str(trained_12)
    commands = (
        ("eval", "--checkpoint", ck),
        ("eval", "--checkpoint", ck, "--noise", "--start-stage", "HT"),
        ("play", "--checkpoint", ck),
        ("eval", "--deploy-sim", "--checkpoint", ck, "--episodes", "1"),
    )
    for args in commands:
        result = invoke(*args, "--device", "cpu")
        assert isinstance(result.exception, Built), result.output
    plain, noisy, played, deploy_sim = built
    for cfg in built:
        assert cfg.control.action_scale == 12.0 and cfg.task.hover_steps == 200 and cfg.sim.robot == "iiwa14"
    for cfg in (plain, played, deploy_sim):  # training's noise off, every episode a throw
        assert cfg.observation.noise_scale == 0.0 and cfg.action_noise_std == 0.0 and cfg.mid_task_share == 0.0
    assert noisy.observation.noise_scale == 1.0 and noisy.action_noise_std > 0.0
    assert noisy.mid_task_share == 1.0 and noisy.mid_task_stages == (int(Stage.HOVER_AT_TARGET),)


def test_config_survives_the_checkpoint_round_trip(tmp_path):
    """Nested configs, tuples of tuples (the reward's weight overrides) and every changed field come back as they
    went in; a record without a field keeps its default, an unknown key is dropped."""
    from dataclasses import asdict, replace

    from nonprehensile.config import EnvConfig, config_from_dict, training_config

    cfg = training_config("iiwa14", mid_task_share=0.4, gamma=0.99)
    rows = (("catch", (1.0, 2.0, 0.0, 0.0, 0.0, 0.0)),)
    cfg = replace(cfg, control=replace(cfg.control, action_scale=12.0),
                  reward=replace(cfg.reward, weight_overrides=rows))  # fmt: skip
    train.save_atomic({"env_config": asdict(cfg)}, tmp_path / "c.pt")
    record = torch.load(tmp_path / "c.pt", weights_only=True)["env_config"]
    assert config_from_dict(EnvConfig, record) == cfg
    record = json.loads(json.dumps(record))  # lists where tuples were, as in a JSON file
    assert config_from_dict(EnvConfig, record) == cfg
    del record["task"]["hover_steps"]
    record["task"]["from_later_code"] = 1
    assert config_from_dict(EnvConfig, record).task == replace(cfg.task, hover_steps=EnvConfig().task.hover_steps)


def test_a_checkpoint_without_an_env_record_gets_what_train_ran_then():
    """The committed CPU checkpoint (format 1 before the env_config record): training_config for its robot and
    share; eval and play make that an evaluation."""
    from nonprehensile.config import training_config
    from nonprehensile.tools import evaluate

    path = Path(__file__).resolve().parents[1] / "docs" / "checkpoints" / "cpu9_share70_model_004761.pt"
    ckpt = train.read_checkpoint(path)
    assert "env_config" not in ckpt
    assert train.trained_env_config(ckpt) == training_config("iiwa7", mid_task_share=0.7, gamma=0.995)
    assert evaluate.checkpoint_env_config(ckpt) == evaluate.env_config(training_config("iiwa7", gamma=0.995))
