"""A scripted catcher (no learning, perfect knowledge of each throw's flight) as a policy with the trained actor's
call signature, ``policy(obs) -> actions (N, 7)``: what ``play --policy scripted`` runs and what
``examples/scripted_catch.py`` measures.

Per world, when an episode starts: the ball's free flight (launch point, velocity, gravity of that world's draw) is
sampled every control step; the intercept is the flight point closest to the home tray position while the ball
descends, and the tray is sent to ``below`` m under that ball centre by inverse kinematics
(``throws.solve_tray_ik``), level or with its normal turned a share ``face`` of the way towards the incoming ball.
With ``retreat`` D it waits instead D m up the ball's flight line from the intercept and leaves for the intercept
``lead`` s before the ball gets there, so that it moves with the ball at impact (a "soft" catch).

With ``track``, once the ball has touched the tray (stage S or later), the tray is driven in closed loop through
the 5-row tray Jacobian (position and tilt) to sit under the ball's predicted landing point, moving with the
ball's horizontal velocity, tilted against the ball's velocity relative to the tray so that rolling slows down.

Before that, the action drives each joint towards its goal at the law's top speed: the impedance law sets the
target to q + k_a·Δt·a, so a = (q* − q) / (k_a·Δt), clipped to [−1, 1]. It never carries the ball to a target or
throws it back: it shows what the arm, the control law and the impact law allow, not what PPO will find.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch

from nonprehensile.layout import NUM_JOINTS, Stage
from nonprehensile.sim import throws

FLIGHT_STEPS = 400
"""Control steps of the flight searched for the intercept (1.6 s)."""


def plan(env, below: float, retreat: float, lead: float, face: float = 0.0, worlds=None) -> tuple[np.ndarray, ...]:
    """(q_goal (W, 7), q_early (W, 7), switch step (W,)) for ``worlds`` (default: all) from their current draws:
    the pose to be in at the intercept, the pose to wait in before it, and the episode's control step at which to
    go from the second to the first."""
    v, sc, dt = env.views, env.scene, env.control_dt
    worlds = np.arange(env.num_envs) if worlds is None else np.asarray(worlds, dtype=np.int64)
    p0, v0, g = (x.cpu().numpy() for x in (v.launch_point, v.launch_velocity, v.gravity))
    radius = env.cfg.task.ball_radius
    home = throws.tray_pose(sc.robot, sc.robot.home)[0]
    t = np.arange(1, FLIGHT_STEPS) * dt
    n = len(worlds)
    q_goal, q_early, switch = np.zeros((n, NUM_JOINTS)), np.zeros((n, NUM_JOINTS)), np.zeros(n, dtype=np.int64)
    for i, w in enumerate(worlds):
        path = p0[w] + v0[w] * t[:, None] + 0.5 * g[w] * t[:, None] ** 2
        vel = v0[w] + g[w] * t[:, None]
        descending = vel[:, 2] < 0.0
        dist = np.linalg.norm(path - (home + [0.0, 0.0, radius]), axis=1)
        k = int(np.argmin(np.where(descending, dist, np.inf)))
        if face > 0.0:  # tilt the normal from +z towards the incoming ball by this share of the angle between them
            incoming = -vel[k] / np.linalg.norm(vel[k])
            angle = face * np.arccos(np.clip(incoming[2], -1.0, 1.0))
            horizontal = incoming[:2] / max(np.linalg.norm(incoming[:2]), 1e-9)
            normal = np.array([*(np.sin(angle) * horizontal), np.cos(angle)])
        else:
            normal = np.array([0.0, 0.0, 1.0])
        hit = path[k] - (radius + below) * normal
        q_goal[i] = throws.solve_tray_ik(sc.robot, hit, normal=normal).q
        if retreat > 0.0:
            early = hit - retreat * vel[k] / np.linalg.norm(vel[k])
            q_early[i] = throws.solve_tray_ik(sc.robot, early, q_start=q_goal[i], normal=normal).q
            switch[i] = max(k - int(round(lead / dt)), 0)
        else:
            q_early[i] = q_goal[i]
    return q_goal, q_early, switch


class Tracker:
    """Closed-loop tray control after the first contact: joint velocities from the tray's desired linear
    velocity and tilt rate by damped least squares, as actions of the law (q̇ ≈ a · top joint speed)."""

    def __init__(self, env, gain: float = 8.0, tilt_gain: float = 0.25, max_tilt: float = 0.35):
        self.model = mujoco.MjModel.from_xml_path(env.scene.robot.mjcf_path)
        self.data = mujoco.MjData(self.model)
        self.body = self.model.body(throws.TRAY_BODY).id
        self.top = env.cfg.control.top_joint_speed(env.control_dt)
        self.g = env.views.gravity.cpu().numpy().astype(np.float64)
        """(N, 3) each world's gravity; the owner refreshes a world's row when it draws a new episode."""
        self.radius = env.cfg.task.ball_radius
        self.gain, self.tilt_gain, self.max_tilt = gain, tilt_gain, max_tilt
        self.jacp, self.jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))

    def action(self, w: int, q, tray_pos, tray_vel, ball_pos, ball_vel, hold_z: float) -> np.ndarray:
        d = self.data
        d.qpos[:7] = q
        mujoco.mj_kinematics(self.model, d)
        mujoco.mj_comPos(self.model, d)
        mujoco.mj_jacBody(self.model, d, self.jacp, self.jacr, self.body)
        rot = d.xmat[self.body].reshape(3, 3)
        # where the ball comes down to the tray's height (now, if it is lower already)
        g = self.g[w][2]
        dz = ball_pos[2] - (tray_pos[2] + self.radius)
        disc = ball_vel[2] ** 2 + 2.0 * (-g) * max(dz, 0.0)
        t_land = (ball_vel[2] + np.sqrt(disc)) / (-g) if dz > 0.0 else 0.0
        land = ball_pos[:2] + ball_vel[:2] * t_land
        v_des = np.zeros(3)
        v_des[:2] = ball_vel[:2] + self.gain * (land - tray_pos[:2])
        v_des[2] = self.gain * (hold_z - tray_pos[2])
        # tilt the face against the ball's motion relative to the tray: rolling climbs and slows
        rel = ball_vel[:2] - tray_vel[:2]
        tilt = min(self.tilt_gain * np.linalg.norm(rel), self.max_tilt)
        normal = np.array([0.0, 0.0, 1.0])
        if np.linalg.norm(rel) > 1e-6:
            normal[:2] = -np.sin(tilt) * rel / np.linalg.norm(rel)
            normal[2] = np.cos(tilt)
        omega = self.gain * np.cross(rot[:, 2], normal)
        jac = np.vstack([self.jacp[:, :7], rot[:, :2].T @ self.jacr[:, :7]])
        twist = np.concatenate([v_des, rot[:, :2].T @ omega])
        qd = jac.T @ np.linalg.solve(jac @ jac.T + 1e-3 * np.eye(5), twist)
        return np.clip(qd / self.top, -1.0, 1.0)


class ScriptedCatcher:
    """``policy(obs) -> actions (N, 7)`` on ``env.device``, like the trained actor; ``obs`` is ignored: the
    catcher reads the env's draws and state (the flight it knows exactly). A world whose episode has just started
    (``episode_step`` 0: after ``env.reset()``, or reset inside the last step) is planned anew at the call.

    The defaults are the best strategy of docs/results.md ("What a scripted catcher achieves"): tracking on, the
    tray turned 0.7 of the way towards the ball at impact."""

    def __init__(self, env, *, below: float = 0.0, retreat: float = 0.0, lead: float = 0.1, face: float = 0.7,
                 track: bool = True):  # fmt: skip
        self.env = env
        self.below, self.retreat, self.lead, self.face = below, retreat, lead, face
        n = env.num_envs
        self.q_goal, self.q_early = np.zeros((n, NUM_JOINTS)), np.zeros((n, NUM_JOINTS))
        self.switch = np.zeros(n, dtype=np.int64)
        self.tracker = Tracker(env) if track else None
        self.touched = np.zeros(n, dtype=bool)
        """The ball has touched the tray in this episode (the tracker holds the tray from then on)."""
        self.hold_z = np.zeros(n)
        """Tray height at the first touch, m: the tracker keeps the tray there."""
        self.step_rad = env.cfg.control.action_scale * env.control_dt

    def replan(self, worlds) -> None:
        """Plan ``worlds`` from their current draws (episode starts do this themselves)."""
        worlds = np.asarray(worlds, dtype=np.int64)
        q_goal, q_early, switch = plan(self.env, self.below, self.retreat, self.lead, self.face, worlds)
        self.q_goal[worlds], self.q_early[worlds], self.switch[worlds] = q_goal, q_early, switch
        self.touched[worlds] = False
        if self.tracker is not None:
            self.tracker.g[worlds] = self.env.views.gravity.cpu().numpy()[worlds]

    def __call__(self, obs: torch.Tensor | None = None) -> torch.Tensor:
        env, views = self.env, self.env.scene.views
        step = env.views.episode_step.cpu().numpy()
        fresh = np.flatnonzero(step == 0)
        if fresh.size:
            self.replan(fresh)
        q = views.arm_q.cpu().numpy()
        goal = np.where((step < self.switch)[:, None], self.q_early, self.q_goal)
        act = np.clip((goal - q) / self.step_rad, -1.0, 1.0)
        if self.tracker is not None:
            tray_pos, tray_vel = views.tray_pos.cpu().numpy(), views.tray_vel.cpu().numpy()
            ball_pos, ball_vel = views.ball_pos.cpu().numpy(), views.ball_vel.cpu().numpy()
            first = (env.views.stage.cpu().numpy() >= Stage.STABILIZE) & ~self.touched
            self.hold_z[first] = tray_pos[first, 2]
            self.touched |= first
            for w in np.flatnonzero(self.touched):
                act[w] = self.tracker.action(w, q[w], tray_pos[w], tray_vel[w], ball_pos[w], ball_vel[w],
                                             self.hold_z[w])  # fmt: skip
        return torch.as_tensor(act, dtype=torch.float32, device=env.device)
