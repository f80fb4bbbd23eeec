"""Data-parallel training over several processes, one GPU each, on one machine or several: the rank and its
device, the process group, the few collectives PPO and the runner need, and the ``--gpus`` launcher.

Every rank steps its own worlds (``--envs`` is per rank) with its own seed, and holds the same network. What
crosses between ranks, and when:

- at start: the run plan (run folder, the checkpoint being resumed) and the parameters, broadcast from rank 0;
  the world counts, gathered (the env-step counter is global);
- each iteration, before the epochs: the advantages' sum, sum of squares and count (float64), for one global
  normalization;
- each minibatch: the flattened gradients with the minibatch KL and a non-finite-loss flag appended, averaged
  in one all-reduce; so every rank clips the same gradient, takes the same step and adapts the learning rate
  from the same KL, and the parameters (log-std included, hence the entropy coefficient) stay identical;
- each iteration, after the update: every rank's statistics and its Ctrl-C flag, gathered; the merged
  statistics are logged by rank 0, and all ranks stop at the same iteration.

Rank 0 alone writes the run folder, the checkpoints and TensorBoard, and prints; a checkpoint does not depend
on the number of ranks, so a run resumes on any number of them.
"""

from __future__ import annotations

import os
import pickle
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

import torch
import torch.distributed as tdist

T = TypeVar("T")

RANK_SEED_STRIDE = 1000
"""Rank r seeds its worlds and its sampling with ``seed + RANK_SEED_STRIDE * r`` (plus the iterations done)."""

MULTICAST_OFF = {"NCCL_NVLS_ENABLE": "0", "TORCH_SYMM_MEM_DISABLE_MULTICAST": "1"}
"""NVLink multicast (NVLS) stays off: set in the launched processes and again before the process group starts."""


class QuietExit(Exception):
    """A rank other than 0 stops on an error that rank 0 reports: exit with ``code``, print nothing."""

    def __init__(self, code: int = 2):
        super().__init__(code)
        self.code = code


class Distributed:
    """This process's place among the ranks and the collectives between them; with ``world_size == 1`` (no
    torchrun) there is no process group and each collective acts on this process's values alone."""

    def __init__(self, rank: int = 0, local_rank: int = 0, world_size: int = 1):
        if not 0 <= rank < world_size:
            raise ValueError(f"rank {rank} outside a world of {world_size}")
        self.rank, self.local_rank, self.world_size = rank, local_rank, world_size
        self._owns_group = False

    @classmethod
    def from_environment(cls) -> Distributed:
        """The rank torchrun gave this process (RANK, LOCAL_RANK, WORLD_SIZE); one rank without them."""
        environ = os.environ
        return cls(int(environ.get("RANK", 0)), int(environ.get("LOCAL_RANK", 0)), int(environ.get("WORLD_SIZE", 1)))

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def __repr__(self) -> str:
        return f"Distributed(rank={self.rank}, local_rank={self.local_rank}, world_size={self.world_size})"

    # --- the process group -------------------------------------------------------------------------------------

    def init_process_group(self, device: str | torch.device) -> None:
        """Join the other ranks (MASTER_ADDR / MASTER_PORT from torchrun): NCCL for a CUDA device, gloo for the
        CPU."""
        if not self.enabled or tdist.is_initialized():
            return
        os.environ.update(MULTICAST_OFF)
        device = torch.device(device)
        if device.type == "cuda":
            torch.cuda.set_device(device)
            tdist.init_process_group("nccl", rank=self.rank, world_size=self.world_size, device_id=device)
        else:
            tdist.init_process_group("gloo", rank=self.rank, world_size=self.world_size)
        self._owns_group = True

    def close(self) -> None:
        if self._owns_group and tdist.is_initialized():
            tdist.destroy_process_group()
        self._owns_group = False

    # --- collectives -------------------------------------------------------------------------------------------

    def run_on_main(self, fn: Callable[[], T]) -> T:
        """``fn()`` on rank 0 and its result on every rank; if it raises, the same exception on every rank."""
        if not self.enabled:
            return fn()
        box: list[Any] = [None]
        error: Exception | None = None
        if self.is_main:
            try:
                box[0] = (True, fn())
            except Exception as e:  # sent on, so that the other ranks stop too instead of waiting
                error = e
                box[0] = (False, e if _picklable(e) else RuntimeError(f"{type(e).__name__}: {e}"))
        tdist.broadcast_object_list(box, src=0)
        if error is not None:
            raise error
        ok, value = box[0]
        if not ok:
            raise value
        return value

    def all_gather(self, obj: T) -> list[T]:
        """Every rank's ``obj`` (a small picklable value), in rank order."""
        if not self.enabled:
            return [obj]
        out: list[Any] = [None] * self.world_size
        tdist.all_gather_object(out, obj)
        return out

    @torch.no_grad()
    def broadcast_module_(self, module: torch.nn.Module) -> None:
        """Rank 0's parameters and buffers on every rank."""
        if not self.enabled:
            return
        for t in (*module.parameters(), *module.buffers()):
            tdist.broadcast(t.data, src=0)

    @torch.no_grad()
    def mean_std(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and (unbiased) standard deviation of ``x`` over the elements of every rank, from one all-reduce of
        its sum, sum of squares and count in float64."""
        x = x.detach().double()
        moments = torch.stack(
            (x.sum(), x.square().sum(), torch.tensor(float(x.numel()), device=x.device, dtype=x.dtype))
        )
        if self.enabled:
            tdist.all_reduce(moments)
        total, squares, n = moments.unbind()
        mean = total / n
        var = ((squares - n * mean.square()) / (n - 1.0).clamp_min(1.0)).clamp_min(0.0)
        return mean.float(), var.sqrt().float()

    @torch.no_grad()
    def average_gradients_(self, params: Sequence[torch.nn.Parameter], *extra: torch.Tensor) -> torch.Tensor:
        """Replace each gradient by its mean over the ranks, in one all-reduce with the 0-dim tensors ``extra``
        appended; returns their means (one tensor)."""
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([*(g.reshape(-1) for g in grads), torch.stack(extra).to(grads[0].dtype)])
        if self.enabled:
            tdist.all_reduce(flat)
            flat /= self.world_size
        offset = 0
        for p in params:
            p.grad = flat[offset : offset + p.numel()].view_as(p)
            offset += p.numel()
        return flat[offset:]


def _picklable(obj: Any) -> bool:
    try:
        pickle.dumps(obj)
    except Exception:
        return False
    return True


# --- `nonprehensile train --gpus K` --------------------------------------------------------------------------------


def forwarded_options(ctx, drop: Sequence[str] = ("gpus",)) -> list[str]:
    """The options a click/typer command was given (``ctx.params``; None left out), as a command line, less
    ``drop``."""
    args: list[str] = []
    for param in ctx.command.params:
        value = ctx.params.get(param.name)
        if param.name in drop or value is None or not param.opts or not param.opts[0].startswith("--"):
            continue
        if isinstance(value, bool):  # --flag / --no-flag
            args += [param.opts[0]] if value else param.secondary_opts[:1]
            continue
        if isinstance(value, list | tuple):  # a repeatable option: once per value
            for item in value:
                args += [param.opts[0], str(item)]
            continue
        args += [param.opts[0], str(value)]
    return args


def torchrun_command(nproc: int, command_args: Sequence[str]) -> list[str]:
    """``python -m torch.distributed.run --standalone --nproc-per-node K -m nonprehensile.cli <command_args>``
    (--standalone: a free local port, so two runs on one machine do not collide)."""
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        str(nproc),
        "-m",
        "nonprehensile.cli",
        *command_args,
    ]


def launch_environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """The launched processes' environment: this one with NVLink multicast off (and one OpenMP thread per
    process unless set, which torchrun would otherwise set with a warning)."""
    environ = dict(os.environ if base is None else base)
    environ.setdefault("OMP_NUM_THREADS", "1")
    environ.update(MULTICAST_OFF)
    return environ


def _cuda_device_count() -> int:
    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def check_launch(nproc: int, device: str | None) -> None:
    """ValueError (one line) for a ``--gpus`` launch that cannot work here."""
    if nproc < 1:
        raise ValueError(f"--gpus must be at least 1, got {nproc}")
    if int(os.environ.get("WORLD_SIZE", 1)) > 1:
        raise ValueError("--gpus starts torchrun itself; under torchrun leave it out")
    d = (device or "cuda").strip().lower()
    if d == "cpu":
        return  # K CPU processes over gloo: slow, but the same code path (a smoke test of the launcher)
    if d != "cuda":
        raise ValueError(f"--gpus with --device {device!r}: each process takes cuda:LOCAL_RANK; pass cuda or cpu")
    count = _cuda_device_count()
    if count < nproc:
        raise ValueError(f"--gpus {nproc}: this machine has {count} CUDA device(s)")


def launch(nproc: int, command_args: Sequence[str]) -> int:
    """Run ``command_args`` under torchrun in ``nproc`` processes; their exit code. Ctrl-C goes to torchrun,
    which passes it to every rank (each stops at the end of its iteration, rank 0 writes a checkpoint)."""
    interrupted: list[int] = []
    main_thread = threading.current_thread() is threading.main_thread()
    # A handler, not SIG_IGN: the child starts with the default (an ignored SIGINT would be inherited).
    previous = signal.signal(signal.SIGINT, lambda signum, frame: interrupted.append(signum)) if main_thread else None
    try:
        proc = subprocess.Popen(torchrun_command(nproc, command_args), env=launch_environment())
        code = proc.wait()
    finally:
        if previous is not None:
            signal.signal(signal.SIGINT, previous)
    return 130 if interrupted and code != 0 else code  # torchrun itself exits 1 on a Ctrl-C
