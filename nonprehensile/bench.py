"""``nonprehensile bench``: steps per second, measured as ratios inside one run on one device.

- ``physics``: the bare solver step (2 physics steps per control step, no impacts, no control law,
  no state read-out) — the baseline every other number is divided by;
- ``world``: + ball–tray impact law + computed-torque impedance law + state read-out (issue 2);
- ``env`` and ``train`` rows are added once the task and trainer exist.
Each row is a CUDA graph replayed ``steps`` times after a warm-up (on CPU: plain launches).
"""

from __future__ import annotations

import json
import time

import warp as wp
from rich.console import Console
from rich.table import Table

from nonprehensile.config import SimConfig
from nonprehensile.scene import Scene, resolve_device


def _time_scene(scene: Scene, with_control: bool, steps: int) -> float:
    """Control steps per second (all worlds together) of ``scene`` with or without the control law."""
    scene.graph = None
    scene.capture(with_control=with_control)
    dev = scene.device

    def one() -> None:
        if scene.graph is not None:
            wp.capture_launch(scene.graph)
        else:
            scene.simulate(with_control=with_control)

    with wp.ScopedDevice(dev):
        for _ in range(10):
            one()
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        for _ in range(steps):
            one()
        wp.synchronize_device(dev)
        dt = time.perf_counter() - t0
    return steps * scene.num_worlds / dt


def run(counts: list[int], device: str | None, robot: str, steps: int, json_out: str | None) -> list[dict]:
    if not counts or any(n < 1 for n in counts):
        raise ValueError(f"--envs needs world counts of at least 1, got {counts}")
    if steps < 1:
        raise ValueError(f"--steps must be at least 1, got {steps}")
    dev = resolve_device(device)
    console = Console()
    name = wp.get_device(dev).name if dev.is_cuda else "CPU"
    console.print(f"[bold]nonprehensile bench[/] on {dev} ({name}), robot {robot}, {steps} timed control steps each")
    rows = []
    for n in counts:
        scene = Scene(n, device=str(dev), sim=SimConfig(robot=robot))
        physics = _time_scene(scene, with_control=False, steps=steps)
        world = _time_scene(scene, with_control=True, steps=steps)
        rows.append({"worlds": n, "physics_sps": physics, "world_sps": world, "world_over_physics": physics / world})
        console.print(f"  {n:>6} worlds: physics {physics:,.0f} steps/s, world {world:,.0f} steps/s")
        del scene
    table = Table(title=f"control steps per second (all worlds) on {name}")
    for col in ("worlds", "bare physics", "physics + impacts + control law", "cost ratio"):
        table.add_column(col, justify="right")
    for r in rows:
        table.add_row(str(r["worlds"]), f"{r['physics_sps']:,.0f}", f"{r['world_sps']:,.0f}",
                      f"{r['world_over_physics']:.3f}×")  # fmt: skip
    console.print(table)
    if json_out:
        with open(json_out, "w") as f:
            json.dump({"device": str(dev), "card": name, "robot": robot, "steps": steps, "rows": rows}, f, indent=2)
    return rows
