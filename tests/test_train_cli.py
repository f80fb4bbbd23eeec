"""`nonprehensile train` through typer: a smoke run on the toy env, resume, Ctrl-C, and bad input (one line on
stderr, a non-zero exit, nothing written). The last test runs the real env once it exists."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_runner import ToyReachEnv, one_torch_thread  # noqa: F401 (an autouse fixture)
from typer.testing import CliRunner

from nonprehensile import train
from nonprehensile.cli import app
from nonprehensile.config import training_config
from nonprehensile.layout import LAYOUT_VERSION
from nonprehensile.train import launch

made: list[ToyReachEnv] = []


@pytest.fixture
def toy_env(monkeypatch):
    """Replace the task env with the toy env; record what the command asked for."""
    made.clear()

    def create_env(num_envs, device, seed, robot, mid_task_share=0.0, gamma=0.995, env_overrides=(), **kw):
        env = ToyReachEnv(num_envs, device=device, seed=seed, **kw)
        env.env_overrides = env_overrides
        env.robot, env.seed, env.mid_task_share, env.gamma = robot, seed, mid_task_share, gamma
        env.cfg = training_config(robot, mid_task_share=mid_task_share, gamma=gamma)  # what config.json records
        made.append(env)
        return env

    monkeypatch.setattr(launch, "create_env", create_env)
    return create_env


def invoke(*args: str):
    return CliRunner().invoke(app, ["train", *args])


def assert_one_line_error(result, *words: str) -> None:
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    for w in words:
        assert w in lines[0], lines[0]
    assert "Traceback" not in result.output


def test_train_smoke_writes_checkpoints_config_and_events(tmp_path, toy_env):
    result = invoke("--envs", "8", "--iterations", "2", "--device", "cpu", "--log-dir", str(tmp_path))
    assert result.exit_code == 0, result.output
    (run_dir,) = tmp_path.iterdir()
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["model_000002.pt"]
    assert list(run_dir.glob("events.out.tfevents.*"))
    config = json.loads((run_dir / "config.json").read_text())
    assert config["run"]["num_envs"] == 8 and config["ppo"]["gamma"] == 0.995
    assert made[0].num_envs == 8 and made[0].robot == "iiwa7" and made[0].closed
    ckpt = train.read_checkpoint(run_dir / "checkpoints" / "model_000002.pt")
    assert ckpt["iteration"] == 2 and ckpt["layout_version"] == LAYOUT_VERSION


def test_train_defaults_to_few_worlds_on_the_cpu_with_a_warning(tmp_path, toy_env):
    result = invoke("--iterations", "1", "--log-dir", str(tmp_path), "--run-name", "cpu")
    assert result.exit_code == 0, result.output
    assert made[0].num_envs == train.CPU_DEFAULT_ENVS and str(made[0].device) == "cpu"
    assert "warning:" in result.stderr and "--envs" in result.stderr


def test_train_resume_continues_the_run(tmp_path, toy_env):
    common = ("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path))
    assert invoke(*common, "--iterations", "2", "--run-name", "r", "--save-interval", "1").exit_code == 0
    result = invoke(*common, "--resume", "r", "--iterations", "3")
    assert result.exit_code == 0, result.output
    names = sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir())
    assert names == ["model_000001.pt", "model_000002.pt", "model_000003.pt"]
    config = json.loads((tmp_path / "r" / "config.json").read_text())
    assert config["resumed"][0]["from_iteration"] == 2
    assert made[1].seed == 1 + 2  # the resumed run does not replay the first throws
    # Already at the target: refused, nothing written.
    before = sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir())
    assert_one_line_error(invoke(*common, "--resume", "r"), "already completed 3")
    assert sorted(p.name for p in (tmp_path / "r" / "checkpoints").iterdir()) == before
    # Resuming from a checkpoint file into a new run folder.
    ckpt = tmp_path / "r" / "checkpoints" / "model_000001.pt"
    result = invoke(*common, "--resume", str(ckpt), "--run-name", "branch", "--iterations", "2")
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in (tmp_path / "branch" / "checkpoints").iterdir()) == ["model_000002.pt"]


def test_train_ctrl_c_writes_a_checkpoint_and_exits_cleanly(tmp_path, toy_env, monkeypatch):
    monkeypatch.setattr(launch, "create_env", lambda *a, **_: toy_env(*a, interrupt_at=30))  # iteration 2 of 24 steps
    result = invoke("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path), "--run-name", "c")
    assert result.exit_code == 130, result.output
    assert "Traceback" not in result.output and "interrupted at iteration 1" in result.output
    assert (tmp_path / "c" / "checkpoints" / "model_000001.pt").is_file()


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--envs", "0"), ("--envs",)),
        (("--envs", "-3"), ("--envs",)),
        (("--iterations", "0"), ("--iterations",)),
        (("--device", "tpu:0"), ("unknown device",)),
        (("--device", "cuda:7"), ("cuda:7",)),
        (("--robot", "ur5"), ("ur5", "iiwa7")),
        (("--run-name", "a/b"), ("--run-name",)),
        (("--resume", "no-such-run"), ("no-such-run",)),
    ],
)
def test_train_bad_input_is_one_line_and_writes_nothing(tmp_path, toy_env, args, words):
    log_dir = tmp_path / "runs"
    assert_one_line_error(invoke("--log-dir", str(log_dir), *args), *words)
    assert not log_dir.exists() and not made


def test_train_refuses_corrupt_and_foreign_checkpoints(tmp_path, toy_env):
    corrupt = tmp_path / "model_000005.pt"
    corrupt.write_bytes(b"\x00garbage")
    log_dir = tmp_path / "runs"
    result = invoke("--log-dir", str(log_dir), "--resume", str(corrupt))
    assert_one_line_error(result, "not a readable checkpoint")
    assert len(result.stderr) < 200  # not PyTorch's paragraph
    pickled = tmp_path / "pickled.pt"
    torch.save({"format": "nonprehensile-ppo", "extra": ToyReachEnv}, pickled)  # a class: refused by weights_only
    result = invoke("--log-dir", str(log_dir), "--resume", str(pickled))
    assert_one_line_error(result, "not a readable checkpoint")
    assert len(result.stderr) < 200
    empty_run = log_dir / "empty"
    empty_run.mkdir(parents=True)
    assert_one_line_error(invoke("--log-dir", str(log_dir), "--resume", "empty"), "holds no checkpoint")

    ok = invoke("--envs", "8", "--device", "cpu", "--iterations", "1", "--log-dir", str(log_dir), "--run-name", "ok")
    assert ok.exit_code == 0, ok.output
    path = log_dir / "ok" / "checkpoints" / "model_000001.pt"
    ckpt = torch.load(path, weights_only=True)
    ckpt["layout_version"] = "v0-48"
    old = tmp_path / "old.pt"
    torch.save(ckpt, old)
    assert_one_line_error(invoke("--log-dir", str(log_dir), "--resume", str(old)), "layout v0-48")
    assert_one_line_error(invoke("--log-dir", str(log_dir), "--run-name", "ok"), "already exists")
    assert sorted(p.name for p in log_dir.iterdir()) == ["empty", "ok"]


def test_train_with_the_real_env(tmp_path):
    pytest.importorskip("nonprehensile.env", reason="nonprehensile.env is not written yet")
    result = invoke(
        "--envs", "8", "--iterations", "2", "--device", "cpu", "--log-dir", str(tmp_path), "--run-name", "e"
    )
    assert result.exit_code == 0, result.output
    assert (tmp_path / "e" / "checkpoints" / "model_000002.pt").is_file()
    assert list((tmp_path / "e").glob("events.out.tfevents.*"))


def test_train_curriculum_share_and_env_config_are_recorded(tmp_path, toy_env):
    common = ("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path))
    result = invoke(*common, "--iterations", "1", "--run-name", "m", "--mid-task-share", "0.6")
    assert result.exit_code == 0, result.output
    assert made[0].mid_task_share == 0.6 and made[0].gamma == 0.995  # the shaping's γ is the learner's
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    assert config["run"]["mid_task_share"] == 0.6 and config["env"]["mid_task_share"] == 0.6
    assert config["env"]["reward"]["gamma"] == 0.995 and config["env"]["observation"]["noise_scale"] == 1.0
    assert invoke(*common, "--resume", "m", "--iterations", "2").exit_code == 0
    assert made[1].mid_task_share == 0.6  # a resumed run keeps its curriculum
    result = invoke(*common, "--iterations", "1", "--run-name", "s", "--mid-task-share", "0.6",
                    "--set", "env.mid_task_share=0.4")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert made[2].mid_task_share == 0.4  # --set is applied last, and what runs is recorded
    assert json.loads((tmp_path / "s" / "config.json").read_text())["run"]["mid_task_share"] == 0.4


def test_a_checkpoint_from_before_session_5_resumes_with_its_curriculum(tmp_path, toy_env):
    """The committed CPU checkpoint keeps its share (0.7) in runner_config, where runs before session 5 did."""
    ckpt = Path(__file__).resolve().parents[1] / "docs" / "checkpoints" / "cpu9_share70_model_004761.pt"
    assert train.read_checkpoint(ckpt)["runner_config"]["mid_task_share"] == 0.7
    result = invoke("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path), "--resume", str(ckpt),
                    "--run-name", "old", "--iterations", "4762")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert made[-1].mid_task_share == 0.7


def test_train_refuses_a_curriculum_share_outside_0_1(tmp_path, toy_env):
    result = invoke("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path), "--mid-task-share", "1.5")
    assert_one_line_error(result, "mid_task_share")


def test_a_config_error_from_the_env_is_one_line(tmp_path, monkeypatch):
    """A ConfigError raised while the env is built (not by a flag check) still reaches the user as one line."""
    from nonprehensile.config import ConfigError

    def bad_env(*args, **kwargs):
        raise ConfigError("task.ball_radius: 0.05 differs from the robot model's 0.04")

    monkeypatch.setattr(launch, "create_env", bad_env)
    result = invoke("--envs", "8", "--device", "cpu", "--iterations", "1", "--log-dir", str(tmp_path))
    assert_one_line_error(result, "task.ball_radius")


def test_train_set_overrides_configs_and_records_them(tmp_path, toy_env):
    common = ("--envs", "8", "--device", "cpu", "--iterations", "1", "--log-dir", str(tmp_path))
    sets = ("--set", "ppo.init_std=0.2", "--set", "ppo.std_bounds=0.05,0.3", "--set", "env.reward.potential_scale=5")
    result = invoke(*common, "--run-name", "s", *sets)
    assert result.exit_code == 0, result.output
    config = json.loads((tmp_path / "s" / "config.json").read_text())
    assert config["ppo"]["init_std"] == 0.2 and config["ppo"]["std_bounds"] == [0.05, 0.3]
    assert made[0].env_overrides == (("reward.potential_scale", "5"),)
    for bad, words in (
        ("ppo.init_stdd=0.3", "unknown field"),
        ("ppo.init_std=abc", "not a valid float"),
        ("ppo.init_std=2.0", "std_bounds"),  # validated after the change
        ("env.reward=1", "a section"),
        ("env.reward.nope=1", "unknown field"),
        ("robot.x=1", "unknown section"),
        ("init_std=0.3", "section.field=value"),
    ):
        assert_one_line_error(invoke(*common, "--set", bad), words)
