"""Deployment: the exported ONNX policy fed from what a real robot cell measures.

On the robot, nothing of the simulator is there: FRI reports the measured joint positions every cycle (no
velocities), a ball tracker reports positions at its own rate with noise and latency, and the task (target,
the thrower's position, v_req) comes from the operator. ``PolicyRunner`` turns those into the 52 observation
values the policy was trained on (``layout.OBS_PARTS``, the same formulas as ``kernels/observations.py``), runs
the policy (onnxruntime, one thread) and returns the joint position targets FRI's POSITION command mode takes::

    runner = PolicyRunner("policy.onnx", target=..., launch_point=..., v_req=throw_back_velocity(...)[0])
    runner.reset(q_measured, t=0.0)
    every 4 ms:   runner.add_ball_measurement(p, sample_time)     # whenever the tracker delivers one
                  out = runner.step(t, q_measured)                 # out.q_target -> FRI setJointPosition

Estimation, per cycle (host, NumPy + MuJoCo):
    joint velocities  finite difference of the measured positions through a first-order low-pass
                      (``SensingConfig.velocity_filter_hz``)
    tray pose, velocity  forward kinematics of the robot's MJCF (MuJoCo ``mj_kinematics`` + ``mj_jacBody``,
                      about 2 µs; it matches the simulator's tray state to float32 precision, quaternion sign
                      included), tray velocity = J(q) q̇_est
    ball              a Kalman filter on position and velocity (``BallFilter``): ballistic (gravity) in flight;
                      on the tray it moves with the tray and rolls, the contact fused as soft measurements
                      along the normal; tracker samples are fused at their sample time (latency) and the
                      estimate is predicted forward to the control time; an innovation beyond the gate (an
                      impact, a bounce) re-opens the velocity uncertainty
    stage             ``task_np.StageTracker``, the host twin of ``kernels/stages.py`` update_stages, on the
                      estimates

Modules: ``policy`` (the ONNX file), ``estimation`` (joint velocities, arm kinematics, ball filter), ``runner``
(``PolicyRunner``, ``throw_back_velocity``, ``time_runner_cycle``); the stage machine and the observation are
``nonprehensile.task.task_np``, shared with the simulator's tests. ``nonprehensile.tools.deploy_sim`` closes the loop
against the simulator (``eval --deploy-sim``).

Frames: robot base frame (= the simulator's world frame), SI units, quaternions (x, y, z, w) as in the
observation. This package imports neither Warp nor torch at import time: a robot PC needs NumPy, MuJoCo and
onnxruntime only.
"""

from nonprehensile.config import DEFAULT_GRAVITY, SensingConfig
from nonprehensile.deploy.estimation import ArmModel, BallFilter, JointVelocityEstimator, TrayHistory, TrayState
from nonprehensile.deploy.policy import DeployError, OnnxPolicy
from nonprehensile.deploy.runner import Estimates, PolicyRunner, RunnerStep, throw_back_velocity, time_runner_cycle
from nonprehensile.task.task_np import StageTracker, build_observation

__all__ = [
    "DEFAULT_GRAVITY",
    "ArmModel",
    "BallFilter",
    "DeployError",
    "Estimates",
    "JointVelocityEstimator",
    "OnnxPolicy",
    "PolicyRunner",
    "RunnerStep",
    "SensingConfig",
    "StageTracker",
    "TrayHistory",
    "TrayState",
    "build_observation",
    "throw_back_velocity",
    "time_runner_cycle",
]
