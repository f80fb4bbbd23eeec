"""Every knob of nonprehensile, as frozen dataclasses, one per concern.

Variants are made with ``dataclasses.replace``; ``validate()`` refuses impossible values at start,
naming the field. Units are SI; "control step" is the 4 ms step at which the policy acts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields


class ConfigError(ValueError):
    """An impossible configuration value; the message names the field."""


def _check_range(name: str, lo_hi: tuple[float, float], lo: float = -math.inf, hi: float = math.inf) -> None:
    a, b = lo_hi
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ConfigError(f"{name}: bounds must be finite, got {lo_hi}")
    if a > b:
        raise ConfigError(f"{name}: min {a} is greater than max {b}")
    if a < lo or b > hi:
        raise ConfigError(f"{name}: {lo_hi} lies outside [{lo}, {hi}]")


def _check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{name}: must be > 0, got {value}")


def _check_nonnegative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"{name}: must be >= 0, got {value}")


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    robot: str = "iiwa7"
    """Robot model: ``iiwa7`` (KUKA LBR iiwa 7 R800, the paper's) or ``iiwa14`` (iiwa 14 R820)."""
    physics_dt: float = 0.002
    """Physics step, s (500 Hz)."""
    decimation: int = 2
    """Physics steps per control step (250 Hz control)."""
    solver: str = "mujoco"
    """``mujoco`` (Newton's SolverMuJoCo on MuJoCo Warp, the default) or ``featherstone`` (Newton's
    differentiable SolverFeatherstone, for gradients through short rollouts; no calibrated contact)."""
    njmax: int = 48
    """Constraint rows per world reserved in MuJoCo Warp (ball–tray contact, ball–arm contacts,
    joint limits)."""
    nconmax: int = 16
    """Contacts per world reserved in MuJoCo Warp."""

    @property
    def control_dt(self) -> float:
        return self.physics_dt * self.decimation

    def validate(self) -> None:
        _check_positive("sim.physics_dt", self.physics_dt)
        if self.decimation < 1:
            raise ConfigError(f"sim.decimation: must be >= 1, got {self.decimation}")
        if self.decimation % 2:
            # Newton swaps two State objects each physics step; an even count keeps the current state in
            # the same object after every control step, which the captured graph relies on.
            raise ConfigError(f"sim.decimation: must be even (state swap), got {self.decimation}")
        if self.solver not in ("mujoco", "featherstone"):
            raise ConfigError(f"sim.solver: must be 'mujoco' or 'featherstone', got {self.solver!r}")
        if self.njmax < 1 or self.nconmax < 1:
            raise ConfigError("sim.njmax / sim.nconmax: must be >= 1")


@dataclass(frozen=True, kw_only=True)
class ControlConfig:
    """The computed-torque joint impedance law (SPEC section 2, paper Eq. 1–7)."""

    action_scale: float = 18.0
    """k_a: an action of 1 moves the joint target by k_a·Δt rad within one control step."""
    stiffness: tuple[float, ...] = (400.0, 400.0, 400.0, 400.0, 400.0, 100.0, 100.0)
    """Ks, 1/s² (a desired acceleration per rad of error; M(q) turns it into torque)."""
    damping: tuple[float, ...] = (28.0, 28.0, 28.0, 28.0, 28.0, 14.0, 14.0)
    """Kd, 1/s."""
    target_limit_fraction: float = 0.98
    """Joint targets are clamped to this fraction of the position limits."""

    def validate(self) -> None:
        _check_positive("control.action_scale", self.action_scale)
        if len(self.stiffness) != 7 or len(self.damping) != 7:
            raise ConfigError("control.stiffness / control.damping: need 7 values each")
        for i, (k, d) in enumerate(zip(self.stiffness, self.damping, strict=True)):
            _check_nonnegative(f"control.stiffness[{i}]", k)
            _check_nonnegative(f"control.damping[{i}]", d)
        if not 0.0 < self.target_limit_fraction <= 1.0:
            raise ConfigError(f"control.target_limit_fraction: must lie in (0, 1], got {self.target_limit_fraction}")


@dataclass(frozen=True, kw_only=True)
class ContactConfig:
    """Ball–tray contact. MuJoCo has no restitution: the bounce comes from the contact's solref,
    calibrated against the coefficient of restitution asked for (docs/physics.md)."""

    restitution: tuple[float, float] = (0.2, 0.4)
    """Coefficient of restitution of ball on tray, sampled per world at reset."""
    friction: tuple[float, float] = (0.5, 1.0)
    """Effective Coulomb friction of the ball–tray pair, sampled per world at reset. MuJoCo has one
    coefficient per shape (no static/dynamic split) and takes the max of the pair, so tray and ball get
    the same value, drawn from the union of the paper's static [0.7, 1.0] and dynamic [0.5, 0.8]."""

    def validate(self) -> None:
        _check_range("contact.restitution", self.restitution, 0.0, 1.0)
        _check_range("contact.friction", self.friction, 0.0)
        if self.restitution[1] >= 1.0:
            raise ConfigError("contact.restitution: a soft contact cannot return all the energy; max must be < 1")


# === task: stages, terminations, rewards, observations (kernels/stages.py, rewards.py, ...) ===
# (TASK-CONFIG-END)

# === randomization and throws (kernels/randomize.py, nonprehensile/throws.py) ===
# (RANDOMIZATION-CONFIG-END)

# === learning (nonprehensile/ppo.py, nonprehensile/runner.py) ===
# (LEARNING-CONFIG-END)


def validate_all(*configs) -> None:
    """Run ``validate()`` of each config (and of nested configs) so that a bad value fails at start."""
    for cfg in configs:
        cfg.validate()
        for f in fields(cfg):
            value = getattr(cfg, f.name)
            if hasattr(value, "validate") and f.name != "validate":
                value.validate()


__all__ = [
    "ConfigError",
    "ContactConfig",
    "ControlConfig",
    "SimConfig",
    "field",
    "validate_all",
]
