"""The ``nonprehensile`` command line (typer); installed as ``nonprehensile.cli``. No logic lives here:
each command parses its flags and calls into the package."""

from __future__ import annotations

import functools
import signal
import sys

import typer

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Catch, stabilize, hover, carry and throw back a ball with a KUKA iiwa and a flat tray: "
    "one PPO policy on thousands of GPU worlds (NVIDIA Warp + Newton).",
)


@app.callback()
def _quiet_warp() -> None:
    """Warp logs every module it loads; on the command line only its warnings are worth a line."""
    import warp as wp

    wp.config.log_level = max(wp.config.log_level, wp.LOG_WARNING)


def fail(message: str) -> None:
    """One line on stderr, exit code 2, no traceback."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


def command(name: str | None = None):
    """``app.command`` whose body reports any NonprehensileError (bad input, the one error base class of the
    package) as one line and exit code 2."""

    def register(fn):
        @functools.wraps(fn)
        def run(*args, **kwargs):
            from nonprehensile.config import NonprehensileError

            try:
                return fn(*args, **kwargs)
            except NonprehensileError as e:
                fail(str(e))

        return app.command(name=name)(run)

    return register


@command()
def bench(
    envs: str = typer.Option("1024,4096,16384", help="Comma-separated world counts to time."),
    device: str = typer.Option(None, help="Warp device (default: cuda:0 if present, else cpu)."),
    robot: str = typer.Option("iiwa7", help="iiwa7 or iiwa14."),
    steps: int = typer.Option(200, help="Timed control steps per configuration."),
    json_out: str = typer.Option(None, "--json", help="Also write the results to this JSON file."),
    train_envs: str = typer.Option(
        "4096,16384", help="Comma-separated world counts of the training-iteration rows (0 skips them)."
    ),
    teacher_envs: int = typer.Option(
        0, help="Worlds for the rows of train --teacher's rollout, one per --teacher (0 skips them)."
    ),
    teacher: list[str] = typer.Option(  # noqa: B008 (typer reads the default; nothing mutates it)
        None, help="A teacher to time at --teacher-envs: expert (the default) or students A,B,C; repeatable."
    ),
    compare: list[str] = typer.Option(  # noqa: B008
        None, help="Time each training row again with this PPO setting, e.g. ppo.cuda_graphs=false; repeatable."
    ),
    profile: bool = typer.Option(False, help="Time the env step's kernels one by one (GPU) at the largest --envs."),
    deploy: bool = typer.Option(
        False, "--deploy", help="Only time one deployment-runner cycle (estimation + ONNX) on one CPU core."
    ),
) -> None:
    """Steps per second on one device, as ratios inside one run: the compile first (its time apart), then the bare
    physics step, + impact and impedance laws, the full env step, PPO iterations (rollout + update) at each
    --train-envs, with --teacher-envs the rollout of train --teacher for each --teacher, with --profile the env
    step's kernels; --deploy times the deployment runner's cycle on one CPU core instead."""
    from nonprehensile.tools import bench as bench_mod

    if deploy:
        t = bench_mod.time_deploy_cycle()
        typer.echo(f"deployment runner cycle on one CPU core: median {t['median_us']:.0f} µs, "
                   f"99th percentile {t['p99_us']:.0f} µs (FRI cycle at 250 Hz: 4000 µs)")  # fmt: skip
        return
    counts, train_counts = _int_list(envs, "--envs"), _int_list(train_envs, "--train-envs")
    teachers = []
    if teacher_envs:
        from nonprehensile.train.launch import resolve_teacher

        teachers = [resolve_teacher(t, "runs", robot) for t in teacher or ["expert"]]
    bench_mod.run(counts, device=device, robot=robot, steps=steps, json_out=json_out, train_worlds=train_counts,
                  teacher_worlds=teacher_envs, teachers=teachers, compare=compare or (),
                  profile=profile)  # fmt: skip


def _int_list(text: str, flag: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        fail(f"{flag} must be a comma-separated list of integers, got {text!r}")


@command()
def train(
    ctx: typer.Context,
    envs: int = typer.Option(
        None,
        help="Simulated worlds per GPU / process (default: 4096 on a GPU; on the CPU 16, a smoke run, and 256 with "
        "--teacher; or a resumed run's).",
    ),
    device: str = typer.Option(
        None, help="cpu, cuda or cuda:N (default: cuda:0 if present, else cpu; under torchrun cuda:LOCAL_RANK)."
    ),
    iterations: int = typer.Option(
        None, help="Iterations the run reaches in total (default: 5000, or a resumed run's own target)."
    ),
    seed: int = typer.Option(
        None, help="Seed of the throws and the network (default: 1, or a resumed run's); rank r adds 1000 r."
    ),
    run_name: str = typer.Option(None, help="Run folder name under --log-dir (default: the date and time)."),
    resume: str = typer.Option(
        None, help="Continue from a run name, a run folder or a checkpoint file (model, optimizer, schedules, RNG)."
    ),
    robot: str = typer.Option(
        None, help="iiwa7 or iiwa14 (default: iiwa7, or a resumed run's; a resumed run refuses another)."
    ),
    log_dir: str = typer.Option("runs", help="Folder that holds one folder per run."),
    save_interval: int = typer.Option(None, help="Iterations between checkpoints (default: 100, or a resumed run's)."),
    mid_task_share: float = typer.Option(
        None,
        help="Curriculum: share of episodes that start mid-task (S, MT, HT or TB, the ball at rest on the tray) "
        "instead of with a throw (default: 0.3, or a resumed run's).",
    ),
    set_: list[str] = typer.Option(  # noqa: B008 (typer reads the default; nothing mutates it)
        None,
        "--set",
        help="Override a config field, repeatable: section.field=value with section ppo, runner, env, distill or "
        "expert (the scripted teacher's gains), nested with dots, e.g. --set ppo.init_std=0.3 --set "
        "env.reward.potential_scale=5; recorded in config.json.",
    ),
    teacher: str = typer.Option(
        None,
        help="Distil a teacher into the policy first, then fine-tune with PPO from it (the critic warmed up, a "
        "behaviour-cloning term annealed): expert (the scripted expert of all six stages, with the true state) or "
        "students, comma-separated checkpoints or runs whose actors' mean action teaches (e.g. students of "
        "--teacher expert of several seeds); --set distill.… tunes it. Without it: pure PPO, the paper's method.",
    ),
    gpus: int = typer.Option(
        None,
        help="Train on this many GPUs of this machine: starts torchrun with one process per GPU (--envs is per "
        "GPU). Several machines: run torchrun yourself (README).",
    ),
) -> None:
    """Train the policy with PPO: a run folder with config.json, checkpoints/ and TensorBoard events, a live view
    of the per-stage progress, Ctrl-C (exit 130) or SIGTERM (exit 143) to stop with a checkpoint, --resume to go on
    as the run was configured (every config travels in its checkpoint; --envs, --iterations, --save-interval and
    --set may change and are printed; another robot is refused). One train writes to a run folder at a time. Under
    torchrun (`torchrun --nproc-per-node K -m nonprehensile.cli train ...`) each process trains on its own GPU and
    worlds with gradients averaged; rank 0 logs and writes."""
    from nonprehensile.train import distributed, launch

    options = launch.TrainOptions(
        envs=envs,
        device=device,
        iterations=iterations,
        seed=seed,
        run_name=run_name,
        resume=resume,
        robot=robot,
        log_root=log_dir,
        save_interval=save_interval,
        mid_task_share=mid_task_share,
        overrides=tuple(set_ or ()),
        teacher=teacher,
    )
    if gpus is not None:
        try:
            distributed.check_launch(gpus, device)
            launch.check_train(options)
        except ValueError as e:
            fail(str(e))
        raise typer.Exit(code=distributed.launch(gpus, ["train", *distributed.forwarded_options(ctx)]))
    from nonprehensile.train import signals

    try:
        result = launch.train(options)
    except distributed.QuietExit as e:  # a rank other than 0: rank 0 prints the error
        raise typer.Exit(code=e.code) from None
    except KeyboardInterrupt as e:  # before the training loop (the env was being built): no checkpoint to write
        signum = signals.stop_signal(e)
        typer.echo(f"stopped by {signal.Signals(signum).name} before training started; nothing saved", err=True)
        raise typer.Exit(code=signals.exit_code(signum)) from None
    if result.interrupted:
        raise typer.Exit(code=signals.exit_code(result.stop_signal or signal.SIGINT))


_SET_ENV_HELP = (
    "Override a field of the env config, repeatable: env.field=value (nested with dots), e.g. --set "
    "env.task.hover_steps=100 --set env.termination.time_out_steps=5000; on top of the env the checkpoint was trained "
    "in (its --set included, training's noise off); with --policy expert also expert.field=value (its gains, e.g. "
    "--set expert.ball_kp=5); eval records them in its JSON."
)


def _checkpoint_help() -> str:
    # the help says what happens without the flag in this install: a policy may ship later, none does yet
    from importlib import resources

    if resources.files("nonprehensile.assets").joinpath("policy.pt").is_file():
        return (
            "Checkpoint file (runs/<run>/checkpoints/model_*.pt) or run folder (runs/<run>: its latest checkpoint; "
            "default: the policy shipped in nonprehensile/assets)."
        )
    return (
        "Checkpoint file (runs/<run>/checkpoints/model_*.pt) or run folder (its latest checkpoint). Needed: no policy "
        "ships with this install yet, so "
        "leaving it out stops with an error that asks for it."
    )


_CHECKPOINT_HELP = _checkpoint_help()


@command()
def play(
    checkpoint: str = typer.Option(None, help=_CHECKPOINT_HELP + " Not with --policy scripted."),
    policy: str = typer.Option(
        "checkpoint",
        help="checkpoint (the trained policy of --checkpoint), expert (the scripted expert of all six stages, "
        "with the true state: the distillation teacher) or scripted (the scripted catcher of "
        "examples/scripted_catch.py); the scripted ones run the iiwa 7.",
    ),
    envs: int = typer.Option(None, help="Simulated worlds (default: enough for --worlds)."),
    worlds: str = typer.Option("0", help="Comma-separated indices of the worlds to show."),
    log_rerun: bool = typer.Option(
        False, "--log-rerun", help="Stream to a spawned Rerun viewer (no display: write play.rrd instead)."
    ),
    rrd: str = typer.Option(None, help="Write the Rerun recording to this .rrd file."),
    usd: str = typer.Option(None, help="Write the shown worlds as a USD stage (.usd, .usda or .usdc)."),
    video: str = typer.Option(
        None,
        help="Render the shown worlds side by side into this .mp4 or .gif (offscreen, no display needed: MuJoCo's "
        "renderer on EGL unless MUJOCO_GL names another backend, e.g. osmesa; extra video).",
    ),
    fps: float = typer.Option(
        None, help="--video: frames per second, real time (default: 50; at most 250, the control rate)."
    ),
    video_size: str = typer.Option("480x360", help="--video: WIDTHxHEIGHT of each world's tile, pixels (even)."),
    episodes: int = typer.Option(1, help="Stop when every shown world has finished this many episodes."),
    max_steps: int = typer.Option(None, help="Stop after this many control steps (default: episodes x time-out)."),
    device: str = typer.Option(None, help="cpu, cuda or cuda:N (default: cuda:0 if present, else cpu)."),
    seed: int = typer.Option(0, help="Seed of the throws (offset from the training seeds)."),
    set_: list[str] = typer.Option(  # noqa: B008 (typer reads the default; nothing mutates it)
        None, "--set", help=_SET_ENV_HELP
    ),
) -> None:
    """Run a policy (its deterministic mean action, or a scripted one) and show selected worlds: robot, tray,
    ball and its trail, launch point, target, release point, the stage and every reward term, in Rerun and/or as a
    USD stage, or as a video file rendered offscreen (the stage as a caption)."""
    from nonprehensile.tools import play as play_mod
    from nonprehensile.tools import video as video_mod

    try:
        indices = [int(s) for s in worlds.split(",") if s.strip()]
    except ValueError:
        fail(f"--worlds must be a comma-separated list of world indices, got {worlds!r}")
    size = video_mod.parse_size(video_size)
    play_mod.play(checkpoint=checkpoint, policy=policy, envs=envs, worlds=indices, log_rerun=log_rerun, rrd=rrd,
                  usd=usd, video=video, fps=fps, video_size=size, episodes=episodes, device=device, seed=seed,
                  max_steps=max_steps, overrides=tuple(set_ or ()))  # fmt: skip


@command(name="eval")
def eval_(
    checkpoint: str = typer.Option(
        None,
        help=_CHECKPOINT_HELP + " Several, comma-separated: the mean of their actors, a teacher of train "
        "--teacher (not with --deploy-sim).",
    ),
    policy: str = typer.Option(
        "checkpoint",
        help="checkpoint (the trained policy of --checkpoint), expert (the scripted expert of all six stages) or "
        "scripted (the scripted catcher); the scripted ones run the iiwa 7.",
    ),
    episodes: int = typer.Option(1000, help="Episodes to count."),
    seed: int = typer.Option(0, help="Seed of the throws (offset by 1,000,000 from the training seeds)."),
    json_out: str = typer.Option(None, "--json", help="Also write the results to this JSON file."),
    envs: int = typer.Option(
        None, help="Simulated worlds (default: 1024 on a GPU, 16 on the CPU; at most --episodes)."
    ),
    device: str = typer.Option(None, help="cpu, cuda or cuda:N (default: cuda:0 if present, else cpu)."),
    start_stage: str = typer.Option(
        "C", help="Stage every episode starts in: C (a throw), or S, MT, HT, TB with the ball at rest on the tray."
    ),
    noise: bool = typer.Option(False, "--noise", help="Training's observation and action noise on."),
    deploy_sim: bool = typer.Option(
        False,
        "--deploy-sim",
        help="Run the deployment runner (ONNX policy, estimated state) in closed loop "
        "against the simulator, beside the same throws with ideal observations.",
    ),  # fmt: skip
    tracker_rate: float = typer.Option(100.0, help="--deploy-sim: ball tracker rate, Hz."),
    tracker_noise: float = typer.Option(0.005, help="--deploy-sim: tracker position noise (std), m."),
    tracker_latency: float = typer.Option(0.010, help="--deploy-sim: tracker latency, s."),
    encoder_noise: float = typer.Option(0.0, help="--deploy-sim: joint encoder noise (std), rad."),
    velocity_filter: float = typer.Option(50.0, help="--deploy-sim: joint velocity low-pass cutoff, Hz."),
    set_: list[str] = typer.Option(  # noqa: B008 (typer reads the default; nothing mutates it)
        None, "--set", help=_SET_ENV_HELP
    ),
) -> None:
    """Deterministic episodes of a policy: the share of throws reaching each stage and the full sequence with 95%
    Wilson intervals, episode ends by cause, and how close the thrown-back ball comes to its launch point.
    With --deploy-sim: the same for the deployment runner fed only what a robot and a tracker give."""
    from nonprehensile.config import SensingConfig
    from nonprehensile.tools import deploy_sim as deploy_sim_mod
    from nonprehensile.tools import evaluate

    if deploy_sim:
        if checkpoint and "," in checkpoint:
            fail("--deploy-sim runs one checkpoint (its exported network), not the mean of several")
        if set_:
            fail("--set is not taken with --deploy-sim (it runs the deployment runner's own env)")
        sensing = SensingConfig(tracker_rate_hz=tracker_rate, tracker_noise_m=tracker_noise,
                                tracker_latency_s=tracker_latency, encoder_noise_rad=encoder_noise,
                                velocity_filter_hz=velocity_filter)  # fmt: skip
        deploy_sim_mod.evaluate_deploy_sim(checkpoint, episodes=episodes, seed=seed, sensing=sensing, num_envs=envs,
                                           device=device, json_out=json_out)  # fmt: skip
    else:
        evaluate.evaluate(checkpoint=checkpoint, policy=policy, episodes=episodes, seed=seed, envs=envs, device=device,
                          json_out=json_out, start_stage=start_stage, noise=noise,
                          overrides=tuple(set_ or ()))  # fmt: skip


@command()
def export(
    checkpoint: str = typer.Option(None, help=_CHECKPOINT_HELP),
    fmt: str = typer.Option(..., "--format", help="onnx or torchscript."),
    out: str = typer.Option(None, help="Output file (default: next to the checkpoint, .onnx / .torchscript.pt)."),
) -> None:
    """Export the deterministic policy (Softsign mean action) with its observation layout, action scaling, control
    rate, robot and joint limits as metadata."""
    from nonprehensile.tools import export as export_mod

    path = export_mod.export(checkpoint=checkpoint, fmt=fmt, out=out)
    typer.echo(f"wrote {path}")


def main() -> None:  # pragma: no cover - console entry for `python cli.py`
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
