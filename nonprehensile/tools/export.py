"""``nonprehensile export``: the deterministic policy (the actor's Softsign mean, actions in (-1, 1)) as ONNX or
TorchScript, with everything a deployment needs to feed it and to use its output, as metadata.

ONNX: input ``obs`` (batch, 52) float32, output ``action`` (batch, 7); the metadata JSON in the model's
``metadata_props`` under ``nonprehensile``, and its main entries also as flat keys (``layout_version``,
``robot``, ``control_rate_hz``, ``action_scale``). TorchScript: ``module(obs) -> action``, the metadata JSON as
the extra file ``metadata.json`` (``torch.jit.load(path, _extra_files={"metadata.json": ""})``).

The metadata (``policy_metadata``; action, controller and robot are those of the env the checkpoint was trained
in, ``trained_env_config``)::

    format "nonprehensile-policy", format_version 1, layout_version, obs_dim, action_dim
    observation   {frame, quaternion, parts: [{name, start, stop, size, scale}], stage_labels}: obs[start:stop]
                  holds ``scale`` × the raw SI value (joint_pos: scaled to [-1, 1] by the limits first)
    action        {meaning, clip, action_scale, control_dt, control_rate_hz, target_limit_fraction, law}
    controller    {stiffness, damping, law}: the joint impedance law the simulator ran
    robot         {name, joint_pos_limit, joint_vel_limit, joint_torque_limit} (rad, rad/s, N·m; symmetric)
    env_config    the EnvConfig the policy was trained with, as a dict (training's noise and curriculum included):
                  the stage machine's thresholds (``task``) for the runner, the env for ``eval --deploy-sim``
    network       the checkpoint's NetworkSpec
    source        {checkpoint (its file name), checkpoint_sha256, iteration, run (students named by file), saved_at}:
                  no path of the machine that made it
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import warnings
from pathlib import Path

import torch

from nonprehensile import __version__
from nonprehensile.config import NetworkSpec
from nonprehensile.deploy.policy import OnnxPolicy
from nonprehensile.inputs import InputError, check_writable, resolve_checkpoint, shipped_policy
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, OBS, OBS_DIM, OBS_PARTS, STAGE_LABELS
from nonprehensile.policies import Teacher, file_sha256, load_policy, read_checkpoint, trained_env_config
from nonprehensile.policies.network import ActorCritic
from nonprehensile.sim.robots import get_robot

FORMATS = ("onnx", "torchscript")
SUFFIX = {"onnx": ".onnx", "torchscript": ".torchscript.pt"}
METADATA_FORMAT = "nonprehensile-policy"
METADATA_VERSION = 1
ONNX_OPSET = 17


class ExportError(InputError):
    """Bad input to ``export``; the CLI prints one line."""


def policy_metadata(ckpt: dict, checkpoint: Path) -> dict:
    """The metadata stored with an exported policy (module docstring)."""
    cfg = trained_env_config(ckpt, str(checkpoint))
    try:
        robot = get_robot(cfg.sim.robot)
    except ValueError as e:
        raise ExportError(f"{checkpoint}: {e}") from None
    control, sim = cfg.control, cfg.sim
    q_lim, qd_lim, tau_lim = robot.limits()
    parts = [
        {"name": name, "start": OBS[name].start, "stop": OBS[name].stop, "size": size, "scale": scale}
        for name, size, scale in OBS_PARTS
    ]
    run = {k: v for k, v in (ckpt.get("run") or {}).items() if isinstance(v, (str, int, float, bool))}
    teacher = Teacher.from_record(run)
    if teacher is not None:  # students by their file names (the files leave this machine)
        run["teacher"] = teacher.names()
    return {
        "format": METADATA_FORMAT,
        "format_version": METADATA_VERSION,
        "nonprehensile_version": __version__,
        "layout_version": LAYOUT_VERSION,
        "obs_dim": OBS_DIM,
        "action_dim": ACTION_DIM,
        "observation": {
            "frame": "robot base frame (m, m/s); quaternions x, y, z, w",
            "parts": parts,
            "note": "obs[start:stop] = scale * raw value; joint_pos is first scaled to [-1, 1] by the position "
            "limits; target/release/v_req parts are zero before their stage",
            "stage_labels": list(STAGE_LABELS),
        },
        "action": {
            "meaning": "joint target rate, one per joint",
            "clip": [-1.0, 1.0],
            "action_scale": control.action_scale,
            "control_dt": sim.control_dt,
            "control_rate_hz": 1.0 / sim.control_dt,
            "target_limit_fraction": control.target_limit_fraction,
            "law": "q_target = clamp(q + control_dt * clip(a, -1, 1) * action_scale, "
            "-target_limit_fraction * joint_pos_limit, target_limit_fraction * joint_pos_limit), "
            "set once per control step from the q of that moment",
        },
        "controller": {
            "stiffness": list(control.stiffness),
            "damping": list(control.damping),
            "law": "tau = clip(M(q) (stiffness (q_target - q) - damping qdot) + g(q), -tau_max, tau_max), "
            "at each physics step",
            "physics_dt": sim.physics_dt,
        },
        "robot": {
            "name": robot.name,
            "joint_pos_limit": [float(x) for x in q_lim],
            "joint_vel_limit": [float(x) for x in qd_lim],
            "joint_torque_limit": [float(x) for x in tau_lim],
        },
        "env_config": dataclasses.asdict(cfg),
        "network": ckpt.get("network"),
        "source": {
            "checkpoint": checkpoint.name,
            "checkpoint_sha256": file_sha256(checkpoint) if checkpoint.is_file() else None,
            "iteration": ckpt.get("iteration"),
            "run": run,
            "saved_at": ckpt.get("saved_at"),
        },
    }


def default_out(checkpoint: Path, fmt: str) -> Path:
    """Next to the checkpoint: ``model_000100.pt`` → ``model_000100.onnx`` / ``model_000100.torchscript.pt``; for the
    shipped policy, in the working folder (never inside the installed package)."""
    shipped = shipped_policy()
    if shipped is not None and checkpoint.resolve() == shipped.resolve():
        return Path.cwd() / (checkpoint.stem + SUFFIX[fmt])
    return checkpoint.with_name(checkpoint.stem + SUFFIX[fmt])


def _write_atomic(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def export_onnx(actor: torch.nn.Module, metadata: dict, out: Path) -> None:
    import onnx

    example = torch.zeros(1, OBS_DIM)

    def write(tmp: Path) -> None:
        with warnings.catch_warnings():  # the TorchScript-based exporter: no onnxscript needed
            warnings.simplefilter("ignore")
            torch.onnx.export(
                actor,
                (example,),
                str(tmp),
                dynamo=False,
                input_names=["obs"],
                output_names=["action"],
                dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}},
                opset_version=ONNX_OPSET,
            )
        model = onnx.load(str(tmp))
        flat = {
            "nonprehensile": json.dumps(metadata),
            "layout_version": metadata["layout_version"],
            "robot": metadata["robot"]["name"],
            "control_rate_hz": str(metadata["action"]["control_rate_hz"]),
            "action_scale": str(metadata["action"]["action_scale"]),
        }
        for key, value in flat.items():
            prop = model.metadata_props.add()
            prop.key, prop.value = key, value
        model.doc_string = "nonprehensile policy: obs (batch, 52) -> action (batch, 7) in (-1, 1)"
        onnx.checker.check_model(model)
        onnx.save(model, str(tmp))

    _write_atomic(out, write)


def export_torchscript(actor: torch.nn.Module, metadata: dict, out: Path) -> None:
    extra = {"metadata.json": json.dumps(metadata)}
    with warnings.catch_warnings():  # torch.jit is deprecated in favour of torch.export, still the format asked for
        warnings.simplefilter("ignore")
        module = torch.jit.script(actor)
        _write_atomic(out, lambda tmp: torch.jit.save(module, str(tmp), _extra_files=extra))


def export(*, checkpoint: str | Path | None = None, fmt: str = "onnx", out: str | Path | None = None) -> Path:
    """``nonprehensile export``: check the inputs (ExportError / CheckpointError), write the file, return its path."""
    fmt = fmt.strip().lower()
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}: use onnx or torchscript")
    path = resolve_checkpoint(checkpoint)
    ckpt = read_checkpoint(path)
    out_path = Path(out) if out is not None else default_out(path, fmt)
    check_writable(out_path, "--out")
    metadata = policy_metadata(ckpt, path)
    actor = load_policy(path, "cpu")
    try:
        (export_onnx if fmt == "onnx" else export_torchscript)(actor, metadata, out_path)
    except OSError as e:
        raise ExportError(f"--out {out_path}: {e.strerror or e}") from None
    return out_path


def export_untrained_policy(out: str | Path, seed: int = 0, robot: str = "iiwa7") -> Path:
    """Write an untrained (randomly initialised) policy as ONNX with full metadata: for tests, the bench and
    the FRI dry run where no trained policy exists. Needs torch and onnx."""
    out = Path(out)
    spec = NetworkSpec()
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        policy = ActorCritic(spec)
    ckpt = {"network": spec.to_dict(), "run": {"robot": robot, "seed": seed}, "iteration": 0, "saved_at": None}
    metadata = policy_metadata(ckpt, Path(f"untrained-seed{seed}"))
    export_onnx(policy.actor.eval(), metadata, out)
    return out


def load_policy_file(policy: str | Path) -> tuple[OnnxPolicy, tempfile.TemporaryDirectory | None]:
    """An ``OnnxPolicy`` from an ``.onnx`` file, or from a training checkpoint exported to ONNX in a temporary
    folder (returned, so that the caller keeps it alive; None for an ONNX file)."""
    path = Path(policy)
    if path.suffix == ".onnx":
        return OnnxPolicy(path), None
    ckpt = read_checkpoint(path)
    tmp = tempfile.TemporaryDirectory(prefix="nonprehensile-deploy-")
    out = Path(tmp.name) / (path.stem + ".onnx")
    export_onnx(load_policy(path, "cpu"), policy_metadata(ckpt, path), out)
    return OnnxPolicy(out), tmp
