"""One writer per run folder: ``train`` holds ``<run folder>/train.lock`` from before the env is built until it
exits, so that a second ``train`` of the same run (two ``--run-name X`` started together, two ``--resume X``) is
refused in one line instead of interleaving its checkpoints and overwriting ``config.json``.

The lock is an ``flock`` on that file, which the kernel drops when the process dies however it dies; the file holds
the holder's PID, host and start time, for the message and for file systems without ``flock``, where the lock is
taken when its PID no longer runs on this host. A lock left by a killed run is therefore free, and the next ``train``
says that it took it over. Releasing removes the file while still holding it; a process that opened it just before
finds it gone and tries again, so two holders never coexist."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
from datetime import datetime
from pathlib import Path

from nonprehensile.config import NonprehensileError

LOCK_NAME = "train.lock"


class RunFolderBusyError(NonprehensileError):
    """The run folder exists already (a new run) or another process trains in it; one line."""


def _holder(fd: int) -> dict:
    try:
        text = os.pread(fd, 4096, 0).decode("utf-8", "replace")
        holder = json.loads(text) if text.strip() else {}
    except (OSError, ValueError):
        return {}
    return holder if isinstance(holder, dict) else {}


def _describe(holder: dict) -> str:
    if not holder:
        return "another process"
    started = f", started {holder['started']}" if holder.get("started") else ""
    return f"PID {holder.get('pid')} on {holder.get('host')}{started}"


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


def _holder_alive(holder: dict) -> bool:
    """Whether the process a lock file names may still run: on another host it cannot be told, so it may."""
    if not holder:
        return False
    if holder.get("host") != socket.gethostname():
        return True
    try:
        return pid_alive(int(holder.get("pid")))
    except (TypeError, ValueError):
        return False


class RunLock:
    """The lock of one run folder (module docstring); ``release`` is safe to call more than once."""

    def __init__(self, run_dir: Path, fd: int, created: bool, stale: dict):
        self.run_dir, self.path = run_dir, run_dir / LOCK_NAME
        self._fd: int | None = fd
        self.created = created
        """The folder was made by ``acquire`` (a new run): ``release`` removes it again if nothing was written."""
        self.stale = stale
        """The record of a holder that died without releasing (``kill -9``, a crash), whose lock this took over;
        empty otherwise."""

    @classmethod
    def acquire(cls, run_dir: str | Path, *, create: bool) -> RunLock:
        """Take the lock of ``run_dir``; with ``create`` make the folder first, which must not exist (of two new runs
        of one name, the ``mkdir`` lets one through). RunFolderBusyError with one line otherwise."""
        run_dir = Path(run_dir)
        if create:
            try:
                run_dir.mkdir(parents=True)
            except FileExistsError:
                raise RunFolderBusyError(
                    f"run folder {run_dir} already exists; pick another --run-name or --resume it"
                ) from None
            except OSError as e:
                raise RunFolderBusyError(f"cannot make the run folder {run_dir}: {e.strerror or e}") from None
        try:
            fd, stale = cls._take(run_dir / LOCK_NAME)
        except BaseException:
            if create:
                with contextlib.suppress(OSError):
                    run_dir.rmdir()
            raise
        return cls(run_dir, fd, create, stale)

    @staticmethod
    def _take(path: Path) -> tuple[int, dict]:
        for _ in range(10):
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            except OSError as e:
                raise RunFolderBusyError(f"cannot write the lock {path}: {e.strerror or e}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as e:
                holder = _holder(fd)
                if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES) or _holder_alive(holder):
                    os.close(fd)
                    raise RunFolderBusyError(
                        f"run folder {path.parent} is in use by {_describe(holder)}: one train writes to a run "
                        f"folder at a time (if that process is gone, delete {path})"
                    ) from None
                # no flock on this file system (ENOLCK, EOPNOTSUPP): the holder's PID alone says it is gone
            try:
                same = os.fstat(fd).st_ino == os.stat(path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # released (and removed) by its holder after we opened it: the next one is a new file
                os.close(fd)
                continue
            stale = _holder(fd)
            record = {"pid": os.getpid(), "host": socket.gethostname(),
                      "started": datetime.now().isoformat(timespec="seconds")}  # fmt: skip
            os.ftruncate(fd, 0)
            os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
            os.fsync(fd)
            return fd, stale
        raise RunFolderBusyError(f"run folder {path.parent}: its lock keeps changing hands; is another train starting?")

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        if self._fd is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()  # while still holding it: see the module docstring
        os.close(self._fd)
        self._fd = None
        if self.created:  # a new run that stopped before writing anything leaves no empty folder behind
            with contextlib.suppress(OSError):
                self.run_dir.rmdir()

    def __enter__(self) -> RunLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()
