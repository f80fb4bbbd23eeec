"""One room for policies: what eval, play, export and train's teacher take a policy from. Reading a checkpoint (its
format, the check that it fits this code's observation layout and network, its actor, the configs it trained with),
the students' mean (``StudentEnsemble``), the scripted policies, and the names each command accepts. Writing
checkpoints is training's (``nonprehensile.train``); nothing here imports it."""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path

import torch

from nonprehensile.config import (
    TRAINING_MID_TASK_SHARE,
    ConfigError,
    EnvConfig,
    ExpertConfig,
    NetworkSpec,
    NonprehensileError,
    PPOConfig,
    config_from_dict,
    training_config,
)
from nonprehensile.config.learning import CRITIC_INPUTS
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, OBS_DIM
from nonprehensile.policies.network import ActorCritic, StageMLP

CHECKPOINT_FORMAT = "nonprehensile-ppo"
CHECKPOINT_VERSION = 1


class CheckpointError(NonprehensileError):
    """A checkpoint that is missing, unreadable or not ours."""


class IncompatibleCheckpointError(CheckpointError):
    """A checkpoint made for another observation layout or another network."""


POLICIES = ("checkpoint", "expert", "scripted")
"""``--policy``: a checkpoint's deterministic actor, the scripted expert of all six stages
(``nonprehensile.policies.expert``) or the scripted catcher (``nonprehensile.policies.scripted``)."""


# --- reading a checkpoint ----------------------------------------------------------------------------------------


def _describe(spec: NetworkSpec) -> str:
    return (
        f"stage embedding {spec.stage_embedding_size}, hidden {list(spec.hidden_sizes)}, {spec.activation}, "
        f"critic of {spec.critic_obs_dim} inputs"
    )


def check_compatible(
    ckpt: dict, expected: NetworkSpec | None = None, source: str = "checkpoint", new_critic: bool = False
) -> NetworkSpec:
    """The checkpoint's network spec, after refusing another format, layout or (if given) network. ``new_critic``:
    a critic of other inputs than ``expected``'s passes (``Runner.load`` then starts the critic anew)."""
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{source} is not a nonprehensile training checkpoint")
    if int(ckpt.get("format_version", 0)) > CHECKPOINT_VERSION:
        raise IncompatibleCheckpointError(
            f"{source} has checkpoint format {ckpt.get('format_version')}; this code reads up to {CHECKPOINT_VERSION}"
        )
    layout = (ckpt.get("layout_version"), ckpt.get("obs_dim"), ckpt.get("action_dim"))
    if layout != (LAYOUT_VERSION, OBS_DIM, ACTION_DIM):
        raise IncompatibleCheckpointError(
            f"{source} was made for observation layout {layout[0]} ({layout[1]} observations, {layout[2]} actions);"
            f" this code uses layout {LAYOUT_VERSION} ({OBS_DIM} observations, {ACTION_DIM} actions)"
        )
    try:
        spec = NetworkSpec.from_dict(ckpt["network"])
    except (KeyError, TypeError) as e:
        raise IncompatibleCheckpointError(f"{source} has no readable network record ({e})") from None
    built = NetworkSpec(stage_embedding_size=spec.stage_embedding_size, hidden_sizes=spec.hidden_sizes,
                        critic_obs_dim=spec.critic_obs_dim)  # fmt: skip
    if spec != built or spec.critic_obs_dim not in CRITIC_INPUTS.values():
        raise IncompatibleCheckpointError(f"{source} holds a network this code cannot build: {spec}")
    if new_critic and expected is not None:
        spec_as_run = dataclasses.replace(spec, critic_obs_dim=expected.critic_obs_dim)
        if spec_as_run == expected:
            return spec
    if expected is not None and spec != expected:
        raise IncompatibleCheckpointError(
            f"{source} was made for another network ({_describe(spec)}); this run builds {_describe(expected)}"
        )
    return spec


def read_checkpoint(path: str | Path) -> dict:
    """Load a checkpoint on the CPU and check its format and layout; CheckpointError with one line otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    ckpt = load_file(path, "checkpoint")
    check_compatible(ckpt, source=str(path))
    return ckpt


def load_file(path: str | Path, what: str, hint: str = ""):
    """What ``torch.save`` wrote to ``path``, on the CPU; for a file torch cannot read, CheckpointError in one line:
    ``what`` the file should have been, and ``hint`` after it."""
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch.load raises many kinds (pickle, zip, EOF, runtime) for a damaged file
        # the kind of failure only: PyTorch's messages run to paragraphs (weights-only unpickling advice)
        kind = type(e).__name__
        raise CheckpointError(f"{path} is not a readable {what} (damaged or not ours: {kind}){hint}") from None


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> StageMLP:
    """The actor of a checkpoint, in eval mode without gradients: ``actor(obs (N, 52)) -> mean action (N, 7)``
    in (-1, 1), the deterministic policy for play, eval and export. IncompatibleCheckpointError for another
    layout."""
    ckpt = read_checkpoint(path)
    spec = check_compatible(ckpt, source=str(path))
    policy = ActorCritic(spec)
    try:
        policy.load_state_dict(ckpt["model"])
    except (KeyError, RuntimeError) as e:
        first = (str(e).strip().splitlines() or [""])[0][:160]
        raise IncompatibleCheckpointError(f"{path}: weights do not fit the network ({first})") from None
    actor = policy.actor.to(device).eval()
    actor.requires_grad_(False)
    return actor


def checkpoint_robot(ckpt: dict) -> str:
    """The robot a checkpoint was trained for (its run record; iiwa7 where it says nothing)."""
    run = ckpt.get("run") or {}
    return str(run.get("robot") or "iiwa7")


def trained_ppo_config(ckpt: dict) -> PPOConfig:
    """The PPO config the checkpoint was trained with (its ``ppo_config`` record). A record from before
    ``ppo.critic_obs`` had the critic its network record shows (the policy's 52 inputs)."""
    record = dict(ckpt.get("ppo_config") or {})
    if "critic_obs" not in record:
        width = int((ckpt.get("network") or {}).get("critic_obs_dim", OBS_DIM))
        record["critic_obs"] = next((name for name, dim in CRITIC_INPUTS.items() if dim == width), "policy")
    return config_from_dict(PPOConfig, record)


def trained_env_config(ckpt: dict, source: str = "checkpoint") -> EnvConfig:
    """The env config the checkpoint was trained with, noise and curriculum included: its ``env_config`` record, or
    for a checkpoint from before that record (format 1 without it) what ``train`` ran then: ``training_config`` for
    its robot, its curriculum share and its learner's γ, without the ``--set env.…`` overrides it may have had.
    CheckpointError if the record does not make a valid config."""
    record = ckpt.get("env_config")
    try:
        if isinstance(record, dict):
            cfg = config_from_dict(EnvConfig, record)
        else:
            run = ckpt.get("run") or {}
            share = run.get("mid_task_share")
            if share is None:  # the oldest checkpoints kept the share in runner_config
                share = (ckpt.get("runner_config") or {}).get("mid_task_share", TRAINING_MID_TASK_SHARE)
            gamma = (ckpt.get("ppo_config") or {}).get("gamma", PPOConfig().gamma)
            cfg = training_config(checkpoint_robot(ckpt), mid_task_share=float(share), gamma=float(gamma))
        cfg.validate()
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"{source}: its env config is not one this code can build ({e})") from None
    return cfg


# --- teachers and scripted policies ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Teacher:
    """A distillation teacher (``train --teacher``): the scripted expert, or students whose mean action teaches (their
    checkpoint files and each one's SHA-256). Made once, from the flag (``train.launch.resolve_teacher``, the one
    parser of its comma-separated list) or from a run's record (``from_record``); everything after reads it."""

    files: tuple[Path, ...] = ()
    """The students' checkpoint files; none: the scripted expert."""
    sha256: tuple[str, ...] = ()
    """Each student file's SHA-256 (a resume refuses files that changed)."""
    expert: ExpertConfig | None = None
    """The scripted expert's gains (``--set expert.…``); None: the defaults."""

    @property
    def scripted(self) -> bool:
        return not self.files

    def describe(self) -> str:
        """The teacher in words."""
        return "the scripted expert" if self.scripted else f"the mean of {len(self.files)} students"

    def short(self) -> str:
        """The teacher as a line of a table names it: ``expert`` or ``<3 students>``."""
        return "expert" if self.scripted else f"<{len(self.files)} students>"

    def names(self) -> str:
        """The teacher as files that leave the machine name it: ``expert``, or the students' file names."""
        return "expert" if self.scripted else ",".join(p.name for p in self.files)

    def record(self, run_dir: str | Path) -> dict:
        """The teacher as a run records it (checkpoint, ``config.json``): ``{"teacher": "expert"}``, or the students'
        files relative to the run folder, comma-separated, with ``teacher_sha256``. A checkpoint leaves the machine
        that made it, so it names none of its folders."""
        if self.scripted:
            return {"teacher": "expert", **({"expert": dataclasses.asdict(self.expert)} if self.expert else {})}
        base = Path(run_dir).resolve()
        files = ",".join(os.path.relpath(p.resolve(), base) for p in self.files)
        return {"teacher": files, "teacher_sha256": list(self.sha256)}

    @classmethod
    def from_record(cls, record: dict | None, run_dir: str | Path | None = None) -> Teacher | None:
        """The teacher a run recorded (a checkpoint's ``distill`` section, or the shipped policy's record), None for
        none; the students found from ``run_dir``, the folder that recorded them (records before 2026-12-25 hold
        absolute paths, kept as they are; without a folder, paths as recorded)."""
        name = (record or {}).get("teacher")
        if name is None:
            return None
        if name == "expert":
            expert = (record or {}).get("expert")
            return cls(expert=config_from_dict(ExpertConfig, expert) if expert else None)
        base = Path(run_dir) if run_dir is not None else None
        files = tuple((base / p).resolve() if base is not None else Path(p) for p in str(name).split(","))
        return cls(files, tuple((record or {}).get("teacher_sha256") or ()))

    def build(self, env):
        """The teacher acting on ``env``: ``expert(obs) -> labels`` with the trained actor's call signature."""
        if self.scripted:
            return scripted_actor("expert", env, self.expert)
        return StudentEnsemble.from_files(list(self.files), env.device)


EXPERT = Teacher()
"""``train --teacher expert``."""


def make_teacher(teacher: Teacher, env):
    """``teacher`` acting on ``env`` (``Teacher.build``; the training loop calls it by this name, which tests replace
    with a teacher of their own)."""
    return teacher.build(env)


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


class StudentEnsemble(torch.nn.Module):
    """A teacher made of students: the mean of their actors' mean actions. Students of one command differ with the
    seed (49-75 % success from the validation throws, seeds 1-9), and the mean of three of them did better than the
    best (81 %, the expert's level), its students 71-79 % (docs/results.md, "A teacher made of students"). Its labels
    are a function of the observation alone, which the paper's network clones more closely than the expert's, whose
    catch and push depend on what the student cannot observe."""

    def __init__(self, actors: list[torch.nn.Module]):
        super().__init__()
        self.actors = torch.nn.ModuleList(actors)

    @classmethod
    def from_files(cls, paths: list[str | Path], device) -> StudentEnsemble:
        """The students' actors (their files' hashes are the ``Teacher``'s, taken when it was resolved)."""
        return cls([load_policy(p, device) for p in paths])

    @torch.inference_mode()
    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.stack([actor(obs) for actor in self.actors]).mean(0)


def scripted_actor(name: str, env, expert: ExpertConfig | None = None):
    """The scripted policy ``name`` ("expert" or "scripted") on ``env``, with the trained actor's call signature;
    ``expert``: the expert's gains (None: the defaults)."""
    if name == "expert":
        from nonprehensile.policies.expert import Expert

        return Expert(env, expert)
    from nonprehensile.policies.scripted import ScriptedCatcher

    return ScriptedCatcher(env)
