"""The task in NumPy, for one world or a batch: the host reference of the task kernels.

``kernels/stages.py`` (the stage machine), ``kernels/task_math.py`` (ball on the tray, stable, the throw's
closest approach) and ``kernels/observations.py`` (the 52 observation values) run on the GPU; this module is
their twin on the host, with the same formulas and thresholds (``TaskConfig``). Deployment runs it on the
robot PC (``deploy.PolicyRunner``), and the kernel tests compare the kernels against it. It imports neither
Warp nor torch.
"""

from __future__ import annotations

import numpy as np

from nonprehensile.config import DEFAULT_GRAVITY, TaskConfig
from nonprehensile.layout import NUM_STAGES, OBS, OBS_DIM, OBS_SCALE, Stage, ThrowResult

# --- the stage machine (kernels/stages.py) -----------------------------------------------------------------------


def ball_on_tray(task: TaskConfig, ball_pos, tray_pos, normal) -> bool:
    """kernels/task_math.py ball_on_tray: gap to the top face along the normal within catch_gap, the centre not
    below the face, inside the disc radius."""
    d = np.asarray(ball_pos) - np.asarray(tray_pos)
    h = float(d @ normal)
    r = float(np.linalg.norm(d - h * np.asarray(normal)))
    return h >= 0.0 and h - task.ball_radius <= task.catch_gap and r <= task.tray_radius


def ball_stable(task: TaskConfig, on: bool, ball_vel, tray_vel) -> bool:
    return (
        on
        and float(np.linalg.norm(ball_vel)) < task.stable_speed
        and float(np.linalg.norm(np.asarray(ball_vel) - np.asarray(tray_vel))) < task.stable_rel_speed
    )


def ball_in_contact(task: TaskConfig, ball_pos, tray_pos, normal) -> bool:
    """kernels/task_math.py ball_in_contact: TB's release test with ``release_gap``."""
    d = np.asarray(ball_pos) - np.asarray(tray_pos)
    h = float(d @ normal)
    r = float(np.linalg.norm(d - h * np.asarray(normal)))
    return h >= 0.0 and h - task.ball_radius <= task.release_gap and r <= task.tray_radius


def hold_step(on: bool, near: bool, stable: bool, hold: int, needed: int) -> tuple[int, int]:
    """The rule of H and HT, (hold after, outcome -1 revert / 0 go on / 1 complete): ``kernels/stages.py:hold_step``
    on the host."""
    if (not on) or (not near) or ((not stable) and hold > 0):
        return 0, -1
    if stable:
        held = hold + 1
        return (0, 1) if held >= needed else (held, 0)
    return hold, 0


def judge_throw(task: TaskConfig, release_point, ball_pos, ball_vel, v_req, launch_point, gravity):
    """The throw-back test of kernels/stages.py at the release: (success, landing (3,), distance towards the
    thrower, distance short of the thrower)."""
    from nonprehensile.sim.throwback import floor_landing, thrown_distance, toward_thrower

    pb, vb, vr = (np.asarray(a, dtype=np.float64) for a in (ball_pos, ball_vel, v_req))
    land = floor_landing(pb, vb, gravity)
    distance, short = thrown_distance(land, release_point, launch_point)
    speed = float(np.linalg.norm(vb))
    at_release = float(np.linalg.norm(pb - np.asarray(release_point))) <= task.release_radius
    vh = np.array([vb[0], vb[1], 0.0])
    ahead = toward_thrower(release_point, launch_point)
    aimed = float(vh @ ahead) >= np.cos(np.radians(task.throw_angle_tolerance)) * float(np.linalg.norm(vh))
    fast_enough = speed >= task.throw_speed_fraction * float(np.linalg.norm(vr))
    success = at_release and aimed and fast_enough and distance >= task.throw_min_distance
    return success, land, distance, short


class StageTracker:
    """The stage machine of ``kernels/stages.py`` (update_stages / reset_stages) for one world, on the host,
    with the same transitions, thresholds (TaskConfig) and counters. The throw back is judged as there (the robot's
    ``release_point``); the landing uses the runner's gravity (the nominal one on a robot: the simulator uses the
    world's perturbed draw). After the throw (SUCCESS or FAILED, where the simulator ends the episode) the stage
    stays TB and ``throw_result`` keeps the verdict (``ThrowResult``), ``throw_distance`` how far it went towards
    the thrower."""

    def __init__(self, task: TaskConfig, release_point, gravity=DEFAULT_GRAVITY):
        self.task = task
        self.release_point = np.asarray(release_point, dtype=np.float64)
        self.gravity = np.asarray(gravity, dtype=np.float64)
        self.reset(np.zeros(3))

    def reset(self, ball_pos, start_stage: int = Stage.CATCH) -> None:
        """As reset_stages: start in ``start_stage`` with the stages before it counted as completed."""
        self.stage = int(start_stage)
        self.hold = 0
        self.hover_point = np.array(ball_pos, dtype=np.float64)
        self.completed_mask = (1 << int(start_stage)) - 1
        self.throw_result = ThrowResult.NONE
        self.throw_landing = np.zeros(3)
        self.throw_distance = 0.0
        self.throw_short = 0.0
        self.reverted = False
        self.completed = -1

    def update(self, ball_pos, ball_vel, tray_pos, normal, tray_vel, target, launch_point, v_req) -> int:
        """One control step's transition (at most one); returns the new stage."""
        task = self.task
        pb = np.asarray(ball_pos, dtype=np.float64)
        vb = np.asarray(ball_vel, dtype=np.float64)
        on = ball_on_tray(task, pb, tray_pos, normal)
        stable = ball_stable(task, on, vb, tray_vel)
        s, hold = self.stage, self.hold
        new_s, completed, reverted = s, -1, False
        if self.throw_result != ThrowResult.NONE:  # thrown: the episode is over (the simulator resets here)
            self.completed, self.reverted = -1, False
            return s
        if s == Stage.CATCH:
            if on:
                new_s, completed = Stage.STABILIZE, Stage.CATCH
        elif s == Stage.STABILIZE:
            if not on:
                new_s, reverted = Stage.CATCH, True
            elif stable:
                new_s, completed = Stage.HOVER, Stage.STABILIZE
                self.hover_point = pb.copy()
                hold = 1
        elif s == Stage.HOVER:
            near = float(np.linalg.norm(pb - self.hover_point)) <= task.hover_radius
            hold, outcome = hold_step(on, near, stable, hold, task.hover_steps)
            if outcome < 0:
                new_s, reverted = Stage.STABILIZE, True
            elif outcome > 0:
                new_s, completed = Stage.MOVE_TO_TARGET, Stage.HOVER
        elif s == Stage.MOVE_TO_TARGET:
            if not on:
                new_s, reverted, hold = Stage.HOVER, True, 0
            elif float(np.linalg.norm(pb - target)) <= task.target_radius:
                new_s, completed = Stage.HOVER_AT_TARGET, Stage.MOVE_TO_TARGET
                hold = 1 if stable else 0
        elif s == Stage.HOVER_AT_TARGET:
            near = float(np.linalg.norm(pb - target)) <= task.target_radius
            hold, outcome = hold_step(on, near, stable, hold, task.target_hover_steps)
            if outcome < 0:
                new_s, reverted = Stage.MOVE_TO_TARGET, True
            elif outcome > 0:
                new_s, completed = Stage.THROW_BACK, Stage.HOVER_AT_TARGET
        elif s == Stage.THROW_BACK and not ball_in_contact(task, pb, tray_pos, normal):
            success, self.throw_landing, self.throw_distance, self.throw_short = judge_throw(
                task, self.release_point, pb, vb, v_req, launch_point, self.gravity
            )
            if success:
                self.throw_result, completed = ThrowResult.SUCCESS, Stage.THROW_BACK
            else:
                self.throw_result = ThrowResult.FAILED
        if completed >= 0:
            self.completed_mask |= 1 << int(completed)
        self.stage, self.hold = int(new_s), int(hold)
        self.completed, self.reverted = int(completed), reverted
        return self.stage


# --- the observation (kernels/observations.py) -------------------------------------------------------------------


def observation_goal(stage, target, hover_point):
    """The point the ``target_minus_ball`` part measures from: the hover point in H, the target from MT on
    (layout v2); None before H, where the part is zero. Batched: ``stage`` (N,) gives (N, 3), the rows before H
    left for the caller to mask."""
    stage = np.asarray(stage)
    if stage.ndim == 0:
        if stage < Stage.HOVER:
            return None
        goal = target if stage >= Stage.MOVE_TO_TARGET else hover_point
        if goal is None:
            raise ValueError("build_observation: stage H needs the hover point")
        return np.asarray(goal, dtype=np.float64)
    hover_point = np.zeros((len(stage), 3)) if hover_point is None else np.asarray(hover_point, dtype=np.float64)
    return np.where((stage >= Stage.MOVE_TO_TARGET)[:, None], np.asarray(target, dtype=np.float64), hover_point)


def build_observation(
    *,
    prev_action,
    joint_pos,
    joint_vel,
    q_limit,
    ball_pos,
    tray_pos,
    ball_vel,
    tray_vel,
    tray_quat,
    target,
    release_point,
    v_req,
    stage,
    hover_point=None,
) -> np.ndarray:
    """The 52 values of ``kernels/observations.py`` compute_observations (without its training noise), float32:
    each part times its scale, joint positions over the limits, the target part the hover point in H and the
    target from MT on (zero in C and S), release / v_req parts zero before TB, non-finite values as 0.

    One world (``stage`` an int, vectors (3,), joints (7,)) gives (52,); a batch (``stage`` (N,), arrays
    (N, ...)) gives (N, 52). ``hover_point`` is needed in H."""
    stage = np.asarray(stage)
    batch = stage.shape
    pb, vb = np.asarray(ball_pos, dtype=np.float64), np.asarray(ball_vel, dtype=np.float64)
    obs = np.zeros((*batch, OBS_DIM), dtype=np.float64)

    def put(name, value, active=True):
        active = np.asarray(active)[..., None]
        obs[..., OBS[name]] = np.where(active, np.asarray(value, dtype=np.float64) * OBS_SCALE[name], 0.0)

    put("prev_action", prev_action)
    put("joint_pos", np.asarray(joint_pos, dtype=np.float64) / np.asarray(q_limit))
    put("joint_vel", joint_vel)
    put("ball_pos", pb)
    put("tray_pos", tray_pos)
    put("ball_vel", vb)
    put("tray_vel", tray_vel)
    put("tray_quat", tray_quat)
    goal = observation_goal(stage, target, hover_point)
    if goal is not None:
        put("target_minus_ball", goal - pb, stage >= Stage.HOVER)
    throw_active = stage >= Stage.THROW_BACK
    put("release_minus_ball", np.asarray(release_point, dtype=np.float64) - pb, throw_active)
    put("vreq_minus_ball_vel", np.asarray(v_req, dtype=np.float64) - vb, throw_active)
    put("stage_onehot", np.eye(NUM_STAGES)[stage])
    obs[~np.isfinite(obs)] = 0.0
    return obs.astype(np.float32)
