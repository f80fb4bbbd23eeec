"""Progress must pay (docs/results.md, "Progress must pay"): the reward of the kernels, measured along scripted
episodes.

Every trajectory is a sequence of world states s_0, s_1, … fed through the task kernels in the env's order
(update_stages → evaluate_terminations → compute_rewards → update_potentials) with the default configs and the
trainer's γ; its value is the discounted return from s_0 until the episode ends (a time-out is bootstrapped with
the last reward kept forever). The ball is "held" when it rests on the level tray and moves with it.

1. The per-step reward of a stage's ideal state (every state term of its row at its best) does not fall from one
   stage to the next.
2. From the start of every stage, finishing it in its nominal time and going on ideally to success is worth more
   than staying in the stage (the best state that does not complete it, until the episode ends) and more than
   reverting and re-entering it over and over.
3. Releasing a good throw (success ends the episode) is worth more than holding on instead.
And for a learner: completing a stage and then failing at once in the next is still worth more than staying
(a penalty that grows with the stage would make waiting out the budget pay more than progress).
"""

from dataclasses import dataclass

import numpy as np
import pytest
from task_twin import RELEASE_POINT, TRAY_POS, Task, World

from nonprehensile.config import PPOConfig, RewardConfig, SimConfig, TaskConfig, TerminationConfig, ThrowConfig
from nonprehensile.kernels import rewards
from nonprehensile.kernels.terminations import Termination
from nonprehensile.layout import Stage
from nonprehensile.sim.throwback import release_reference, required_velocity

C, S, H, MT, HT, TB = list(Stage)
GAMMA = PPOConfig().gamma
TASK = TaskConfig()
R = TASK.ball_radius
UP = np.array([0.0, 0.0, 1.0])
REST = TRAY_POS + R * UP  # where the held ball's centre is at the hover point
TARGET = np.array([0.45, 0.10, 0.97])  # 0.145 m from REST, inside the training target box
RELEASE = RELEASE_POINT
CONTROL_DT = SimConfig().control_dt
LAUNCH = np.array([2.75, 0.0, 1.25])  # the middle of the launch box
V_REQ = required_velocity(RELEASE, LAUNCH, [0.0, 0.0, -9.81],
                          ThrowConfig().release_speed_share * release_reference("iiwa7").speed)[0]  # fmt: skip


@dataclass
class State:
    tray_pos: np.ndarray
    tray_vel: np.ndarray
    ball_pos: np.ndarray
    ball_vel: np.ndarray


def held(p: np.ndarray, v=(0.0, 0.0, 0.0)) -> State:
    """The ball resting at ``p`` on the level tray, both moving with velocity ``v``."""
    v = np.asarray(v, dtype=np.float64)
    return State(p - R * UP, v, np.asarray(p, dtype=np.float64), v)


def above(p: np.ndarray, gap: float, v=(0.0, 0.0, 0.0)) -> State:
    """The ball ``gap`` above its rest spot ``p`` (off the tray once gap > catch_gap), moving with the tray."""
    s = held(p, v)
    s.ball_pos = s.ball_pos + gap * UP
    return s


def move(a: np.ndarray, b: np.ndarray, steps: int) -> list[State]:
    """The held ball carried from a to b at constant velocity in ``steps`` control steps, then at rest at b."""
    v = (b - a) / (steps * CONTROL_DT)
    return [held(a + (b - a) * (i / steps), v) for i in range(1, steps)] + [held(b)]


def finish(start: Stage) -> list[State]:
    """Finishing ``start`` in its nominal time, then every later stage ideally, to a successful throw."""
    s: list[State] = []
    if start <= C:
        s += [above(REST, 0.03, (0, 0, -0.2)), held(REST, (0, 0, -0.2))]  # falling with the tray, then on it
    if start <= S:
        s += [held(REST)]  # at rest: stable
    if start <= H:
        s += [held(REST)] * (TASK.hover_steps - 1)  # the S→H step counts as the first held step
    if start <= MT:
        s += move(REST, TARGET, 250)  # 0.145 m in 1 s, stable all the way
    if start <= HT:
        s += [held(TARGET)] * TASK.target_hover_steps
    # TB: carry the ball to where the throw starts, move at v_req for 0.1 s up to the release point, let go
    wind_up = RELEASE - R * UP - 0.1 * V_REQ
    s += move(TARGET, wind_up + R * UP, 150)
    s += [held(wind_up + R * UP + V_REQ * CONTROL_DT * i, V_REQ) for i in range(1, 26)]
    s += [above(RELEASE, 0.03, V_REQ)]
    return s


def complete(start: Stage) -> list[State]:
    """Only the completion of ``start``, in its nominal time (the first part of ``finish``)."""
    return {
        C: [above(REST, 0.03, (0, 0, -0.2)), held(REST, (0, 0, -0.2))],
        S: [held(REST)],
        H: [held(REST)] * (TASK.hover_steps - 1),
        MT: move(REST, TARGET, 250),
        HT: [held(TARGET)] * TASK.target_hover_steps,
    }[start]


def dropped(s: State) -> State:
    """The ball fallen off the tray's edge to 0.15 m below it (an episode past the catch ends as ball_dropped)."""
    return State(s.tray_pos, s.tray_vel, s.tray_pos + np.array([0.3, 0.0, -0.15]), np.array([0.0, 0.0, -1.0]))


def start_state(start: Stage) -> State:
    return {C: above(REST, 0.05, (0, 0, -0.2)), S: held(REST, (0.31, 0, 0)), H: held(REST), MT: held(REST),
            HT: held(TARGET), TB: held(TARGET)}[start]  # fmt: skip


def stall(start: Stage, steps: int = 3000) -> list[State]:
    """The best state of the stage that does not complete it, kept until the episode ends."""
    near_target = TARGET + np.array([TASK.target_radius + 0.01, 0.0, 0.0])
    keep = {
        C: above(REST, TASK.catch_gap + 0.001, (0, 0, -0.05)),  # just above the tray, falling with it
        S: held(REST, (TASK.stable_speed + 0.01, 0, 0)),  # on the tray, a hair too fast to be stable
        MT: held(near_target),  # at rest just outside the target radius (the dithering of the review)
        TB: held(RELEASE),  # at the release point, never letting go
    }[start]
    return [keep] * steps


def cycle(start: Stage, steps: int = 3000) -> list[State]:
    """Dropping back one stage and re-entering, over and over."""
    unstable = TASK.stable_speed + 0.01
    if start == S:  # the ball hops off the tray (S → C) and lands back (C → S)
        period = [above(REST, 0.03), held(REST, (unstable, 0, 0))]
    elif start == H:  # held nearly long enough, one unstable step (H → S), stable again (S → H)
        period = [held(REST)] * (TASK.hover_steps - 2) + [held(REST, (unstable, 0, 0)), held(REST)]
    elif start == HT:  # the same around the target (HT → MT → HT)
        period = [held(TARGET)] * (TASK.target_hover_steps - 2) + [held(TARGET, (unstable, 0, 0)), held(TARGET)]
    else:
        raise ValueError(start)
    return (period * (steps // len(period) + 1))[:steps]


@dataclass
class Outcome:
    value: float
    steps: int
    end: str
    rewards: np.ndarray


def run(start: Stage, trajectory: list[State], reward: RewardConfig | None = None, until_end: bool = True) -> Outcome:
    """The discounted return of ``trajectory`` (after start_state) from ``start``, through the kernels
    (``until_end``: the trajectory must end the episode; else its end is "open", not bootstrapped)."""
    t = Task(1, reward=reward or RewardConfig(gamma=GAMMA))
    hold = 1 if start in (H, HT) else 0  # just entered (and stable), as update_stages leaves it
    t.set_stage(start, hold=hold, hover_point=REST, completed_mask=(1 << int(start)) - 1)
    w = world(start_state(start), 0)
    t.update_potentials(np.ones(1), w.device())
    rewards = []
    for i, s in enumerate(trajectory):
        d = world(s, i + 1).device()
        t.update_stages(d)
        t.evaluate_terminations(d)
        t.compute_rewards(d)
        rewards.append(float(t.reward.numpy()[0]))
        if t.done.numpy()[0]:
            break
        t.update_potentials(np.zeros(1), d)
    else:
        if until_end:
            raise AssertionError(f"the trajectory from {start.name} ended after {len(trajectory)} steps without a done")
    r = np.asarray(rewards)
    value = float(np.sum(r * GAMMA ** np.arange(len(r))))
    if not t.done.numpy()[0]:
        end = "open"
    elif t.success.numpy()[0]:
        end = "success"
    elif t.time_out.numpy()[0]:
        end = "time_out"
        value += GAMMA ** len(r) * r[-1] / (1.0 - GAMMA)  # bootstrapped: the last reward kept forever
    else:
        end = Termination(int(t.cause.numpy()[0])).name.lower()
    return Outcome(value, len(r), end, r)


def world(s: State, episode_step: int) -> World:
    return World(
        n=1,
        tray_pos=s.tray_pos[None],
        tray_vel=s.tray_vel[None],
        ball_pos=s.ball_pos[None],
        ball_vel=s.ball_vel[None],
        target=TARGET[None],
        v_req=V_REQ[None],
        launch_point=LAUNCH[None],
        episode_step=np.array([episode_step], dtype=np.int32),
    )


@pytest.fixture(scope="module")
def finished() -> dict[Stage, Outcome]:
    return {stage: run(stage, finish(stage)) for stage in Stage}


def test_finishing_reaches_success_from_every_stage(finished):
    for stage, out in finished.items():
        assert out.end == "success", (stage.name, out.end, out.steps)


def _progress_part(t: Task) -> float:
    """The progress terms' share of Φ of t's one world (kernels/rewards.py, PROGRESS_TERM_NAMES)."""
    table = rewards.reward_weight_table()
    cols = [rewards.TERM_NAMES.index(name) for name in rewards.PROGRESS_TERM_NAMES]
    stage = int(t.stage.numpy()[0])
    return float(np.sum(table[stage, cols] * t.reward_terms.numpy()[0, cols]))


def test_ideal_per_step_reward_does_not_fall_from_stage_to_stage():
    """Property 1, on compute_rewards: every state term of the stage's row at its best, no event.

    The progress terms (how far the holds of H and HT have come) make Φ of a later stage's ideal state higher,
    and the shaping's discount takes c(1 − γ) of Φ per step: the per-step reward falls by exactly c(1 − γ) times
    the progress gained, which the shaping paid in full while it was gained (property 2 measures the whole).
    Net of that, the per-step reward does not fall; the test checks both."""
    ideal = {
        C: held(REST, (0, 0, -0.2)),  # on the rest spot, falling with the level tray: orientation −z·v̂ = 1
        S: held(REST),
        H: held(REST),
        MT: held(TARGET),
        HT: held(TARGET),
        TB: held(RELEASE, V_REQ),  # at the release point moving at v_req
    }
    per_step = []
    reward_cfg = RewardConfig(gamma=GAMMA)
    for stage in Stage:
        t = Task(1, reward=reward_cfg)
        t.set_stage(stage)
        t.stage_prev.assign(np.array([stage], dtype=np.int32))
        t.completed.assign(np.array([-1], dtype=np.int32))
        d = world(ideal[stage], 1).device()
        t.update_potentials(np.ones(1), d)
        t.compute_rewards(d)
        progress = _progress_part(t)
        # the quality part of Φ at its best (1), plus the progress of the stages before this one
        np.testing.assert_allclose(t.phi.numpy()[0] - progress, 1.0, atol=1e-4, err_msg=stage.name)
        drain = reward_cfg.potential_scale * (1.0 - GAMMA) * progress
        np.testing.assert_allclose(t.reward.numpy()[0], -reward_cfg.potential_scale * (1.0 - GAMMA) * t.phi.numpy()[0],
                                   atol=1e-5, err_msg=stage.name)  # fmt: skip
        per_step.append(float(t.reward.numpy()[0]) + drain)
    assert all(b >= a - 1e-5 for a, b in zip(per_step, per_step[1:], strict=False)), per_step
    # and the ball merely at rest at the release point in TB does not pay less than the ideal HT state
    t = Task(1, reward=RewardConfig(gamma=GAMMA))
    t.set_stage(TB)
    t.stage_prev.assign(np.array([TB], dtype=np.int32))
    t.completed.assign(np.array([-1], dtype=np.int32))
    d = world(held(RELEASE), 1).device()
    t.update_potentials(np.ones(1), d)
    t.compute_rewards(d)
    drain = reward_cfg.potential_scale * (1.0 - GAMMA) * _progress_part(t)
    assert float(t.reward.numpy()[0]) + drain >= per_step[HT] - 1e-5


@pytest.mark.parametrize("stage", [C, S, MT, TB], ids=lambda s: s.name)
def test_finishing_beats_staying(stage, finished):
    """Property 2: staying in the stage ends at its budget (a termination), and is worth less than going on."""
    stay = run(stage, stall(stage))
    assert stay.end == "stage_timeout", stay.end
    assert stay.steps == TerminationConfig().stage_budget_steps[stage]
    assert finished[stage].value > stay.value + 1.0, (finished[stage].value, stay.value)


@pytest.mark.parametrize("stage", [S, H, HT], ids=lambda s: s.name)
def test_finishing_beats_reversion_cycles(stage, finished):
    """Property 2: dropping back and re-entering pays the reversion penalty each time and no bonus twice."""
    loop = run(stage, cycle(stage))
    assert loop.end == "stage_timeout", loop.end
    assert finished[stage].value > loop.value + 1.0, (finished[stage].value, loop.value)


def test_releasing_beats_holding_on():
    """Property 3: at the release point moving at v_req, letting the ball go (success ends the episode) is worth
    more than carrying on holding it until TB's budget runs out."""
    ready = held(RELEASE, V_REQ)
    go = run(TB, [ready, above(RELEASE, 0.03, V_REQ)])
    hold_on = run(TB, [ready] + [held(RELEASE)] * 3000)
    assert go.end == "success" and hold_on.end == "stage_timeout"
    assert go.value > hold_on.value + 1.0, (go.value, hold_on.value)
    assert go.rewards[-1] > 0.0  # the success step itself pays: the bonus outweighs the potential it ends


@pytest.mark.parametrize("stage", [S, H, MT, HT], ids=lambda s: s.name)
def test_completing_then_failing_next_beats_staying(stage):
    """A learner that cannot yet do the next stage still gains by completing this one: completing it and dropping the
    ball at once in the next is worth more than staying (the best non-completing state, or the reversion cycle, until
    the budget ends it)."""
    steps = complete(stage)
    fail_next = run(stage, steps + [dropped(steps[-1])])
    assert fail_next.end == "ball_dropped", fail_next.end
    stay = run(stage, stall(stage) if stage in (S, MT) else cycle(stage))
    assert fail_next.value > stay.value, (fail_next.value, stay.value)


def test_catching_then_dropping_beats_missing():
    steps = complete(C)
    catch_then_drop = run(C, steps + [dropped(steps[-1])])
    miss = run(C, [above(REST, 0.05, (0, 0, -0.2)), dropped(held(REST))])
    # the dropped ball sends S back to C in the same step, so both end as missed; only one was caught first
    assert catch_then_drop.end == miss.end == "ball_missed", (catch_then_drop.end, miss.end)
    assert catch_then_drop.value > miss.value, (catch_then_drop.value, miss.value)


@pytest.mark.parametrize("stage", [H, HT], ids=lambda s: s.name)
def test_a_held_step_pays_and_a_broken_hold_takes_it_back(stage):
    """The progress terms: each stable step of H's (HT's) hold raises Φ by w/needed, and the step that breaks
    the hold (H → S, HT → MT) takes back what the hold had earned."""
    cfg = RewardConfig(gamma=GAMMA)
    table = rewards.reward_weight_table(cfg)
    w = {n: float(table[0, rewards.TERM_NAMES.index(n)]) for n in rewards.PROGRESS_TERM_NAMES}
    if stage == H:
        point, needed, w_hold, before = REST, TASK.hover_steps, w["reward_hover_progress"], 0.0
    else:  # H is done in HT: its progress term is at 1
        point, needed = TARGET, TASK.target_hover_steps
        w_hold, before = w["reward_target_progress"], w["reward_hover_progress"]
    held_steps = needed // 2
    out = run(stage, [held(point)] * held_steps + [held(point, (TASK.stable_speed + 0.01, 0, 0))], until_end=False)
    c = cfg.potential_scale

    def phi(hold: int) -> float:  # the ball at rest at the stage's point: the quality part is 1
        return 1.0 + before + w_hold * hold / needed

    mid = held_steps // 2  # the step from hold mid + 1 (the entry step counts) to mid + 2
    np.testing.assert_allclose(out.rewards[mid], c * (GAMMA * phi(mid + 2) - phi(mid + 1)), atol=2e-4)
    assert out.rewards[mid] > c * (GAMMA - 1.0) * phi(mid + 1)  # more than keeping Φ where it is
    earned = c * w_hold * held_steps / needed
    assert out.rewards[held_steps] < -0.9 * earned, (out.rewards[held_steps], earned)


# --- property 4: trying never pays less than waiting --------------------------------------------------------------


def give_up(start: Stage, steps: int = 3000) -> list[State]:
    """Waiting out the stage's budget without completing it: the best non-completing state (``stall``), or for the
    holds the ball kept on the tray but a hair too fast to be stable (H drops back to S and stays there; HT to MT,
    which at the target re-enters HT with no hold)."""
    unstable = (TASK.stable_speed + 0.01, 0.0, 0.0)
    if start == H:
        return [held(REST, unstable)] * steps
    if start == HT:
        return [held(TARGET, unstable)] * steps
    return stall(start, steps)


def fail_now(start: Stage) -> list[State]:
    """Failing the stage at once: the ball dropped off the tray (C: missed)."""
    if start == C:
        return [dropped(held(REST))]
    if start == TB:  # the ball thrown at once where TB begins, too slowly: throw_failed
        return [above(TARGET, 0.03, 0.3 * V_REQ)]
    return [dropped(start_state(start))]


@pytest.mark.parametrize("stage", list(Stage), ids=lambda s: s.name)
def test_waiting_out_the_budget_pays_no_more_than_failing_now(stage):
    """Property 4 (SPEC section 6): from the step a stage is reached, running out its budget is worth no more than
    failing it at once (a stage time-out costs the penalty divided by γ^B). Before this, holding the ball in TB until
    the budget ended it (−20.1) paid more than throwing and failing (−29.2)."""
    wait = run(stage, give_up(stage))
    assert wait.end == "stage_timeout", wait.end
    assert wait.steps == TerminationConfig().stage_budget_steps[stage]
    now = run(stage, fail_now(stage))
    assert now.end != "stage_timeout" and now.steps == 1, (now.end, now.steps)
    assert wait.value <= now.value + 1e-3, (wait.value, now.value)


@pytest.mark.parametrize("stage", [H, HT], ids=lambda s: s.name)
def test_a_hold_lost_halfway_pays_no_less_than_giving_up(stage):
    """Property 4: holding the ball for half the hold and then losing it off the tray is worth at least as much as
    giving up the hold at once and waiting out the budget (before: −15.6 against −11.3 in H)."""
    point, needed = (REST, TASK.hover_steps) if stage == H else (TARGET, TASK.target_hover_steps)
    lost = run(stage, [held(point)] * (needed // 2) + [dropped(held(point))])
    assert lost.end == "ball_dropped", lost.end
    wait = run(stage, give_up(stage))
    assert lost.value >= wait.value, (lost.value, wait.value)


def test_a_stage_timeout_costs_the_penalty_over_gamma_to_the_budget():
    """The raw termination term of a stage time-out is γ^-B, B the budget of the stage that ran out."""
    out = run(MT, stall(MT))
    budget = TerminationConfig().stage_budget_steps[MT]
    expected = -10.0 * GAMMA**-budget
    # the last reward is the shaping's −cΦ(s) plus the penalty (and the tiny smoothness costs)
    assert out.rewards[-1] == pytest.approx(expected, abs=RewardConfig().potential_scale * 3.0)
    assert out.rewards[-1] < -10.0 / GAMMA ** (budget - 1)
