"""How ``nonprehensile.deploy.PolicyRunner`` plugs into a KUKA FRI client loop. Interfaces only: no KUKA SDK
code; ``--dry-run`` runs the loop for a second against a fake robot and a fake ball tracker.

On the robot, KUKA's FRI Client SDK (C++, ``KUKA::FRI::LBRClient``) calls four callbacks of the client once per
FRI cycle; ``TrayPolicyClient`` below has the same four, so a thin C++ (pybind11) or Python binding of the SDK
calls into it. Set up the Sunrise application for this policy:

- FRI send period 4 ms (the policy's control step, ``policy.control_dt``), receive multiplier 1;
- client command mode POSITION: ``command()`` sends the joint position targets (``RunnerStep.q_target``); the
  robot's own joint controller then tracks them. The simulator ran a computed-torque impedance law
  (``ControlConfig``: Ks, Kd in 1/s²) on those same targets, so the tracking differs; that gap is not measured
  here. With command mode TORQUE, send ``runner.torque(q_target, include_gravity=False)`` as well (the robot
  adds its own gravity compensation; check the FRI manual of your Sunrise version);
- FRI reports measured joint positions (``getMeasuredJointPosition``), no velocities: the runner estimates them.

The ball tracker (motion capture, a camera) is separate hardware: ``BallTracker.poll()`` returns the samples that
arrived since the last call, each with its sample time on the runner's clock (a tracker without time stamps:
pass None and the runner subtracts ``SensingConfig.tracker_latency_s``).

FRI session states (``KUKA::FRI::ESessionState``): IDLE, MONITORING_WAIT, MONITORING_READY, COMMANDING_WAIT,
COMMANDING_ACTIVE. In COMMANDING_WAIT FRI expects the commanded position to follow the robot's interpolator
(``getIpoJointPosition``); the policy takes over in COMMANDING_ACTIVE.

    python examples/fri_client.py --dry-run                  # an untrained policy, 1 s
    python examples/fri_client.py --dry-run --policy runs/<run>/checkpoints/model_005000.onnx
"""

from __future__ import annotations

import argparse
import tempfile
import time
from enum import IntEnum
from pathlib import Path
from typing import Protocol

import numpy as np

from nonprehensile.deploy import OnnxPolicy, PolicyRunner, SensingConfig, throw_back_velocity


class SessionState(IntEnum):
    """Mirror of ``KUKA::FRI::ESessionState``."""

    IDLE = 0
    MONITORING_WAIT = 1
    MONITORING_READY = 2
    COMMANDING_WAIT = 3
    COMMANDING_ACTIVE = 4


class RobotState(Protocol):
    """What the client reads each cycle (``LBRClient::robotState()`` in the SDK)."""

    def measured_joint_position(self) -> np.ndarray:
        """``getMeasuredJointPosition()``: 7 joint angles, rad."""

    def ipo_joint_position(self) -> np.ndarray:
        """``getIpoJointPosition()``: the robot interpolator's joint positions, rad (to echo in COMMANDING_WAIT)."""

    def time(self) -> float:
        """``getTimestampSec() + 1e-9 getTimestampNanoSec()``: the sample time of this cycle, s."""


class RobotCommand(Protocol):
    """What the client writes each cycle (``LBRClient::robotCommand()`` in the SDK)."""

    def set_joint_position(self, q: np.ndarray) -> None:
        """``setJointPosition(const double*)``, rad."""

    def set_torque(self, tau: np.ndarray) -> None:
        """``setTorque(const double*)``, N·m (command mode TORQUE only)."""


class BallTracker(Protocol):
    def poll(self) -> list[tuple[float | None, np.ndarray]]:
        """The (sample time on the runner's clock or None, ball centre (3,) in the robot base frame, m) samples
        that arrived since the last call."""


class TrayPolicyClient:
    """The four FRI callbacks around a ``PolicyRunner`` (what a ``KUKA::FRI::LBRClient`` subclass does)."""

    def __init__(self, runner: PolicyRunner, state: RobotState, command: RobotCommand, tracker: BallTracker):
        self.runner, self.state, self.cmd, self.tracker = runner, state, command, tracker
        self.session = SessionState.IDLE
        self.t0: float | None = None
        self.cycles = 0
        self.cycle_s: list[float] = []

    def onStateChange(self, old: SessionState, new: SessionState) -> None:  # noqa: N802 (the SDK's names)
        """``LBRClient::onStateChange``: a new episode starts when commanding becomes active."""
        self.session = new
        if new == SessionState.COMMANDING_ACTIVE:
            self.t0 = self.state.time()
            self.runner.reset(self.state.measured_joint_position(), t=0.0)

    def monitor(self) -> None:
        """``LBRClient::monitor``: nothing is commanded; drain the tracker so that stale samples do not pile up."""
        self.tracker.poll()

    def waitForCommand(self) -> None:  # noqa: N802
        """``LBRClient::waitForCommand``: FRI wants the interpolator's position echoed until commanding starts."""
        self.tracker.poll()
        self.cmd.set_joint_position(self.state.ipo_joint_position())

    def command(self) -> None:
        """``LBRClient::command``: one control cycle of the policy."""
        start = time.perf_counter()
        t = self.state.time() - self.t0
        for sample_time, p in self.tracker.poll():
            self.runner.add_ball_measurement(p, None if sample_time is None else sample_time - self.t0)
        out = self.runner.step(t, self.state.measured_joint_position())
        self.cmd.set_joint_position(out.q_target)
        self.cycle_s.append(time.perf_counter() - start)
        self.cycles += 1


# --- the dry run ---------------------------------------------------------------------------------------------------


class FakeRobot:
    """A robot that reaches every commanded joint position by the next cycle (``RobotState`` and
    ``RobotCommand`` in one)."""

    def __init__(self, q0, dt: float):
        self.q = np.array(q0, dtype=np.float64)
        self.q_cmd = self.q.copy()
        self.dt = dt
        self.t = 0.0

    def measured_joint_position(self) -> np.ndarray:
        return self.q.copy()

    def ipo_joint_position(self) -> np.ndarray:
        return self.q.copy()

    def time(self) -> float:
        return self.t

    def set_joint_position(self, q) -> None:
        self.q_cmd = np.asarray(q, dtype=np.float64).copy()

    def set_torque(self, tau) -> None:
        raise NotImplementedError("the fake robot runs in POSITION mode")

    def tick(self) -> None:
        self.q = self.q_cmd.copy()
        self.t += self.dt


class FakeTracker:
    """A ball thrown at the robot, seen at ``rate_hz`` with Gaussian noise and a fixed latency."""

    def __init__(self, robot: FakeRobot, sensing: SensingConfig, launch, velocity, seed: int = 0):
        self.robot, self.cfg = robot, sensing
        self.p0, self.v0 = np.asarray(launch, dtype=np.float64), np.asarray(velocity, dtype=np.float64)
        self.rng = np.random.default_rng(seed)
        self.next_sample = 0.0
        self.in_flight: list[tuple[float, float, np.ndarray]] = []

    def truth(self, t: float) -> np.ndarray:
        return self.p0 + self.v0 * t + 0.5 * np.array([0.0, 0.0, -9.81]) * t * t

    def poll(self) -> list[tuple[float | None, np.ndarray]]:
        now = self.robot.time()
        while self.next_sample <= now:
            p = self.truth(self.next_sample) + self.rng.normal(0.0, self.cfg.tracker_noise_m, 3)
            self.in_flight.append((self.next_sample + self.cfg.tracker_latency_s, self.next_sample, p))
            self.next_sample += 1.0 / self.cfg.tracker_rate_hz
        arrived = [(ts, p) for arrival, ts, p in self.in_flight if arrival <= now]
        self.in_flight = [s for s in self.in_flight if s[0] > now]
        return arrived


def dry_run(policy_path: Path, seconds: float, realtime: bool = True) -> dict:
    """The client against ``FakeRobot`` and ``FakeTracker``, paced at the FRI period when ``realtime``."""
    policy = OnnxPolicy(policy_path)
    sensing = SensingConfig()
    dt = policy.control_dt
    launch, v0 = np.array([2.8, 0.0, 1.3]), np.array([-3.2, 0.0, 2.4])
    robot = FakeRobot(policy.robot.home, dt)
    tracker = FakeTracker(robot, sensing, launch, v0)
    v_req, _ = throw_back_velocity(launch, robot=policy.robot)
    runner = PolicyRunner(policy, target=[0.45, 0.1, 0.97], launch_point=launch, v_req=v_req, sensing=sensing)
    client = TrayPolicyClient(runner, robot, robot, tracker)
    states = [SessionState.MONITORING_WAIT, SessionState.MONITORING_READY, SessionState.COMMANDING_WAIT]
    old = SessionState.IDLE
    cycles = int(round(seconds / dt))
    next_tick = time.perf_counter()
    for k in range(cycles):
        new = states[k] if k < len(states) else SessionState.COMMANDING_ACTIVE
        if new != old:
            client.onStateChange(old, new)
            old = new
        if new == SessionState.COMMANDING_ACTIVE:
            client.command()
        elif new == SessionState.COMMANDING_WAIT:
            client.waitForCommand()
        else:
            client.monitor()
        robot.tick()
        if realtime:
            next_tick += dt
            time.sleep(max(0.0, next_tick - time.perf_counter()))
    err = float(np.linalg.norm(runner.est.ball_pos - tracker.truth(robot.time() - dt)))
    cycle_us = 1e6 * np.asarray(client.cycle_s)
    return {
        "cycles": client.cycles,
        "stage": runner.stage,
        "ball_error_m": err,
        "cycle_median_us": float(np.median(cycle_us)),
        "cycle_max_us": float(cycle_us.max()),
        "q": robot.q,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dry-run", action="store_true", help="run against a fake robot and tracker")
    parser.add_argument("--policy", type=Path, default=None, help="an exported .onnx (default: an untrained one)")
    parser.add_argument("--seconds", type=float, default=1.0, help="length of the dry run, s")
    args = parser.parse_args()
    if not args.dry_run:
        parser.error("only --dry-run is implemented here: bind TrayPolicyClient to the FRI Client SDK for a robot")
    with tempfile.TemporaryDirectory() as tmp:
        path = args.policy
        if path is None:  # torch and onnx make it; a robot PC given an exported policy needs neither
            from nonprehensile.tools.export import export_untrained_policy

            path = export_untrained_policy(Path(tmp) / "untrained.onnx")
        r = dry_run(path, args.seconds)
    print(
        f"dry run: {r['cycles']} commanded cycles, stage {r['stage']}, ball estimate {1000 * r['ball_error_m']:.1f} mm "
        f"from the truth, cycle median {r['cycle_median_us']:.0f} µs (max {r['cycle_max_us']:.0f} µs)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
