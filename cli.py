"""The ``nonprehensile`` command line (typer); installed as ``nonprehensile.cli``. No logic lives here:
each command parses its flags and calls into the package."""

from __future__ import annotations

import sys

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Catch, stabilize, hover, carry and throw back a ball with a KUKA iiwa and a flat tray: "
    "one PPO policy on thousands of GPU worlds (NVIDIA Warp + Newton).",
)


def fail(message: str) -> None:
    """One line on stderr, exit code 2, no traceback."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


@app.command()
def bench(
    envs: str = typer.Option("1024,4096,16384", help="Comma-separated world counts to time."),
    device: str = typer.Option(None, help="Warp device (default: cuda:0 if present, else cpu)."),
    robot: str = typer.Option("iiwa7", help="iiwa7 or iiwa14."),
    steps: int = typer.Option(200, help="Timed control steps per configuration."),
    json_out: str = typer.Option(None, "--json", help="Also write the results to this JSON file."),
) -> None:
    """Control steps per second of the simulated world: bare physics against physics + control law (and
    the full task step and a training iteration, where those exist), in one run, on one card."""
    from nonprehensile import bench as bench_mod

    try:
        counts = [int(s) for s in envs.split(",") if s.strip()]
    except ValueError:
        fail(f"--envs must be a comma-separated list of integers, got {envs!r}")
    try:
        bench_mod.run(counts, device=device, robot=robot, steps=steps, json_out=json_out)
    except ValueError as e:
        fail(str(e))


def main() -> None:  # pragma: no cover - console entry for `python cli.py`
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
