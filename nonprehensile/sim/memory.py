"""Memory for N worlds, checked before any of it is allocated: ``--envs 999999999999`` is one line that names the
memory it would need and what the device has, not a MemoryError from deep inside the scene build."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from nonprehensile.config import NonprehensileError
from nonprehensile.layout import ACTION_DIM, OBS_DIM

ENV_BYTES_PER_WORLD = 48_000
"""Memory of one world of the task env: the Newton model and state, MuJoCo Warp's data and our buffers. 46 kB
measured on the CPU as the growth of the process from 2,048 to 8,192 worlds (iiwa 7, after a step); a GPU holds
the same arrays."""


def rollout_bytes_per_world(steps_per_env: int) -> int:
    """PPO's rollout storage for one world: per step the observation, action, mean, std and a few scalars
    (float32); the measured growth (6.9 kB for 24 steps) matches it."""
    return int(steps_per_env) * (OBS_DIM + 3 * ACTION_DIM + 6) * 4


class OutOfMemoryError(NonprehensileError):
    """Too many worlds for this device's memory; one line with the numbers."""


def _size(n: float) -> str:
    for unit, size in (("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6)):
        if n >= size:
            return f"{n / size:,.0f} {unit}" if n >= 100 * size else f"{n / size:.1f} {unit}"
    return f"{n / 1e3:,.0f} kB"


def available_bytes(device: str) -> int | None:
    """Memory free for new allocations on ``device`` (``cpu`` or ``cuda:N``), or None where it cannot be told. The
    CPU: the kernel's MemAvailable (free memory plus the cache it can drop), within a cgroup's limit where one is
    set; else os.sysconf's free pages. CUDA: ``torch.cuda.mem_get_info``."""
    if device.startswith("cuda"):
        import torch

        try:
            free, _ = torch.cuda.mem_get_info(torch.device(device))
        except (RuntimeError, AssertionError):
            return None
        return int(free)
    avail = None
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                avail = int(line.split()[1]) * 1024
    if avail is None:
        with contextlib.suppress(OSError, ValueError, AttributeError):
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    with contextlib.suppress(OSError, ValueError):  # a container's limit (cgroup v2)
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
        if limit != "max":
            room = max(int(limit) - used, 0)
            avail = room if avail is None else min(avail, room)
    return avail


def check_fits(need_bytes: int, device: str, what: str) -> None:
    """Refuse work whose estimated memory ``need_bytes`` exceeds what ``device`` has free: OutOfMemoryError that
    starts with ``what`` (the flag and why) and names both amounts. Where the free memory cannot be told, nothing
    is checked."""
    avail = available_bytes(device)
    if avail is None or need_bytes <= avail:
        return
    where = "GPU" if device.startswith("cuda") else "host"
    raise OutOfMemoryError(
        f"{what} need about {_size(need_bytes)} of {where} memory and {device} has {_size(avail)} free"
    )


def check_worlds_fit(num_envs: int, device: str, *, extra_bytes_per_world: int = 0, flag: str = "--envs") -> None:
    """Refuse ``num_envs`` worlds whose estimated memory (``ENV_BYTES_PER_WORLD`` plus ``extra_bytes_per_world``,
    e.g. PPO's rollout) exceeds what ``device`` has free (``check_fits``), saying how many would fit."""
    per_world = ENV_BYTES_PER_WORLD + int(extra_bytes_per_world)
    avail = available_bytes(device)
    fit = f"; about {avail // per_world:,} fit" if avail is not None else ""
    try:
        check_fits(
            int(num_envs) * per_world, device, f"{flag} {num_envs:,}: that many worlds ({per_world / 1e3:.0f} kB each)"
        )
    except OutOfMemoryError as e:
        raise OutOfMemoryError(f"{e}{fit}") from None
