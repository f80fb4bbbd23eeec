"""NumPy twins of the reward and observation kernels, and a small harness that builds world states
and launches the task kernels on them (shared by the task tests)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from types import SimpleNamespace

import numpy as np
import warp as wp

from nonprehensile.config import EnvConfig, ObservationConfig, RewardConfig, TaskConfig, TerminationConfig
from nonprehensile.kernels import rewards, terminations
from nonprehensile.kernels import task as task_k
from nonprehensile.kernels.randomize import ResetDraws, ResetParams
from nonprehensile.kernels.reset import NominalBall
from nonprehensile.kernels.task import TaskData, TaskModel
from nonprehensile.kernels.world import WorldKinematics
from nonprehensile.layout import Stage
from nonprehensile.sim.robots import IIWA7
from nonprehensile.sim.throwback import release_reference
from nonprehensile.task import task_np

Q_LIMIT, QD_LIMIT, _ = IIWA7.limits()
RELEASE_POINT = np.asarray(release_reference("iiwa7").point)
"""The iiwa 7's release point, which the harness's kernels use."""
TRAY_POS = np.array([0.55, 0.0, 0.9])
BALL_RADIUS = 0.04


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v (..., 3) by unit quaternions q (..., 4) in (x, y, z, w) order."""
    u, w = q[..., :3], q[..., 3:4]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_from_axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2.0), [np.cos(angle / 2.0)]])


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 1e-6, v / np.maximum(n, 1e-30), 0.0)


def _softshrink(x: np.ndarray, lam: float) -> np.ndarray:
    return np.sign(x) * np.maximum(np.abs(x) - lam, 0.0)


@dataclass
class World:
    """Per-world inputs of the task kernels as NumPy arrays (float64 here, float32 on the device).

    Default: a level tray in front of the robot with the ball resting on it, everything at rest."""

    n: int
    arm_q: np.ndarray = None
    arm_qd: np.ndarray = None
    tray_pos: np.ndarray = None
    tray_quat: np.ndarray = None
    tray_vel: np.ndarray = None
    ball_pos: np.ndarray = None
    ball_vel: np.ndarray = None
    target: np.ndarray = None
    launch_point: np.ndarray = None
    v_req: np.ndarray = None
    episode_step: np.ndarray = None
    action: np.ndarray = None
    prev_action: np.ndarray = None
    qd_prev: np.ndarray = None
    qdd_prev: np.ndarray = None
    gravity: np.ndarray = field(default_factory=lambda: np.array([[0.0, 0.0, -9.81]]))

    def __post_init__(self):
        n = self.n
        defaults = {
            "arm_q": np.zeros((n, 7)),
            "arm_qd": np.zeros((n, 7)),
            "tray_pos": np.tile(TRAY_POS, (n, 1)),
            "tray_quat": np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
            "tray_vel": np.zeros((n, 3)),
            "ball_pos": np.tile(TRAY_POS + [0.0, 0.0, BALL_RADIUS], (n, 1)),
            "ball_vel": np.zeros((n, 3)),
            "target": np.tile([0.6, 0.25, 1.0], (n, 1)),
            "launch_point": np.tile([2.8, 0.0, 1.2], (n, 1)),
            "v_req": np.tile([4.0, 0.5, 3.0], (n, 1)),
            "episode_step": np.ones(n, dtype=np.int32),
            "action": np.zeros((n, 7)),
            "prev_action": np.zeros((n, 7)),
            "qd_prev": np.zeros((n, 7)),
            "qdd_prev": np.zeros((n, 7)),
        }
        for name, value in defaults.items():
            if getattr(self, name) is None:
                setattr(self, name, value)

    def device(self) -> dict[str, wp.array]:
        """The inputs as Warp arrays with the kernels' dtypes."""
        vec = {"tray_pos", "tray_vel", "ball_pos", "ball_vel", "target", "launch_point", "v_req", "gravity"}
        out = {}
        for f in fields(self):
            if f.name == "n":
                continue
            value = getattr(self, f.name)
            if f.name in vec:
                out[f.name] = wp.array(np.asarray(value, dtype=np.float32), dtype=wp.vec3)
            elif f.name == "tray_quat":
                out[f.name] = wp.array(np.asarray(value, dtype=np.float32), dtype=wp.quat)
            elif f.name == "episode_step":
                out[f.name] = wp.array(np.asarray(value, dtype=np.int32), dtype=wp.int32)
            else:
                out[f.name] = wp.array(np.asarray(value, dtype=np.float32), dtype=wp.float32)
        return out


def random_world(n: int, rng: np.random.Generator) -> World:
    """Random but plausible states: tilted trays, the ball near the tray, joints spread over (and a few
    past 97% of) their limits, random actions."""
    axis = rng.normal(size=(n, 3))
    angle = rng.uniform(0.0, 0.8, size=n)
    quat = np.stack([quat_from_axis_angle(a, t) for a, t in zip(axis, angle, strict=True)])
    tray_pos = TRAY_POS + rng.uniform(-0.3, 0.3, size=(n, 3))
    return World(
        n=n,
        arm_q=rng.uniform(-1.0, 1.0, size=(n, 7)) * Q_LIMIT,
        arm_qd=rng.uniform(-1.0, 1.0, size=(n, 7)) * QD_LIMIT,
        tray_pos=tray_pos,
        tray_quat=quat,
        tray_vel=rng.normal(scale=0.8, size=(n, 3)),
        ball_pos=tray_pos + rng.normal(scale=0.3, size=(n, 3)),
        ball_vel=rng.normal(scale=2.0, size=(n, 3)),
        target=TRAY_POS + rng.uniform(-0.3, 0.3, size=(n, 3)),
        v_req=rng.normal(scale=2.0, size=(n, 3)),
        action=rng.uniform(-1.0, 1.0, size=(n, 7)),
        prev_action=rng.uniform(-1.0, 1.0, size=(n, 7)),
        qd_prev=rng.uniform(-1.0, 1.0, size=(n, 7)) * QD_LIMIT,
        qdd_prev=rng.normal(scale=50.0, size=(n, 7)),
    )


# --- twins ------------------------------------------------------------------------------------------


def reward_twin(
    w: World,
    stage_prev: np.ndarray,
    completed: np.ndarray,
    first_completion: np.ndarray,
    reverted: np.ndarray,
    terminated: np.ndarray,
    cause: np.ndarray,
    cfg: RewardConfig | None = None,
    task: TaskConfig | None = None,
    control_dt: float = 0.004,
    stage: np.ndarray | None = None,
    phi: np.ndarray | None = None,
    success: np.ndarray | None = None,
    hold: np.ndarray | None = None,
    frontier: np.ndarray | None = None,
    term: TerminationConfig | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(reward_terms (N, NUM_TERMS), reward (N,), qdd (N, 7), phi_next (N,)) as compute_rewards defines them.
    ``stage``: the stage after the update (Φ(s′)'s row; default stage_prev), ``phi``: Φ(s) (default 0),
    ``success``: evaluate_terminations' success flags (default none), ``hold``: the hold count after the update
    (default 0), ``frontier``: the highest stage reached (default ``stage``; a stage time-out's penalty is divided by
    γ to the power of that stage's budget in ``term``)."""
    cfg = cfg or RewardConfig()
    task = task or TaskConfig()
    stage = stage_prev if stage is None else stage
    frontier = np.asarray(stage if frontier is None else frontier)
    budget = np.asarray((term or TerminationConfig()).stage_budget_steps, dtype=np.float64)
    hold = np.zeros(w.n) if hold is None else np.asarray(hold, dtype=np.float64)

    def progress(hold_stage: int, needed: int) -> np.ndarray:
        return np.where(stage < hold_stage, 0.0, np.where(stage > hold_stage, 1.0, np.minimum(hold / needed, 1.0)))

    phi = np.zeros(w.n) if phi is None else phi
    success = np.zeros(w.n, dtype=np.int32) if success is None else success
    names = rewards.TERM_NAMES
    table = rewards.reward_weight_table(cfg).astype(np.float64)
    z = quat_rotate(w.tray_quat, np.array([0.0, 0.0, 1.0]))
    p_rest = w.tray_pos + task.ball_radius * z
    d2 = np.sum((p_rest - w.ball_pos) ** 2, axis=-1)
    dv2 = np.sum((w.tray_vel - w.ball_vel) ** 2, axis=-1)
    d2_release = np.sum((p_rest - RELEASE_POINT) ** 2, axis=-1)
    qdd = (w.arm_qd - w.qd_prev) / control_dt
    qddd = (qdd - w.qdd_prev) / control_dt
    flips = _softshrink(w.action, cfg.softshrink) * _softshrink(w.prev_action, cfg.softshrink) < 0.0
    paid = (completed >= 0) & ((first_completion != 0) | (not cfg.bonus_once))
    raw = {
        "reward_distance": 1.0 / (1.0 + d2),
        "reward_orientation": -np.sum(z * _unit(w.ball_vel), axis=-1),
        "reward_relvel": np.exp(-d2) / (1.0 + dv2),
        "reward_stability": 1.0 / (1.0 + np.linalg.norm(w.ball_vel, axis=-1)),
        "reward_gravity": z[:, 2],
        "reward_target": 1.0 / (1.0 + cfg.target_sharpness * np.sum((w.target - w.ball_pos) ** 2, axis=-1)),
        "reward_throw_velocity": np.exp(-cfg.release_sharpness * d2_release)
        / (1.0 + np.sum((w.tray_vel - w.v_req) ** 2, axis=-1)),
        "reward_throw_position": 1.0 / (1.0 + cfg.release_sharpness * d2_release),
        "reward_throw_orientation": np.sum(_unit(w.v_req) * _unit(w.ball_vel), axis=-1),
        "reward_hover_progress": progress(int(Stage.HOVER), task.hover_steps),
        "reward_target_progress": progress(int(Stage.HOVER_AT_TARGET), task.target_hover_steps),
        "reward_completion": paid.astype(np.float64),
        "cost_termination": np.where(
            terminated != 0,
            np.where(cause == int(terminations.Termination.STAGE_TIMEOUT), cfg.gamma ** -budget[frontier], 1.0),
            0.0,
        ),
        "cost_reversion": ((reverted != 0) & (terminated == 0)).astype(np.float64),
        "cost_joint_pos_limit": np.sum(np.abs(w.arm_q) >= cfg.joint_pos_fraction * Q_LIMIT, axis=-1) * 1.0,
        "cost_joint_vel_limit": np.sum(np.abs(w.arm_qd) >= cfg.joint_vel_fraction * QD_LIMIT, axis=-1) * 1.0,
        "cost_action_sign_change": np.sum(flips, axis=-1) * 1.0,
        "cost_joint_acc": np.linalg.norm(qdd, axis=-1),
        "cost_joint_jerk": np.linalg.norm(qddd, axis=-1),
    }
    terms = np.stack([raw[name] for name in names], axis=-1)
    bad = cause == int(terminations.Termination.NON_FINITE)
    terms[bad] = 0.0
    terms[bad, names.index("cost_termination")] = 1.0
    n_state = len(rewards.STATE_TERM_NAMES)
    phi_next = np.sum(table[stage, :n_state] * terms[:, :n_state], axis=-1)
    ends = (terminated != 0) | (success != 0)
    shaping = cfg.potential_scale * (cfg.gamma * np.where(ends, 0.0, phi_next) - phi)
    reward = shaping + np.sum(table[stage_prev, n_state:] * terms[:, n_state:], axis=-1)
    qdd = np.where(bad[:, None], 0.0, qdd)
    return terms, reward, qdd, phi_next


def observation_twin(
    w: World, stage: np.ndarray, task: TaskConfig | None = None, hover_point: np.ndarray | None = None
) -> np.ndarray:
    """obs (N, 52) as compute_observations defines it, without noise (``hover_point`` (N, 3): default 0): the
    host reference ``task_np.build_observation`` on the world's arrays."""
    task = task or TaskConfig()
    return task_np.build_observation(
        prev_action=w.action, joint_pos=w.arm_q, joint_vel=w.arm_qd, q_limit=Q_LIMIT, ball_pos=w.ball_pos,
        tray_pos=w.tray_pos, ball_vel=w.ball_vel, tray_vel=w.tray_vel, tray_quat=w.tray_quat, target=w.target,
        release_point=RELEASE_POINT, v_req=w.v_req, stage=np.asarray(stage), hover_point=hover_point,
    ).astype(np.float64)  # fmt: skip


# --- harness ----------------------------------------------------------------------------------------


def kinematics(d: dict[str, wp.array]) -> WorldKinematics:
    """The arm, tray and ball of ``World.device()`` as the struct the task kernels' launchers take."""
    return WorldKinematics(arm_q=d["arm_q"], arm_qd=d["arm_qd"], tray_pos=d["tray_pos"], tray_quat=d["tray_quat"],
                           tray_vel=d["tray_vel"], tray_omega=wp.zeros_like(d["tray_vel"]), ball_pos=d["ball_pos"],
                           ball_vel=d["ball_vel"])  # fmt: skip


def draws(d: dict[str, wp.array]) -> ResetDraws:
    """The per-world task and gravity of ``World.device()`` as the reset draws the launchers take (the rest zero)."""
    blank = ResetDraws.allocate(d["target"].shape[0], d["target"].device)
    return replace(blank, target=d["target"], launch_point=d["launch_point"], v_req=d["v_req"], gravity=d["gravity"])


class Task:
    """The env's task model and data for n worlds (``kernels/task.py``: the same ``TaskModel``, ``TaskData`` and
    launchers the env runs) and one method per launch, in the env's order; a ``World``'s arrays go into the data
    before each launch. A buffer reads by its name: ``task.stage`` is ``task.data.stages.stage``, ``task.params``
    ``task.model.params``."""

    def __init__(
        self,
        n: int,
        task: TaskConfig | None = None,
        term: TerminationConfig | None = None,
        reward: RewardConfig | None = None,
        obs: ObservationConfig | None = None,
        release_point=RELEASE_POINT,
    ):
        self.n = n
        cfg = EnvConfig(task=task or TaskConfig(), termination=term or TerminationConfig(),
                        reward=reward or RewardConfig(), observation=obs or ObservationConfig())  # fmt: skip
        ball = NominalBall(mass=1.0, inertia=wp.vec3(), invweight=wp.vec2(), mjc_body=0)  # the resets are not run here
        self.model = TaskModel.build(cfg, Q_LIMIT, QD_LIMIT, release_point, ball, ResetParams(), seed=0)
        scene = SimpleNamespace(action=wp.zeros((n, 7), dtype=wp.float32), restitution=wp.zeros(n, dtype=wp.float32),
                                friction=wp.zeros(n, dtype=wp.float32), gravity=wp.zeros(n, dtype=wp.vec3))  # fmt: skip
        self.data = TaskData.allocate(n, scene, wp.zeros(n, dtype=wp.int32))

    def __getattr__(self, name: str):
        model, data = self.__dict__.get("model"), self.__dict__.get("data")
        for part in (model, data, *(getattr(data, p) for p in ("stages", "events", "ends", "rewards", "counters"))):
            if part is not None and hasattr(part, name):
                return getattr(part, name)
        raise AttributeError(name)

    @property
    def noise_counter(self) -> wp.array:
        return self.data.obs_noise_counter

    def set_stage(self, stage, hold=None, hover_point=None, completed_mask=None, frontier=None, frontier_steps=0):
        """The stage machine's state; the frontier defaults to the stage, reached ``frontier_steps`` ago."""

        def ints(value):
            return np.broadcast_to(np.asarray(value, dtype=np.int32), (self.n,)).copy()

        st = self.data.stages
        st.stage.assign(ints(stage))
        st.frontier.assign(ints(stage if frontier is None else frontier))
        st.frontier_steps.assign(ints(frontier_steps))
        if hold is not None:
            st.hold_steps.assign(ints(hold))
        if hover_point is not None:
            hp = np.broadcast_to(np.asarray(hover_point, dtype=np.float32), (self.n, 3)).copy()
            st.hover_point.assign(wp.array(hp, dtype=wp.vec3))
        if completed_mask is not None:
            st.completed_mask.assign(ints(completed_mask))

    def _place(self, d: dict[str, wp.array]) -> WorldKinematics:
        """The world's per-world task inputs into the data (a new TaskData: read ``self.data`` after this call); its
        arm, tray and ball as the launchers' kinematics."""
        self.data = replace(self.data, action=d["action"], prev_action=d["prev_action"],
                            episode_step=d["episode_step"], draws=draws(d))  # fmt: skip
        return kinematics(d)

    @staticmethod
    def _flags(reset: np.ndarray) -> wp.array:
        return wp.array(np.asarray(reset, dtype=np.int32), dtype=wp.int32)

    def update_stages(self, d: dict[str, wp.array]):
        kin = self._place(d)
        task_k.launch_update_stages(self.model, self.data, kin)

    def reset_stages(self, reset: np.ndarray, d: dict[str, wp.array], start_stage=0):
        self.data.start_stage.assign(np.broadcast_to(np.asarray(start_stage, dtype=np.int32), (self.n,)).copy())
        kin = self._place(d)
        task_k.launch_reset_stages(self.data, kin, self._flags(reset))

    def evaluate_terminations(self, d: dict[str, wp.array]):
        kin = self._place(d)
        task_k.launch_evaluate_terminations(self.model, self.data, kin)

    def compute_rewards(self, d: dict[str, wp.array]):
        self.data.rewards.qd_prev.assign(d["qd_prev"])
        self.data.rewards.qdd_prev.assign(d["qdd_prev"])
        kin = self._place(d)
        task_k.launch_compute_rewards(self.model, self.data, kin)

    def update_potentials(self, reset: np.ndarray, d: dict[str, wp.array]):
        kin = self._place(d)
        task_k.launch_update_potentials(self.model, self.data, kin, self._flags(reset))

    def compute_observations(self, d: dict[str, wp.array]):
        kin = self._place(d)
        task_k.launch_observations(self.model, self.data, kin)
