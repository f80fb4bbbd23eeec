"""What a command says while Warp starts: Warp's own line about a missing CUDA driver kept off the terminal (the
device rules say it once, in our words, or not at all when ``--device cpu`` was asked for), and a note before the
kernels of a first run compile, which takes minutes with nothing else on the screen."""

from __future__ import annotations

import os
import sys
import tempfile
import threading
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
SLOW_MODULE_S = 5.0
"""A module that takes longer than this to build is not a cache hit: a run whose own kernels were cached (a resumed
one, say, that builds a solver module of another size) says from then on that it compiles."""


def announce_compile(device: str, console=None) -> bool:
    """Before a command's first env build: where the cache lacks our kernels for ``device``, say that they compile
    now (first run only, where they are cached). From then on, every ``PROGRESS_EVERY_S`` seconds while a module
    builds, how many are done and which one is building (Warp compiles the solver's modules at the first reset and
    step, after the build, some for a minute alone); where the cache had ours, the same lines once a module takes
    over ``SLOW_MODULE_S`` to build. Returns whether it announced a compile. ``console``: a rich Console (default:
    stderr)."""
    from rich.console import Console

    console = console or Console(stderr=True)
    cold = not kernels_cached(device)
    if cold:
        kind = "the GPU" if device.startswith("cuda") else "the CPU"
        console.print(f"compiling kernels for {kind} (first run only, a few minutes; cached in {kernel_cache_dir()})",
                      highlight=False, soft_wrap=True)  # fmt: skip
    _WATCH.install(console, announced=cold)
    return cold


class _CompileWatch:
    """The modules Warp builds, counted through its private compile step (``Module._compile``, called for every
    module it loads, cache hits included; if a Warp release renames it, only the count is lost), and a daemon thread
    that speaks while one builds: a single module may take a minute, and a count printed only when one ends went
    silent for that long."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.console = None
        self.announced = False
        self.modules = 0
        self.t0: float | None = None  # when the first module that built began (or the announcement)
        self.building: str | None = None  # the module in Warp's compile step now
        self.since = 0.0
        self.said = 0.0
        self.thread: threading.Thread | None = None
        self.stop = threading.Event()

    def install(self, console, announced: bool) -> None:
        with self.lock:
            self.console = console
            if announced and not self.announced:
                self.announced, self.t0, self.said = True, time.perf_counter(), time.perf_counter()
        module_cls = getattr(getattr(getattr(wp, "_src", None), "context", None), "Module", None)
        original = getattr(module_cls, "_compile", None)
        if original is None or getattr(original, "_counting", False):
            return
        watch = self

        def counting(module, *args, **kwargs):
            watch.begin(module.name)
            built = False
            try:
                built = original(module, *args, **kwargs)
            finally:
                watch.end(bool(built))
            return built

        counting._counting = True
        module_cls._compile = counting
        self.thread = threading.Thread(target=self._speak_while_building, name="compile-watch", daemon=True)
        self.thread.start()

    def begin(self, name: str) -> None:
        with self.lock:
            self.building, self.since = name, time.perf_counter()

    def end(self, built: bool) -> None:
        with self.lock:
            now = time.perf_counter()
            if built:
                self.modules += 1
                if self.t0 is None:
                    self.t0 = self.since
                if self.announced and now - self.said >= PROGRESS_EVERY_S:
                    self._say(f"  compiling kernels: {self.modules} modules in {now - self.t0:.0f} s (the last "
                              f"{self.building})")  # fmt: skip
            self.building = None

    def _speak_while_building(self) -> None:
        while not self.stop.wait(0.5):
            with self.lock:
                if self.building is None:
                    continue
                now = time.perf_counter()
                if not self.announced and now - self.since >= SLOW_MODULE_S:
                    self.announced = True
                    self.t0 = self.t0 if self.t0 is not None else self.since
                    self._say(
                        f"compiling kernels not in Warp's cache (cached in {kernel_cache_dir()} for the next run)"
                    )
                elif self.announced and now - self.said >= PROGRESS_EVERY_S:
                    self._say(f"  compiling kernels: {self.modules} modules in {now - self.t0:.0f} s, now "
                              f"{self.building} ({now - self.since:.0f} s so far)")  # fmt: skip

    def _say(self, line: str) -> None:
        self.said = time.perf_counter()
        try:
            self.console.print(line, highlight=False, soft_wrap=True)
        except Exception:  # a console closed under us (a test's) must not kill the thread or the build
            pass


_WATCH = _CompileWatch()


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
