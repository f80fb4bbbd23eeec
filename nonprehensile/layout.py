"""The env contract in one place: stage ids, throw results, observation layouts (the policy's and the critic's),
action size.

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


def _slices(parts: tuple[tuple, ...], start: int = 0) -> dict[str, slice]:
    """Each part's slice by name, ``parts`` of (name, size, …) laid out one after another from ``start``."""
    out = {}
    for name, size, *_ in parts:
        out[name] = slice(start, start + size)
        start += size
    return out


OBS: dict[str, slice] = _slices(OBS_PARTS)
"""Slice of each observation part by name, e.g. ``obs[:, OBS["ball_pos"]]``."""
OBS_SCALE: dict[str, float] = {name: scale for name, _, scale in OBS_PARTS}
OBS_DIM = sum(size for _, size, _ in OBS_PARTS)
assert OBS_DIM == 52

LAYOUT_VERSION = "v2-52"
"""Stored in checkpoints and exports; a checkpoint with another layout is refused. v2: target_minus_ball shows
the hover point in H (v1, the paper's, zeroed it before MT)."""

# (name, size, scale): what the critic reads after the policy's 52 values (``CRITIC_OBS_DIM`` in all; SPEC section 8).
# The actor never sees these, so export and deployment keep the 52; the critic sees what decides the return and the
# policy cannot observe: the stage clocks and the true (noise-free) ball state relative to the tray.
CRITIC_EXTRA_PARTS: tuple[tuple[str, int, float], ...] = (
    ("hold_progress", 1, 1.0),  # H and HT: the hold's count over the count it needs; 0 in other stages
    ("stage_time_left", 1, 1.0),  # the frontier stage's budget left, as a share of it (0: its time-out)
    ("episode_time", 1, 1.0),  # the episode's step over its time-out
    ("frontier_onehot", NUM_STAGES, 1.0),  # the highest stage the episode reached
    ("ball_in_tray", 3, 5.0),  # true ball centre minus tray centre in the tray's frame, m (clipped to +-1 m)
    ("ball_vel_in_tray", 3, 0.5),  # true ball velocity minus the tray's, tray frame, m/s (clipped to +-10 m/s)
)


CRITIC_OBS: dict[str, slice] = {**OBS, **_slices(CRITIC_EXTRA_PARTS, OBS_DIM)}
"""Slice of each part of the critic's observation: the policy's 52 (``OBS``), then ``CRITIC_EXTRA_PARTS``."""
CRITIC_OBS_SCALE: dict[str, float] = {**OBS_SCALE, **{name: scale for name, _, scale in CRITIC_EXTRA_PARTS}}
CRITIC_OBS_DIM = OBS_DIM + sum(size for _, size, _ in CRITIC_EXTRA_PARTS)
assert CRITIC_OBS_DIM == 67

# (name, size): what a teacher reads (``Env.views.teacher_obs``, written by ``compute_teacher_observations``): the true
# state and the episode's task in SI units, unscaled and noise-free, as rsl_rl's teachers read a privileged group.
# The scripted expert reads this alone of the env's state; the students the policy's 52.
TEACHER_OBS_PARTS: tuple[tuple[str, int], ...] = (
    ("arm_q", NUM_JOINTS),  # rad
    ("arm_qd", NUM_JOINTS),  # rad/s
    ("tray_pos", 3),
    ("tray_vel", 3),
    ("ball_pos", 3),
    ("ball_vel", 3),
    ("action", ACTION_DIM),  # the last action applied (noised and clipped)
    ("stage", 1),  # the stage id (``Stage``)
    ("episode_step", 1),  # control steps since the episode began (0: it begins now)
    ("hover_point", 3),  # where H holds the ball
    ("target", 3),  # MT's and HT's target
    ("launch_point", 3),  # where the ball was thrown from
    ("launch_velocity", 3),  # the velocity it was thrown with
    ("gravity", 3),
)


TEACHER_OBS: dict[str, slice] = _slices(TEACHER_OBS_PARTS)
"""Slice of each part of the teacher's observation by name."""
TEACHER_OBS_DIM = sum(size for _, size in TEACHER_OBS_PARTS)
assert TEACHER_OBS_DIM == 50
