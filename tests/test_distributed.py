"""Data-parallel training on the CPU: two gloo ranks (spawned processes, the torchrun environment variables set
by hand) train the toy env through ``train.train``, the code path of ``nonprehensile train`` under torchrun;
their collectives against single-process references; the merged statistics; the ``--gpus`` launcher's command
line (nothing launched)."""

from __future__ import annotations

import functools
import io
import os
import signal
import socket
import sys
import time
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp
from rich.console import Console
from test_runner import SMALL, ToyReachEnv, one_torch_thread  # noqa: F401 (an autouse fixture)
from typer.testing import CliRunner

from nonprehensile import train
from nonprehensile.cli import app
from nonprehensile.train import distributed, launch
from nonprehensile.train import runner as train_runner
from nonprehensile.train.distributed import Distributed
from nonprehensile.train.metrics import merge_rank_stats

ENVS, ITERATIONS, SEED = 8, 2, 3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _spawn(fn, world_size: int, *args, timeout_s: float = 120.0) -> None:
    """``fn(rank, world_size, port, *args)`` in ``world_size`` fresh processes; a failure in one is raised here."""
    ctx = mp.start_processes(fn, args=(world_size, _free_port(), *args), nprocs=world_size, join=False,
                             start_method="spawn")  # fmt: skip
    deadline = time.monotonic() + timeout_s
    while not ctx.join(timeout=1.0):
        if time.monotonic() > deadline:
            for p in ctx.processes:
                p.kill()
            pytest.fail(f"{world_size} ranks did not finish in {timeout_s} s")


def _become_rank(rank: int, world_size: int, port: int) -> None:
    """What torchrun gives each process, on the loopback interface."""
    import warp as wp

    wp.config.quiet = True
    torch.set_num_threads(1)
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world_size))
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    os.environ.setdefault("GLOO_SOCKET_IFNAME", "lo")


def toy_env(num_envs, device, seed, cfg=None):
    env = ToyReachEnv(num_envs, device=device, seed=seed)
    env.seed = seed
    return env


class CtrlCEnv(ToyReachEnv):
    """Sends its process a SIGINT (a Ctrl-C that reached this rank only) at step ``sigint_at``."""

    sigint_at = 0

    def step(self, actions):
        if self.steps_taken + 1 == self.sigint_at:
            os.kill(os.getpid(), signal.SIGINT)
        return super().step(actions)


def ctrl_c_env(num_envs, device, seed, cfg=None, sigint_at=0):
    env = CtrlCEnv(num_envs, device=device, seed=seed)
    env.sigint_at = sigint_at
    return env


def _train_rank(rank: int, world_size: int, port: int, out: str, iterations: int = ITERATIONS, sigint_at=None):
    _become_rank(rank, world_size, port)
    factory = toy_env if sigint_at is None or rank != 1 else functools.partial(ctrl_c_env, sigint_at=sigint_at)
    out = Path(out)
    writes: list[str] = []
    made: list[train.Runner] = []
    save_atomic, write_json = train_runner.save_atomic, launch.write_json_atomic
    train_runner.save_atomic = lambda obj, path: (writes.append(str(path)), save_atomic(obj, path))[1]
    launch.write_json_atomic = lambda obj, path: (writes.append(str(path)), write_json(obj, path))[1]

    class RecordedRunner(train.Runner):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            made.append(self)

    launch.Runner = RecordedRunner
    console = io.StringIO()
    options = train.TrainOptions(
        envs=ENVS,
        device="cpu",
        iterations=iterations,
        seed=SEED,
        run_name="dist",
        log_root=out / "runs",
        save_interval=1,
        ppo_cfg=SMALL,
    )
    result = train.train(options, env_factory=factory, console=Console(file=console, width=200))
    (r,) = made
    torch.save(
        {
            "interrupted": result.interrupted,
            "model": r.algo.policy.state_dict(),
            "optimizer": [opt.state_dict() for opt in r.algo.optimizers],
            "learning_rate": r.algo.learning_rate,
            "entropy_coef": r.algo.entropy_coef,
            "iteration": result.iteration,
            "env_seed": getattr(r.env, "seed", None),
            "first_target": r.env.target[0].clone(),
            "writes": writes,
            "console": console.getvalue(),
            "stats": result.stats,
        },
        out / f"rank{rank}.pt",
    )


@pytest.fixture(scope="module")
def two_rank_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    _spawn(_train_rank, 2, str(out))
    ranks = [torch.load(out / f"rank{r}.pt", weights_only=False) for r in range(2)]
    return out, ranks


def test_two_ranks_end_identical_and_only_rank_0_writes(two_rank_run):
    out, (r0, r1) = two_rank_run
    assert r0["iteration"] == r1["iteration"] == ITERATIONS
    assert r0["model"].keys() == r1["model"].keys()
    for key in r0["model"]:
        assert torch.equal(r0["model"][key], r1["model"][key]), key
    states = [[st for opt in r["optimizer"] for st in opt["state"].values()] for r in (r0, r1)]
    for s0, s1 in zip(*states, strict=True):
        assert torch.equal(s0["exp_avg"], s1["exp_avg"]) and torch.equal(s0["exp_avg_sq"], s1["exp_avg_sq"])
    assert r0["learning_rate"] == r1["learning_rate"] and r0["entropy_coef"] == r1["entropy_coef"]
    assert r0["stats"] == r1["stats"]  # the merged statistics

    # Each rank its own worlds: seeds offset by 1000 · rank, so their throws differ.
    assert (r0["env_seed"], r1["env_seed"]) == (SEED, SEED + distributed.RANK_SEED_STRIDE)
    assert not torch.equal(r0["first_target"], r1["first_target"])

    # Rank 0 alone writes and prints.
    assert r1["writes"] == [] and r1["console"] == ""
    assert any(w.endswith("model_000002.pt") for w in r0["writes"]) and "run folder" in r0["console"]
    (run_dir,) = (out / "runs").iterdir()
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == ["model_000001.pt", "model_000002.pt"]
    assert len(list(run_dir.glob("events.out.tfevents.*"))) == 1

    ckpt = train.read_checkpoint(run_dir / "checkpoints" / "model_000002.pt")
    for key in r0["model"]:
        assert torch.equal(ckpt["model"][key], r1["model"][key]), key
    assert ckpt["env_steps"] == ITERATIONS * SMALL.steps_per_env * ENVS * 2  # the worlds of both ranks
    assert ckpt["run"]["ranks"] == 2 and ckpt["run"]["num_envs"] == ENVS


def test_ctrl_c_on_one_rank_stops_every_rank_at_the_same_iteration(tmp_path):
    _spawn(_train_rank, 2, str(tmp_path), 5, SMALL.steps_per_env + 3)  # rank 1, during the second rollout
    r0, r1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in range(2))
    assert r0["interrupted"] and r1["interrupted"]
    assert r0["iteration"] == r1["iteration"] == 2  # the iteration it came in was finished, on both
    for key in r0["model"]:
        assert torch.equal(r0["model"][key], r1["model"][key]), key
    assert "interrupted at iteration 2" in r0["console"] and r1["console"] == ""
    ckpt = train.read_checkpoint(tmp_path / "runs" / "dist" / "checkpoints" / "model_000002.pt")
    assert ckpt["iteration"] == 2 and ckpt["target_iterations"] == 5


def test_resume_on_one_rank_continues_the_two_rank_run(two_rank_run, tmp_path):
    out, (r0, _) = two_rank_run
    resumed_from = out / "runs" / "dist" / "checkpoints" / "model_000002.pt"
    options = train.TrainOptions(
        envs=ENVS, device="cpu", iterations=ITERATIONS + 1, resume=str(resumed_from), run_name="one", log_root=tmp_path
    )
    result = train.train(options, env_factory=toy_env, console=Console(file=io.StringIO()))
    assert result.iteration == ITERATIONS + 1 and result.checkpoint.name == "model_000003.pt"
    ckpt = train.read_checkpoint(result.checkpoint)
    assert ckpt["env_steps"] == ITERATIONS * SMALL.steps_per_env * ENVS * 2 + SMALL.steps_per_env * ENVS
    assert ckpt["run"]["ranks"] == 1
    assert any(not torch.equal(ckpt["model"][k], r0["model"][k]) for k in r0["model"])  # it trained on from there


def _collectives_rank(rank: int, world_size: int, port: int, out: str) -> None:
    _become_rank(rank, world_size, port)
    dist = Distributed.from_environment()
    dist.init_process_group("cpu")
    try:
        gen = torch.Generator().manual_seed(rank)
        x = torch.randn(50 + 30 * rank, generator=gen) * (1 + rank) + rank  # unequal sizes and moments
        mean, std = dist.mean_std(x)
        layer = torch.nn.Linear(3, 2)
        dist.broadcast_module_(layer)
        layer(torch.randn(4, 3, generator=gen)).square().sum().backward()
        grads = [p.grad.clone() for p in layer.parameters()]
        extra = dist.average_gradients_(list(layer.parameters()), torch.tensor(float(rank)), torch.tensor(2.0 * rank))
        averaged = [p.grad for p in layer.parameters()]
        gathered = dist.all_gather({"rank": rank})
        record = {"x": x, "mean": mean, "std": std, "grads": grads, "averaged": averaged, "extra": extra}
        torch.save({**record, "gathered": gathered}, Path(out) / f"c{rank}.pt")
    finally:
        dist.close()


def test_collectives_match_single_process_references(tmp_path):
    _spawn(_collectives_rank, 2, str(tmp_path))
    c0, c1 = (torch.load(tmp_path / f"c{r}.pt", weights_only=False) for r in range(2))
    both = torch.cat((c0["x"], c1["x"]))
    for c in (c0, c1):
        torch.testing.assert_close(c["mean"], both.mean())
        torch.testing.assert_close(c["std"], both.std())
        for g0, g1, avg in zip(c0["grads"], c1["grads"], c["averaged"], strict=True):
            torch.testing.assert_close(avg, (g0 + g1) / 2)
        torch.testing.assert_close(c["extra"], torch.tensor([0.5, 1.0]))
        assert c["gathered"] == [{"rank": 0}, {"rank": 1}]
    assert not torch.equal(c0["grads"][0], c1["grads"][0])  # the ranks' own gradients did differ


def test_merge_rank_stats_by_kind():
    keys = ("episode/finished", "success", "termination/far", "perf/steps_per_s", "perf/learn_s")
    rank0 = dict(zip(keys, (2.0, 1.0, 3.0, 100.0, 0.5), strict=True))
    rank1 = dict(zip(keys, (6.0, 0.5, 1.0, 120.0, 0.75), strict=True))
    rank0.update({"policy/learning_rate": 1e-3, "loss/value": 1.0, "reward/reach": 0.25})
    rank1.update({"policy/learning_rate": 1e-3, "loss/value": 3.0, "throw/closest_approach_m": 0.1})
    merged = merge_rank_stats([rank0, rank1])
    assert merged["episode/finished"] == 8.0 and merged["termination/far"] == 4.0
    assert merged["perf/steps_per_s"] == 220.0 and merged["perf/learn_s"] == 0.75
    assert merged["success"] == pytest.approx((2 * 1.0 + 6 * 0.5) / 8)  # weighted by the episodes finished
    assert merged["loss/value"] == 2.0 and merged["policy/learning_rate"] == 1e-3
    assert merged["reward/reach"] == 0.25 and merged["throw/closest_approach_m"] == 0.1  # the ranks that have it
    assert merge_rank_stats([rank0]) == rank0


class FakePopen:
    calls: list[tuple[list[str], dict]] = []
    returncode = 0

    def __init__(self, cmd, env):
        FakePopen.calls.append((cmd, env))

    def wait(self) -> int:
        return FakePopen.returncode


@pytest.fixture
def fake_launch(monkeypatch):
    FakePopen.calls, FakePopen.returncode = [], 0
    monkeypatch.setattr(distributed.subprocess, "Popen", FakePopen)
    monkeypatch.setattr(distributed, "_cuda_device_count", lambda: 2)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    monkeypatch.setenv("NCCL_NVLS_ENABLE", "1")  # the launcher must turn it off again
    return FakePopen


def test_gpus_launches_torchrun_with_the_same_flags(fake_launch, tmp_path):
    args = [
        "train",
        "--gpus",
        "2",
        "--envs",
        "4096",
        "--iterations",
        "10",
        "--run-name",
        "r",
        "--log-dir",
        str(tmp_path),
    ]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    ((cmd, env),) = fake_launch.calls
    assert cmd == [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                   "-m", "nonprehensile.cli", "train", "--envs", "4096", "--iterations", "10", "--run-name", "r",
                   "--log-dir", str(tmp_path)]  # fmt: skip
    assert env["NCCL_NVLS_ENABLE"] == "0" and env["TORCH_SYMM_MEM_DISABLE_MULTICAST"] == "1"
    assert not tmp_path.exists() or not any(tmp_path.iterdir())  # the launcher itself writes nothing

    sets = ["--set", "ppo.init_std=0.3", "--set", "runner.save_interval=7"]
    assert CliRunner().invoke(app, ["train", "--gpus", "2", *sets, "--log-dir", str(tmp_path)]).exit_code == 0
    cmd = fake_launch.calls[-1][0]
    start = cmd.index("--set")
    assert cmd[start : start + len(sets)] == sets  # a repeatable option goes on once per value, in order

    fake_launch.returncode = 130  # the ranks' exit code comes back (Ctrl-C)
    assert CliRunner().invoke(app, ["train", "--gpus", "2", "--device", "cuda"]).exit_code == 130
    assert "--device" in fake_launch.calls[-1][0] and "--gpus" not in fake_launch.calls[-1][0]


@pytest.mark.parametrize(
    ("args", "env", "words"),
    [
        (("--gpus", "4"), {}, ("--gpus 4", "2 CUDA device")),
        (("--gpus", "0"), {}, ("at least 1",)),
        (("--gpus", "2", "--device", "cuda:1"), {}, ("cuda:LOCAL_RANK",)),
        (("--gpus", "2"), {"WORLD_SIZE": "2"}, ("under torchrun",)),
        (("--gpus", "2", "--resume", "no-such-run"), {}, ("no-such-run",)),  # checked before torchrun starts
        (("--gpus", "2", "--envs", "0"), {}, ("--envs",)),
    ],
)
def test_gpus_refuses_what_cannot_work(fake_launch, monkeypatch, args, env, words):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    result = CliRunner().invoke(app, ["train", *args])
    assert result.exit_code == 2, result.output
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: ") and all(w in line for w in words), line
    assert fake_launch.calls == []


def test_torchrun_rank_refuses_an_explicit_cuda_index(monkeypatch, tmp_path):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "0")
    with pytest.raises(train.TrainSetupError, match="cuda:LOCAL_RANK"):
        train.train(train.TrainOptions(device="cuda:1", log_root=tmp_path), env_factory=toy_env)
    monkeypatch.setenv("RANK", "1")  # another rank: stops without a message of its own
    with pytest.raises(distributed.QuietExit):
        train.train(train.TrainOptions(device="cuda:1", log_root=tmp_path), env_factory=toy_env)
    assert not any(tmp_path.iterdir())
