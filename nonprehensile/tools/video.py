"""``play --video``: the selected worlds rendered offscreen by MuJoCo's OpenGL renderer, one tile per world side by
side, written as MP4 (H.264 through the ffmpeg binary that the ``imageio-ffmpeg`` wheel carries) or as GIF
(Pillow). Both are in the extra ``video``.

Each world is drawn from its joint coordinates (arm angles and the ball's free joint) in a MuJoCo model of one
world: the robot's MJCF with a floor, a light and a sky added. Markers as in Rerun: the ball's trail in this
episode, the launch point (red), the target (green), the release point (yellow) with the throw-back velocity it asks
for (an arrow, 0.2 s of flight); the caption gives the world, the episode, its time and the stage, and for a moment
how the last episode ended. A frame is taken at the first control step at or after each multiple of 1/fps, so the
file plays in real time.

No display is needed: where ``MUJOCO_GL`` is unset, the context is EGL (Mesa's software rasterizer on a machine
without a GPU, the GPU's driver where there is one); ``MUJOCO_GL=osmesa`` or ``glfw`` pick another. This is host
work per frame (about 0.07 s for a 480 × 360 tile with Mesa's software rasterizer, measured on a busy 2-core CPU), for
play only, never for training.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from nonprehensile.config import NonprehensileError
from nonprehensile.inputs import check_writable
from nonprehensile.layout import STAGE_LABELS

VIDEO_SUFFIXES = (".mp4", ".gif")
DEFAULT_FPS = 50.0
"""Frames per second of the file (real time); at most the control rate (250 Hz). GIF players round delays to 10 ms
and slow down anything faster than 50."""
DEFAULT_SIZE = (480, 360)
"""Width × height of one world's tile, pixels."""
TRAIL_EVERY = 4
"""Control steps between ball trail points (in the video and in Rerun, which re-logs the whole trail with each)."""
TRAIL_LENGTH = 125
"""Ball trail points kept (2 s)."""
END_CAPTION_S = 1.0
"""How long the caption says how the last episode ended, s."""
GIF_COLORS = 255
"""Colours of a GIF's palette; the 256th index is transparent (a pixel unchanged since the frame before)."""
GIF_TRANSPARENT = 255
STAGE_NAMES = ("catch", "stabilize", "hover", "move to target", "hover at target", "throw back")


@dataclass(frozen=True)
class CameraView:
    """A fixed free camera (MuJoCo's ``mjvCamera``): looks at ``lookat`` from ``distance`` m, ``azimuth`` degrees
    about +z from +x, ``elevation`` degrees above the horizontal (negative: from above). The default sees the
    robot from its side, the thrower's launch box (2.5–3 m out along +x) near the right edge."""

    lookat: tuple[float, float, float] = (1.5, 0.0, 1.05)
    distance: float = 3.6
    azimuth: float = 100.0
    elevation: float = -12.0


_RGBA = {
    "launch_point": (0.94, 0.24, 0.24, 0.8),
    "target": (0.24, 0.78, 0.31, 0.8),
    "release_point": (0.94, 0.78, 0.16, 0.8),
    "v_req": (0.94, 0.78, 0.16, 0.9),
    "trail": (0.47, 0.75, 1.0, 0.9),
}
_MARKER_RADIUS = {"launch_point": 0.05, "target": 0.05, "release_point": 0.04}
_TRAIL_RADIUS = 0.006
V_REQ_SECONDS = 0.2
"""The throw-back arrow is the flight of this long at v_req (as in Rerun)."""


class VideoError(NonprehensileError):
    """``--video`` cannot be written here (a path, a missing extra, no offscreen OpenGL); the CLI prints one line."""


# --- inputs --------------------------------------------------------------------------------------------------------


def parse_size(text: str) -> tuple[int, int]:
    """``--video-size WxH`` (even numbers: H.264's 4:2:0 colour needs them) as (width, height)."""
    try:
        w, h = (int(s) for s in text.lower().split("x"))
    except ValueError:
        raise VideoError(f"--video-size {text!r}: use WIDTHxHEIGHT, e.g. 480x360") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096) or w % 2 or h % 2:
        raise VideoError(f"--video-size {text!r}: width and height must be even numbers from 16 to 4096")
    return w, h


def check_video(path: str | Path, fps: float, control_dt: float) -> Path:
    """``--video``'s file and ``--fps``, checked before anything runs: the suffix, a writable place, the writer's
    package (the extra ``video``) and an offscreen OpenGL backend (``gl_backend``)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise VideoError(f"--video {path}: the file name must end in {' or '.join(VIDEO_SUFFIXES)}")
    rate = 1.0 / control_dt
    if not (np.isfinite(fps) and 0.0 < fps <= rate + 1e-9):
        raise VideoError(f"--fps {fps:g}: must lie in (0, {rate:g}] (the control rate)")
    check_writable(path, "--video")
    module, package = ("imageio_ffmpeg", "imageio-ffmpeg") if suffix == ".mp4" else ("PIL", "Pillow")
    try:
        __import__(module)
    except ImportError:
        raise VideoError(
            f"--video {path}: writing {suffix} needs {package}, which is not installed: "
            "pip install 'nonprehensile[video]'"
        ) from None
    gl_backend()
    return path


# --- offscreen rendering of one world -----------------------------------------------------------------------------


GL_BACKENDS = ("egl", "osmesa", "glfw")
"""The ``MUJOCO_GL`` values MuJoCo can render offscreen with."""


def gl_backend() -> str:
    """The offscreen backend ``MUJOCO_GL`` names (EGL where it is unset on Linux), VideoError in one line where it
    cannot work here: an unknown name, glfw without a display, OSMesa without its library."""
    backend = os.environ.get("MUJOCO_GL", "").strip().lower()
    if not backend and sys.platform.startswith("linux"):
        backend = "egl"
        os.environ["MUJOCO_GL"] = backend  # what MuJoCo itself would use from now on, e.g. in a child process
    if backend not in GL_BACKENDS:
        raise VideoError(f"MUJOCO_GL={backend}: MuJoCo renders offscreen with {', '.join(GL_BACKENDS)}")
    if backend == "glfw" and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise VideoError("MUJOCO_GL=glfw needs a display (DISPLAY is unset); MUJOCO_GL=egl renders without one")
    if backend == "osmesa":
        try:
            import mujoco.osmesa  # first: it points PyOpenGL at OSMesa before PyOpenGL loads

            # else mujoco's GLContext fails half made, and its __del__ again
            found = bool(mujoco.osmesa.osmesa.OSMesaCreateContextExt)
        except Exception:  # PyOpenGL raises several kinds where the platform library is missing
            found = False
        if not found:
            raise VideoError("MUJOCO_GL=osmesa: OSMesa's library (libOSMesa) was not found on this machine")
    return backend


def _gl_context(width: int, height: int):
    """An OpenGL context made current, of ``gl_backend``. MuJoCo reads ``MUJOCO_GL`` when it is first imported (long
    before ``play`` knows it will render), so the context is made here rather than through ``mujoco.Renderer``."""
    backend = gl_backend()
    try:
        if backend == "egl":
            from mujoco.egl import GLContext
        elif backend == "osmesa":
            from mujoco.osmesa import GLContext
        else:
            GLContext = getattr(mujoco, "GLContext", None)
            if GLContext is None:
                raise RuntimeError(f"MuJoCo has no OpenGL context for MUJOCO_GL={backend or '(unset)'}")
        ctx = GLContext(width, height)
        ctx.make_current()
    except Exception as e:  # EGL, OSMesa and PyOpenGL raise several kinds
        first = (str(e).strip().splitlines() or [type(e).__name__])[0][:200]
        raise VideoError(
            f"offscreen rendering needs EGL or OSMesa (MUJOCO_GL={backend or '(unset)'}): {first}"
        ) from None
    return ctx


def video_model(mjcf_path: str, width: int, height: int) -> mujoco.MjModel:
    """One world's MuJoCo model for the camera: the robot's MJCF (arm, tray, ball: the Newton model's own source,
    so its 14 joint coordinates are the env's) with a floor, a light, a sky and an offscreen buffer of the tile's
    size. The model is only posed (kinematics), never stepped."""
    spec = mujoco.MjSpec.from_file(mjcf_path)
    spec.visual.global_.offwidth, spec.visual.global_.offheight = width, height
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.5, 0.5, 0.5]
    spec.add_texture(name="sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
                     rgb1=[0.55, 0.68, 0.82], rgb2=[0.1, 0.12, 0.16], width=256, height=1536)  # fmt: skip
    spec.add_texture(name="floor", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.55, 0.57, 0.6], rgb2=[0.46, 0.48, 0.51], width=256, height=256)  # fmt: skip
    floor_mat = spec.add_material(name="floor", texrepeat=[2.0, 2.0], texuniform=True)
    floor_mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "floor"
    # white: the MJCF's default class paints geoms orange, and a geom's own colour tints its material's texture
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[20.0, 20.0, 0.05],
                            material="floor", rgba=[1.0, 1.0, 1.0, 1.0], contype=0, conaffinity=0)  # fmt: skip
    spec.worldbody.add_light(name="sun", type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, pos=[1.0, -1.0, 4.0],
                             dir=[-0.2, 0.3, -1.0], diffuse=[0.6, 0.6, 0.6], castshadow=False)  # fmt: skip
    model = spec.compile()
    if model.nq != 14:
        raise VideoError(
            f"{mjcf_path}: expected 7 arm joints and the ball's free joint (14 coordinates), got {model.nq}"
        )
    return model


@dataclass
class Markers:
    """What is drawn over one world besides the model, world frame, m."""

    trail: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    launch_point: np.ndarray | None = None
    target: np.ndarray | None = None
    release_point: np.ndarray | None = None
    v_req: np.ndarray | None = None
    """m/s at the release point."""


class WorldRenderer:
    """MuJoCo's renderer on an offscreen buffer of one tile: ``render(joint_q, markers, caption)`` poses the model
    and returns an (H, W, 3) uint8 image; ``project`` maps world points to its pixels."""

    def __init__(self, mjcf_path: str, width: int, height: int, camera: CameraView | None = None):
        self.width, self.height = width, height
        self.model = video_model(mjcf_path, width, height)
        self.data = mujoco.MjData(self.model)
        self._gl = _gl_context(width, height)
        # the caption's font for the tile: readable at 320 px and up, a corner of the picture below
        scale = 150 if width >= 640 else 100 if width >= 320 else 50
        self._con = mujoco.MjrContext(self.model, mujoco.mjtFontScale(scale))
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self.scene = mujoco.MjvScene(self.model, maxgeom=self.model.ngeom + TRAIL_LENGTH + 16)
        self.option = mujoco.MjvOption()
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        view = camera or CameraView()
        self.camera.lookat[:] = view.lookat
        self.camera.distance, self.camera.azimuth, self.camera.elevation = view.distance, view.azimuth, view.elevation
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self._rgb = np.zeros((height, width, 3), dtype=np.uint8)

    def pose(self, joint_q: np.ndarray) -> None:
        """Set the model to one world's joint coordinates (Newton's order: 7 arm angles, ball position, ball
        quaternion x, y, z, w) and compute where every geom is."""
        q = np.asarray(joint_q, dtype=np.float64)
        self.data.qpos[:10] = q[:10]
        self.data.qpos[10:14] = (q[13], q[10], q[11], q[12])  # MuJoCo's quaternions are w, x, y, z
        mujoco.mj_kinematics(self.model, self.data)

    def render(self, joint_q: np.ndarray, markers: Markers | None = None, caption: tuple[str, str] = ("", ""),
               *, segmentation: bool = False) -> np.ndarray:  # fmt: skip
        """The world at ``joint_q`` with ``markers`` and a two-column ``caption`` (top left) as (H, W, 3) uint8; with
        ``segmentation``, (H, W) int: the model's geom id per pixel, -1 for the sky and the markers."""
        self.pose(joint_q)
        self._gl.make_current()
        mujoco.mjv_updateScene(self.model, self.data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self.scene)  # fmt: skip
        if markers is not None:
            self._add_markers(markers)
        flags = self.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = segmentation
        mujoco.mjr_render(self._rect, self.scene, self._con)
        if not segmentation and any(caption):
            mujoco.mjr_overlay(mujoco.mjtFont.mjFONT_NORMAL, mujoco.mjtGridPos.mjGRID_TOPLEFT, self._rect, caption[0],
                               caption[1], self._con)  # fmt: skip
        mujoco.mjr_readPixels(self._rgb, None, self._rect, self._con)
        image = np.flipud(self._rgb)  # OpenGL's rows start at the bottom
        if not segmentation:
            return image.copy()
        seg = image.astype(np.int64)
        segid = seg[..., 0] + (seg[..., 1] << 8) + (seg[..., 2] << 16) - 1  # 0 is the background
        lut = np.full(self.scene.ngeom + 1, -1, dtype=np.int64)
        for g in self.scene.geoms[: self.scene.ngeom]:
            if g.segid >= 0 and g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                lut[g.segid] = g.objid
        return np.where((segid >= 0) & (segid < self.scene.ngeom), lut[np.clip(segid, 0, self.scene.ngeom)], -1)

    def _add_markers(self, m: Markers) -> None:
        eye = np.eye(3).reshape(-1)

        def add(kind: str):
            scn = self.scene
            if scn.ngeom >= scn.maxgeom:
                return None
            g = scn.geoms[scn.ngeom]
            mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_SPHERE, np.zeros(3), np.zeros(3), eye,
                                np.asarray(_RGBA[kind], np.float32))  # fmt: skip
            g.segid = scn.ngeom
            scn.ngeom += 1
            return g

        trail = np.asarray(m.trail, dtype=np.float64).reshape(-1, 3)
        for a, b in zip(trail[:-1], trail[1:], strict=True):
            if np.linalg.norm(b - a) < 1e-6:  # a connector has no direction then
                continue
            g = add("trail")
            if g is not None:
                mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, _TRAIL_RADIUS, a, b)
        for kind in ("launch_point", "target", "release_point"):
            point = getattr(m, kind)
            if point is not None and (g := add(kind)) is not None:
                g.size[:] = _MARKER_RADIUS[kind]
                g.pos[:] = point
        if m.release_point is not None and m.v_req is not None and np.linalg.norm(m.v_req) > 1e-6:
            g = add("v_req")
            if g is not None:
                tip = np.asarray(m.release_point, np.float64) + V_REQ_SECONDS * np.asarray(m.v_req, np.float64)
                mujoco.mjv_connector(
                    g, mujoco.mjtGeom.mjGEOM_ARROW, 0.012, np.asarray(m.release_point, np.float64), tip
                )

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) pixel coordinates (column, row; row 0 at the top) of world points (N, 3) in the last render's
        camera; NaN for points behind it."""
        cam = mujoco.mjv_averageCamera(self.scene.camera[0], self.scene.camera[1])  # the eyes sit ±ipd/2 apart
        pos, forward, up = np.array(cam.pos), np.array(cam.forward), np.array(cam.up)
        right = np.cross(forward, up)
        d = np.asarray(points, dtype=np.float64).reshape(-1, 3) - pos
        z = d @ forward
        with np.errstate(divide="ignore", invalid="ignore"):
            x = np.where(z > 0, (d @ right) * cam.frustum_near / z, np.nan)
            y = np.where(z > 0, (d @ up) * cam.frustum_near / z, np.nan)
        half_h = 0.5 * (cam.frustum_top - cam.frustum_bottom)
        half_w = cam.frustum_width if cam.frustum_width > 0 else half_h * self.width / self.height
        u = (x - cam.frustum_center) / half_w
        v = (y - 0.5 * (cam.frustum_top + cam.frustum_bottom)) / half_h
        return np.stack([(u + 1.0) * 0.5 * self.width, (1.0 - v) * 0.5 * self.height], axis=1)

    def close(self) -> None:
        if self._con is not None:
            self._gl.make_current()  # the GL objects to free are this context's
            self._con.free()
            self._con = None
        if self._gl is not None:
            self._gl.free()  # now, not in __del__ at exit, when EGL's module is half torn down
            self._gl = None


# --- files ---------------------------------------------------------------------------------------------------------


class VideoWriter:
    """Frames (H, W, 3) uint8 of one size into an MP4 (H.264, yuv420p, streamed to ffmpeg) or a GIF (Pillow; the
    frames are held, as palette indices, until ``close``)."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int]):
        self.path, self.fps, self.size = Path(path), float(fps), size
        self.count = 0
        self._palette = None  # the GIF's: the first frame's colours
        self._gif: list[np.ndarray] = []
        self._mp4 = None
        if self.path.suffix.lower() == ".mp4":
            import imageio_ffmpeg

            self._mp4 = imageio_ffmpeg.write_frames(str(self.path), size, fps=self.fps, codec="libx264",
                                                    pix_fmt_in="rgb24", pix_fmt_out="yuv420p", quality=7,
                                                    macro_block_size=2, ffmpeg_log_level="error")  # fmt: skip
            self._mp4.send(None)

    def write(self, image: np.ndarray) -> None:
        if image.shape != (self.size[1], self.size[0], 3):
            raise ValueError(f"frame of shape {image.shape}, the video is {self.size[0]}x{self.size[1]}")
        if self._mp4 is not None:
            self._mp4.send(np.ascontiguousarray(image))
        else:
            from PIL import Image

            # one palette for all frames (the first frame already shows every marker colour), without dithering:
            # a pixel that does not change keeps its index, which close() turns into "transparent, keep the last"
            rgb = Image.fromarray(np.ascontiguousarray(image))
            if self._palette is None:
                self._palette = rgb.quantize(colors=GIF_COLORS, method=Image.Quantize.MEDIANCUT,
                                             dither=Image.Dither.NONE)  # fmt: skip
            self._gif.append(np.asarray(rgb.quantize(palette=self._palette, dither=Image.Dither.NONE)))
        self.count += 1

    def close(self) -> None:
        if self._mp4 is not None:
            self._mp4.close()
            self._mp4 = None
        elif self._gif:
            from PIL import Image

            # after the first frame, only the pixels that changed carry a colour; the rest are the transparent
            # index over the frame before (disposal 1), long runs that LZW packs to almost nothing: 3-4x smaller
            frames = []
            for k, idx in enumerate(self._gif):
                if k:
                    idx = np.where(idx == self._gif[k - 1], GIF_TRANSPARENT, idx).astype(np.uint8)
                im = Image.fromarray(idx)  # "L", made "P" by putpalette
                im.putpalette(self._palette.getpalette())
                frames.append(im)
            delay = int(round(1000.0 / self.fps))
            frames[0].save(self.path, save_all=True, append_images=frames[1:], duration=delay, loop=0,
                           optimize=False, disposal=1, transparency=GIF_TRANSPARENT)  # fmt: skip
            self._gif = []


# --- play's recorder -----------------------------------------------------------------------------------------------


def caption(world: int, episode: int, t: float, stage: int, end_text: str | None) -> tuple[str, str]:
    """The two caption columns of one tile: the stage (and "ended" for a moment), then the world, episode and
    time (and how the last episode ended)."""
    left, right = f"{STAGE_LABELS[stage]}  {STAGE_NAMES[stage]}", f"world {world}, episode {episode}, {t:.2f} s"
    if end_text:
        left, right = f"{left}\nended", f"{right}\n{end_text}"
    return left, right


class VideoRecorder:
    """``play``'s frames of the selected worlds into one video file, the worlds side by side (``add`` per control
    step, ``episode_end`` when a shown world's episode ends, ``close`` at the end)."""

    def __init__(self, path: Path, worlds: list[int], mjcf_path: str, control_dt: float, release_point, *,
                 fps: float = DEFAULT_FPS, size: tuple[int, int] = DEFAULT_SIZE):  # fmt: skip
        self.path, self.worlds, self.control_dt, self.fps = Path(path), list(worlds), control_dt, float(fps)
        self.release_point = np.asarray(release_point, dtype=np.float64)
        self.renderer = WorldRenderer(mjcf_path, *size)
        self.writer = VideoWriter(self.path, self.fps, (size[0] * len(self.worlds), size[1]))
        n = len(self.worlds)
        self.trails: list[list[np.ndarray]] = [[] for _ in range(n)]
        self.markers = [Markers() for _ in range(n)]
        self.episode = [0] * n
        self.episode_start = [0] * n
        self.ended: list[tuple[str, int] | None] = [None] * n  # (text, step it was said)

    @property
    def frames(self) -> int:
        return self.writer.count

    def episode_end(self, j: int, step: int, end) -> None:
        """A shown world's episode ended (a ``viz.EpisodeEnd``): its caption stays on the tile a while."""
        self.ended[j] = (end.caption, step)

    def add(self, f) -> None:
        """One control step of the selected worlds (a ``viz.Frame``); renders it when a frame is due."""
        for j in range(len(self.worlds)):
            if f.new_episode[j]:
                self.episode[j] += 1
                self.episode_start[j] = f.step
                self.trails[j] = []
                self.markers[j] = Markers(launch_point=f.launch_point[j].copy(), target=f.target[j].copy(),
                                          release_point=self.release_point, v_req=f.v_req[j].copy())  # fmt: skip
            if f.new_episode[j] or f.step % TRAIL_EVERY == 0:
                self.trails[j].append(f.ball_pos[j].copy())
                del self.trails[j][:-TRAIL_LENGTH]
        if f.step * self.control_dt + 1e-9 < self.frames / self.fps:
            return
        tiles = []
        for j, k in enumerate(self.worlds):
            m = self.markers[j]
            m.trail = np.asarray(self.trails[j] + [f.ball_pos[j]])
            said = self.ended[j]
            end_text = said[0] if said is not None and (f.step - said[1]) * self.control_dt < END_CAPTION_S else None
            t = (f.step - self.episode_start[j]) * self.control_dt
            text = caption(k, self.episode[j], t, int(f.stage[j]), end_text)
            tiles.append(self.renderer.render(f.joint_q[j], m, text))
        self.writer.write(np.concatenate(tiles, axis=1))

    def close(self) -> None:
        try:
            self.writer.close()
        finally:
            self.renderer.close()
