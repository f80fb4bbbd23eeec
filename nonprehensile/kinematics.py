"""The arm's kinematics in PyTorch, batched over worlds, on any device: forward kinematics of the tray frame, its
Jacobian, and damped-least-squares inverse kinematics for a tray pose.

Read from the robot's MJCF (every joint turns about its local +z at its body's origin; ``assets/``), so it is the
simulator's own chain; ``tests/test_expert.py`` compares it with MuJoCo's ``mj_jacBody``. The scripted expert
(``nonprehensile.expert``) runs on it, so that a teacher for thousands of worlds needs no host loop.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from nonprehensile.layout import NUM_JOINTS
from nonprehensile.robots import RobotSpec

TRAY_BODY = "tray"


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

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(joint origins (N, 7, 3), joint axes (N, 7, 3), tray position (N, 3), tray rotation (N, 3, 3)) at joint
        positions q (N, 7), base frame."""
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
        iterations: int = 60,
        limit_fraction: float = 0.95,
        damping: float = 1e-3,
        max_step: float = 0.3,
        q_rest: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Joint positions (N, 7) that put the tray frame at ``point`` (N, 3) with its normal along ``normal``
        (N, 3, unit), from ``q_start`` (N, 7): damped least squares on 5 rows (position, and the tilt about the
        tray's own x and y: its yaw is free), the null space pulled towards the start, joints kept inside
        ``limit_fraction`` of their limits; ``q_rest``: where the null space pulls (default the start). The batched
        twin of ``throws.solve_tray_ik`` (no self-contact check)."""
        q = q_start.to(self.dtype).clone()
        q_rest = q.clone() if q_rest is None else q_rest.to(self.dtype)
        q_max = limit_fraction * self.q_limit
        eye5 = torch.eye(5, device=self.device, dtype=self.dtype)
        eye7 = torch.eye(NUM_JOINTS, device=self.device, dtype=self.dtype)
        for _ in range(iterations):
            jp, jr, pos, rot = self.jacobian(q)
            err_rot = torch.cross(rot[:, :, 2], normal, dim=-1)
            frame = rot[:, :, :2].transpose(1, 2)  # (N, 2, 3): the tray's own x and y axes
            jac = torch.cat((jp, frame @ jr), dim=1)
            err = torch.cat((point - pos, (frame @ err_rot[:, :, None])[:, :, 0]), dim=1)
            pinv = jac.transpose(1, 2) @ torch.linalg.inv(jac @ jac.transpose(1, 2) + damping * eye5)
            dq = (pinv @ err[:, :, None])[:, :, 0]
            dq = dq + ((eye7 - pinv @ jac) @ (0.1 * (q_rest - q))[:, :, None])[:, :, 0]
            norm = dq.norm(dim=1, keepdim=True)
            dq = dq * torch.clamp(max_step / norm.clamp(min=1e-9), max=1.0)
            q = torch.maximum(torch.minimum(q + dq, q_max), -q_max)
        return q
