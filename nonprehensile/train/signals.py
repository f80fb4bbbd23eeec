"""Stopping a run cleanly: SIGINT and SIGTERM become a flag or a KeyboardInterrupt at a point where a
checkpoint can be written, so that Ctrl-C (or a scheduler's SIGTERM) saves one. The command then exits with the
shell's code for the signal, 128 + its number: 130 for Ctrl-C, 143 for SIGTERM, wherever it came in."""

from __future__ import annotations

import contextlib
import signal
import threading

_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where Ctrl-C raises KeyboardInterrupt (so that both stop with a checkpoint); its type tells
    the exit code apart."""

    signum = signal.SIGTERM


def stop_signal(interrupt: BaseException) -> int:
    """The signal a KeyboardInterrupt stands for: SIGTERM for ``Terminated``, SIGINT for any other."""
    return int(getattr(interrupt, "signum", signal.SIGINT))


def exit_code(signum: int) -> int:
    """The exit code of a command stopped by ``signum``, as the shell reports a process killed by it."""
    return 128 + int(signum)


def interrupt_for(signums) -> KeyboardInterrupt:
    """The exception for signals received (SIGTERM wins: a scheduler that also sent Ctrl-C wants the job gone)."""
    return Terminated() if signal.SIGTERM in set(signums) else KeyboardInterrupt()


@contextlib.contextmanager
def sigint_sets_flag():
    """Ctrl-C (or SIGTERM) sets ``flag[0]`` to the signal's number instead of raising (several ranks: read at the end
    of the iteration, so that every rank stops at the same one; one stopping alone would leave the others waiting in
    a collective)."""
    flag: list = [False]
    if threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def record(signum, frame):
        # SIGTERM is not overwritten by a later Ctrl-C: it decides the exit code
        flag[0] = signal.SIGTERM if flag[0] == signal.SIGTERM else signum

    previous = {sig: signal.signal(sig, record) for sig in _STOP_SIGNALS}
    try:
        yield flag
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _raise_terminated(signum, frame):
    raise Terminated


@contextlib.contextmanager
def sigterm_interrupts():
    """SIGTERM (``kill``, a scheduler's preemption) stops like Ctrl-C: ``Terminated``, a KeyboardInterrupt."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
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
    interrupting = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: _raise_terminated}
    deferred = [sig for sig, handler in interrupting.items() if signal.getsignal(sig) is handler]
    received: list[int] = []
    previous = {sig: signal.signal(sig, lambda signum, frame: received.append(signum)) for sig in deferred}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if received:
        raise interrupt_for(received)
