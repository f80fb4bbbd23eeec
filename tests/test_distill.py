"""train --teacher: DAgger distillation into the actor, then PPO kickstarted from it (nonprehensile/train/distill.py),
on the toy env of test_runner, whose best action is known (``ToyReachEnv.desired``): a teacher that knows it."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from test_ppo import collect
from test_runner import SMALL, ToyReachEnv, one_torch_thread  # noqa: F401 (a fixture)

from nonprehensile.config import ConfigError, DistillConfig, PPOConfig, RunnerConfig
from nonprehensile.layout import OBS, Stage
from nonprehensile.policies import EXPERT
from nonprehensile.train import CheckpointError, Runner, read_checkpoint
from nonprehensile.train import runner as runner_module
from nonprehensile.train.distill import bc_coefficient
from nonprehensile.train.ppo import PPO


class ToyTeacher:
    def __init__(self, env: ToyReachEnv):
        self.env, self.calls = env, 0

    def __call__(self, obs):
        self.calls += 1
        return self.env.desired().clamp(-1.0, 1.0)


CFG = DistillConfig(iterations=12, round_iterations=3, beta_rounds=2, buffer_size=2048, batch_size=256,
                    updates_per_round=120, critic_warmup_iterations=2, ppo_init_std=0.1, bc_coef=1.0,
                    bc_anneal_iterations=3)  # fmt: skip


def make(tmp_path, monkeypatch, cfg: DistillConfig = CFG) -> Runner:
    monkeypatch.setattr(runner_module, "make_teacher", lambda name, env: ToyTeacher(env))
    torch.manual_seed(0)
    env = ToyReachEnv(32, seed=0)
    return Runner(env, SMALL, RunnerConfig(num_iterations=2, save_interval=100), tmp_path / "run", console=None,
                  teacher=EXPERT, distill_cfg=cfg)  # fmt: skip


def _imitation_error(runner: Runner) -> float:
    env = runner.env
    obs = env.reset()
    with torch.no_grad():
        return float((runner.algo.policy.actor(obs) - env.desired()).square().mean())


def test_distillation_teaches_the_actor_the_teachers_actions(tmp_path, monkeypatch):
    runner = make(tmp_path, monkeypatch)
    before = _imitation_error(runner)
    result = runner.learn(CFG.iterations)
    after = _imitation_error(runner)
    assert after < 0.1 * before, (before, after)
    labelled = CFG.iterations * SMALL.steps_per_env * runner.env.num_envs
    assert result.stats["distill/beta"] == 0.0 and result.stats["distill/buffer"] == min(labelled, CFG.buffer_size)
    # the student acted: β fell to 0, and the teacher labelled every step
    assert runner.distiller.teacher.calls == CFG.iterations * SMALL.steps_per_env
    assert result.stats["distill/round"] == CFG.iterations // CFG.round_iterations - 1


def test_beta_halves_each_round_then_stops():
    cfg = DistillConfig(round_iterations=2, beta_rounds=3)
    d = runner_module.Distiller(cfg, None, torch.nn.Linear(52, 7), 4, torch.device("cpu"))
    assert [d.beta(i) for i in range(8)] == [1.0, 1.0, 0.5, 0.5, 0.25, 0.25, 0.0, 0.0]


def test_the_student_is_fit_at_the_end_of_each_round_only(tmp_path, monkeypatch):
    runner = make(tmp_path, monkeypatch)
    runner.learn(CFG.round_iterations - 1)
    held = [p.detach().clone() for p in runner.algo.policy.actor.parameters()]
    assert math.isnan(runner.distiller.loss)  # collected, not fit yet
    runner.learn(CFG.round_iterations)
    moved = any(not torch.equal(p, q) for p, q in zip(runner.algo.policy.actor.parameters(), held, strict=True))
    assert moved and math.isfinite(runner.distiller.loss)
    # the rate fell by the cosine to the final one over the fit
    assert runner.distiller.optimizer.param_groups[0]["lr"] == pytest.approx(CFG.learning_rate_final, rel=0.01)


def test_the_phases_and_the_switch_to_ppo(tmp_path, monkeypatch):
    runner = make(tmp_path, monkeypatch)
    phases = [runner.phase(i) for i in range(CFG.iterations + CFG.critic_warmup_iterations + 2)]
    assert phases == ["distill"] * 12 + ["critic"] * 2 + ["ppo"] * 2
    runner.learn(CFG.iterations + 1)  # one critic iteration: the std is set, the actor held
    assert runner.algo.policy.std.mean().item() == pytest.approx(CFG.ppo_init_std, rel=1e-5)
    held = [p.detach().clone() for p in runner.algo.policy.actor.parameters()]
    runner.learn(CFG.iterations + 2)
    for p, q in zip(runner.algo.policy.actor.parameters(), held, strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=0)
    assert runner.algo.learning_rate == pytest.approx(SMALL.learning_rate)  # the critic warms up at PPO's own rate
    result = runner.learn(CFG.iterations + 3)  # the actor's first update starts from the distillation's PPO rate
    most = CFG.ppo_learning_rate * 1.5 ** (SMALL.num_epochs * SMALL.num_minibatches) * (1 + 1e-6)  # 1.5 x per step
    assert CFG.ppo_learning_rate <= result.stats["policy/learning_rate"] <= most
    result = runner.learn(CFG.iterations + 4)  # PPO with the behaviour-cloning term
    assert result.stats["policy/bc_coef"] > 0.0 and math.isfinite(result.stats["loss/behaviour_cloning"])
    ckpt = read_checkpoint(result.checkpoint)
    assert ckpt["distill"]["teacher"] == "expert" and ckpt["distill"]["config"]["iterations"] == CFG.iterations


def test_resume_goes_on_across_the_switch(tmp_path, monkeypatch):
    first = make(tmp_path, monkeypatch)
    result = first.learn(CFG.iterations - 1)
    again = make(tmp_path / "again", monkeypatch)
    again.load(result.checkpoint)
    assert again.iteration == CFG.iterations - 1
    assert again.distiller.optimizer.state_dict()["state"]  # the student's optimizer came back
    # and the labelled buffer, in its order: the last fit of a resumed run regresses on what the run had gathered
    saved, loaded = first.distiller.buffer_state(), again.distiller.buffer_state()
    assert first.distiller.filled == again.distiller.filled == CFG.buffer_size  # the ring has wrapped
    assert torch.equal(saved["obs"], loaded["obs"]) and torch.equal(saved["labels"], loaded["labels"])
    out = again.learn(CFG.iterations + 1)
    assert out.iteration == CFG.iterations + 1 and out.stats["train/phase"] == 1.0  # now warming the critic


def test_a_resume_without_the_buffer_says_so(tmp_path, monkeypatch, capsys):
    first = make(tmp_path, monkeypatch)
    result = first.learn(4)
    first.buffer_path(result.checkpoint.parent).unlink()
    again = make(tmp_path / "again", monkeypatch)
    again.console = runner_module.Console(file=None, width=400)
    again.load(result.checkpoint)
    assert again.distiller.filled == 0
    assert "no distillation buffer of iteration 4" in capsys.readouterr().out


def test_a_damaged_buffer_is_refused_in_one_line(tmp_path, monkeypatch):
    first = make(tmp_path, monkeypatch)
    result = first.learn(4)
    path = first.buffer_path(result.checkpoint.parent)
    path.write_bytes(path.read_bytes()[:1000])  # cut short, as a full disk or a killed copy leaves it
    again = make(tmp_path / "again", monkeypatch)
    with pytest.raises(CheckpointError, match=r"not a readable distillation buffer .*remove it") as err:
        again.load(result.checkpoint)
    assert "\n" not in str(err.value)


def test_the_buffer_keeps_its_most_recent_samples_in_a_smaller_ring(tmp_path, monkeypatch):
    first = make(tmp_path, monkeypatch)
    first.learn(2)
    state = first.distiller.buffer_state()
    small = make(tmp_path / "small", monkeypatch, replace(CFG, buffer_size=100))
    small.distiller.load_buffer(state)
    assert small.distiller.filled == 100 and small.distiller.head == 0
    assert torch.equal(small.distiller.buffer_state()["obs"], state["obs"][-100:])


def test_bc_coefficient_anneals_to_zero():
    cfg = DistillConfig(bc_coef=2.0, bc_anneal_iterations=4)
    assert [bc_coefficient(cfg, i) for i in range(-1, 6)] == [2.0, 2.0, 1.5, 1.0, 0.5, 0.0, 0.0]


def test_distill_config_checks_itself():
    with pytest.raises(ConfigError, match="distill.batch_size"):
        DistillConfig(batch_size=0)
    with pytest.raises(ConfigError, match="distill.ppo_init_std"):
        DistillConfig(ppo_init_std=0.0)
    with pytest.raises(ConfigError, match="distill.stage_weights"):
        DistillConfig(stage_weights=(1.0, 1.0))
    with pytest.raises(ConfigError, match="distill.stage_weights"):
        DistillConfig(stage_weights=(0.0,) * 6)


class _Constant(torch.nn.Module):
    """An actor that ignores the observation: its fit is the loss's weighted mean of the labels."""

    def __init__(self):
        super().__init__()
        self.value = torch.nn.Parameter(torch.zeros(7))

    def forward(self, obs):
        return self.value.expand(obs.shape[0], 7)


@pytest.mark.parametrize(("weights", "mean"), [((1.0,) * 6, 0.5), ((3.0, 1.0, 1.0, 1.0, 1.0, 1.0), 0.75)])
def test_the_stage_weights_weigh_each_stages_samples(weights, mean):
    cfg = DistillConfig(iterations=1, buffer_size=400, batch_size=400, updates_per_round=600, learning_rate=0.05,
                        learning_rate_final=1e-3, stage_weights=weights)  # fmt: skip
    d = runner_module.Distiller(cfg, None, _Constant(), 400, torch.device("cpu"))
    obs = torch.zeros(400, 52)
    obs[:200, OBS["stage_onehot"].start + Stage.CATCH] = 1.0  # the catch's samples are labelled 1, the hover's 0
    obs[200:, OBS["stage_onehot"].start + Stage.HOVER] = 1.0
    labels = torch.zeros(400, 7)
    labels[:200] = 1.0
    d._store(obs, labels)
    d.update(0)
    assert d.actor.value.detach() == pytest.approx(torch.full((7,), mean), abs=0.02)


@pytest.mark.parametrize(("weights", "loss"), [(None, 0.5), ((3.0, 1.0, 1.0, 1.0, 1.0, 1.0), 0.75)])
def test_ppos_behaviour_cloning_weighs_each_stages_samples_as_the_distillation_does(weights, loss):
    """The catch's samples are few in PPO's rollouts: its behaviour-cloning term weighs them by the distillation's
    stage weights (the actor held in a critic's update, so the term is that of the student's own mean)."""
    env = ToyReachEnv(16, seed=0)
    algo = PPO(PPOConfig(steps_per_env=4, num_minibatches=1), env.num_envs, "cpu")  # the whole batch at once
    collect(algo, env, env.reset())
    s = algo.storage
    s.obs[..., OBS["stage_onehot"]] = 0.0
    s.obs[:, :8, OBS["stage_onehot"].start + Stage.CATCH] = 1.0  # half the worlds in C, half in H
    s.obs[:, 8:, OBS["stage_onehot"].start + Stage.HOVER] = 1.0
    with torch.no_grad():
        s.teacher_actions.copy_(algo.policy.actor(s.obs.flatten(0, 1)).view_as(s.teacher_actions))
    s.teacher_actions[:, :8] += 1.0  # the teacher disagrees by 1 in every joint in C, not at all in H
    stage_weights = None if weights is None else torch.tensor(weights)
    stats = algo.update(0, value_only=True, bc_stage_weights=stage_weights)
    assert stats["loss/behaviour_cloning"] == pytest.approx(loss, abs=1e-4)


def test_the_eta_times_each_phase_and_the_fits_and_leaves_out_the_first_iteration():
    from nonprehensile.train.logger import IterationClock

    clock = IterationClock()
    assert clock.eta({"distill": 3}) == math.inf  # nothing timed yet
    for seconds in (60.0, 1.0, 3.0):  # the first one held the compile
        clock.add("distill", seconds)
    assert clock.mean("distill") == 2.0 and clock.mean("fit") is None
    # a fit not timed yet costs its estimate; PPO, not timed yet, costs what the last phase's iteration cost
    assert clock.eta({"distill": 3, "fit": 1, "critic": 0, "ppo": 2}, fit_estimate=5.0) == 3 * 2.0 + 5.0 + 2 * 2.0
    clock.add("fit", 7.0)  # the only fit so far: it counts, and the estimate no longer does
    assert clock.eta({"fit": 2}, fit_estimate=5.0) == 14.0
    assert clock.eta({"distill": 0, "fit": 0}) == 0.0


def test_the_fits_time_is_estimated_without_touching_the_student_or_the_random_numbers(tmp_path, monkeypatch):
    runner = make(tmp_path, monkeypatch)
    assert runner.distiller.fit_seconds() is None  # nothing labelled yet
    runner.learn(1)
    held = [p.detach().clone() for p in runner.algo.policy.actor.parameters()]
    rng = torch.get_rng_state()
    seconds = runner.distiller.fit_seconds()
    assert seconds > 0.0 and runner.distiller.fit_seconds() == seconds  # measured once
    assert torch.equal(torch.get_rng_state(), rng)
    for p, q in zip(runner.algo.policy.actor.parameters(), held, strict=True):
        assert torch.equal(p, q)
    assert [runner.distiller.fits_at(i) for i in range(CFG.iterations)] == [i % 3 == 2 for i in range(12)]
    result = runner.learn(2)
    assert math.isfinite(result.stats["perf/eta_s"])


def test_the_critics_warm_up_ends_on_its_fit_past_the_returns_horizon(tmp_path, monkeypatch):
    cfg = replace(CFG, critic_warmup_iterations=30, critic_warmup_ev=0.3)
    runner = make(tmp_path, monkeypatch, cfg)
    assert runner.warmup_horizon() == 0  # the toy env has no time-out: the fit alone decides
    result = runner.learn(cfg.iterations + 30)
    fitted = runner.critic_fitted_at
    assert fitted is not None and cfg.iterations < fitted < cfg.iterations + 30, fitted
    assert [runner.phase(i) for i in (fitted - 1, fitted)] == ["critic", "ppo"]
    assert runner.bc_coef(fitted) == pytest.approx(cfg.bc_coef)  # the imitation term anneals from the warm-up's end
    ckpt = read_checkpoint(result.checkpoint)
    assert ckpt["distill"]["critic_fitted_at"] == fitted
    again = make(tmp_path / "again", monkeypatch, cfg)
    again.load(result.checkpoint)
    assert again.critic_fitted_at == fitted and again.phase(fitted) == "ppo"
    # past the horizon only: a fit reached at once does not end a warm-up whose returns have not come back yet
    late = make(tmp_path / "late", monkeypatch, cfg)
    monkeypatch.setattr(late, "warmup_horizon", lambda: 10)
    late.learn(cfg.iterations + 30)
    assert late.critic_fitted_at is None or late.critic_fitted_at >= cfg.iterations + 10
    with pytest.raises(ConfigError, match="distill.critic_warmup_ev"):
        DistillConfig(critic_warmup_ev=1.0)


def test_a_teacher_is_recorded_from_its_run_folder_and_read_back_from_either_record(tmp_path):
    from pathlib import Path

    from nonprehensile.policies import Teacher

    assert Teacher.from_record(None) is None and Teacher.from_record({"teacher": None}) is None
    assert Teacher.from_record(EXPERT.record(tmp_path)) == EXPERT and EXPERT.names() == "expert"
    files = (tmp_path / "runs" / "a" / "checkpoints" / "model_000001.pt", tmp_path / "b.pt")
    students = Teacher(files, ("1" * 64, "2" * 64))
    run_dir = tmp_path / "runs" / "s"
    record = students.record(run_dir)
    assert record == {"teacher": "../a/checkpoints/model_000001.pt,../../b.pt", "teacher_sha256": ["1" * 64, "2" * 64]}
    assert Teacher.from_record(record, run_dir) == students  # found from the run folder
    legacy = {"teacher": ",".join(str(f) for f in files), "teacher_sha256": list(students.sha256)}
    assert Teacher.from_record(legacy, run_dir) == students  # absolute paths, as records before 2026-12-25 hold
    assert students.names() == "model_000001.pt,b.pt" and students.short() == "<2 students>"
    assert Teacher.from_record(record).files[1] == Path("../../b.pt")  # without a folder: as recorded


def test_the_behaviour_cloning_term_can_anchor_on_the_student_without_the_teacher(tmp_path, monkeypatch):
    cfg = replace(CFG, bc_target="student", bc_anneal_iterations=10)
    runner = make(tmp_path, monkeypatch, cfg)
    ppo_start = cfg.iterations + cfg.critic_warmup_iterations
    runner.learn(ppo_start)
    student = [p.detach().clone() for p in runner.algo.policy.actor.parameters()]
    calls = runner.distiller.teacher.calls
    result = runner.learn(ppo_start + 3)
    assert runner.distiller.teacher.calls == calls  # PPO's labels came from the frozen student, not the teacher
    for p, q in zip(runner.anchor.parameters(), student, strict=True):
        assert torch.equal(p, q) and not p.requires_grad
    moved = any(not torch.equal(p, q) for p, q in zip(runner.algo.policy.actor.parameters(), student, strict=True))
    assert moved and result.stats["loss/behaviour_cloning"] > 0.0
    obs = runner.env.reset()
    with torch.no_grad():
        torch.testing.assert_close(runner.bc_label(obs), runner.anchor(obs))
    again = make(tmp_path / "again", monkeypatch, cfg)
    again.load(result.checkpoint)  # the anchor travels in the checkpoint: a resume pulls towards the same student
    for p, q in zip(again.anchor.parameters(), student, strict=True):
        assert torch.equal(p, q)
    with pytest.raises(ConfigError, match="distill.bc_target"):
        DistillConfig(bc_target="expert")
