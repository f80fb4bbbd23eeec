"""`nonprehensile eval`: Wilson intervals, the per-episode tracker (by hand and against the env's own counters), the
JSON fields, and bad input as one line with a non-zero exit."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from test_export import assert_one_line_error, invoke, make_bad_layout_checkpoint, make_checkpoint
from test_viz import short_config

from nonprehensile import inputs
from nonprehensile.config import ConfigError, ExpertConfig, training_config
from nonprehensile.kernels.terminations import Termination
from nonprehensile.layout import NUM_STAGES, STAGE_LABELS, Stage
from nonprehensile.task.env import make_env
from nonprehensile.tools import evaluate


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "model_000000.pt")


def test_wilson_interval_hand_values():
    lo, hi = evaluate.wilson_interval(5, 10)
    assert (lo, hi) == pytest.approx((0.236593, 0.763407), abs=1e-6)
    lo, hi = evaluate.wilson_interval(0, 10)
    assert lo == 0.0 and hi == pytest.approx(3.841459 / 13.841459, abs=1e-6)  # z² / (n + z²)
    lo, hi = evaluate.wilson_interval(10, 10)
    assert hi == 1.0 and lo == pytest.approx(10 / 13.841459, abs=1e-6)
    assert evaluate.wilson_interval(0, 0) == (0.0, 1.0)


class FakeEnv:
    """The views EpisodeTracker reads (``Env.views``), set by hand for each step."""

    def __init__(self, n: int):
        self.num_envs, self.device = n, torch.device("cpu")
        z = torch.zeros
        self.views = SimpleNamespace(stage_prev=z(n, dtype=torch.int32), completed=z(n, dtype=torch.int32),
                                     throw_result=z(n, dtype=torch.int32), cause=z(n, dtype=torch.int32),
                                     success=z(n, dtype=torch.int32), last_throw_landing=z(n, 3),
                                     last_throw_distance=z(n), last_throw_short=z(n))  # fmt: skip

    def set(self, stage_prev, completed, throw_result=(0, 0, 0), cause=(0, 0, 0), success=(0, 0, 0), throws=()):
        v = self.views
        for name, value in (("stage_prev", stage_prev), ("completed", completed), ("throw_result", throw_result),
                            ("cause", cause), ("success", success)):  # fmt: skip
            getattr(v, name)[:] = torch.tensor(value)
        for w, distance in throws:  # the counters keep each ended episode's throw; the live events are reset
            v.last_throw_distance[w] = distance
            v.last_throw_short[w] = 2.5 - distance
            v.last_throw_landing[w] = torch.tensor([distance, 0.0, 0.0])


def test_tracker_keeps_what_the_in_step_reset_clears():
    env = FakeEnv(3)
    tracker = evaluate.EpisodeTracker(env)
    no = torch.zeros(3, dtype=torch.bool)
    # step 1: world 0 catches (C completed -> S), world 1 is in H, world 2 in TB
    env.set((0, 2, 5), (0, -1, -1))
    tracker.update(no, no)
    # step 2: world 2 throws alone and succeeds (0.3 m towards the thrower)
    env.set((1, 2, 5), (-1, -1, 5), throw_result=(0, 0, 1), success=(0, 0, 1), throws=((2, 0.3),))
    e = tracker.update(torch.tensor([False, False, True]), no)
    assert int(e["reached"][2]) == 5 and bool(e["success"][2]) and int(e["length"][2]) == 2
    assert bool(e["threw"][2]) and float(e["throw_distance"][2]) == pytest.approx(0.3)
    assert float(e["throw_short"][2]) == pytest.approx(2.2) and float(e["throw_landing"][2, 0]) == pytest.approx(0.3)
    # step 3: world 1 completes H (-> MT) and, with world 0, ends on a failed throw in the same step; world 2
    # restarted in C
    env.set((1, 2, 0), (-1, 2, -1), throw_result=(2, 2, 0), cause=(8, 8, 0), throws=((0, 0.2), (1, 0.4)))
    e = tracker.update(torch.tensor([True, True, False]), no)
    assert e["reached"][:2].tolist() == [1, 3]
    assert e["cause"][:2].tolist() == [Termination.THROW_FAILED] * 2 and not e["success"][:2].any()
    assert e["throw_distance"][:2].tolist() == pytest.approx([0.2, 0.4])  # each episode its own value
    assert e["length"].tolist()[:2] == [3, 3]
    # step 4: world 2's new episode started from scratch
    env.set((0, 0, 0), (-1, -1, -1))
    e = tracker.update(torch.tensor([False, False, True]), torch.tensor([False, False, True]))
    assert int(e["reached"][2]) == 0 and int(e["length"][2]) == 2 and bool(e["time_out"][2])
    assert not bool(e["threw"][2]) and float(e["throw_distance"][2]) == 0.0


def test_tracker_agrees_with_the_env_counters():
    """Zero actions hold the home pose: some throws land on the tray (S) before the ball rolls off."""
    n = 8
    env = make_env(n, "cpu", evaluate.EVAL_SEED_OFFSET)
    tracker = evaluate.EpisodeTracker(env)
    env.reset()
    reached = np.zeros(NUM_STAGES, dtype=int)
    ends = np.zeros(len(env.end_count_labels), dtype=int)
    actions = torch.zeros(n, 7)
    for _ in range(280):
        _, _, done, time_out, _ = env.step(actions)
        e = tracker.update(done, time_out)
        for w in torch.nonzero(done).flatten().tolist():
            reached[: int(e["reached"][w]) + 1] += 1
            ends[0] += 1
            ends[int(e["cause"][w])] += 1 if int(e["cause"][w]) else 0
    counters = env.episode_counters()
    assert ends[0] >= n and reached[1] > 0  # a non-trivial check
    assert reached.tolist() == counters["reached"].tolist()
    labels = env.end_count_labels
    end_count = counters["end_count"].tolist()
    for cause in list(Termination)[1:]:
        assert ends[cause] == end_count[labels.index(cause.name.lower())], cause
    assert ends[0] == end_count[labels.index("episodes")]


def test_eval_json_has_the_documented_fields(checkpoint, tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate, "env_config", lambda robot, *_: short_config(30))
    out = tmp_path / "eval.json"
    args = ("--checkpoint", str(checkpoint), "--episodes", "5", "--envs", "2", "--device", "cpu", "--json", str(out))
    result = invoke("eval", *args)
    assert result.exit_code == 0, result.output
    assert "stage reached" in result.output and "95% CI" in result.output
    r = json.loads(out.read_text())
    keys = "checkpoint robot layout_version episodes worlds seed env_seed device control_steps wall_time_s"
    keys += " stages success ends throw_back episode_length_s"
    assert set(keys.split()) <= set(r)
    assert r["episodes"] == 5 and r["worlds"] == 2 and r["env_seed"] == r["seed"] + 10**6
    assert r["control_steps"] >= 3 * 30  # world 0 plays 3 episodes, world 1 two
    assert list(r["stages"]) == list(STAGE_LABELS)
    rates = [s["rate"] for s in r["stages"].values()]
    assert rates[0] == 1.0 and rates == sorted(rates, reverse=True)
    for s in [*r["stages"].values(), r["success"]]:
        lo, hi = s["ci95"]
        assert 0.0 <= lo <= s["rate"] <= hi <= 1.0
    assert sum(e["count"] for e in r["ends"].values()) == 5
    assert all(0.0 <= e["rate"] <= 1.0 for e in r["ends"].values())
    assert set(r["ends"]) == {c.name.lower() for c in list(Termination)[1:]} | {"success", "time_out"}
    assert r["ends"]["time_out"]["count"] == 5  # nothing ends a random policy's episode within 30 steps
    assert r["episode_length_s"]["mean"] == pytest.approx(30 * 0.004)
    none = {"median": None, "p90": None}
    assert r["throw_back"] == {"throws": 0, "successes": 0, "distance_m": none, "short_m": none,
                               "landing_median_m": None}  # fmt: skip


def test_summary_of_the_throws():
    """The throw-back rows: only the episodes that threw count, with their landing, distance and shortfall."""
    n = 5
    records = evaluate.EpisodeRecords(
        reached=np.full(n, 5), cause=np.array([0, 8, 8, 0, 9]), success=np.array([1, 0, 0, 1, 0], bool),
        time_out=np.zeros(n, bool), threw=np.array([1, 1, 1, 1, 0], bool),
        throw_landing=np.array([[0.5, 0.0, 0.0], [0.2, 0.1, 0.0], [0.1, 0.0, 0.0], [0.6, -0.1, 0.0], [9, 9, 0]]),
        throw_distance=np.array([0.5, 0.2, 0.1, 0.6, 9.0]), throw_short=np.array([2.0, 2.3, 2.4, 1.9, -6.5]),
        length=np.full(n, 100),
    )  # fmt: skip
    tb = evaluate.summarize(records, 0.004)["throw_back"]
    assert tb["throws"] == 4 and tb["successes"] == 2
    assert tb["distance_m"]["median"] == pytest.approx(0.35)
    assert tb["distance_m"]["p90"] == pytest.approx(np.percentile([0.5, 0.2, 0.1, 0.6], 90))
    assert tb["short_m"]["median"] == pytest.approx(2.15)
    assert tb["landing_median_m"] == pytest.approx([0.35, 0.0])


def test_eval_bad_input_is_one_line(checkpoint, tmp_path, monkeypatch):
    ck = str(checkpoint)
    assert_one_line_error(invoke("eval", "--checkpoint", ck, "--episodes", "0"), "--episodes")
    missing = tmp_path / "model_000100.pt"
    assert_one_line_error(invoke("eval", "--checkpoint", str(missing)), "no checkpoint")
    bad = make_bad_layout_checkpoint(tmp_path / "bad" / "model_000001.pt")
    assert_one_line_error(invoke("eval", "--checkpoint", str(bad)), "layout v0-48")
    assert_one_line_error(invoke("eval", "--checkpoint", ck, "--json", str(tmp_path / "nope" / "e.json")), "--json")
    assert_one_line_error(invoke("eval", "--checkpoint", ck, "--json", str(tmp_path)), "is a folder")
    assert_one_line_error(invoke("eval", "--checkpoint", ck, "--device", "tpu"), "tpu")
    clamped = invoke("eval", "--checkpoint", ck, "--device", "cpu", "--envs", "1000000000000", "--episodes", "2")
    assert clamped.exit_code == 0, clamped.output
    assert "note: --envs 1,000,000,000,000 is more than --episodes 2: 2 worlds run" in clamped.output
    monkeypatch.setattr(inputs, "shipped_policy", lambda: None)
    assert_one_line_error(invoke("eval"), "pass --checkpoint")


def test_env_overrides_are_applied_and_checked():
    cfg = evaluate.with_env_overrides(evaluate.env_config(training_config("iiwa7")), ("env.task.hover_steps=100",))
    assert cfg.task.hover_steps == 100
    assert evaluate.with_env_overrides(cfg, ()) is cfg
    refused = {
        "env.task.nope=1": "unknown field",
        "ppo.init_std=0.3": "use env or expert",
        "env.sim.robot=iiwa14": "checkpoint's",
        "env.task.hover_steps=0": "hover_steps",
    }
    for bad, words in refused.items():
        with pytest.raises(ConfigError, match=words):
            evaluate.with_env_overrides(cfg, (bad,))


def test_the_experts_gains_are_set_for_the_expert_alone():
    assert evaluate.expert_overrides(("env.task.hover_steps=100",), "expert") is None
    gains = evaluate.expert_overrides(("expert.ball_kp=5", "env.task.hover_steps=100"), "expert")
    assert gains == ExpertConfig(ball_kp=5.0)
    refused = {
        ("expert.ball_kp=5", "checkpoint"): "not --policy expert",
        ("expert.nope=1", "expert"): "unknown field",
        ("expert.ball_kp=-1", "expert"): "expert.ball_kp: must be > 0",
    }
    for (bad, policy), words in refused.items():
        with pytest.raises(ConfigError, match=words):
            evaluate.expert_overrides((bad,), policy)


def test_eval_set_changes_the_env_and_is_recorded(checkpoint, tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate, "env_config", lambda robot, *_: short_config(30))
    out = tmp_path / "eval.json"
    args = ("--checkpoint", str(checkpoint), "--episodes", "2", "--envs", "2", "--device", "cpu", "--json", str(out))
    result = invoke("eval", *args, "--set", "env.termination.time_out_steps=20")
    assert result.exit_code == 0, result.output
    r = json.loads(out.read_text())
    assert r["overrides"] == ["env.termination.time_out_steps=20"]
    assert r["episode_length_s"]["mean"] == pytest.approx(20 * 0.004)  # not the config's 30
    assert_one_line_error(invoke("eval", *args, "--set", "env.task.nope=1"), "env.task.nope")


def test_start_stage_config_and_bad_stages():
    trained = training_config("iiwa7", mid_task_share=0.3)
    cfg = evaluate.env_config(trained, evaluate.parse_stage("ht"))
    assert cfg.mid_task_share == 1.0 and cfg.mid_task_stages == (int(Stage.HOVER_AT_TARGET),)
    assert evaluate.env_config(trained, evaluate.parse_stage("C")).mid_task_share == 0.0
    for bad in ("X", "H", "h"):
        with pytest.raises(evaluate.EvalError, match="C, S, MT, HT, TB") as e:
            evaluate.parse_stage(bad)
        assert "H," not in str(e.value)  # H is not offered as a start (it cannot be one)


def test_eval_refuses_an_unknown_start_stage(checkpoint):
    result = invoke("eval", "--checkpoint", str(checkpoint), "--device", "cpu", "--start-stage", "Q")
    assert_one_line_error(result, "--start-stage", "TB")


def test_run_episodes_shows_progress_on_a_terminal():
    import io

    from rich.console import Console

    env = make_env(2, "cpu", 3, short_config(40))
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=100)
    records, _ = evaluate.run_episodes(env, lambda obs: torch.zeros(obs.shape[0], 7), 4, progress=console)
    assert records.length.shape == (4,)
    assert "episodes" in buf.getvalue() and "/4" in buf.getvalue()
    quiet = io.StringIO()  # not a terminal (a log file): no bar
    evaluate.run_episodes(make_env(2, "cpu", 3, short_config(40)), lambda obs: torch.zeros(obs.shape[0], 7), 2,
                          progress=Console(file=quiet))  # fmt: skip
    assert quiet.getvalue() == ""


def test_the_committed_old_checkpoint_still_evaluates(tmp_path):
    """docs/checkpoints/cpu9_share70_model_004761.pt predates the env_config record: it loads and runs as before."""
    path = Path(__file__).resolve().parents[1] / "docs" / "checkpoints" / "cpu9_share70_model_004761.pt"
    out = tmp_path / "old.json"
    result = invoke("eval", "--checkpoint", str(path), "--episodes", "2", "--envs", "2", "--device", "cpu",
                    "--set", "env.termination.time_out_steps=30", "--json", str(out))  # fmt: skip
    assert result.exit_code == 0, result.output
    r = json.loads(out.read_text())
    assert r["robot"] == "iiwa7" and r["episodes"] == 2 and sum(e["count"] for e in r["ends"].values()) == 2


def _no_env(*args, **kwargs):
    raise AssertionError("an env was built before the bad input was found")


@pytest.mark.skipif(sys.platform != "linux", reason="/proc is Linux's")
def test_eval_refuses_unwritable_outputs_and_absurd_sizes_before_any_work(checkpoint, monkeypatch):
    import nonprehensile.task.env

    monkeypatch.setattr(nonprehensile.task.env, "make_env", _no_env)
    ck = ("eval", "--checkpoint", str(checkpoint), "--device", "cpu")
    assert_one_line_error(invoke(*ck, "--json", "/proc/x.json"), "--json /proc/x.json", "cannot write there")
    assert_one_line_error(invoke(*ck, "--episodes", "999999999999"), "--episodes 999,999,999,999", "memory")
    assert_one_line_error(invoke(*ck, "--deploy-sim", "--json", "/proc/x.json"), "--json /proc/x.json")


def test_eval_results_are_never_lost(checkpoint, tmp_path, monkeypatch):
    """The --json folder goes away during the run: the results land in a temporary file, and the one line says
    where."""
    import shutil

    import nonprehensile.task.env

    real = nonprehensile.task.env.make_env
    folder = tmp_path / "gone"
    folder.mkdir()

    def make_env_then_lose_the_folder(*args, **kwargs):
        shutil.rmtree(folder)
        return real(*args, **kwargs)

    monkeypatch.setattr(nonprehensile.task.env, "make_env", make_env_then_lose_the_folder)
    monkeypatch.setattr(evaluate, "env_config", lambda trained, *_: short_config(30))
    result = invoke("eval", "--checkpoint", str(checkpoint), "--episodes", "2", "--envs", "2", "--device", "cpu",
                    "--json", str(folder / "e.json"))  # fmt: skip
    assert_one_line_error(result, "--json", "could not be written", "the results are in")
    spare = result.stderr.strip().rsplit("the results are in ", 1)[1]
    r = json.loads(Path(spare).read_text())
    assert r["episodes"] == 2 and r["checkpoint"] == str(checkpoint)
    Path(spare).unlink()


def test_several_checkpoints_are_evaluated_as_the_mean_of_their_actors(checkpoint, tmp_path, monkeypatch):
    monkeypatch.setattr(evaluate, "env_config", lambda robot, *_: short_config(30))
    other = make_checkpoint(tmp_path / "other" / "model_000000.pt")
    ckpt = torch.load(other, map_location="cpu", weights_only=True)
    ckpt["model"] = {k: v + 0.1 * torch.randn_like(v) for k, v in ckpt["model"].items()}  # another student
    torch.save(ckpt, other)
    acted = []
    run = evaluate.run_episodes
    monkeypatch.setattr(
        evaluate, "run_episodes", lambda env, actor, *a, **kw: acted.append(actor) or run(env, actor, *a, **kw)
    )
    out = tmp_path / "eval.json"
    args = ("--episodes", "2", "--envs", "2", "--device", "cpu", "--json", str(out))
    result = invoke("eval", "--checkpoint", f"{checkpoint},{other}", *args)
    assert result.exit_code == 0, result.output
    assert "the mean of 2 checkpoints'" in result.output
    assert json.loads(out.read_text())["checkpoint"] == f"{checkpoint},{other}"
    obs = torch.randn(8, 52)
    one, two = (evaluate.load_policy(p) for p in (checkpoint, other))
    torch.testing.assert_close(acted[0](obs), (one(obs) + two(obs)) / 2)
    assert not torch.allclose(one(obs), two(obs))
    assert_one_line_error(invoke("eval", "--checkpoint", f"{checkpoint},{other}", "--deploy-sim"), "one checkpoint")
