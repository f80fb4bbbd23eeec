"""The env contract in one place: stage ids, throw results, observation layout, action size.

Export, deployment and the network all slice observations through ``OBS`` so that the layout is named
exactly once. Frames: robot base frame (= world frame of each world; worlds share the origin).
Quaternions are Warp's (x, y, z, w).
"""

from __future__ import annotations

from enum import IntEnum

NUM_JOINTS = 7
"""The arm's joints (the iiwa's seven revolute joints)."""
ACTION_DIM = NUM_JOINTS
"""Joint target rates, one per joint, in [-1, 1]."""


class Stage(IntEnum):
    """Stage ids; mirrored by the ``STAGE_*`` wp.constants in ``kernels/stages.py`` (a test checks)."""

    CATCH = 0
    STABILIZE = 1
    HOVER = 2
    MOVE_TO_TARGET = 3
    HOVER_AT_TARGET = 4
    THROW_BACK = 5


class ThrowResult(IntEnum):
    """How TB's throw went, judged when the ball leaves the tray; mirrored by ``THROW_*`` in ``kernels/stages.py``."""

    NONE = 0
    SUCCESS = 1
    FAILED = 2


NUM_STAGES = len(Stage)
STAGE_LABELS = ("C", "S", "H", "MT", "HT", "TB")

# (name, size, scale): the order of the 52 observation values (paper Table I). The scale multiplies
# the raw value (SI units) before the policy sees it.
OBS_PARTS: tuple[tuple[str, int, float], ...] = (
    ("prev_action", 7, 1.0),
    ("joint_pos", 7, 1.0),  # scaled to [-1, 1] by the position limits
    ("joint_vel", 7, 0.31),
    ("ball_pos", 3, 0.25),
    ("tray_pos", 3, 1.0),
    ("ball_vel", 3, 0.15),
    ("tray_vel", 3, 0.15),
    ("tray_quat", 4, 1.0),
    ("target_minus_ball", 3, 1.0),  # H: hover point, MT on: target, minus the ball; zero in C and S
    ("release_minus_ball", 3, 0.5),  # zero before TB
    ("vreq_minus_ball_vel", 3, 0.15),  # zero before TB
    ("stage_onehot", NUM_STAGES, 1.0),
)


def _slices() -> dict[str, slice]:
    out, start = {}, 0
    for name, size, _ in OBS_PARTS:
        out[name] = slice(start, start + size)
        start += size
    return out


OBS: dict[str, slice] = _slices()
"""Slice of each observation part by name, e.g. ``obs[:, OBS["ball_pos"]]``."""
OBS_SCALE: dict[str, float] = {name: scale for name, _, scale in OBS_PARTS}
OBS_DIM = sum(size for _, size, _ in OBS_PARTS)
assert OBS_DIM == 52

LAYOUT_VERSION = "v2-52"
"""Stored in checkpoints and exports; a checkpoint with another layout is refused. v2: target_minus_ball shows
the hover point in H (v1, the paper's, zeroed it before MT)."""
