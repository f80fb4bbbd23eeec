"""A privileged scripted expert for all six stages, batched over worlds in PyTorch on the env's device: the teacher
of ``train --teacher expert`` and what ``eval/play --policy expert`` run.

It reads the true state (the env's views: arm, tray and ball, the episode's draws, the stage machine), never the
observation, and acts through the same action as the policy (a joint-target rate in [-1, 1]^7 of the impedance law).
No host loop over worlds: a catch plan is made for the worlds whose episode has just begun (one batched inverse
kinematics), everything else is a few tensor operations per step.

What it does, stage by stage (the method and numbers of ``docs/results.md``, "The scripted expert"):

- **C**: the catcher of ``policies/scripted.py``: the ball's free flight is known, so the tray is sent by inverse
  kinematics to the flight point nearest the home tray while the ball descends, its normal turned ``face`` of the way
  towards the incoming ball (0.5 beat 0.7 and 0.4: fewer bounces off, and a tray nearer level to start from).
- **From the first touch on** (S … HT): a ball servo. The ball's wanted horizontal acceleration
  a* = kp (p_ref − p_ball) − kd v_ball is made by tilting the tray (a ball rolling on a plane tilted by θ accelerates
  at 5/7 g sin θ), the tray frame is held under p_ref, and the twist (3 position rows, 2 tilt-rate rows) goes
  through a damped pseudo-inverse of the tray Jacobian, with a null-space pull towards the home posture. The
  reference: S the ball itself (damping only: stop it where it is), H the hover point, MT a carrot a few cm ahead
  on the line to the target, HT the target.
- **TB**: carry the ball to the release reference's wind-up pose, let it settle, then the reference throw (one action
  held for some steps, found in the simulator by ``examples/release_reference.py``; ``_throw``).

From H to HT the servo is a function of what the observation holds (hover point, target, ball, tray and joint
states, the stage), so a student network can clone it; TB's carry pursues a path planned from the pose TB began in
(close to a function of the state), and the push's share of the label is one too (a readiness that ramps in at the
settle's thresholds, plus the last action's share of the way from the hold to the push, amplified, within
``PUSH_PATH_TOLERANCE`` of the push's path; no timer decides it); C and S depend on the throw's plan and the first
touch.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from nonprehensile.config import ExpertConfig
from nonprehensile.layout import TEACHER_OBS, Stage
from nonprehensile.sim.kinematics import ArmKinematics

FLIGHT_STEPS = 400
"""Control steps of the known flight searched for the intercept (1.6 s)."""
ROLLING = 5.0 / 7.0
"""A solid ball rolling on a plane tilted by θ accelerates at 5/7 g sin θ."""
CARRY, SETTLE, PUSH, DONE = 0, 1, 2, 3
"""The phases of the expert's TB."""
CARRY_WAYPOINTS = 32
"""Levelled waypoints of the TB carry's joint-space path."""
CARRY_SPEED_SHARE = 0.85
"""The TB carry moves its slowest joint at this share of the law's top speed."""
CARRY_RAMP = 0.5
"""The TB carry speeds up from rest to its speed in this time at the least, s."""
CARRY_SETTLE_TIME = 0.15
"""The TB carry's last approach to the wind-up pose converges with this time constant, s."""
CARRY_FLOOR_WAYPOINTS = 8
"""The TB carry's speed share never falls below CARRY_SPEED_SHARE × (nearest waypoint / this), so that a student that
stalls on the path is told to go on at the carry's speed. Ramped from the last action alone, the label of an arm that
had stopped 0.4 s short of the wind-up said to creep on at 5 % of the top speed, and a PPO fine-tune stalled there
(docs/results.md, "PPO from the student measured once more")."""
CARRY_LOOKAHEAD = 2
"""The TB carry pursues the path's waypoint this many beyond the nearest."""
PUSH_CHECK_STEPS = 15
"""A throw whose ball is still on the tray this many steps after the push is planned again."""
PUSH_GAIN = 2.5
"""The push's share of the label grows by this per unit of the last action's share along the push, …"""
PUSH_DEADBAND = 0.15
"""… above this share (a student's small error about the hold is not a push)."""
READY_RAMP = 1.25
"""TB's readiness to push falls from 1 at each settle threshold to 0 at this many times it."""
PUSH_PATH_TOLERANCE = 0.06
"""The push's path: joint positions this close (rad, every joint) to the straight joint-space line the push runs
along from the wind-up pose. The expert's own pushes stay within 0.044 rad of it; at 0.15 rad a student that
overshot the wind-up or stopped 0.1 rad short of it, leaning towards the push, was told to push from there, and threw
from 0.25–0.3 m before the release point (half the throws of one seed's student failed so)."""
CARRY_ARRIVED = 0.02
"""The TB carry ends this close to the wind-up pose, in seconds of the slowest joint at top speed."""


class TeacherState:
    """``layout.TEACHER_OBS`` by part: ``arm_q``, ``ball_pos``, … as (N, size) tensors, ``stage`` and ``episode_step``
    as (N,) int64, each a buffer of its own that ``read`` fills from the env's group (contiguous, as the kinematics'
    kernels take them; the same values as the group's)."""

    def __init__(self, group: torch.Tensor):
        self._group = group
        n, dev = group.shape[0], group.device
        for name, part in TEACHER_OBS.items():
            if name in ("stage", "episode_step"):
                setattr(self, name, torch.zeros(n, dtype=torch.int64, device=dev))
            else:
                setattr(self, name, torch.zeros(n, part.stop - part.start, device=dev))

    def read(self) -> None:
        for name, part in TEACHER_OBS.items():
            buf = getattr(self, name)
            buf.copy_(self._group[:, part.start] if buf.dim() == 1 else self._group[:, part])


def _ramp(x: torch.Tensor, at: float) -> torch.Tensor:
    """1 up to ``at``, falling linearly to 0 at ``READY_RAMP`` × ``at``."""
    return ((READY_RAMP * at - x) / ((READY_RAMP - 1.0) * at)).clamp(0.0, 1.0)


class Expert:
    """``expert(obs) -> actions (N, 7)`` on ``env.device``, with the call signature of the trained actor; ``obs`` is
    ignored (the expert reads the env). Worlds whose episode has just begun (``episode_step`` 0) are planned at the
    call."""

    def __init__(self, env, cfg: ExpertConfig | None = None):
        self.env, self.cfg = env, cfg or ExpertConfig()
        self.device = env.device
        robot = env.scene.robot
        self.arm = ArmKinematics(robot, self.device)
        n, dev = env.num_envs, self.device
        self.home = torch.tensor(robot.home, device=dev)
        self.top = torch.tensor(env.cfg.control.top_joint_speed(env.control_dt), device=dev, dtype=torch.float32)
        self.step_rad = env.cfg.control.action_scale * env.control_dt
        self.radius = env.cfg.task.ball_radius
        self.home_tray = self.arm.forward(self.home[None])[2][0]
        self._home_q = tuple(float(x) for x in self.home.cpu())  # once, at the start: kernel arguments
        self._top = tuple(float(x) for x in self.top.cpu())
        self._catch_aim = tuple(float(x) for x in (self.home_tray.cpu() + torch.tensor([0.0, 0.0, self.radius])))
        """Where the catch plan aims the ball's centre: on the tray at home."""
        self.state = TeacherState(env.views.teacher_obs)
        """What the expert reads of the env: the teacher's observation by part, read at each call (``observe``)."""
        self.q_goal = self.home.repeat(n, 1)
        self.touched = torch.zeros(n, dtype=torch.bool, device=dev)
        """The ball has touched the tray in this episode (the servo holds it from then on)."""
        self.hold_z = torch.zeros(n, device=dev)
        """Tray height at the first touch, m: C's tracker after a bounce and S keep the tray there (H holds it under the
        hover point)."""
        ref = env.release
        self.windup_q = np.asarray(ref.windup_q, dtype=np.float32)
        self._windup_q = tuple(float(x) for x in self.windup_q)
        self.windup = torch.tensor(self.windup_q, device=dev)
        self.push_action = torch.tensor(ref.push_action, device=dev, dtype=torch.float32)
        self.push_steps = int(ref.push_steps)
        self.push_span = self.push_action * self.top * (self.push_steps * env.control_dt)
        """The push's path in joint space: where its joint speeds carry the arm from the wind-up pose in its steps (rad,
        7)."""
        self.phase = torch.full((n,), -1, dtype=torch.int64, device=dev)
        """TB: -1 before TB, then CARRY, SETTLE, PUSH, DONE."""
        self.phase_step = torch.zeros(n, dtype=torch.int64, device=dev)
        """TB: control steps spent in the phase."""
        self.carry_path = self.home.repeat(n, CARRY_WAYPOINTS + 1, 1)
        """TB: the carry's levelled joint-space waypoints, (N, CARRY_WAYPOINTS + 1, 7)."""
        self.windup_tray = self.arm.forward(self.windup[None])[2][0]

    def observe(self) -> TeacherState:
        """Read the env's state (its teacher's observation) as the next label sees it; ``__call__`` does it first."""
        self.state.read()
        return self.state

    # --- C: the catch plan -----------------------------------------------------------------------------------

    def replan(self, worlds: torch.Tensor) -> None:
        """Plan the catch of ``worlds`` (a mask over the worlds) from their episode's draws: the pose where the tray
        meets the ball's known flight (``ArmKinematics.plan_catches``), one launch for every world."""
        s = self.state
        self.arm.plan_catches(worlds, s.launch_point, s.launch_velocity, s.gravity, aim=self._catch_aim,
                              radius=self.radius, face=self.cfg.face, q_home=self._home_q, dt=self.env.control_dt,
                              flight_steps=FLIGHT_STEPS, out=self.q_goal)  # fmt: skip
        self.touched &= ~worlds
        self.phase = torch.where(worlds, -1, self.phase)

    # --- the step --------------------------------------------------------------------------------------------

    @torch.no_grad()
    def __call__(self, obs: torch.Tensor | None = None) -> torch.Tensor:
        v = self.observe()
        self.replan(v.episode_step == 0)  # no host test of whether an episode begins: one launch a step
        stage = v.stage
        q = v.arm_q
        catch = ((self.q_goal - q) / self.step_rad).clamp(-1.0, 1.0)

        first = (stage >= Stage.STABILIZE) & ~self.touched
        self.hold_z = torch.where(first, v.tray_pos[:, 2], self.hold_z)
        self.touched |= first

        servo = torch.where((stage == Stage.CATCH)[:, None], self._follow(q), self._servo(stage, q))
        throw = self._throw(stage, q)
        servo = torch.where((stage == Stage.THROW_BACK)[:, None], throw, servo)
        return torch.where(self.touched[:, None], servo, catch)

    def _level_wrist(self, q: torch.Tensor, normal: torch.Tensor | None = None, iterations: int = 20) -> torch.Tensor:
        """q with joints 5 and 6 (the wrist's roll and pitch) turned so that the tray's normal is ``normal`` (default
        +z: level); the other joints as given. Damped Newton on the two tilt rows."""
        q = q.clone()
        wrist = [4, 5]
        eye = torch.eye(2, device=self.device)
        for _ in range(iterations):
            _, jr, _, rot = self.arm.jacobian(q)
            frame = rot[:, :, :2].transpose(1, 2)
            want = rot.new_tensor([0.0, 0.0, 1.0]).expand_as(rot[:, :, 2]) if normal is None else normal
            err = (frame @ torch.cross(rot[:, :, 2], want, dim=-1)[:, :, None])[:, :, 0]
            jac = (frame @ jr)[:, :, wrist]
            q[:, wrist] += torch.linalg.solve(jac + 1e-3 * eye, err[:, :, None])[:, :, 0]
        return q

    def _plan_carry(self, worlds: torch.Tensor, q: torch.Tensor) -> None:
        """TB entry of ``worlds`` (a mask): the carry from ``q`` (their joint positions) to the wind-up pose as a
        joint-space path that keeps the tray level (the straight joint interpolation, each waypoint levelled by inverse
        kinematics where it puts the tray, from the waypoint before, its redundancy pulled to the straight path's
        joints). The carry pursues it from wherever the arm is (``_throw``); the elbow's swing of about 2.4 rad makes
        it 4–5 s."""
        self.arm.level_path(q, self.windup_q, CARRY_WAYPOINTS, rows=worlds, out=self.carry_path)

    def _throw(self, stage: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """TB: carry the ball to the release reference's wind-up pose along a levelled joint-space path (pursued from
        where the arm is, the wrist turned towards the ball servo's tilt), let arm and ball settle there under the
        hover servo, then the reference throw: its action, blended in by the push's share of the label (readiness and
        the student's own start), for its push steps, then zero (the law brakes; the ball is gone)."""
        env, v, cfg = self.env, self.state, self.cfg
        dt = env.control_dt
        entering = (stage == Stage.THROW_BACK) & (self.phase < 0)
        self._plan_carry(entering, q)
        self.phase = torch.where(entering, CARRY, self.phase)
        self.phase_step = torch.where(entering, 0, self.phase_step)

        # carry: pursue the path from where the arm is (a function of the state, so that a student can clone it):
        # towards the waypoint a few ahead of the nearest one, the slowest joint at the carry's speed, slowing down
        # near the wind-up and speeding up from the last action no faster than the ramp allows; the wrist (joints 5,
        # 6) turned on top towards the ball servo's tilt
        path, top = self.carry_path, self.top
        away = ((path - q[:, None]) / top).abs().amax(dim=2)  # (N, K + 1): seconds at top speed to each waypoint
        nearest = away.argmin(dim=1)
        rows = torch.arange(q.shape[0], device=self.device)
        goal = path[rows, (nearest + CARRY_LOOKAHEAD).clamp(max=CARRY_WAYPOINTS)]
        step = goal - q
        needs = (step / top).abs().amax(dim=1, keepdim=True).clamp(min=1e-9)  # s at top speed
        remaining = ((self.windup - q) / top).abs().amax(dim=1, keepdim=True)
        moving = v.action.abs().amax(dim=1, keepdim=True)  # the last action (the observation has it)
        ramped = moving + CARRY_SPEED_SHARE * dt / CARRY_RAMP
        floor = CARRY_SPEED_SHARE * (nearest[:, None].float() / CARRY_FLOOR_WAYPOINTS).clamp(max=1.0)
        share = torch.minimum(torch.full_like(moving, CARRY_SPEED_SHARE), torch.maximum(ramped, floor))
        share = torch.minimum(share, remaining / CARRY_SETTLE_TIME)  # near the end: converge with that time constant
        qd = step / needs * share  # rad/s: the slowest joint at share x its top speed
        _, _, tray, rot = self.arm.forward(q)
        normal = self._tilt(tray + self.radius * rot[:, :, 2], v.tray_vel, v.ball_pos, v.ball_vel)
        tilted = self._level_wrist(q, normal, iterations=2)
        qd[:, 4:6] = qd[:, 4:6] + cfg.tilt_gain * (tilted - q)[:, 4:6]
        # the law settles at a joint speed of a x its top speed under an action a
        carry = (qd / top).clamp(-1.0, 1.0)
        arrived = (nearest == CARRY_WAYPOINTS) | (remaining[:, 0] < CARRY_ARRIVED)
        # settle: the hover servo at the wind-up pose (the tray there, the ball brought to rest on its centre)
        windup_tray = self.windup_tray.expand_as(tray)
        ball_ref = windup_tray + torch.tensor([0.0, 0.0, self.radius], device=self.device)
        hold_normal = self._tilt(ball_ref, torch.zeros_like(tray), v.ball_pos, v.ball_vel)
        hold = self._track(q, windup_tray, hold_normal, torch.zeros_like(tray), posture_to=self._windup_q,
                           posture_gain=cfg.carry_posture_gain)  # fmt: skip
        carry = torch.where(((self.phase == SETTLE) | (self.phase == PUSH))[:, None], hold, carry)

        # readiness: 1 where the reference throw succeeds from (arm and ball settled at the wind-up pose), falling
        # to 0 at READY_RAMP times each threshold, so that a student meets it gradually, not at a step
        ready = (
            _ramp((q - self.windup).abs().amax(dim=1), cfg.settle_tolerance)
            * _ramp(v.arm_qd.abs().amax(dim=1), cfg.settle_joint_speed)
            * _ramp((v.ball_vel - v.tray_vel).norm(dim=1), cfg.settle_ball_speed)
            * _ramp((v.ball_pos - ball_ref)[:, :2].norm(dim=1), cfg.settle_ball_offset)
        )
        # the push's share of the label is a function of what a student sees, with no timer: the readiness, plus the
        # last action's share of the way from the hold to the push, amplified (a student's hesitant start is told
        # to push harder, not to stop), on the push's path only (the wind-up pose and the straight joint-space line
        # the saturated push runs along)
        towards = self.push_action - hold
        pushed = ((v.action - hold) * towards).sum(dim=1) / towards.square().sum(dim=1).clamp(min=1e-9)
        push_share = ready + PUSH_GAIN * (pushed - PUSH_DEADBAND).clamp(min=0.0)
        on_path, along = self._on_push_path(q)
        push_share = torch.where(on_path, push_share.clamp(0.0, 1.0), 0.0)
        to_settle = (self.phase == CARRY) & arrived
        to_push = (self.phase == SETTLE) & (push_share >= 0.5)
        # done by the push's steps and by the arm having gone half its path (a student that holds still under the
        # push's label is told to push, not that the throw is over)
        to_done = (self.phase == PUSH) & (self.phase_step >= self.push_steps) & (along >= 0.5)
        back = (self.phase == PUSH) & (push_share < 0.5)  # a push the student gave up: the labels hold again
        new = torch.where(to_settle, SETTLE, torch.where(to_push, PUSH, torch.where(to_done, DONE, self.phase)))
        new = torch.where(back, SETTLE, new)
        self.phase_step = torch.where(new != self.phase, 0, self.phase_step + 1)
        self.phase = torch.where(stage == Stage.THROW_BACK, new, self.phase)
        # a throw whose ball is still on the tray after the push: planned again from here at the next call
        retry = (self.phase == DONE) & (self.phase_step >= PUSH_CHECK_STEPS)
        self.phase = torch.where(retry, -1, self.phase)

        push = self.push_action.expand_as(carry)
        pushing = (self.phase == SETTLE) | (self.phase == PUSH)
        out = torch.where(pushing[:, None], carry + push_share[:, None] * (push - carry), carry)
        return torch.where((self.phase == DONE)[:, None], 0.0, out)

    def _on_push_path(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(whether joint positions q (N, 7) lie on the push's path, how far along it they are in [0, 1]): within
        ``PUSH_PATH_TOLERANCE`` (rad, every joint) of the segment from the wind-up pose along the push's joint speeds
        for its steps (the saturated push runs close to that straight line)."""
        span = self.push_span
        along = (((q - self.windup) * span).sum(dim=1) / span.square().sum()).clamp(0.0, 1.0)
        return ((q - self.windup - along[:, None] * span).abs().amax(dim=1)) < PUSH_PATH_TOLERANCE, along

    def _tilt(self, ref: torch.Tensor, v_ref: torch.Tensor, pb: torch.Tensor, vb: torch.Tensor) -> torch.Tensor:
        """The tray normal that makes the ball's wanted horizontal acceleration a* = kp (ref − p) + kd (v_ref − v) by
        rolling (5/7 g sin θ), at most ``max_tilt``."""
        cfg = self.cfg
        g = self.state.gravity.norm(dim=1)
        accel = cfg.ball_kp * (ref - pb)[:, :2] + cfg.ball_kd * (v_ref - vb)[:, :2]
        tilt = accel / (ROLLING * g[:, None])
        tilt = tilt * torch.clamp(math.sin(cfg.max_tilt) / tilt.norm(dim=1, keepdim=True).clamp(min=1e-9), max=1.0)
        return torch.cat((tilt, (1.0 - tilt.square().sum(1, keepdim=True)).sqrt()), dim=1)

    def _follow(self, q: torch.Tensor) -> torch.Tensor:
        """C after the first touch (the ball bounces): the catcher's tracker (``scripted.Tracker``): the tray under
        the ball's landing point at the touch height, moving with the ball, tilted against the ball's velocity
        relative to the tray so that rolling slows down."""
        v, cfg = self.state, self.cfg
        pb, vb, pt, vt = v.ball_pos, v.ball_vel, v.tray_pos, v.tray_vel
        g = self.state.gravity[:, 2]
        dz = pb[:, 2] - (pt[:, 2] + self.radius)
        disc = vb[:, 2].square() + 2.0 * (-g) * dz.clamp(min=0.0)
        t_land = torch.where(dz > 0.0, (vb[:, 2] + disc.sqrt()) / (-g), 0.0)
        land = pb[:, :2] + vb[:, :2] * t_land[:, None]
        rel = vb[:, :2] - vt[:, :2]
        speed = rel.norm(dim=1, keepdim=True)
        tilt = (cfg.follow_tilt_gain * speed).clamp(max=cfg.follow_max_tilt)
        normal = torch.cat((-torch.sin(tilt) * rel / speed.clamp(min=1e-6), torch.cos(tilt)), dim=1)
        tray_ref = torch.cat((land, self.hold_z[:, None]), dim=1)
        v_ref = torch.cat((vb[:, :2], torch.zeros_like(g)[:, None]), dim=1)
        return self._track(q, tray_ref, normal, v_ref, gain=cfg.follow_gain, posture=False)

    def _servo(self, stage: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        v, cfg = self.state, self.cfg
        pb, vb = v.ball_pos, v.ball_vel
        target = v.target
        # the reference of each stage (S: the ball itself, damping only)
        to_target = target - pb
        dist = to_target.norm(dim=1, keepdim=True)
        direction = to_target / dist.clamp(min=1e-9)
        carrot = pb + direction * dist.clamp(max=cfg.carrot)
        moving = (stage == Stage.MOVE_TO_TARGET)[:, None]
        v_ref = torch.where(moving, direction * (cfg.ball_kp * dist).clamp(max=cfg.move_speed), 0.0)
        ref = pb.clone()
        ref = torch.where((stage == Stage.HOVER)[:, None], self.state.hover_point, ref)
        ref = torch.where((stage == Stage.MOVE_TO_TARGET)[:, None], carrot, ref)
        ref = torch.where((stage >= Stage.HOVER_AT_TARGET)[:, None], target, ref)
        # tray height: where it touched in S, under the reference from H on (in H the hover point: a tray pulled back
        # to the touch height moved the ball away from it, and that height is not observed; 202 of 210 H done from
        # 256 throws, 210 of 210 under the hover point)
        tray_z = torch.where(stage >= Stage.HOVER, ref[:, 2] - self.radius, self.hold_z)

        normal = self._tilt(ref, v_ref, pb, vb)
        tray_ref = torch.cat((ref[:, :2], tray_z[:, None]), dim=1)
        return self._track(q, tray_ref, normal, v_ref)

    def _track(self, q: torch.Tensor, tray_ref: torch.Tensor, normal: torch.Tensor, v_ref: torch.Tensor,
               gain: float | None = None, posture: bool = True, posture_to: tuple[float, ...] | None = None,
               posture_gain: float | None = None) -> torch.Tensor:  # fmt: skip
        """The action that moves the tray frame towards ``tray_ref`` (N, 3), with the feed-forward velocity ``v_ref``
        (N, 3), and its normal towards ``normal`` (N, 3): joint velocities by a damped pseudo-inverse of the 5-row
        tray Jacobian plus a null-space pull to the home pose (or ``posture_to``), divided by the law's top joint
        speed and scaled down together where one would exceed 1 (``ArmKinematics.track``: one launch)."""
        cfg = self.cfg
        return self.arm.track(q, tray_ref, normal, v_ref, position_gain=gain or cfg.position_gain,
                              tilt_gain=gain or cfg.tilt_gain, damping=cfg.damping, top=self._top,
                              posture_to=(posture_to or self._home_q) if posture else None,
                              posture_gain=posture_gain or cfg.posture_gain)  # fmt: skip
