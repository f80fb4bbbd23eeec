"""What the robot cell measures and how the deployment runner estimates from it (nonprehensile/deploy/,
nonprehensile/tools/deploy_sim.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from nonprehensile.config.checks import Checked, ConfigError


@dataclass(frozen=True, kw_only=True)
class SensingConfig(Checked):
    """What the robot cell measures (the deploy-sim evaluation simulates these sensors) and how the runner
    estimates from it. The runner uses the tracker noise for its filter and the latency to time-stamp samples
    that come without a sample time."""

    # sensors
    tracker_rate_hz: float = 100.0
    """Ball tracker sample rate, Hz."""
    tracker_noise_m: float = 0.005
    """Std of the tracker's position noise, per axis, m (Gaussian, white)."""
    tracker_latency_s: float = 0.010
    """Time from a tracker sample to its arrival at the runner, s."""
    encoder_noise_rad: float = 0.0
    """Std of the measured joint position noise, rad (the iiwa's encoders resolve far below 1e-4 rad)."""
    launch_velocity_std: float = 0.3
    """Deploy-sim only: each episode's ball filter starts from the launch point and the true launch velocity
    plus Gaussian noise of this std per axis, m/s, standing for a tracker that saw the throw begin (on a robot
    the runner starts once the ball flies; the simulator's episode starts at the release). ``inf``: no prior,
    the filter starts from rest and learns the velocity from its first samples."""
    # estimator
    velocity_filter_hz: float = 50.0
    """Cutoff of the first-order low-pass on the finite-difference joint velocity, Hz; 0 = no filter. The
    estimate lags the true velocity by about Δt/2 + Δt (1 - α)/α, α = 1 - exp(-2π cutoff Δt): 3.6 ms at 50 Hz
    and 250 Hz control (2 ms without the filter)."""
    flight_accel_noise: float = 0.3
    """Ball filter process noise in flight: sqrt of the white-noise acceleration spectral density, m/s^1.5
    (what the ballistic model misses: drag, spin, gravity error). Air drag on the 0.1 kg, 8 cm ball is about
    0.35 m/s² at 5 m/s; the simulator has none, and 0.1 would filter its flights better (1.9 vs 2.6 mm rms per
    axis in the tests), but a real ball needs the room."""
    contact_accel_noise: float = 0.2
    """Process noise while the ball is on the tray, m/s^1.5 (rolling relative to the tray). 0.2 rather than the 0.5
    of earlier sessions: the policies hold the ball still on the tray, and at 5 mm tracker noise the looser filter's
    velocity noise (median 0.067 m/s against 0.039) cost deploy-sim 3.5 points of success (distill29) and 5.8
    (ft12) on the validation throws; 0.1 cost more again (docs/results.md, "What the deployment's drop is made
    of")."""
    contact_height_std: float = 0.002
    """On the tray, "height of the ball centre above the top face = ball radius" is fused with this std, m."""
    contact_normal_velocity_std: float = 0.05
    """On the tray, "ball velocity along the normal = the tray's" is fused with this std, m/s."""
    contact_normal_speed: float = 0.5
    """The ball counts as resting on the tray for the filter when it is on the tray (stage rule, 1 cm margin)
    and its speed along the normal relative to the tray is below this, m/s; otherwise it flies (a bounce)."""
    gate_chi2: float = 16.27
    """Squared innovation over its variance (3 dof) beyond which a sample is taken as an impact: 99.9%."""
    impact_velocity_std: float = 3.0
    """Velocity std added to the filter on an impact (the velocity is re-learnt from the next samples), m/s."""

    def validate(self) -> None:
        for name in ("tracker_rate_hz", "contact_normal_speed", "gate_chi2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ConfigError(f"sensing.{name}: must be > 0, got {value}")
        for name in ("tracker_noise_m", "tracker_latency_s", "encoder_noise_rad", "velocity_filter_hz",
                     "flight_accel_noise", "contact_accel_noise", "contact_height_std", "contact_normal_velocity_std",
                     "impact_velocity_std"):  # fmt: skip
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"sensing.{name}: must be >= 0, got {value}")
        if not self.launch_velocity_std >= 0.0:  # inf allowed: no prior
            raise ConfigError(f"sensing.launch_velocity_std: must be >= 0 or inf, got {self.launch_velocity_std}")
