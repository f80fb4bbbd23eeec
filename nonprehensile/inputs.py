"""What train, play, eval, export, deploy-sim and bench take from the user, checked before anything is built: the
device, the checkpoint (the shipped policy where none is given), the worlds by default, and the files and folders
they will write. A bad one is an ``InputError``: one line on the command line.

Warp and torch are imported only inside the device functions, so that the flag checks stay cheap."""

from __future__ import annotations

import json
import os
import re
import tempfile
from importlib import resources
from pathlib import Path

from nonprehensile.config import NonprehensileError


class InputError(NonprehensileError):
    """Bad input from the user (a flag, a device, a path), found before any work; the CLI prints one line."""


# --- the device ----------------------------------------------------------------------------------------------------

_DEVICE_RE = re.compile(r"cuda(?::(\d+))?")


def check_device_name(device: str | None) -> str | None:
    """``device`` normalized (``cpu``, ``cuda``, ``cuda:N``), or None; InputError for anything else. Needs no Warp."""
    if device is None:
        return None
    d = device.strip().lower()
    if d != "cpu" and not _DEVICE_RE.fullmatch(d):
        raise InputError(f"unknown device {device!r}; use cpu, cuda or cuda:N")
    return d


def cuda_missing() -> str | None:
    """Why there is no CUDA device for training here (Warp's or PyTorch's side), or None where there is one. Warp
    starts here, its own missing-driver line kept off the terminal (``startup.init_warp``)."""
    import torch
    import warp as wp

    from nonprehensile.startup import init_warp

    init_warp()
    if not wp.is_cuda_available():
        return "Warp finds no NVIDIA CUDA driver"
    if not torch.cuda.is_available():
        return "this PyTorch build has no CUDA"
    return None


def resolve_device(device: str | None, local_rank: int = 0) -> str:
    """``cpu`` or ``cuda:N``; None picks ``cuda:<local_rank>`` where Warp and PyTorch both see a CUDA device, else
    the CPU, and ``cuda`` alone means ``cuda:<local_rank>`` (the GPU torchrun gives the rank; 0 without it). The CPU
    also gets its PyTorch threads set (``startup.configure_cpu_threads``: one per process unless asked otherwise),
    since every command that runs the env resolves its device here."""
    import torch
    import warp as wp

    from nonprehensile.startup import configure_cpu_threads

    why = cuda_missing()
    if device is None:
        device = "cuda" if why is None else "cpu"
    d = check_device_name(device)
    if d == "cpu":
        configure_cpu_threads("cpu")
        return "cpu"
    if why is not None:
        raise InputError(f"device {device!r} is not available here ({why}); use --device cpu")
    index = _DEVICE_RE.fullmatch(d).group(1)
    index = int(index) if index is not None else local_rank
    count = min(wp.get_cuda_device_count(), torch.cuda.device_count())
    if index >= count:
        raise InputError(f"device {device!r} is not available: this machine has {count} CUDA device(s)")
    return f"cuda:{index}"


CPU_DEFAULT_ENVS = 16
"""Worlds on the CPU when ``--envs`` is not given (the CPU is for smoke runs, not for learning)."""
CPU_DISTILL_ENVS = 256
"""Worlds ``train --teacher`` runs on the CPU when ``--envs`` is not given: the shipped policy's distillation setting
(on 2 cores a student of the expert in about 11 minutes: docs/results.md, "The first run on a CPU")."""
TRAIN_GPU_ENVS = 4096
"""Worlds ``train`` runs on a GPU (per GPU) when ``--envs`` is not given."""
EVAL_GPU_ENVS = 1024
"""Worlds ``eval`` runs on a GPU when ``--envs`` is not given (at most ``--episodes``)."""


def default_envs(device: str, gpu_envs: int) -> int:
    """The worlds to run on ``device`` when ``--envs`` is not given: ``gpu_envs`` on a GPU, else the CPU's few."""
    return gpu_envs if device.startswith("cuda") else CPU_DEFAULT_ENVS


# --- the checkpoint ------------------------------------------------------------------------------------------------

SHIPPED_POLICY = "policy.pt"
"""File name of the policy shipped in ``nonprehensile/assets``."""


def shipped_policy() -> Path | None:
    """The policy shipped with the package (``nonprehensile/assets/policy.pt``), or None where there is none."""
    path = resources.files("nonprehensile.assets").joinpath(SHIPPED_POLICY)
    return Path(str(path)) if path.is_file() else None


def latest_checkpoint(run_dir: Path) -> Path | None:
    """The checkpoint with the highest iteration in ``run_dir/checkpoints`` (or ``run_dir`` itself)."""
    best, best_it = None, -1
    for folder in (run_dir / "checkpoints", run_dir):
        for p in folder.glob("model_*.pt") if folder.is_dir() else ():
            m = re.fullmatch(r"model_(\d+)\.pt", p.name)
            if m and int(m.group(1)) > best_it:
                best, best_it = p, int(m.group(1))
    return best


def resolve_checkpoint(checkpoint: str | Path | None) -> Path:
    """``--checkpoint``: a checkpoint file, or a run folder (its latest checkpoint); the shipped policy when not
    given. InputError with one line if there is none."""
    if checkpoint is not None:
        path = Path(checkpoint)
        if path.is_dir():
            latest = latest_checkpoint(path)
            if latest is None:
                raise InputError(f"--checkpoint {path}: a folder that holds no checkpoint (checkpoints/model_*.pt)")
            return latest
        return path
    path = shipped_policy()
    if path is None:
        raise InputError(
            "no policy ships with this install yet (nonprehensile/assets/policy.pt); "
            "pass --checkpoint runs/<run>/checkpoints/model_XXXXXX.pt"
        )
    return path


# --- what a command writes -----------------------------------------------------------------------------------------


def check_writable(path: str | Path, flag: str) -> Path:
    """``path`` can be written: an existing file opened for appending (nothing changes in it), or a new file made
    and removed again in its folder; InputError naming ``flag`` otherwise. Checked before anything is built, by
    trying: ``os.access`` says yes to root in /proc or on a read-only mount."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{flag} {path}: is a folder, not a file")
    parent = path.parent if str(path.parent) else Path(".")
    if not path.exists() and not parent.is_dir():
        what = "is a file, not a folder" if parent.exists() else "does not exist"
        raise InputError(f"{flag} {path}: the folder {parent} {what}")
    try:
        if path.exists():
            with open(path, "ab"):
                pass
        else:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            os.close(fd)
            path.unlink()
    except OSError as e:
        raise InputError(f"{flag} {path}: cannot write there ({e.strerror or e})") from None
    return path


def check_folder_writable(folder: Path, flag: str) -> None:
    """``folder`` (or, where it does not exist yet, the nearest folder above it) is a folder this process can write
    in, found by making and removing a folder there (``os.access`` says yes to root even on a read-only mount or
    in /proc)."""
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise InputError(f"{flag} {folder}: {probe} is a file, not a folder")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".nonprehensile-probe-", dir=probe))
    except OSError as e:
        raise InputError(f"{flag} {folder}: cannot write in {probe} ({e.strerror or e})") from None


def write_results(result: dict, path: str | Path, flag: str = "--json") -> Path:
    """Write ``result`` as JSON to ``path``; where that fails after the work (the disk filled, the folder went), to
    a file in the temporary folder instead, and InputError naming both, so that no result is lost."""
    text = json.dumps(result, indent=2) + "\n"
    path = Path(path)
    try:
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            tmp.write_text(text)
            os.replace(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        return path
    except OSError as e:
        try:
            fd, spare = tempfile.mkstemp(prefix="nonprehensile-results-", suffix=".json")
            with os.fdopen(fd, "w") as f:
                f.write(text)
        except OSError:
            raise InputError(f"{flag} {path}: could not be written ({e.strerror or e}), nor a temporary file; the "
                             "tables above hold the results") from None  # fmt: skip
        raise InputError(
            f"{flag} {path}: could not be written ({e.strerror or e}); the results are in {spare}"
        ) from None
