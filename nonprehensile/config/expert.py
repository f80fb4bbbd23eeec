"""The scripted expert's gains and references (``--set expert.…``: ``train --teacher expert``, ``eval`` and ``play
--policy expert``; the expert itself is ``nonprehensile/policies/expert.py``)."""

from __future__ import annotations

from dataclasses import dataclass

from nonprehensile.config.checks import ConfigError


@dataclass(frozen=True, kw_only=True)
class ExpertConfig:
    """Gains and references of the scripted expert (SI units)."""

    face: float = 0.5
    """C: share of the angle between +z and the incoming ball that the tray's normal is turned by at the catch."""
    ball_kp: float = 6.0
    """Ball servo: wanted ball acceleration per m of error, 1/s²."""
    ball_kd: float = 4.5
    """Ball servo: wanted ball deceleration per m/s of ball velocity, 1/s."""
    max_tilt: float = 0.25
    """Largest tilt the servo asks of the tray, rad."""
    position_gain: float = 6.0
    """Tray position servo, 1/s."""
    tilt_gain: float = 10.0
    """Tray tilt servo, 1/s."""
    posture_gain: float = 1.0
    """Null-space pull of the joints towards the home pose, 1/s."""
    carrot: float = 0.03
    """MT: the servo's reference runs this far ahead of the ball on the line to the target, m."""
    move_speed: float = 0.25
    """MT: the ball's wanted speed towards the target, m/s (less within ``move_speed / ball_kp`` m of it)."""
    follow_gain: float = 8.0
    """C after the first touch: position and tilt gain of the tray following the bouncing ball, 1/s."""
    follow_tilt_gain: float = 0.25
    """C after the first touch: tray tilt per m/s of the ball's velocity relative to the tray, rad·s/m."""
    follow_max_tilt: float = 0.35
    """C after the first touch: largest tilt against the ball's relative velocity, rad."""
    carry_posture_gain: float = 6.0
    """TB carry: pull of the redundant joints (elbow swivel, tray yaw) towards the carry path's, 1/s."""
    settle_tolerance: float = 0.05
    """TB: the push is fully ready (``READY_RAMP`` above each threshold, not at all) once every joint is this close to
    the wind-up pose, rad, …"""
    settle_joint_speed: float = 0.2
    """… every joint this slow, rad/s (the reference throw is found from rest; from TB starts the expert throws 95 of
    96 balls pushing from 0.2 rad/s, 78 of 96 from 0.25: the faster, the flatter; a student holds the wind-up less
    still than the expert: 0.18 rad/s median), …"""
    settle_ball_speed: float = 0.1
    """… and the ball this slow relative to the tray, m/s, …"""
    settle_ball_offset: float = 0.03
    """… and this close to the tray's centre, m (the reference throw holds from balls up to 2 cm off it)."""
    damping: float = 1e-3
    """Damping of the tray Jacobian's pseudo-inverse (m²)."""

    def __post_init__(self) -> None:
        for name in (
            "ball_kp",
            "ball_kd",
            "max_tilt",
            "position_gain",
            "tilt_gain",
            "carrot",
            "move_speed",
            "damping",
            "carry_posture_gain",
            "settle_tolerance",
            "settle_ball_speed",
            "settle_ball_offset",
            "settle_joint_speed",
        ):
            if not getattr(self, name) > 0.0:
                raise ConfigError(f"expert.{name}: must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.face <= 1.0:
            raise ConfigError(f"expert.face: must lie in [0, 1], got {self.face}")

    def validate(self) -> None:
        """No rule across its fields (``__post_init__`` checks each); here for ``apply_overrides``."""
