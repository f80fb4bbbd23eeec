"""`nonprehensile play --video` and `--policy scripted`: the files hold the expected frames (count, size, timing), the
frames show something and change, the tray is drawn where the env's state puts it, the markers are drawn where they
are, and a missing extra or OpenGL, or bad input, is one line and a non-zero exit.

Skipped, with the reason, where no offscreen OpenGL context can be made (no EGL here and MUJOCO_GL unset)."""

from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from rich.console import Console
from test_export import assert_one_line_error, invoke
from test_viz import short_config

from nonprehensile.layout import Stage
from nonprehensile.policies.scripted import ScriptedCatcher
from nonprehensile.sim.robots import get_robot
from nonprehensile.task.env import make_env
from nonprehensile.tools import evaluate, video, viz
from nonprehensile.tools import play as play_mod

W, H = 160, 120
STEPS = 40
FPS = 50.0  # a frame every 5 control steps (250 Hz)


@pytest.fixture(scope="module")
def renderer():
    try:
        r = video.WorldRenderer(get_robot("iiwa7").mjcf_path, W, H)
    except video.VideoError as e:
        pytest.skip(str(e))
    yield r
    r.close()


@pytest.fixture(scope="module")
def mp4(renderer, tmp_path_factory) -> tuple[play_mod.PlayResult, list[np.ndarray]]:
    """Worlds 0 and 2 of 3 under the scripted catcher for STEPS control steps, as an MP4, and its frames read back."""
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="the extra video writes MP4")

    path = tmp_path_factory.mktemp("video") / "play.mp4"
    result = play_mod.play(policy="scripted", envs=3, worlds=[0, 2], video=path, fps=FPS, video_size=(W, H),
                      device="cpu", max_steps=STEPS, config=short_config(1000))  # fmt: skip
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    assert meta["size"] == (2 * W, H) and meta["fps"] == pytest.approx(FPS)
    frames = [np.frombuffer(b, dtype=np.uint8).reshape(H, 2 * W, 3) for b in reader]
    return result, frames


def changed(a: np.ndarray, b: np.ndarray) -> int:
    """Pixels whose colour differs by more than 48 (summed over R, G, B) between two images."""
    return int((np.abs(a.astype(int) - b.astype(int)).sum(axis=-1) > 48).sum())


def test_mp4_has_a_frame_every_1_over_fps_seconds(mp4):
    result, frames = mp4
    # steps 0, 5, ..., 40: the reset state and a frame whenever 1/50 s has passed
    expected = STEPS // 5 + 1
    assert result.frames == expected and len(frames) == expected and result.steps == STEPS
    assert result.video is not None and result.video.suffix == ".mp4"


def test_frames_show_something_and_change(mp4):
    _, frames = mp4
    for f in frames:
        assert f.std() > 10.0  # not one flat colour
        assert len(np.unique(f.reshape(-1, 3) // 32, axis=0)) >= 8  # floor, sky, robot, markers, caption...
    # between any two frames 0.02 s apart the ball flies on, its trail grows and the clock in the caption turns
    # (about 20-60 pixels change by more than H.264's noise)
    assert min(changed(a, b) for a, b in zip(frames[:-1], frames[1:], strict=True)) >= 8
    first, last = frames[0], frames[-1]
    assert changed(first, last) >= 100  # the arm has moved too (about 400 pixels)
    assert changed(last[:, :W], last[:, W:]) >= 100  # the two tiles are two different throws


def test_gif_from_the_command_line(renderer, tmp_path):
    from PIL import Image

    path = tmp_path / "play.gif"
    result = invoke("play", "--policy", "scripted", "--video", str(path), "--video-size", f"{W}x{H}", "--fps", "25",
                    "--max-steps", "30", "--device", "cpu")  # fmt: skip
    assert result.exit_code == 0, result.output
    assert f"video: {path} (4 frames at 25 fps)" in result.output  # steps 0, 10, 20, 30
    with Image.open(path) as gif:
        assert gif.n_frames == 4 and gif.size == (W, H)
        assert gif.info["duration"] == 40 and gif.info.get("loop") == 0
        rgb = []
        for i in range(gif.n_frames):
            gif.seek(i)
            rgb.append(np.asarray(gif.convert("RGB"), dtype=int))
    assert all(f.std() > 10.0 for f in rgb)
    assert min(changed(a, b) for a, b in zip(rgb[:-1], rgb[1:], strict=True)) >= 8


def test_gif_frames_decode_to_what_was_written(tmp_path):
    """The GIF stores only the changed pixels of each frame (the rest transparent over the frame before); decoded,
    every frame is the one written, a moving square where it was drawn and what it left behind restored."""
    pytest.importorskip("PIL", reason="Pillow writes the GIF")
    from PIL import Image

    h, w = 48, 64
    background = np.zeros((h, w, 3), dtype=np.uint8)
    background[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    background[..., 2] = 90
    frames = []
    for k in range(6):
        f = background.copy()
        f[10:20, 5 + 8 * k : 15 + 8 * k] = (250, 250, 40)
        frames.append(f)
    writer = video.VideoWriter(tmp_path / "s.gif", 10.0, (w, h))
    for f in frames:
        writer.write(f)
    writer.close()
    with Image.open(tmp_path / "s.gif") as gif:
        assert gif.n_frames == len(frames) and gif.info["duration"] == 100
        for k, f in enumerate(frames):
            gif.seek(k)
            decoded = np.asarray(gif.convert("RGB"), dtype=int)
            assert np.abs(decoded - f.astype(int)).mean() < 3.0, k
            assert (decoded[15, 10 + 8 * k] > 200).sum() == 2  # the square (yellow: red and green high) is here
            if k:
                assert decoded[15, 5 + 8 * (k - 1), 1] < 100  # and gone from where it began the frame before


def test_tray_and_ball_are_drawn_where_the_env_says(renderer):
    """The env's tray and ball positions (read out of Newton's bodies by the state kernel), put through the camera,
    land on pixels that the renderer, posing its MuJoCo model from the joint coordinates alone, gives to the tray and
    to the ball geom."""
    env = make_env(1, "cpu", evaluate.EVAL_SEED_OFFSET, short_config(1000))
    policy = ScriptedCatcher(env)
    grab = viz.FrameGrabber(env, [0])
    tray, ball = renderer.model.geom("tray").id, renderer.model.geom("ball").id
    obs = env.reset()
    shown = []
    with torch.inference_mode():
        for step in range(61):
            if step in (0, 60):  # at home, and on the way to the intercept with the ball in the air
                shown.append(grab.grab(step, None))
            obs, *_ = env.step(policy(obs))
    for f in shown:
        seg = renderer.render(f.joint_q[0], segmentation=True)
        (tu, tv), (bu, bv) = renderer.project(np.stack([f.tray_pos[0], f.ball_pos[0]]))
        assert seg[int(tv), int(tu)] == tray, (f.step, tu, tv)
        assert seg[int(bv), int(bu)] == ball, (f.step, bu, bv)
        # and not just anywhere: with the shoulder (joint 2) turned by 0.5 rad the tray is elsewhere in the picture
        q = f.joint_q[0].copy()
        q[1] += 0.5
        assert renderer.render(q, segmentation=True)[int(tv), int(tu)] != tray
    assert np.linalg.norm(shown[1].tray_pos[0] - shown[0].tray_pos[0]) > 0.02  # the arm really moved the tray


def test_projection_is_the_renderers_camera(renderer):
    """A ball put at three places is drawn centred where ``project`` says, to a fraction of a pixel."""
    ball = renderer.model.geom("ball").id
    for p in ((2.0, 0.0, 1.8), (2.7, 0.2, 1.2), (0.3, -0.2, 1.5)):
        q = np.zeros(14)
        q[:7], q[7:10], q[13] = get_robot("iiwa7").home, p, 1.0
        rows, cols = np.nonzero(renderer.render(q, segmentation=True) == ball)
        assert len(rows) >= 5
        centroid = np.array([cols.mean() + 0.5, rows.mean() + 0.5])  # pixel centres
        assert np.abs(renderer.project(np.array([p]))[0] - centroid).max() < 0.5, (p, centroid)


def test_markers_are_drawn_at_their_points(renderer):
    q = np.zeros(14)
    q[:7], q[7:10], q[13] = get_robot("iiwa7").home, (1.5, 0.0, 2.0), 1.0
    launch, target = np.array([2.7, 0.0, 1.2]), np.array([1.2, 0.3, 0.4])
    markers = video.Markers(launch_point=launch, target=target, trail=np.array([[2.7, 0, 1.2], [2.0, 0, 1.8]]))
    with_markers, without = renderer.render(q, markers).astype(int), renderer.render(q).astype(int)
    (lu, lv), (gu, gv) = renderer.project(np.stack([launch, target])).astype(int)

    def redness(image, u, v):
        return image[v, u, 0] - image[v, u, 1]

    assert redness(with_markers, lu, lv) - redness(without, lu, lv) > 30  # the launch point is red
    assert redness(with_markers, gu, gv) - redness(without, gu, gv) < -30  # the target green
    assert renderer.render(q, markers, segmentation=True)[lv, lu] == -1  # a marker is no model geom


def test_scripted_policy_catches_and_replans_each_throw():
    """The scripted catcher, called like the trained actor, gets the ball onto the tray (stage S) in both worlds; a
    world whose episode starts (episode step 0) is planned anew from its draws, the others keep their plans."""
    env = make_env(2, "cpu", evaluate.EVAL_SEED_OFFSET, short_config(1000))
    policy = ScriptedCatcher(env)
    obs = env.reset()
    reached = np.zeros(2, dtype=bool)
    with torch.inference_mode():
        for _ in range(300):
            obs, *_ = env.step(policy(obs))
            reached |= env.views.stage.cpu().numpy() >= Stage.STABILIZE
            if reached.all():
                break
    assert reached.all()
    first_goal = policy.q_goal.copy()
    # what a reset inside the step leaves in world 1: episode step 0 and a new throw (here: a steeper one)
    env.views.episode_step[1] = 0
    launch_velocity = env.data.draws.ball_vel
    launch_velocity.assign(launch_velocity.numpy() * np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.15]], np.float32))
    policy(obs)
    assert np.allclose(policy.q_goal[0], first_goal[0])  # world 0 is mid-episode: its plan stays
    assert not np.allclose(policy.q_goal[1], first_goal[1], atol=1e-3)  # world 1 has a new flight: a new plan


def test_play_shows_progress_on_a_terminal(renderer, tmp_path):
    buf = io.StringIO()
    console = Console(file=buf, force_terminal=True, width=120)
    result = play_mod.play(policy="scripted", video=tmp_path / "p.gif", fps=50, video_size=(W, H), device="cpu",
                      max_steps=10, config=short_config(1000), console=console)  # fmt: skip
    assert result.frames == 3
    out = buf.getvalue()
    assert "control steps" in out and "frames" in out


def test_missing_extra_is_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)  # import fails as if not installed
    result = invoke("play", "--policy", "scripted", "--video", str(tmp_path / "a.mp4"))
    assert_one_line_error(result, "--video", "imageio-ffmpeg", "nonprehensile[video]")
    assert not (tmp_path / "a.mp4").exists()
    monkeypatch.setitem(sys.modules, "PIL", None)
    assert_one_line_error(invoke("play", "--policy", "scripted", "--video", str(tmp_path / "a.gif")), "Pillow",
                          "nonprehensile[video]")  # fmt: skip


def test_no_opengl_is_one_line(tmp_path, monkeypatch):
    try:
        import mujoco.egl as egl
    except ImportError as e:  # another OpenGL platform was chosen first (PYOPENGL_PLATFORM), or no PyOpenGL
        pytest.skip(f"no EGL bindings to stand in for: {e}")

    class NoDisplay:
        def __init__(self, *args):
            raise ImportError("Cannot initialize a EGL device display. This likely means that your EGL driver ...")

    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(egl, "GLContext", NoDisplay)
    result = invoke("play", "--policy", "scripted", "--video", str(tmp_path / "a.mp4"))
    assert_one_line_error(result, "offscreen rendering needs EGL or OSMesa", "MUJOCO_GL=egl", "EGL device display")


def test_video_bad_input_is_one_line(tmp_path):
    def play(*args):
        return invoke("play", "--policy", "scripted", *args)

    assert_one_line_error(play("--video", str(tmp_path / "a.avi")), "--video", ".mp4 or .gif")
    assert_one_line_error(play("--video", str(tmp_path / "no" / "a.mp4")), "--video", "does not exist")
    assert_one_line_error(play("--video", str(tmp_path / "a.mp4"), "--fps", "300"), "--fps 300", "250")
    assert_one_line_error(play("--video", str(tmp_path / "a.mp4"), "--video-size", "161x120"), "even")
    assert_one_line_error(play("--video", str(tmp_path / "a.mp4"), "--video-size", "big"), "WIDTHxHEIGHT")
    assert_one_line_error(invoke("play", "--policy", "random"), "--policy 'random'", "scripted")
    assert_one_line_error(play("--checkpoint", str(tmp_path / "m.pt")), "--policy scripted takes no --checkpoint")
    assert not any(Path(tmp_path).glob("a.*"))
