"""What a command says while Warp starts: Warp's own line about a missing CUDA driver kept off the terminal (the
device rules say it once, in our words, or not at all when ``--device cpu`` was asked for), and a note before the
kernels of a first run compile, which takes minutes with nothing else on the screen."""

from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

import warp as wp

CUDA_DRIVER_LINE = "Could not find or load the NVIDIA CUDA driver"
"""Warp's native library writes this to stderr at ``wp.init()`` on a machine without the driver, whatever the device
asked for; there is no setting to quiet it."""

_state = {"no_driver": False}


def init_warp() -> None:
    """``wp.init()`` with the C library's stderr caught: everything it wrote but the missing-driver line is passed
    on. Idempotent (a second call writes nothing)."""
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no file descriptor 2 (an embedding host): nothing to catch
        wp.init()
        return
    with tempfile.TemporaryFile() as caught:
        os.dup2(caught.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        caught.seek(0)
        text = caught.read().decode("utf-8", "replace")
    lines = text.splitlines(keepends=True)
    if any(CUDA_DRIVER_LINE in line for line in lines):
        _state["no_driver"] = True
    rest = "".join(line for line in lines if CUDA_DRIVER_LINE not in line)
    if rest:
        sys.stderr.write(rest)
        sys.stderr.flush()


def no_cuda_driver() -> bool:
    """Whether Warp found no CUDA driver when ``init_warp`` started it."""
    return _state["no_driver"]


# --- the first run's kernel compile --------------------------------------------------------------------------------

_OUR_MODULES = "wp_nonprehensile.kernels."


def kernel_cache_dir() -> Path:
    init_warp()
    return Path(wp.config.kernel_cache_dir)


def kernels_cached(device: str) -> bool:
    """Whether Warp's kernel cache holds this project's kernels built for ``device``'s kind (CPU objects, or CUDA
    binaries). A first run on a machine, or the first on its GPU, has none and compiles every module."""
    cache = kernel_cache_dir()
    suffixes = (".o",) if not device.startswith("cuda") else (".cubin", ".ptx")
    try:
        folders = [p for p in cache.iterdir() if p.name.startswith(_OUR_MODULES)]
    except OSError:
        return False
    return any(f.name.endswith(suffixes) for folder in folders for f in folder.iterdir())


PROGRESS_EVERY_S = 10.0
"""Seconds between the lines that count the modules compiled so far."""


def announce_compile(device: str, console=None) -> bool:
    """Before a command's first env build: where the cache lacks our kernels for ``device``, say that they compile
    now (first run only, where they are cached) and, from then on, every ``PROGRESS_EVERY_S`` seconds while modules
    keep compiling, how many are done (Warp compiles the solver's modules at the first reset and step, after the
    build). Returns whether it compiles. ``console``: a rich Console (default: stderr)."""
    if kernels_cached(device):
        return False
    from rich.console import Console

    console = console or Console(stderr=True)
    kind = "the GPU" if device.startswith("cuda") else "the CPU"
    console.print(f"compiling kernels for {kind} (first run only, a few minutes; cached in {kernel_cache_dir()})",
                  highlight=False, soft_wrap=True)  # fmt: skip
    _count_compiles(console)
    return True


def _count_compiles(console) -> None:
    # Through Warp's private compile step of a module; if a Warp release renames it, only the count is lost.
    module_cls = getattr(getattr(getattr(wp, "_src", None), "context", None), "Module", None)
    original = getattr(module_cls, "_compile", None)
    if original is None or getattr(original, "_counting", False):
        return
    t0 = time.perf_counter()
    seen = {"modules": 0, "said": t0}

    def counting(self, *args, **kwargs):
        built = original(self, *args, **kwargs)
        if built:
            seen["modules"] += 1
            now = time.perf_counter()
            if now - seen["said"] >= PROGRESS_EVERY_S:
                seen["said"] = now
                console.print(f"  compiling kernels: {seen['modules']} modules in {now - t0:.0f} s (the last "
                              f"{self.name})", highlight=False, soft_wrap=True)  # fmt: skip
        return built

    counting._counting = True
    module_cls._compile = counting


CPU_TORCH_THREADS_ENV = "NONPREHENSILE_TORCH_THREADS"
"""Environment variable that sets PyTorch's intra-op threads of a CPU run (default 1; ``auto`` leaves PyTorch's own)."""


def configure_cpu_threads(device: str) -> int | None:
    """On the CPU, PyTorch's intra-op threads: one per process unless ``NONPREHENSILE_TORCH_THREADS`` says otherwise.
    Warp runs the env's kernels on one thread of the process; PyTorch's default pool (one thread per core) then
    competes with it and with any other process for the same cores: with another busy process on a 2-core machine a
    training iteration took 9–11 s instead of 0.2 s (docs/performance.md, "CPU threads"). Returns the thread count
    set, or None (a GPU device, or ``auto``)."""
    import torch

    if str(device).startswith("cuda"):
        return None
    wanted = os.environ.get(CPU_TORCH_THREADS_ENV, "1").strip().lower()
    if wanted == "auto":
        return None
    try:
        threads = max(1, int(wanted))
    except ValueError:
        threads = 1
        print(f"warning: {CPU_TORCH_THREADS_ENV}={wanted!r} is neither a count nor 'auto'; using 1", file=sys.stderr)
    torch.set_num_threads(threads)
    return threads
