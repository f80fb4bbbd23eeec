"""The simulation, the joint impedance law and the ball–tray contact: ``env.sim``, ``env.control``,
``env.contact``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nonprehensile.config.checks import (
    Checked,
    ConfigError,
    check_fraction,
    check_nonnegative,
    check_positive,
    check_range,
)


@dataclass(frozen=True, kw_only=True)
class SimConfig(Checked):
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
    nconmax: int = 8
    """Contacts per world reserved in MuJoCo Warp (one pool for all worlds). Measured with a 0.02 m contact gap,
    128 CPU worlds, random actions: 2 per world at most with every ball on its tray, 0.2 with throws; the env
    logs the peak share of the pool (``perf/contact_pool_peak``; 1.0 = full, contacts dropped)."""
    contact_gap: float = 0.02
    """Distance at which MuJoCo Warp starts to track a pair of shapes as a (not yet active) contact, m. Newton's
    default, 0.1 m, kept ten contacts per world at the home pose, nine of them 2–16 cm apart (links 0–2, 4–7,
    4–tray, 5–tray, the ball and the wrist); 0.02 m keeps two and is still more than a ball at 8 m/s moves in a
    physics step (16 mm)."""

    @property
    def control_dt(self) -> float:
        return self.physics_dt * self.decimation

    def validate(self) -> None:
        check_positive("env.sim.physics_dt", self.physics_dt)
        if self.decimation < 1:
            raise ConfigError(f"env.sim.decimation: must be >= 1, got {self.decimation}")
        if self.decimation % 2:
            # Newton swaps two State objects each physics step; an even count keeps the current state in
            # the same object after every control step, which the captured graph relies on.
            raise ConfigError(f"env.sim.decimation: must be even (state swap), got {self.decimation}")
        if self.solver not in ("mujoco", "featherstone"):
            raise ConfigError(f"env.sim.solver: must be 'mujoco' or 'featherstone', got {self.solver!r}")
        if self.njmax < 1 or self.nconmax < 1:
            raise ConfigError("env.sim.njmax / env.sim.nconmax: must be >= 1")
        check_nonnegative("env.sim.contact_gap", self.contact_gap)


@dataclass(frozen=True, kw_only=True)
class ControlConfig(Checked):
    """The computed-torque joint impedance law (paper IV-F, Eq. 1–7)."""

    action_scale: float = 18.0
    """k_a: an action of 1 moves the joint target by k_a·Δt rad within one control step."""
    stiffness: tuple[float, ...] = (400.0, 400.0, 400.0, 400.0, 400.0, 100.0, 100.0)
    """Ks, 1/s² (a desired acceleration per rad of error; M(q) turns it into torque)."""
    damping: tuple[float, ...] = (28.0, 28.0, 28.0, 28.0, 28.0, 14.0, 14.0)
    """Kd, 1/s."""
    target_limit_fraction: float = 0.98
    """Joint targets are clamped to this fraction of the position limits."""

    def validate(self) -> None:
        check_positive("env.control.action_scale", self.action_scale)
        if len(self.stiffness) != 7 or len(self.damping) != 7:
            raise ConfigError("env.control.stiffness / env.control.damping: need 7 values each")
        for i, (k, d) in enumerate(zip(self.stiffness, self.damping, strict=True)):
            check_nonnegative(f"env.control.stiffness[{i}]", k)
            check_nonnegative(f"env.control.damping[{i}]", d)
        check_fraction("env.control.target_limit_fraction", self.target_limit_fraction)

    def top_joint_speed(self, control_dt: float) -> np.ndarray:
        """The joint speeds the law settles at under a full action (a = ±1), rad/s (7).

        The target is q + k_a·Δt·a, re-set from q every control step, so the desired acceleration
        Ks·k_a·Δt·a − Kd·q̇ vanishes at q̇ = Ks·k_a·Δt / Kd: 1.03 rad/s for joints 1–5 and 0.51 rad/s for
        joints 6–7 with the spec's gains, about half the iiwa's velocity limits (tests/test_control.py
        measures it). What the policy can make the tray do is bounded by this, not by the limits alone."""
        ks, kd = np.asarray(self.stiffness, np.float64), np.asarray(self.damping, np.float64)
        with np.errstate(divide="ignore"):
            return np.where(kd > 0.0, ks * self.action_scale * control_dt / kd, np.inf)


@dataclass(frozen=True, kw_only=True)
class ContactConfig(Checked):
    """Ball–tray contact. MuJoCo has no restitution: the bounce comes from the contact's solref,
    calibrated against the coefficient of restitution asked for (docs/physics.md)."""

    restitution: tuple[float, float] = (0.2, 0.4)
    """Coefficient of restitution of ball on tray, sampled per world at reset."""
    friction: tuple[float, float] = (0.5, 1.0)
    """Effective Coulomb friction of the ball–tray pair, sampled per world at reset. MuJoCo has one
    coefficient per shape (no static/dynamic split) and takes the max of the pair, so tray and ball get
    the same value, drawn from the union of the paper's static [0.7, 1.0] and dynamic [0.5, 0.8]."""

    def validate(self) -> None:
        check_range("env.contact.restitution", self.restitution, 0.0, 1.0)
        check_range("env.contact.friction", self.friction, 0.0)
        if self.restitution[1] >= 1.0:
            raise ConfigError("env.contact.restitution: a soft contact cannot return all the energy; max must be < 1")
