"""The errors of bad input and the checks a config makes of its fields when it is made."""

from __future__ import annotations

import math


class NonprehensileError(ValueError):
    """Bad input from the user (a flag, a config value, a file): the command line prints the message as one line
    and exits with code 2. Every error meant for the user derives from it."""


class ConfigError(NonprehensileError):
    """An impossible configuration value; the message names the field."""


def check_range(name: str, lo_hi: tuple[float, float], lo: float = -math.inf, hi: float = math.inf) -> None:
    a, b = lo_hi
    if not (math.isfinite(a) and math.isfinite(b)):
        raise ConfigError(f"{name}: bounds must be finite, got {lo_hi}")
    if a > b:
        raise ConfigError(f"{name}: min {a} is greater than max {b}")
    if a < lo or b > hi:
        raise ConfigError(f"{name}: {lo_hi} lies outside [{lo}, {hi}]")


def check_positive(name: str, value: float) -> None:
    if not (math.isfinite(value) and value > 0.0):
        raise ConfigError(f"{name}: must be > 0, got {value}")


def check_nonnegative(name: str, value: float) -> None:
    if not (math.isfinite(value) and value >= 0.0):
        raise ConfigError(f"{name}: must be >= 0, got {value}")


def check_fraction(name: str, value: float) -> None:
    if not 0.0 < value <= 1.0:
        raise ConfigError(f"{name}: must lie in (0, 1], got {value}")


class Checked:
    """A config checks itself when it is made, so a ``dataclasses.replace`` with an impossible value fails at
    once, naming the field."""

    def __post_init__(self) -> None:
        self.validate()
