"""The robot models in ``assets/`` and the limits that MJCF cannot hold.

Kinematics, masses, position and effort limits are read from the MJCF by the scene; the numbers here
are the datasheet values the tests compare the MJCF against, plus the joint velocity limits (MJCF has
no field for them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

from nonprehensile.config import ConfigError


@dataclass(frozen=True, kw_only=True)
class RobotSpec:
    name: str
    """Name used on the command line (``--robot``)."""
    mjcf: str
    """File name of the MJCF in ``assets/``."""
    q_limit: tuple[float, ...]
    """Symmetric joint position limits, rad."""
    qd_limit: tuple[float, ...]
    """Joint velocity limits, rad/s."""
    tau_limit: tuple[float, ...]
    """Joint torque limits, N·m."""
    mass: float
    """Total mass of links 0–7 (without tray and ball), kg."""
    flange_height: float
    """Height of the flange above the base at q = 0, m."""
    home: tuple[float, ...]
    """Joint positions the arm starts from, rad: tray level in front of the robot, facing the thrower."""

    @property
    def mjcf_path(self) -> str:
        return str(resources.files("nonprehensile.assets").joinpath(self.mjcf))

    def limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_limit, qd_limit, tau_limit) as float32 arrays of 7."""
        return (
            np.asarray(self.q_limit, dtype=np.float32),
            np.asarray(self.qd_limit, dtype=np.float32),
            np.asarray(self.tau_limit, dtype=np.float32),
        )


_DEG = math.pi / 180.0

IIWA7 = RobotSpec(
    name="iiwa7",
    mjcf="iiwa7.xml",
    q_limit=tuple(d * _DEG for d in (170, 120, 170, 120, 170, 120, 175)),
    qd_limit=tuple(d * _DEG for d in (98, 98, 100, 130, 140, 180, 180)),
    tau_limit=(176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0),
    mass=23.9,
    flange_height=1.266,
    # Elbow bent, wrist pitched back so the tray is level, about 0.53 m in front of the base at 0.95 m.
    home=(0.0, 0.35, 0.0, -1.0, 0.0, -1.35, 0.0),
)

IIWA14 = RobotSpec(
    name="iiwa14",
    mjcf="iiwa14.xml",
    q_limit=tuple(d * _DEG for d in (170, 120, 170, 120, 170, 120, 175)),
    qd_limit=tuple(d * _DEG for d in (85, 85, 100, 75, 130, 135, 135)),
    tau_limit=(320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0),
    mass=30.61,
    flange_height=1.306,
    home=(0.0, 0.35, 0.0, -1.0, 0.0, -1.35, 0.0),
)

ROBOTS: dict[str, RobotSpec] = {r.name: r for r in (IIWA7, IIWA14)}


def get_robot(name: str) -> RobotSpec:
    """The robot called ``name``; a ConfigError that lists the known names otherwise."""
    try:
        return ROBOTS[name]
    except KeyError:
        raise ConfigError(f"unknown robot {name!r}; known robots: {', '.join(ROBOTS)}") from None
