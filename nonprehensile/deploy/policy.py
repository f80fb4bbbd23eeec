"""The exported policy file on the robot PC: ``OnnxPolicy`` (onnxruntime, one thread, our metadata checked),
an untrained one for dry runs, and a training checkpoint exported on the fly."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from nonprehensile.config import EnvConfig, NonprehensileError, config_from_dict
from nonprehensile.layout import ACTION_DIM, LAYOUT_VERSION, OBS_DIM
from nonprehensile.sim.robots import RobotSpec, get_robot


class DeployError(NonprehensileError):
    """Bad input to the deployment tools (a file, a flag, a policy without our metadata); one line."""


class OnnxPolicy:
    """An exported policy (nonprehensile/tools/export.py) in onnxruntime: ``policy(obs (B, 52)) -> action (B, 7)``.

    One intra-op and one inter-op thread, sequential execution: a control loop must not fan out over cores it
    shares with the FRI client. The metadata (robot, action scale, control step, limits) is read from the
    file; a file without it, or for another observation layout, is refused."""

    def __init__(self, path: str | Path, threads: int = 1):
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise DeployError(f"no policy file at {self.path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = threads
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for a damaged file
            first = (str(e).strip().splitlines() or [""])[0][:160]
            raise DeployError(f"{self.path} is not a loadable ONNX model ({first})") from None
        props = self.session.get_modelmeta().custom_metadata_map
        if "nonprehensile" not in props:
            raise DeployError(f"{self.path} holds no nonprehensile metadata (export it with `nonprehensile export`)")
        meta = json.loads(props["nonprehensile"])
        if (meta.get("layout_version"), meta.get("obs_dim"), meta.get("action_dim")) != (
            LAYOUT_VERSION,
            OBS_DIM,
            ACTION_DIM,
        ):
            raise DeployError(
                f"{self.path} was exported for observation layout {meta.get('layout_version')}; "
                f"this code builds layout {LAYOUT_VERSION}"
            )
        self.metadata = meta
        try:
            self.robot: RobotSpec = get_robot(meta["robot"]["name"])
        except ValueError as e:
            raise DeployError(f"{self.path}: {e}") from None
        action = meta["action"]
        self.action_scale = float(action["action_scale"])
        self.control_dt = float(action["control_dt"])
        self.target_limit_fraction = float(action["target_limit_fraction"])
        self.q_limit = np.asarray(meta["robot"]["joint_pos_limit"], dtype=np.float64)
        self.env_config: EnvConfig | None = None
        """The env the policy was trained in (the metadata's ``env_config``); None in a file exported before it."""
        if isinstance(meta.get("env_config"), dict):
            try:
                self.env_config = config_from_dict(EnvConfig, meta["env_config"])
            except (ValueError, TypeError) as e:
                raise DeployError(f"{self.path}: its env_config is not one this code can build ({e})") from None
        self.input_name = self.session.get_inputs()[0].name
        self.output_name = self.session.get_outputs()[0].name

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        obs = np.ascontiguousarray(obs, dtype=np.float32)
        return self.session.run([self.output_name], {self.input_name: obs.reshape(-1, OBS_DIM)})[0]
