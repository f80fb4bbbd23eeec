"""`nonprehensile play`: the .rrd holds every step of each selected world (and nothing of the others), the USD stage
holds the expected prims with time samples, and bad input is one line and a non-zero exit."""

from __future__ import annotations

import dataclasses
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from test_export import assert_one_line_error, invoke, make_bad_layout_checkpoint, make_checkpoint

from nonprehensile import inputs
from nonprehensile.config import EnvConfig, TerminationConfig
from nonprehensile.tools import play as play_mod
from nonprehensile.tools import viz

TIME_OUT = 40


def short_config(steps: int = TIME_OUT) -> EnvConfig:
    return dataclasses.replace(EnvConfig(), termination=dataclasses.replace(TerminationConfig(), time_out_steps=steps))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("ckpt") / "model_000000.pt")


@pytest.fixture(scope="module")
def played(checkpoint, tmp_path_factory):
    """One episode (cut at TIME_OUT steps) of worlds 0 and 2 out of 3, to an .rrd and a USD stage."""
    out = tmp_path_factory.mktemp("play")
    result = play_mod.play(checkpoint=checkpoint, envs=3, worlds=[0, 2], rrd=out / "play.rrd", usd=out / "play.usda",
                      episodes=1, device="cpu", config=short_config())  # fmt: skip
    return result


def test_play_stops_after_the_episodes_of_the_selected_worlds(played):
    # a random policy does not end an episode within 40 steps: both worlds time out at TIME_OUT
    assert played.episodes == {0: 1, 2: 1}
    assert played.steps == TIME_OUT and not played.spawned


def test_rrd_has_every_frame_of_each_selected_world(played):
    from rerun.chunk import RrdReader

    rows: Counter[str] = Counter()
    for chunk in RrdReader(played.rrd).stream():
        if not chunk.is_static and "step" in chunk.timeline_names:
            rows[chunk.entity_path] += chunk.num_rows
    frames = TIME_OUT + 1  # the reset state and every step
    for k in (0, 2):
        base = f"/world_{k}"
        for body in [f"robot/link_{i}" for i in range(8)] + ["tray", "ball"]:
            assert rows[f"{base}/{body}"] == frames, (body, rows[f"{base}/{body}"])
        assert rows[f"{base}/plots/stage"] == frames
        assert rows[f"{base}/plots/ball_tray_distance"] == frames
        assert rows[f"{base}/plots/reward/reward_distance"] == frames
        assert rows[f"{base}/plots/reward/cost_joint_jerk"] == frames
        assert rows[f"{base}/events"] >= 2  # the first stage and the episode end
        assert rows[f"{base}/ball_trail"] >= frames // viz.TRAIL_EVERY
        assert rows[f"{base}/target"] >= 1 and rows[f"{base}/launch_point"] >= 1
    assert not any(path.startswith("/world_1") for path in rows)


def test_usd_has_time_sampled_prims_of_each_selected_world(played):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(played.usd))
    assert stage.GetEndTimeCode() == TIME_OUT and stage.GetTimeCodesPerSecond() == pytest.approx(250.0)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert not stage.GetPrimAtPath("/World/world_1").IsValid()
    for j, k in enumerate((0, 2)):
        base = f"/World/world_{k}"
        offset = UsdGeom.Xformable(stage.GetPrimAtPath(base)).ComputeLocalToWorldTransform(0).ExtractTranslation()
        assert tuple(offset) == pytest.approx((0.0, viz.WORLD_SPACING * j, 0.0))
        assert stage.GetPrimAtPath(f"{base}/ball/geom_0").GetTypeName() == "Sphere"
        assert stage.GetPrimAtPath(f"{base}/tray/geom_0").GetTypeName() == "Cylinder"
        assert stage.GetPrimAtPath(f"{base}/robot/link_1/geom_0").GetTypeName() == "Capsule"
        for body in [f"robot/link_{i}" for i in range(8)] + ["tray", "ball"]:
            ops = UsdGeom.Xformable(stage.GetPrimAtPath(f"{base}/{body}")).GetOrderedXformOps()
            assert [op.GetOpName() for op in ops] == ["xformOp:translate", "xformOp:orient"]
            assert len(ops[0].GetTimeSamples()) == TIME_OUT + 1 and len(ops[1].GetTimeSamples()) == TIME_OUT + 1
        ball = UsdGeom.Xformable(stage.GetPrimAtPath(f"{base}/ball")).GetOrderedXformOps()[0]
        start, last = np.array(ball.Get(0)), np.array(ball.Get(TIME_OUT - 1))
        assert 2.3 < start[0] < 3.2  # thrown from the launch region, 2.5–3 m in front of the robot
        assert last[0] < start[0] - 0.3  # and flying towards it
        # the step that ends the episode shows the next episode's first state (the env resets inside step)
        assert np.array(ball.Get(TIME_OUT))[0] > last[0] + 0.3
        target = UsdGeom.Xformable(stage.GetPrimAtPath(f"{base}/target")).GetOrderedXformOps()[0]
        samples = target.GetTimeSamples()
        assert samples[0] == 0 and samples[-2:] == [TIME_OUT - 1, TIME_OUT]  # held, then the next episode's
        assert target.Get(TIME_OUT - 1) == target.Get(0) and target.Get(TIME_OUT) != target.Get(0)
        link0 = UsdGeom.Xformable(stage.GetPrimAtPath(f"{base}/robot/link_0")).GetOrderedXformOps()[0]
        assert np.allclose(link0.Get(TIME_OUT), 0.0)  # the fixed base stays at the world origin


def test_log_rerun_without_a_display_writes_an_rrd(checkpoint, tmp_path, monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(viz.sys, "platform", "linux")
    assert not viz.viewer_available()
    monkeypatch.chdir(tmp_path)
    result = play_mod.play(checkpoint=checkpoint, log_rerun=True, device="cpu", max_steps=2, config=short_config())
    assert result.rrd == Path(play_mod.DEFAULT_RRD) and (tmp_path / play_mod.DEFAULT_RRD).stat().st_size > 0
    assert result.steps == 2 and result.episodes == {0: 0}


def test_play_bad_input_is_one_line(checkpoint, tmp_path, monkeypatch):
    ck = str(checkpoint)
    assert_one_line_error(invoke("play", "--checkpoint", ck, "--envs", "4", "--worlds", "1,5"), "--worlds 5", "4")
    assert_one_line_error(invoke("play", "--checkpoint", ck, "--worlds", "a,b"), "--worlds")
    assert_one_line_error(invoke("play", "--checkpoint", ck, "--set", "ppo.init_std=0.3"), "use env or expert")
    missing = tmp_path / "runs" / "x" / "model_000100.pt"
    assert_one_line_error(invoke("play", "--checkpoint", str(missing)), "no checkpoint", str(missing))
    bad = make_bad_layout_checkpoint(tmp_path / "bad" / "model_000001.pt")
    assert_one_line_error(invoke("play", "--checkpoint", str(bad)), "layout v0-48")
    rrd = tmp_path / "no_such_folder" / "p.rrd"
    assert_one_line_error(invoke("play", "--checkpoint", ck, "--rrd", str(rrd)), "--rrd", "does not exist")
    assert_one_line_error(invoke("play", "--checkpoint", ck, "--usd", str(tmp_path)), "--usd")
    assert_one_line_error(invoke("play", "--checkpoint", ck, "--usd", str(tmp_path / "a.obj")), ".usda")
    monkeypatch.setattr(inputs, "shipped_policy", lambda: None)
    assert_one_line_error(invoke("play"), "--checkpoint runs/<run>/checkpoints/model_XXXXXX.pt")


@pytest.mark.skipif(sys.platform != "linux", reason="/proc is Linux's")
def test_play_refuses_unwritable_outputs_and_absurd_sizes_before_any_work(checkpoint, monkeypatch):
    import nonprehensile.task.env

    def no_env(*args, **kwargs):
        raise AssertionError("an env was built before the bad input was found")

    monkeypatch.setattr(nonprehensile.task.env, "make_env", no_env)
    ck = ("play", "--checkpoint", str(checkpoint), "--device", "cpu")
    for flag, path in (("--video", "/proc/x.mp4"), ("--rrd", "/proc/x.rrd"), ("--usd", "/proc/x.usd")):
        assert_one_line_error(invoke(*ck, flag, path), f"{flag} {path}", "cannot write there")
    assert_one_line_error(invoke(*ck, "--max-steps", "0"), "--max-steps", "at least 1")
    assert_one_line_error(invoke(*ck, "--envs", "999999999999"), "--envs 999,999,999,999", "memory", "fit")
    monkeypatch.setattr(play_mod.importlib.util, "find_spec", lambda name: None)  # an install without the viewer extra
    for flag in (("--rrd", "a.rrd"), ("--log-rerun",)):
        assert_one_line_error(invoke(*ck, *flag), flag[0], "rerun-sdk", "nonprehensile[viewer]")
    assert_one_line_error(invoke(*ck, "--usd", "a.usda"), "--usd", "usd-core")
    assert_one_line_error(invoke(*ck, "--worlds", "-1"), "--worlds -1", "count from 0")


def test_play_video_without_an_offscreen_backend_is_one_line_before_any_work(checkpoint, tmp_path, monkeypatch):
    import nonprehensile.task.env

    def no_env(*args, **kwargs):
        raise AssertionError("an env was built before the bad input was found")

    monkeypatch.setattr(nonprehensile.task.env, "make_env", no_env)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    video = ("play", "--checkpoint", str(checkpoint), "--device", "cpu", "--video", str(tmp_path / "v.mp4"))
    for backend, words in (("glx", "egl, osmesa, glfw"), ("glfw", "needs a display")):
        monkeypatch.setenv("MUJOCO_GL", backend)
        assert_one_line_error(invoke(*video), f"MUJOCO_GL={backend}", words)
