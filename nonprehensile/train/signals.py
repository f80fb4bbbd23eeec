"""Stopping a run cleanly: SIGINT and SIGTERM become a flag or a KeyboardInterrupt at a point where a
checkpoint can be written, so that Ctrl-C (or a scheduler's SIGTERM) saves one."""

from __future__ import annotations

import contextlib
import signal
import threading

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def sigint_sets_flag():
    """Ctrl-C (or SIGTERM) sets ``flag[0]`` instead of raising (several ranks: read at the end of the iteration,
    so that every rank stops at the same one; one stopping alone would leave the others waiting in a
    collective)."""
    flag = [False]
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return
    previous = {sig: signal.signal(sig, lambda signum, frame: flag.__setitem__(0, True)) for sig in _STOP_SIGNALS}
    try:
        yield flag
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


@contextlib.contextmanager
def sigterm_interrupts():
    """SIGTERM (``kill``, a scheduler's preemption) stops training like Ctrl-C: with a checkpoint."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


@contextlib.contextmanager
def defer_sigint():
    """Hold Ctrl-C and SIGTERM back until the block ends, so a checkpoint never holds a half-done update. A
    signal whose handler is not the interrupting one (ignored, say, or the several-rank flag) is left alone."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    interrupting = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: _raise_interrupt}
    deferred = [sig for sig, handler in interrupting.items() if signal.getsignal(sig) is handler]
    received: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: received.append(signum)) for sig in deferred}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if received:
        raise KeyboardInterrupt
