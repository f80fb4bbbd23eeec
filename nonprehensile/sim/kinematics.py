"""The arm's kinematics, batched over worlds, on any device: forward kinematics of the tray frame and its Jacobian
(one Warp launch in float32, the PyTorch chain for float64 or gradients); damped-least-squares inverse kinematics
for a tray pose, and a levelled joint-space path, in Warp kernels (``kernels/kinematics.py``: one launch per plan,
where PyTorch took 150 operations per iteration).

Read from the robot's MJCF (every joint turns about its local +z at its body's origin; ``assets/``), so it is the
simulator's own chain; ``tests/test_expert.py`` compares it with MuJoCo's ``mj_jacBody``. The scripted expert
(``nonprehensile.policies.expert``) runs on it, so that a teacher for thousands of worlds needs no host loop.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
import warp as wp

from nonprehensile.kernels import kinematics as kinematics_k
from nonprehensile.layout import NUM_JOINTS
from nonprehensile.sim.robots import RobotSpec

TRAY_BODY = "tray"
IK_ITERATIONS, IK_LIMIT_FRACTION, IK_DAMPING, IK_MAX_STEP = 60, 0.95, 1e-3, 0.3
"""Damped least squares of a tray pose (``solve_tray_pose``, the expert's catch pose): its iterations, the share of
each joint's limit it stays inside, its damping, the largest step's norm (rad)."""


def _quat_matrix(q) -> np.ndarray:
    """Rotation matrix of a MuJoCo quaternion (w, x, y, z)."""
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


class ArmKinematics:
    """The serial chain link1 … link7 → tray of ``robot``'s MJCF as tensors on ``device``."""

    def __init__(self, robot: RobotSpec, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32):
        model = mujoco.MjModel.from_xml_path(robot.mjcf_path)
        names = [f"link{i}" for i in range(1, NUM_JOINTS + 1)] + [TRAY_BODY]
        ids = [model.body(n).id for n in names]
        for i, b in enumerate(ids[1:], start=1):
            if model.body_parentid[b] != ids[i - 1]:
                raise ValueError(f"{robot.mjcf}: {names[i]} is not a child of {names[i - 1]}")
        self.device, self.dtype = torch.device(device), dtype
        self.offset = torch.tensor(np.array([model.body_pos[b] for b in ids]), device=self.device, dtype=dtype)
        """(8, 3) each body's origin in its parent's frame, m."""
        self.rotation = torch.tensor(np.array([_quat_matrix(model.body_quat[b]) for b in ids]), device=self.device,
                                     dtype=dtype)  # fmt: skip
        """(8, 3, 3) each body's frame in its parent's frame (before its joint turns)."""
        self.q_limit = torch.tensor(robot.q_limit, device=self.device, dtype=dtype)
        self._chain = None
        self._stream = None  # the Warp wrapper of a PyTorch stream that is not Warp's (``_launch_args``)

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(joint origins (N, 7, 3), joint axes (N, 7, 3), tray position (N, 3), tray rotation (N, 3, 3)) at joint
        positions q (N, 7), base frame. In float32 without gradients one Warp launch (``chain_frames``), else the
        chain in PyTorch (``torch_forward``)."""
        if self.dtype != torch.float32 or (q.requires_grad and torch.is_grad_enabled()):
            return self.torch_forward(q)
        n = q.shape[0]
        origins = torch.empty(n, NUM_JOINTS, 3, device=self.device, dtype=torch.float32)
        axes = torch.empty(n, NUM_JOINTS, 3, device=self.device, dtype=torch.float32)
        pos = torch.empty(n, 3, device=self.device, dtype=torch.float32)
        rot = torch.empty(n, 3, 3, device=self.device, dtype=torch.float32)
        if n:
            wp.launch(kinematics_k.chain_frames, dim=n, inputs=[self.chain, self._wp(q, kinematics_k.vec7)],
                      outputs=[wp.from_torch(origins, dtype=kinematics_k.mat73),
                               wp.from_torch(axes, dtype=kinematics_k.mat73), wp.from_torch(pos, dtype=wp.vec3),
                               wp.from_torch(rot, dtype=wp.mat33)], **self._launch_args())  # fmt: skip
        return origins, axes, pos, rot

    def torch_forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """``forward`` in PyTorch: any dtype, differentiable."""
        q = q.to(self.dtype)
        n = q.shape[0]
        rot = torch.eye(3, device=self.device, dtype=self.dtype).expand(n, 3, 3)
        pos = torch.zeros(n, 3, device=self.device, dtype=self.dtype)
        cos, sin = torch.cos(q), torch.sin(q)
        origins, axes = [], []
        for i in range(NUM_JOINTS):
            pos = pos + rot @ self.offset[i]
            rot = rot @ self.rotation[i]
            origins.append(pos)
            axes.append(rot[:, :, 2])
            c, s = cos[:, i, None], sin[:, i, None]
            # rot @ Rz(q_i): the first two columns turn about the third
            x, y = rot[:, :, 0], rot[:, :, 1]
            rot = torch.stack((c * x + s * y, -s * x + c * y, rot[:, :, 2]), dim=2)
        pos = pos + rot @ self.offset[NUM_JOINTS]
        rot = rot @ self.rotation[NUM_JOINTS]
        return torch.stack(origins, 1), torch.stack(axes, 1), pos, rot

    def jacobian(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(linear Jacobian of the tray frame's origin (N, 3, 7) m/rad, angular Jacobian (N, 3, 7), tray position
        (N, 3), tray rotation (N, 3, 3)), world axes."""
        origins, axes, pos, rot = self.forward(q)
        linear = torch.cross(axes, pos[:, None, :] - origins, dim=-1).transpose(1, 2)
        return linear, axes.transpose(1, 2), pos, rot

    def solve_tray_pose(
        self,
        point: torch.Tensor,
        normal: torch.Tensor,
        q_start: torch.Tensor,
        *,
        iterations: int = IK_ITERATIONS,
        limit_fraction: float = IK_LIMIT_FRACTION,
        damping: float = IK_DAMPING,
        max_step: float = IK_MAX_STEP,
        q_rest: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Joint positions (N, 7) that put the tray frame at ``point`` (N, 3) with its normal along ``normal``
        (N, 3, unit), from ``q_start`` (N, 7): damped least squares on 5 rows (position, and the tilt about the
        tray's own x and y: its yaw is free), the null space pulled towards the start, joints kept inside
        ``limit_fraction`` of their limits; ``q_rest``: where the null space pulls (default the start). The batched
        twin of ``throws.solve_tray_ik`` (no self-contact check)."""
        n = point.shape[0]
        q_out = torch.empty(n, NUM_JOINTS, device=self.device, dtype=torch.float32)
        if n:
            start = self._f32(q_start)
            rest = start if q_rest is None else self._f32(q_rest)
            wp.launch(kinematics_k.solve_tray_poses, dim=n, inputs=[
                self.chain, self._all_rows(n), self._wp(point, wp.vec3), self._wp(normal, wp.vec3),
                self._wp(start, kinematics_k.vec7),
                self._wp(rest, kinematics_k.vec7), iterations, limit_fraction, damping, max_step,
                wp.from_torch(q_out, dtype=kinematics_k.vec7)], **self._launch_args())  # fmt: skip
        return q_out.to(self.dtype)

    def level_path(
        self, q_from: torch.Tensor, q_to: np.ndarray, waypoints: int, *, iterations: int = 30,
        limit_fraction: float = IK_LIMIT_FRACTION, damping: float = IK_DAMPING, max_step: float = IK_MAX_STEP,
        rows: torch.Tensor | None = None, out: torch.Tensor | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """(N, waypoints + 1, 7): the straight joint-space path from each row of ``q_from`` (N, 7) to ``q_to`` (7,
        on the host: a kernel argument), each inner waypoint levelled as ``solve_tray_pose`` does it (tray normal
        +z) where the straight path puts the tray, from the waypoint before (no jumps), its null space pulled to the
        straight path's joints; both ends as given (level already where they are the expert's poses). With ``rows``
        (N, bool) and ``out`` (N, waypoints + 1, 7, float32): only those rows, planned into ``out`` in place, in one
        launch whatever the rows (no host test of which ones)."""
        n = q_from.shape[0]
        path = out if out is not None else torch.empty(n, waypoints + 1, NUM_JOINTS, device=self.device,
                                                       dtype=torch.float32)  # fmt: skip
        if n:
            to = np.asarray(q_to, dtype=np.float32)
            mask = self._all_rows(n) if rows is None else wp.from_torch(rows.contiguous(), dtype=wp.bool)
            wp.launch(kinematics_k.plan_level_paths, dim=n, inputs=[
                self.chain, mask, self._wp(q_from, kinematics_k.vec7), kinematics_k.vec7(*to), iterations,
                limit_fraction, damping, max_step, wp.from_torch(path, dtype=kinematics_k.vec7)],
                **self._launch_args())  # fmt: skip
        return path if out is not None else path.to(self.dtype)

    def plan_catches(
        self, rows: torch.Tensor, launch_point: torch.Tensor, ball_vel: torch.Tensor, gravity: torch.Tensor, *,
        aim: tuple[float, float, float], radius: float, face: float, q_home: tuple[float, ...], dt: float,
        flight_steps: int, out: torch.Tensor,
    ) -> None:  # fmt: skip
        """The scripted expert's catch poses of the ``rows`` (N, bool) into ``out`` (N, 7, float32) in place, one
        launch (``kernels/kinematics.py:plan_catches``): on each ball's known flight (launch point, velocity,
        gravity: (N, 3) each), the point nearest ``aim`` while it descends, the tray's normal turned ``face`` of
        the way towards the incoming ball, the pose from ``q_home`` by ``solve_tray_pose``'s least squares."""
        n = rows.shape[0]
        if n:
            wp.launch(kinematics_k.plan_catches, dim=n, inputs=[
                self.chain, wp.from_torch(rows.contiguous(), dtype=wp.bool), self._wp(launch_point, wp.vec3),
                self._wp(ball_vel, wp.vec3), self._wp(gravity, wp.vec3), wp.vec3(*aim), radius, face,
                kinematics_k.vec7(*q_home), dt, flight_steps, IK_ITERATIONS, IK_LIMIT_FRACTION, IK_DAMPING,
                IK_MAX_STEP], outputs=[wp.from_torch(out, dtype=kinematics_k.vec7)],
                **self._launch_args())  # fmt: skip

    def track(
        self, q: torch.Tensor, tray_ref: torch.Tensor, normal: torch.Tensor, v_ref: torch.Tensor, *,
        position_gain: float, tilt_gain: float, damping: float, top: tuple[float, ...],
        posture_to: tuple[float, ...] | None, posture_gain: float = 0.0,
    ) -> torch.Tensor:  # fmt: skip
        """The scripted expert's tracking law (``kernels/kinematics.py:track_tray``) as actions (N, 7): the tray
        frame towards ``tray_ref`` (N, 3) with the feed-forward ``v_ref`` (N, 3), its normal towards ``normal`` (N,
        3), joint velocities over the top speeds ``top`` (7, host); with ``posture_to`` (7, host) a null-space pull
        there, scaled together, else clamped each."""
        n = q.shape[0]
        action = torch.empty(n, NUM_JOINTS, device=self.device, dtype=torch.float32)
        if n:
            pull_to = posture_to if posture_to is not None else (0.0,) * NUM_JOINTS
            wp.launch(kinematics_k.track_tray, dim=n, inputs=[
                self.chain, self._wp(q, kinematics_k.vec7), self._wp(tray_ref, wp.vec3), self._wp(normal, wp.vec3),
                self._wp(v_ref, wp.vec3), position_gain, tilt_gain, damping, kinematics_k.vec7(*top),
                int(posture_to is not None), kinematics_k.vec7(*pull_to), posture_gain],
                outputs=[wp.from_torch(action, dtype=kinematics_k.vec7)], **self._launch_args())  # fmt: skip
        return action

    def _all_rows(self, n: int) -> wp.array:
        return wp.from_torch(torch.ones(n, dtype=torch.bool, device=self.device), dtype=wp.bool)

    # --- the Warp side: one launch per plan, iterating in registers (kernels/kinematics.py says why) -----------

    @property
    def chain(self) -> kinematics_k.Chain:
        """The chain as the kernels take it, on this device's Warp twin (made at first use)."""
        if self._chain is None:
            wp.init()  # a no-op once the env has started Warp; ArmKinematics also runs alone (tests, scripts)
            dev = wp.device_from_torch(self.device)
            c = kinematics_k.Chain()
            c.offset = wp.array(self.offset.to("cpu", torch.float32).numpy(), dtype=wp.vec3, device=dev)
            c.rotation = wp.array(self.rotation.to("cpu", torch.float32).numpy(), dtype=wp.mat33, device=dev)
            c.q_limit = wp.array(self.q_limit.to("cpu", torch.float32).numpy(), dtype=wp.float32, device=dev)
            self._chain = c
        return self._chain

    def _f32(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype == torch.float32 and x.device == self.device and x.is_contiguous() and not x.requires_grad:
            return x  # as the kernels take it: no operation (each one a launch on a GPU, the expert's every step)
        return x.detach().to(self.device, torch.float32).contiguous()

    def _wp(self, x: torch.Tensor, dtype) -> wp.array:
        return wp.from_torch(self._f32(x), dtype=dtype)

    def _launch_args(self) -> dict:
        dev = wp.device_from_torch(self.device)
        if not dev.is_cuda:
            return {"device": dev}
        # On the stream PyTorch is ordering its work on (the env puts PyTorch on Warp's). Never a fresh wrapper of
        # Warp's own stream: a wrapper unregisters its CUDA stream when it is collected, and Warp then refuses to
        # capture on that stream ("unknown stream"); a wrapper of any other stream is made once and kept.
        torch_stream = torch.cuda.current_stream(self.device)
        if torch_stream.cuda_stream == dev.stream.cuda_stream:
            return {"device": dev, "stream": dev.stream}
        if self._stream is None or self._stream.cuda_stream != torch_stream.cuda_stream:
            self._stream = wp.stream_from_torch(torch_stream)
        return {"device": dev, "stream": self._stream}
