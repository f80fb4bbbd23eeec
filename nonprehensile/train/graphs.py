"""CUDA graphs of PyTorch work with fixed shapes: the policy's rollout step, the returns and each PPO minibatch step
are captured once and replayed as one launch (``torch.cuda.CUDAGraph``), so that training is bound by arithmetic
rather than by Python and kernel launches. The env's own step is a Warp graph (``Env.capture``); these sit beside it
on the same stream.

A captured function must read and write only tensors that outlive the graph (preallocated buffers, parameters,
optimizer state): a replay runs the recorded kernels on the same memory. Shapes and control flow are frozen at the
capture, so a key names each variant (``("act", step)``, ``("update", "ppo")``). Off the GPU, or when disabled, the
function simply runs, so one code path serves the CPU, the GPU and the tests that compare them.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable

import torch


class GraphCache:
    """Captures ``fn`` under ``key`` at its first ``run`` (after ``warmup`` eager runs on the capture stream, which
    load kernels and create lazy state such as Adam's moments) and replays it at every later ``run``.

    The warm-up runs really execute: ``fn`` must tolerate running ``warmup + 1`` times at its first use (idempotent,
    or told by ``warm`` to leave state alone). The capture itself runs nothing; the first replay does the work."""

    def __init__(self, device: torch.device | str, enabled: bool = True):
        self.device = torch.device(device)
        self.enabled = bool(enabled) and self.device.type == "cuda"
        self.graphs: dict[Hashable, torch.cuda.CUDAGraph] = {}
        self._pool = None
        self._stream = None

    def run(self, key: Hashable, fn: Callable[[], None], warmup: int = 1, warm: Callable[[bool], None] | None = None):
        """``fn()``: replayed from its graph if captured, captured now if not, or run eagerly when disabled.
        ``warm(True)`` is called before the warm-up runs and the capture, ``warm(False)`` after them."""
        if not self.enabled:
            fn()
            return
        graph = self.graphs.get(key)
        if graph is None:
            graph = self.graphs[key] = self._capture(fn, warmup, warm)
        graph.replay()

    def __deepcopy__(self, memo) -> GraphCache:
        # a copy (of a PPO, say) captures its own graphs: these read the original's tensors
        return GraphCache(self.device, self.enabled)

    def clear(self) -> None:
        """Forget every graph (the tensors they read were replaced, e.g. an optimizer's state on load)."""
        self.graphs.clear()

    def _capture(self, fn, warmup: int, warm) -> torch.cuda.CUDAGraph:
        if self._stream is None:
            self._stream = torch.cuda.Stream(self.device)
            self._pool = torch.cuda.graph_pool_handle()
        ambient = torch.cuda.current_stream(self.device)
        if warm is not None:
            warm(True)
        # Warm up on the side stream the capture will use (torch.cuda.graphs' recipe), in order with the ambient
        # stream on both sides.
        self._stream.wait_stream(ambient)
        with torch.cuda.stream(self._stream):
            for _ in range(warmup):
                fn()
        ambient.wait_stream(self._stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph, pool=self._pool, stream=self._stream):
            fn()
        if warm is not None:
            warm(False)
        return graph
