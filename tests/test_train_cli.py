"""`nonprehensile train` through typer: a smoke run on the toy env, resume, Ctrl-C, and bad input (one line on
stderr, a non-zero exit, nothing written). The last test runs the real env once it exists."""

from __future__ import annotations

import errno
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from test_export import absolute_paths
from test_runner import ToyReachEnv, one_torch_thread  # noqa: F401 (an autouse fixture)
from typer.testing import CliRunner

from nonprehensile import inputs, train
from nonprehensile.cli import app
from nonprehensile.layout import LAYOUT_VERSION
from nonprehensile.policies import Teacher
from nonprehensile.train import launch, lock
from nonprehensile.train import runner as runner_module

made: list[ToyReachEnv] = []


@pytest.fixture
def toy_env(monkeypatch):
    """Replace the task env with the toy env; record what the command asked for."""
    made.clear()

    def create_env(num_envs, device, seed, cfg, **kw):
        env = ToyReachEnv(num_envs, device=device, seed=seed, **kw)
        env.cfg, env.seed = cfg, seed
        env.robot, env.mid_task_share, env.gamma = cfg.sim.robot, cfg.mid_task_share, cfg.reward.gamma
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
    assert config["run"]["num_envs"] == 8 and config["ppo"]["gamma"] == 0.999
    assert config["run"]["commit"] == launch.source_commit()  # the code it ran (None from an installed wheel)
    assert made[0].num_envs == 8 and made[0].robot == "iiwa7" and made[0].closed
    ckpt = train.read_checkpoint(run_dir / "checkpoints" / "model_000002.pt")
    assert ckpt["iteration"] == 2 and ckpt["layout_version"] == LAYOUT_VERSION


@pytest.mark.skipif(subprocess.run(["git", "--version"], capture_output=True).returncode != 0, reason="no git")
def test_the_source_commit_is_the_checkouts_and_says_when_it_differs(tmp_path):
    def git(*args):
        return subprocess.run(["git", "-C", str(tmp_path), *args], capture_output=True, text=True, check=True).stdout

    assert launch.source_commit(tmp_path) is None  # not a checkout
    git("init", "-q")
    (tmp_path / "a.py").write_text("x = 1\n")
    git("add", "a.py")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q", "-m", "one")
    head = git("rev-parse", "HEAD").strip()
    assert launch.source_commit(tmp_path) == head
    (tmp_path / "b.py").write_text("untracked\n")
    assert launch.source_commit(tmp_path) == head  # an untracked file is not the code
    (tmp_path / "a.py").write_text("x = 2\n")
    assert launch.source_commit(tmp_path) == head + "+dirty"
    (tmp_path / "sub").mkdir()
    assert launch.source_commit(tmp_path / "sub") is None  # inside a checkout, but not its top


def test_train_defaults_to_few_worlds_on_the_cpu_with_a_warning(tmp_path, toy_env):
    result = invoke("--iterations", "1", "--log-dir", str(tmp_path), "--run-name", "cpu")
    assert result.exit_code == 0, result.output
    assert made[0].num_envs == inputs.CPU_DEFAULT_ENVS and str(made[0].device) == "cpu"
    assert "warning:" in result.stderr and "--envs" in result.stderr


def test_a_distillation_on_the_cpu_defaults_to_its_own_worlds_with_a_note(tmp_path, toy_env):
    assert invoke("--device", "cpu", "--envs", "8", "--iterations", "1", "--log-dir", str(tmp_path),
                  "--run-name", "a").exit_code == 0  # fmt: skip
    small = ("--set", "distill.iterations=1", "--set", "distill.updates_per_round=2")
    result = invoke("--device", "cpu", "--teacher", "a", "--iterations", "1", "--log-dir", str(tmp_path), *small)
    assert result.exit_code == 0, result.output
    assert made[-1].num_envs == inputs.CPU_DISTILL_ENVS
    assert f"distilling on the CPU with {inputs.CPU_DISTILL_ENVS} worlds" in result.output
    assert "warning:" not in result.stderr and "smoke run" not in result.output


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
        (("--envs", "999999999999", "--device", "cpu"), ("--envs 999,999,999,999", "memory", "free")),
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
    pytest.importorskip("nonprehensile.task.env", reason="nonprehensile.task.env is not written yet")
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
    assert made[0].mid_task_share == 0.6 and made[0].gamma == 0.999  # the shaping's γ is the learner's
    config = json.loads((tmp_path / "m" / "config.json").read_text())
    assert config["run"]["mid_task_share"] == 0.6 and config["env"]["mid_task_share"] == 0.6
    assert config["env"]["reward"]["gamma"] == 0.999 and config["env"]["observation"]["noise_scale"] == 1.0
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
    assert made[0].cfg.reward.potential_scale == 5.0 and config["env"]["reward"]["potential_scale"] == 5.0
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


def test_resume_keeps_the_runs_configuration_and_records_what_changes(tmp_path, toy_env):
    """Robot, worlds, overrides, save interval and runner fields come from the checkpoint; --envs, --save-interval,
    --iterations and --set may change and are printed and recorded; another robot is refused."""
    common = ("--device", "cpu", "--log-dir", str(tmp_path))
    sets = ("--set", "env.reward.potential_scale=5", "--set", "runner.print_interval=3")
    first = invoke(*common, "--run-name", "r14", "--robot", "iiwa14", "--envs", "8", "--iterations", "2",
                   "--save-interval", "1", *sets)  # fmt: skip
    assert first.exit_code == 0, first.output
    result = invoke(*common, "--resume", "r14", "--iterations", "3")
    assert result.exit_code == 0, result.output
    env = made[1]
    assert env.robot == "iiwa14" and env.num_envs == 8 and env.cfg.reward.potential_scale == 5.0
    assert env.cfg.observation.noise_scale == 1.0 and env.cfg.mid_task_share == 0.3  # still training's env
    names = sorted(p.name for p in (tmp_path / "r14" / "checkpoints").iterdir())
    assert names == ["model_000001.pt", "model_000002.pt", "model_000003.pt"]  # save interval 1 kept
    ckpt = train.read_checkpoint(tmp_path / "r14" / "checkpoints" / "model_000003.pt")
    assert ckpt["runner_config"]["save_interval"] == 1 and ckpt["runner_config"]["print_interval"] == 3
    assert ckpt["run"]["robot"] == "iiwa14" and ckpt["run"]["num_envs"] == 8
    assert ckpt["env_config"]["sim"]["robot"] == "iiwa14" and ckpt["env_config"]["reward"]["potential_scale"] == 5.0
    assert ckpt["run"]["overrides"] == ["env.reward.potential_scale=5", "runner.print_interval=3"]
    assert "configured as it was" not in result.output and "target_iterations 2 → 3" in result.output
    config = json.loads((tmp_path / "r14" / "config.json").read_text())
    assert config["resumed"][0]["changes"] == {"target_iterations": {"from": 2, "to": 3}}

    result = invoke(*common, "--resume", "r14", "--iterations", "4", "--envs", "4", "--save-interval", "2",
                    "--set", "env.reward.potential_scale=7")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert made[2].num_envs == 4 and made[2].cfg.reward.potential_scale == 7.0 and made[2].robot == "iiwa14"
    for said in ("num_envs 8 → 4", "runner.save_interval 1 → 2", "env.reward.potential_scale 5.0 → 7.0"):
        assert said in result.output, result.output
    changes = json.loads((tmp_path / "r14" / "config.json").read_text())["resumed"][1]["changes"]
    assert changes["num_envs"] == {"from": 8, "to": 4} and changes["runner.save_interval"] == {"from": 1, "to": 2}
    assert changes["env.reward.potential_scale"] == {"from": 5.0, "to": 7.0}
    ckpt = train.read_checkpoint(tmp_path / "r14" / "checkpoints" / "model_000004.pt")
    assert ckpt["run"]["overrides"][-1] == "env.reward.potential_scale=7"

    before = sorted(p.name for p in (tmp_path / "r14" / "checkpoints").iterdir())
    for refused, words in (
        (("--robot", "iiwa7"), ("--robot iiwa7", "iiwa14")),
        (("--set", "env.sim.robot=iiwa7"), ("env.sim.robot", "keeps its robot")),
        (("--set", "ppo.hidden_sizes=32,32"), ("another network",)),
    ):
        assert_one_line_error(invoke(*common, "--resume", "r14", "--iterations", "5", *refused), *words)
    assert sorted(p.name for p in (tmp_path / "r14" / "checkpoints").iterdir()) == before
    assert len(made) == 3  # nothing was built for the refused ones


def test_a_new_run_refuses_a_robot_override_that_contradicts_robot(tmp_path, toy_env):
    result = invoke("--device", "cpu", "--log-dir", str(tmp_path), "--robot", "iiwa7", "--set", "env.sim.robot=iiwa14")
    assert_one_line_error(result, "env.sim.robot=iiwa14", "--robot")
    result = invoke("--device", "cpu", "--envs", "8", "--iterations", "1", "--log-dir", str(tmp_path),
                    "--run-name", "s", "--set", "env.sim.robot=iiwa14")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert made[-1].robot == "iiwa14"
    assert train.read_checkpoint(tmp_path / "s" / "checkpoints" / "model_000001.pt")["run"]["robot"] == "iiwa14"


@pytest.mark.skipif(sys.platform != "linux", reason="/proc is Linux's")
def test_train_log_dir_that_cannot_hold_runs_is_one_line(tmp_path, toy_env):
    a_file = tmp_path / "afile"
    a_file.write_text("")
    for log_dir, words in ((a_file, ("--log-dir", "is a file")), (a_file / "sub", ("is a file",)),
                           (Path("/proc/nonprehensile-runs"), ("--log-dir", "cannot write in /proc"))):  # fmt: skip
        assert_one_line_error(invoke("--device", "cpu", "--log-dir", str(log_dir)), *words)
    assert not made and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_a_second_writer_of_a_run_folder_is_refused(tmp_path, toy_env):
    common = ("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path))
    assert invoke(*common, "--iterations", "1", "--run-name", "r").exit_code == 0
    assert not (tmp_path / "r" / lock.LOCK_NAME).exists()  # released at the end
    with lock.RunLock.acquire(tmp_path / "r", create=False):  # a train of this run still going
        result = invoke(*common, "--resume", "r", "--iterations", "2")
        assert_one_line_error(result, "in use by PID", str(os.getpid()), "one train writes to a run folder")
    assert len(made) == 1 and train.latest_checkpoint(tmp_path / "r").name == "model_000001.pt"
    # Two new runs of one name: the second finds the folder taken before it builds anything.
    with lock.RunLock.acquire(tmp_path / "n", create=True):
        assert_one_line_error(invoke(*common, "--iterations", "1", "--run-name", "n"), "already exists")
    assert len(made) == 1 and not (tmp_path / "n").exists()  # the holder made nothing, and left nothing


def test_a_lock_left_by_a_killed_run_is_taken_over(tmp_path, toy_env):
    run_dir = tmp_path / "r"
    assert invoke("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path), "--iterations", "1",
                  "--run-name", "r").exit_code == 0  # fmt: skip
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from nonprehensile.train.lock import RunLock; "
                               "RunLock.acquire(sys.argv[1], create=False); print('held', flush=True); "
                               "time.sleep(60)", str(run_dir)], stdout=subprocess.PIPE, text=True)  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        assert_one_line_error(invoke("--log-dir", str(tmp_path), "--resume", "r", "--iterations", "2"),
                              f"PID {holder.pid}")  # fmt: skip
    finally:
        holder.kill()  # kill -9: no release, the lock file stays
        holder.wait()
    assert json.loads((run_dir / lock.LOCK_NAME).read_text())["pid"] == holder.pid
    result = invoke("--log-dir", str(tmp_path), "--resume", "r", "--iterations", "2")
    assert result.exit_code == 0, result.output
    assert "locked by a run that is gone" in result.output and str(holder.pid) in result.output
    assert train.latest_checkpoint(run_dir).name == "model_000002.pt" and not (run_dir / lock.LOCK_NAME).exists()


def test_without_flock_the_pid_tells_a_stale_lock(tmp_path, monkeypatch):
    """File systems without flock (some network ones): the holder's PID on this host decides."""

    def no_flock(fd, op):
        raise OSError(errno.ENOLCK, "No locks available")

    monkeypatch.setattr(lock.fcntl, "flock", no_flock)
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    record = {"pid": os.getpid(), "host": socket.gethostname(), "started": "now"}
    (run_dir / lock.LOCK_NAME).write_text(json.dumps(record))
    with pytest.raises(lock.RunFolderBusyError, match=f"PID {os.getpid()}"):
        lock.RunLock.acquire(run_dir, create=False)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    (run_dir / lock.LOCK_NAME).write_text(json.dumps({**record, "pid": dead.pid}))
    with lock.RunLock.acquire(run_dir, create=False) as held:
        assert held.stale["pid"] == dead.pid
        assert json.loads((run_dir / lock.LOCK_NAME).read_text())["pid"] == os.getpid()
    (run_dir / lock.LOCK_NAME).write_text(json.dumps({**record, "host": "elsewhere"}))
    with pytest.raises(lock.RunFolderBusyError, match="on elsewhere"):  # another host's PID cannot be told
        lock.RunLock.acquire(run_dir, create=False)


def test_the_lock_is_released_and_a_new_folder_removed_when_the_env_fails(tmp_path, monkeypatch):
    from nonprehensile.config import ConfigError

    def bad_env(*args, **kwargs):
        assert (tmp_path / "x" / lock.LOCK_NAME).is_file()  # taken before the env is built
        raise ConfigError("task.ball_radius: 0.05 differs from the robot model's 0.04")

    monkeypatch.setattr(launch, "create_env", bad_env)
    result = invoke("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path), "--run-name", "x")
    assert_one_line_error(result, "task.ball_radius")
    assert not (tmp_path / "x").exists()


class SigtermEnv(ToyReachEnv):
    """Sends its process a SIGTERM (a scheduler's kill) at step ``sigterm_at``."""

    sigterm_at = 0

    def step(self, actions):
        if self.steps_taken + 1 == self.sigterm_at:
            os.kill(os.getpid(), signal.SIGTERM)
        return super().step(actions)


def test_sigterm_exits_143_inside_the_loop_and_before_it(tmp_path, monkeypatch):
    def sigterm_env(num_envs, device, seed, cfg):
        env = SigtermEnv(num_envs, device=device, seed=seed)
        env.sigterm_at = 30  # in the second iteration
        return env

    monkeypatch.setattr(launch, "create_env", sigterm_env)
    result = invoke("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path), "--run-name", "t")
    assert result.exit_code == 143, result.output
    assert "interrupted at iteration 1" in result.output and "Traceback" not in result.output
    assert (tmp_path / "t" / "checkpoints" / "model_000001.pt").is_file()
    assert not (tmp_path / "t" / lock.LOCK_NAME).exists()

    def killed_while_building(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)  # compiling kernels, say
        raise AssertionError("SIGTERM did not stop the build")

    monkeypatch.setattr(launch, "create_env", killed_while_building)
    result = invoke("--envs", "8", "--device", "cpu", "--log-dir", str(tmp_path), "--run-name", "b")
    assert result.exit_code == 143, result.output
    assert "SIGTERM before training started" in result.stderr and "Traceback" not in result.output
    assert not (tmp_path / "b").exists()  # the lock released, the empty folder gone
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_resumed_teacher_run_prints_and_records_its_distillation_changes(tmp_path, toy_env, monkeypatch):
    monkeypatch.setattr(runner_module, "make_teacher", lambda name, env: lambda obs: env.desired().clamp(-1, 1))
    common = ("--device", "cpu", "--log-dir", str(tmp_path), "--envs", "8")
    small = ("--set", "distill.iterations=1", "--set", "distill.updates_per_round=2")
    first = invoke(*common, "--run-name", "t", "--teacher", "expert", "--iterations", "1", *small)
    assert first.exit_code == 0, first.output
    result = invoke(*common, "--resume", "t", "--iterations", "2", "--set", "distill.bc_coef=5")
    assert result.exit_code == 0, result.output
    assert "distill.bc_coef 1.0 → 5.0" in result.output, result.output
    changes = json.loads((tmp_path / "t" / "config.json").read_text())["resumed"][0]["changes"]
    assert changes["distill.bc_coef"] == {"from": 1.0, "to": 5.0}


def test_the_experts_gains_are_set_recorded_and_kept_by_a_resume(tmp_path, toy_env, monkeypatch):
    taught = []

    def teacher_of(teacher, env):
        taught.append(teacher)
        return lambda obs: env.desired().clamp(-1, 1)

    monkeypatch.setattr(runner_module, "make_teacher", teacher_of)
    common = ("--device", "cpu", "--log-dir", str(tmp_path), "--envs", "8")
    small = ("--set", "distill.iterations=1", "--set", "distill.updates_per_round=2")
    gains = ("--set", "expert.ball_kp=5")
    pure = invoke(*common, "--run-name", "p", "--iterations", "1", *gains)
    assert_one_line_error(pure, "only a run with --teacher expert")
    first = invoke(*common, "--run-name", "t", "--teacher", "expert", "--iterations", "1", *small, *gains)
    assert first.exit_code == 0, first.output
    assert taught[-1].expert.ball_kp == 5.0
    record = train.read_checkpoint(tmp_path / "t" / "checkpoints" / "model_000001.pt")["distill"]
    assert record["expert"]["ball_kp"] == 5.0 and Teacher.from_record(record).expert.ball_kp == 5.0
    again = invoke(*common, "--resume", "t", "--iterations", "2")
    assert again.exit_code == 0, again.output
    assert taught[-1].expert.ball_kp == 5.0  # the recorded gains, not the defaults
    assert_one_line_error(invoke(*common, "--resume", "t", "--iterations", "3", *gains), "keeps its teacher's gains")


def test_students_teach_by_the_mean_of_their_actors_and_a_resume_checks_they_are_the_same(tmp_path, toy_env):
    common = ("--device", "cpu", "--log-dir", str(tmp_path), "--envs", "8")
    small = ("--set", "distill.iterations=1", "--set", "distill.updates_per_round=2")
    for seed, name in ((1, "a"), (2, "b")):
        assert invoke(*common, "--run-name", name, "--iterations", "1", "--seed", str(seed)).exit_code == 0
    result = invoke(*common, "--run-name", "s", "--teacher", "a,b", "--iterations", "1", *small)
    assert result.exit_code == 0, result.output
    files = [tmp_path / name / "checkpoints" / "model_000001.pt" for name in ("a", "b")]
    ckpt = train.read_checkpoint(tmp_path / "s" / "checkpoints" / "model_000001.pt")
    record = ckpt["distill"]
    # the students from the run folder: a checkpoint leaves the machine, and names none of its folders
    assert record["teacher"] == "../a/checkpoints/model_000001.pt,../b/checkpoints/model_000001.pt"
    assert ckpt["run"]["teacher"] == record["teacher"] and not absolute_paths(ckpt), absolute_paths(ckpt)
    assert len(set(record["teacher_sha256"])) == 2  # two different students, each file's own hash

    students = Teacher.from_record(record, tmp_path / "s")
    assert students.files == tuple(f.resolve() for f in files) and students.describe() == "the mean of 2 students"
    teacher = runner_module.make_teacher(students, ToyReachEnv(4))
    obs = torch.randn(16, 52)
    actors = [train.load_policy(f) for f in files]
    torch.testing.assert_close(teacher(obs), (actors[0](obs) + actors[1](obs)) / 2)
    assert not torch.allclose(actors[0](obs), actors[1](obs))

    moved = tmp_path / "a.pt"
    files[0].rename(moved)
    gone = invoke(*common, "--resume", "s", "--iterations", "2")
    assert_one_line_error(gone, "no such checkpoint", "--teacher may name its students' files where they are now")
    there = invoke(*common, "--resume", "s", "--iterations", "2", "--teacher", f"{moved},b")
    assert there.exit_code == 0, there.output
    config = json.loads((tmp_path / "s" / "config.json").read_text())
    assert config["resumed"][-1]["checkpoint"] == "checkpoints/model_000001.pt"
    resumed = train.read_checkpoint(tmp_path / "s" / "checkpoints" / "model_000002.pt")
    assert resumed["distill"]["teacher"] == "../a.pt,../b/checkpoints/model_000001.pt"
    again = invoke(*common, "--resume", "s", "--iterations", "3")  # found from the run folder, where it was moved
    assert again.exit_code == 0, again.output
    files[1].write_bytes(moved.read_bytes())  # b's file now holds another student
    other = invoke(*common, "--resume", "s", "--iterations", "4", "--teacher", f"{moved},b")
    assert_one_line_error(other, "not the students the run learnt from")
    assert_one_line_error(invoke(*common, "--run-name", "x", "--teacher", "nosuch"), "--teacher 'nosuch'")
    assert_one_line_error(invoke(*common, "--run-name", "y", "--teacher", "a,"), "an empty name")
    assert_one_line_error(invoke(*common, "--run-name", "z", "--teacher", "expert,x.pt"), "'expert' is a scripted")
