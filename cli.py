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
    train_envs: int = typer.Option(4096, help="Worlds for the training-iteration row (0 skips it)."),
) -> None:
    """Control steps per second of the simulated world: bare physics against physics + control law (and
    the full task step and a training iteration, where those exist), in one run, on one card."""
    from nonprehensile import bench as bench_mod

    try:
        counts = [int(s) for s in envs.split(",") if s.strip()]
    except ValueError:
        fail(f"--envs must be a comma-separated list of integers, got {envs!r}")
    try:
        bench_mod.run(counts, device=device, robot=robot, steps=steps, json_out=json_out, train_worlds=train_envs)
    except ValueError as e:
        fail(str(e))


@app.command()
def train(
    envs: int = typer.Option(None, help="Simulated worlds (default: 4096 on a GPU, 16 on the CPU)."),
    device: str = typer.Option(None, help="cpu, cuda or cuda:N (default: cuda:0 if present, else cpu)."),
    iterations: int = typer.Option(
        None, help="Iterations the run reaches in total (default: 5000, or a resumed run's own target)."
    ),
    seed: int = typer.Option(None, help="Seed of the throws and the network (default: 1, or a resumed run's)."),
    run_name: str = typer.Option(None, help="Run folder name under --log-dir (default: the date and time)."),
    resume: str = typer.Option(
        None, help="Continue from a run name, a run folder or a checkpoint file (model, optimizer, schedules, RNG)."
    ),
    robot: str = typer.Option("iiwa7", help="iiwa7 or iiwa14."),
    log_dir: str = typer.Option("runs", help="Folder that holds one folder per run."),
    save_interval: int = typer.Option(None, help="Iterations between checkpoints (default: 100)."),
) -> None:
    """Train the policy with PPO: a run folder with config.json, checkpoints/ and TensorBoard events, a live view
    of the per-stage progress, Ctrl-C to stop with a checkpoint, --resume to go on."""
    from nonprehensile import runner

    try:
        result = runner.train(
            envs=envs,
            device=device,
            iterations=iterations,
            seed=seed,
            run_name=run_name,
            resume=resume,
            robot=robot,
            log_root=log_dir,
            save_interval=save_interval,
        )
    except (runner.TrainSetupError, runner.CheckpointError) as e:
        fail(str(e))
    if result.interrupted:
        raise typer.Exit(code=130)


def main() -> None:  # pragma: no cover - console entry for `python cli.py`
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
