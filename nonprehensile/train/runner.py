"""The training loop: ``Runner`` runs PPO on an env (the contract in ``nonprehensile.train``'s docstring) for
one run folder: rollouts, updates, logging and checkpoints."""

from __future__ import annotations

import contextlib
import copy
import math
import time
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path

import torch
from rich.console import Console

from nonprehensile import __version__
from nonprehensile.config import ConfigError, DistillConfig, PPOConfig, RunnerConfig
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, OBS_DIM, STAGE_LABELS
from nonprehensile.policies import (
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    IncompatibleCheckpointError,
    Teacher,
    check_compatible,
    load_file,
    make_teacher,
    read_checkpoint,
)
from nonprehensile.task.vec_env import VecEnv
from nonprehensile.train.checkpoint import portable, rng_state, save_atomic, set_rng_state
from nonprehensile.train.distill import PHASES, Distiller, bc_coefficient
from nonprehensile.train.distributed import Distributed
from nonprehensile.train.logger import EnvCounters, EpisodeStats, IterationClock, LiveView
from nonprehensile.train.metrics import merge_rank_stats
from nonprehensile.train.phases import CriticWarmup, Distill, Learn
from nonprehensile.train.ppo import PPO
from nonprehensile.train.signals import defer_sigint, interrupt_for, sigint_sets_flag, sigterm_interrupts
from nonprehensile.train.signals import stop_signal as stop_signal_of


@dataclass(frozen=True, kw_only=True)
class TrainResult:
    run_dir: Path
    checkpoint: Path
    """The last checkpoint written."""
    iteration: int
    """Iterations completed."""
    interrupted: bool
    stats: dict
    """The statistics of the last iteration."""
    stop_signal: int | None = None
    """What interrupted it: signal.SIGINT (Ctrl-C) or signal.SIGTERM; None when it ran to the end."""


class Runner:
    """Runs PPO on an env that follows the contract in ``nonprehensile.train``'s docstring: rollouts, updates,
    logging and checkpoints for one run folder. With several ranks (``dist``), each runs one on its own env; rank 0
    alone writes and prints, and ``env_steps`` counts the worlds of all ranks."""

    def __init__(
        self,
        env: VecEnv,
        ppo_cfg: PPOConfig,
        runner_cfg: RunnerConfig,
        run_dir: str | Path,
        *,
        run_info: dict | None = None,
        env_config=None,
        console: Console | None = None,
        dist: Distributed | None = None,
        teacher: Teacher | None = None,
        distill_cfg: DistillConfig | None = None,
    ):
        self.env = env
        self.device = torch.device(env.device)
        self.ppo_cfg, self.cfg = ppo_cfg, runner_cfg
        self.run_dir = Path(run_dir)
        self.run_info = dict(run_info or {})
        self.env_config = env_config
        """The EnvConfig the env runs, stored in every checkpoint so that resume, eval, play and export build it
        again (None: an env outside the task, e.g. a test's)."""
        self.dist = dist or Distributed()
        self.console = console or Console(quiet=not self.dist.is_main)
        self.algo = PPO(ppo_cfg, env.num_envs, self.device, self.dist)
        if self.algo.privileged and getattr(env, "critic_obs", None) is None:
            raise ConfigError(
                "ppo.critic_obs=privileged: this env gives no critic observation (env.critic_obs); "
                "use --set ppo.critic_obs=policy"
            )
        self.iteration = 0
        """Iterations completed."""
        self.target_iterations = runner_cfg.num_iterations
        self.env_steps = 0
        self.resumed = False
        self.teacher = teacher
        """``train --teacher``: the scripted teacher distilled into the actor first, then kickstarting PPO."""
        self.distill_cfg = distill_cfg or DistillConfig()
        self.anchor: torch.nn.Module | None = None
        """``distill.bc_target="student"``: the actor as the behaviour-cloning term's first step found it, frozen."""
        self.critic_fitted_at: int | None = None
        """The iteration the critic's warm-up ended at by its fit (``distill.critic_warmup_ev``), else None."""
        self.distiller = None
        self._phases = {p.name: p(self) for p in (Distill, CriticWarmup, Learn)}
        """The phases ``phase`` schedules, by name (``train/phases.py``)."""
        if teacher is not None:
            self.distiller = Distiller(self.distill_cfg, make_teacher(teacher, env), self.algo.policy.actor,
                                       env.num_envs, self.device)  # fmt: skip
            most, horizon = self.distill_cfg.critic_warmup_iterations, self.warmup_horizon()
            if self.distill_cfg.critic_warmup_ev > 0.0 and most <= horizon and self.dist.is_main:
                self.console.print(f"note: distill.critic_warmup_ev cannot end the warm-up early: its most, "
                                   f"distill.critic_warmup_iterations={most}, is within the returns' horizon of "
                                   f"{horizon} iterations", highlight=False, soft_wrap=True)  # fmt: skip

    def phase(self, iteration: int) -> str:
        """What iteration ``iteration`` (from 0) does: "distill", "critic" (PPO's critic warm-up) or "ppo"."""
        if self.distiller is None:
            return "ppo"
        if iteration < self.distill_cfg.iterations:
            return "distill"
        return "critic" if iteration < self.warmup_end else "ppo"

    @property
    def warmup_end(self) -> int:
        """The iteration PPO's actor starts at: after the distillation and the critic's warm-up, its most, or the
        iteration after the one whose fit ended it (``distill.critic_warmup_ev``)."""
        cfg = self.distill_cfg
        most = cfg.iterations + cfg.critic_warmup_iterations
        return most if self.critic_fitted_at is None else min(self.critic_fitted_at, most)

    def warmup_horizon(self) -> int:
        """Warm-up iterations before its fit may end it: the episode's time-out in rollouts (``DistillConfig``)."""
        timeout = self.env_config.termination.time_out_steps if self.env_config is not None else 0
        return math.ceil(timeout / self.ppo_cfg.steps_per_env)

    def end_warmup_on_fit(self, it: int, losses: dict) -> None:
        """A warm-up iteration whose fit reaches ``distill.critic_warmup_ev`` past the horizon ends the warm-up (the
        explained variance averaged over the ranks: every rank switches at once)."""
        cfg = self.distill_cfg
        if cfg.critic_warmup_ev <= 0.0 or it + 1 - cfg.iterations < self.warmup_horizon():
            return
        ev = losses.get("loss/explained_variance", float("nan"))
        evs = [e for e in self.dist.all_gather(ev) if math.isfinite(e)] if self.dist.enabled else [ev]
        if evs and sum(evs) / len(evs) >= cfg.critic_warmup_ev:
            self.critic_fitted_at = it + 1
            self.console.print(f"the critic's warm-up ends at iteration {it + 1}: its explained variance "
                               f"{sum(evs) / len(evs):.3f} >= {cfg.critic_warmup_ev}", highlight=False)  # fmt: skip

    def bc_coef(self, iteration: int) -> float:
        """The behaviour-cloning weight of PPO iteration ``iteration`` (0 without a teacher)."""
        if self.distiller is None:
            return 0.0
        return bc_coefficient(self.distill_cfg, iteration - self.warmup_end)

    @property
    def checkpoint_dir(self) -> Path:
        return self.run_dir / "checkpoints"

    def checkpoint(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "layout_version": LAYOUT_VERSION,
            "obs_dim": OBS_DIM,
            "action_dim": ACTION_DIM,
            "stage_labels": STAGE_LABELS,
            "network": self.algo.spec.to_dict(),
            **self.algo.state_dict(),
            "iteration": self.iteration,
            "target_iterations": self.target_iterations,
            "env_steps": self.env_steps,
            "ppo_config": asdict(self.ppo_cfg),
            "runner_config": {**asdict(self.cfg), "log_root": portable(self.cfg.log_root)},
            **({"env_config": asdict(self.env_config)} if self.env_config is not None else {}),
            **(
                {
                    "distill": {
                        **self.teacher.record(self.run_dir),
                        "config": asdict(self.distill_cfg),
                        "critic_fitted_at": self.critic_fitted_at,
                        **({"anchor": self.anchor.state_dict()} if self.anchor is not None else {}),
                        **self.distiller.state_dict(),
                    }
                }
                if self.distiller is not None
                else {}
            ),  # fmt: skip
            "run": self.run_info,
            "rng": rng_state(),
            "saved_at": datetime.now().isoformat(timespec="seconds"),
            "nonprehensile_version": __version__,
        }

    def save(self, path: str | Path | None = None) -> Path:
        """Write a checkpoint (rank 0 only; every rank holds the same state) and return its path. While distilling
        (and at its last iteration) every rank also writes its labelled buffer next to it, one file per rank that
        the next save replaces (``buffer_path``; up to 236 MB at the default million samples)."""
        path = Path(path) if path is not None else self.checkpoint_dir / f"model_{self.iteration:06d}.pt"
        if self.dist.is_main:
            save_atomic(self.checkpoint(), path)
        if self.distiller is not None and self.distiller.filled > 0 and self.iteration <= self.distill_cfg.iterations:
            save_atomic({"iteration": self.iteration, **self.distiller.buffer_state()}, self.buffer_path(path.parent))
        return path

    def buffer_path(self, folder: Path) -> Path:
        """The distillation buffer's file of this rank in the checkpoint folder ``folder``."""
        suffix = f"_rank{self.dist.rank}" if self.dist.enabled else ""
        return Path(folder) / f"distill_buffer{suffix}.pt"

    def _load_buffer(self, folder: Path) -> None:
        """A resume's buffer: the file saved with the checkpoint, else (still distilling) a warning that it is refilled
        from the student's rollouts alone."""
        path = self.buffer_path(folder)
        if path.is_file():
            hint = "; remove it to resume without it (the distillation then refills its buffer from the student alone)"
            state = load_file(path, "distillation buffer", hint)
            if not isinstance(state, dict) or "iteration" not in state:
                raise CheckpointError(f"{path} is not a readable distillation buffer (no iteration in it){hint}")
            if int(state["iteration"]) == self.iteration:
                self.distiller.load_buffer(state)
                return
        if self.iteration < self.distill_cfg.iterations:  # still distilling
            self.console.print(
                f"warning: no distillation buffer of iteration {self.iteration} beside the checkpoint; it is refilled "
                "from the student's own rollouts, and the run is not the one it continues (docs/results.md, "
                '"Distillation does not resume without its buffer")',
                highlight=False, soft_wrap=True,
            )  # fmt: skip

    def load(self, ckpt: dict | str | Path, *, restore_rng: bool = True) -> None:
        """Restore model, optimizer, schedules, counters and (by default) the RNG states from a checkpoint;
        IncompatibleCheckpointError if it was made for another layout or network."""
        source = str(ckpt) if not isinstance(ckpt, dict) else "checkpoint"
        folder = Path(ckpt).parent if not isinstance(ckpt, dict) else self.checkpoint_dir
        if not isinstance(ckpt, dict):
            ckpt = read_checkpoint(ckpt)
        spec = check_compatible(ckpt, self.algo.spec, source=source, new_critic=True)
        critic = spec.critic_obs_dim == self.algo.spec.critic_obs_dim
        if not critic:
            self.console.print(
                f"the checkpoint's critic reads {spec.critic_obs_dim} values and this run's "
                f"{self.algo.spec.critic_obs_dim} (ppo.critic_obs={self.algo.cfg.critic_obs}): the critic starts "
                "untrained; the actor, its std and their optimizer state are the checkpoint's",
                highlight=False, soft_wrap=True,
            )  # fmt: skip
        try:
            self.algo.load_state_dict(ckpt, critic=critic)
        except (KeyError, RuntimeError, ValueError) as e:
            first = (str(e).strip().splitlines() or [""])[0][:160]
            raise IncompatibleCheckpointError(f"{source}: state does not fit this network ({first})") from None
        # the adapted learning rate goes on, unless the schedule is fixed or a resume asked for another rate
        trained = (ckpt.get("ppo_config") or {}).get("learning_rate", self.algo.cfg.learning_rate)
        if not self.algo.cfg.adaptive_lr or trained != self.algo.cfg.learning_rate:
            self.algo.set_learning_rate(self.algo.cfg.learning_rate)
        self.iteration = int(ckpt["iteration"])
        self.target_iterations = int(ckpt.get("target_iterations", self.target_iterations))
        self.env_steps = int(ckpt.get("env_steps", 0))
        self.resumed = True
        if self.distiller is not None and "distill" in ckpt:
            self.distiller.load_state_dict(ckpt["distill"])
            self.critic_fitted_at = ckpt["distill"].get("critic_fitted_at")
            if "anchor" in ckpt["distill"]:
                self.anchor = self._frozen_actor()
                self.anchor.load_state_dict(ckpt["distill"]["anchor"])
            self._load_buffer(folder)
        if restore_rng:
            set_rng_state(ckpt["rng"])

    def bc_label(self, obs: torch.Tensor) -> torch.Tensor:
        """The behaviour-cloning term's label of ``obs``: the teacher's, or the frozen student's
        (``distill.bc_target``), taken at the term's first step (a resume restores it)."""
        if self.distill_cfg.bc_target == "teacher":
            return self.distiller.label(obs)
        if self.anchor is None:
            self.anchor = self._frozen_actor()
        return self.anchor(obs)

    def _frozen_actor(self) -> torch.nn.Module:
        """A copy of the actor as it is now, its weights frozen."""
        actor = copy.deepcopy(self.algo.policy.actor).eval()
        return actor.requires_grad_(False)

    def critic_obs(self) -> torch.Tensor | None:
        """The env's critic observation of the state ``obs`` shows, where the critic reads it."""
        return self.env.critic_obs if self.algo.privileged else None

    def _eta(self, clock: IterationClock) -> float:
        """Seconds to the target: the iterations of each phase left, and the distillation's fits, at their times."""
        now, target = self.iteration, self.target_iterations
        distill = critic = 0  # where PPO's critic warm-up and PPO begin (``phase``)
        if self.distiller is not None:
            distill, critic = self.distill_cfg.iterations, self.warmup_end

        def span(lo: int, hi: int) -> int:  # iterations of [lo, hi) still to run
            return max(0, min(hi, target) - max(lo, now))

        left = {"distill": span(0, distill), "critic": span(distill, critic), "ppo": span(critic, target)}
        fit_estimate = None
        if self.distiller is not None:
            left["fit"] = sum(self.distiller.fits_at(it) for it in range(now, min(distill, target)))
            if left["fit"] and clock.mean("fit") is None:
                fit_estimate = self.distiller.fit_seconds()
        return clock.eta(left, fit_estimate)

    def _iterate(self, it: int, obs: torch.Tensor, episode: EpisodeStats, counters: EnvCounters,
                 clock: IterationClock, total_envs: int) -> tuple[torch.Tensor, dict]:  # fmt: skip
        """Iteration ``it`` of the phase the schedule gives it (entered where the one before differs): its rollout
        from ``obs``, its update, its count; (the observation it ends on, this rank's statistics)."""
        env, steps = self.env, self.ppo_cfg.steps_per_env
        t0 = time.perf_counter()
        phase, previous = self._phases[self.phase(it)], self._phases[self.phase(it - 1)]
        if phase is not previous:
            phase.enter(previous)
        self.algo.storage.step = 0  # a rollout cut short by Ctrl-C must not leave the next one offset
        with torch.inference_mode():
            obs = phase.rollout(obs, it, episode)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)  # once per iteration, for honest timings
        t1 = time.perf_counter()
        with defer_sigint():  # an interrupt here saves after the update and its count
            losses = {**phase.update(it), "train/phase": float(PHASES.index(phase.name))}
            self.iteration = it + 1
            self.env_steps += steps * total_envs
        t2 = time.perf_counter()
        phase.time(clock, it, t1 - t0, t2 - t1)
        return obs, {
            **episode.read(),
            **counters.read(),
            **losses,
            "perf/steps_per_s": steps * env.num_envs / max(t2 - t0, 1e-9),
            "perf/collection_s": t1 - t0,
            "perf/learn_s": t2 - t1,
            "perf/eta_s": self._eta(clock),
            "perf/env_steps": float(self.env_steps),
        }

    def _report(self, it: int, stats: dict, stop: list, writer, display) -> tuple[dict, int | None]:
        """The iteration's statistics merged over the ranks, to TensorBoard and the live view; (them, the stop
        signal any rank received, else None)."""
        stop_signal = None
        if self.dist.enabled:
            gathered = self.dist.all_gather((stats, stop[0]))
            stats = merge_rank_stats([s for s, _ in gathered])
            signums = [flag for _, flag in gathered if flag]
            if signums:
                stop_signal = stop_signal_of(interrupt_for(signums))
        if writer is not None:
            for key, value in stats.items():
                if math.isfinite(value):
                    writer.add_scalar(key, value, it)
        stats.update(iteration=self.iteration, target_iterations=self.target_iterations)
        if display is not None:
            display.show(stats, final=self.iteration == self.target_iterations)
        return stats, stop_signal

    def learn(self, num_iterations: int | None = None) -> TrainResult:
        """Train until ``num_iterations`` iterations are completed in total (default: the config's, or the
        resumed checkpoint's target). Ctrl-C or SIGTERM writes a checkpoint and returns with
        ``interrupted=True`` (several ranks: at the end of the iteration it came in)."""
        from torch.utils.tensorboard import SummaryWriter

        if num_iterations is not None:
            self.target_iterations = num_iterations
        start = self.iteration
        env, dist = self.env, self.dist
        dist.broadcast_module_(self.algo.policy)  # a no-op after a resume (every rank loaded the same checkpoint)
        total_envs = sum(dist.all_gather(env.num_envs))
        writer = None
        if dist.is_main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            writer = SummaryWriter(log_dir=str(self.run_dir), purge_step=start if self.resumed else None)
        episode = EpisodeStats(env.num_envs, self.device, getattr(env, "info_vector_names", None))
        counters = EnvCounters(env)
        interrupted, last_saved, stats, stop_signal, clock = False, None, {}, None, IterationClock()
        sigint = sigint_sets_flag() if dist.enabled else contextlib.nullcontext([False])
        try:
            with (
                sigterm_interrupts(),
                sigint as stop,
                LiveView(self.console if dist.is_main else None, self.cfg.print_interval) as display,
            ):
                obs = env.reset()
                for it in range(start, self.target_iterations):
                    obs, stats = self._iterate(it, obs, episode, counters, clock, total_envs)
                    stats, stop_signal = self._report(it, stats, stop, writer, display)
                    interrupted = stop_signal is not None
                    if (
                        interrupted
                        or self.iteration % self.cfg.save_interval == 0
                        or self.iteration == self.target_iterations
                    ):
                        last_saved = self.save()
                    if interrupted:
                        break
        except KeyboardInterrupt as e:
            interrupted, stop_signal = True, stop_signal_of(e)
            last_saved = self.save()
        finally:
            if writer is not None:
                writer.close()
        if interrupted:
            self.console.print(f"interrupted at iteration {self.iteration}; checkpoint {last_saved}; resume "
                               f"with: nonprehensile train --resume {self.run_dir}", highlight=False,
                               soft_wrap=True)  # fmt: skip
        last_saved = last_saved or self.save()  # nothing to do (already at the target): a checkpoint all the same
        return TrainResult(run_dir=self.run_dir, checkpoint=last_saved, iteration=self.iteration,
                           interrupted=interrupted, stats=stats, stop_signal=stop_signal)  # fmt: skip
