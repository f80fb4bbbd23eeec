"""What ``nonprehensile play`` (``play.py``) shows the selected worlds with: their bodies and shapes read from the
Newton model, one ``Frame`` of them per control step, and two of its outputs, Rerun (a spawned viewer or an ``.rrd``
file) and a USD stage with time samples; the third, the video, is ``video.py``. Every output takes ``add(frame)``,
``episode_end(j, step, end)`` and ``close()``.

Only the selected worlds are copied to the host, once per control step (one gathered tensor): this is a viewer
path, not the training loop. Worlds share the origin in the simulation; here the j-th selected world is shifted
by j × ``WORLD_SPACING`` along y so they don't overlap.

Rerun entities (per selected world ``k``; logged with rerun-sdk directly: Newton's ViewerRerun writes an almost
empty file)::

    world_<k>                         static offset (Transform3D)
    world_<k>/robot/link_<i>          body frame of link i per step (Transform3D); geometry as static children
    world_<k>/tray, world_<k>/ball    the same for the tray (cylinder) and the ball (sphere)
    world_<k>/ball_trail              the ball's path in this episode (LineStrips3D)
    world_<k>/launch_point, target, release_point, v_req    markers (Points3D, Arrows3D), per episode
    world_<k>/events                  stage changes and episode ends (TextLog)
    world_<k>/plots/stage, plots/ball_tray_distance, plots/reward/<term>, plots/reward/total   (Scalars)

Timelines: ``step`` (control steps since the start) and ``sim_time``. The env resets finished worlds inside its
step, so the frame of the step that ends an episode already shows the next episode's first state.

USD (pxr): ``/World/world_<k>/robot/link_<i>``, ``.../tray``, ``.../ball``, ``.../target``, ``.../launch_point``,
``.../release_point``: Xforms with time-sampled ``xformOp:translate`` / ``xformOp:orient`` (time code = control
step, ``timeCodesPerSecond`` = the control rate); capsules, cylinders, cubes and spheres as children. Z up, metres.
"""

from __future__ import annotations

import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import warp as wp

from nonprehensile.kernels.terminations import Termination
from nonprehensile.layout import STAGE_LABELS
from nonprehensile.tools.video import TRAIL_EVERY, TRAIL_LENGTH

WORLD_SPACING = 2.0
"""Distance between shown worlds along y, m."""
USD_SUFFIXES = (".usd", ".usda", ".usdc")

_COLORS = {"link": (235, 120, 30), "tray": (190, 190, 205), "ball": (30, 150, 240)}
_MARKERS = {  # name: (radius m, colour)
    "launch_point": (0.05, (240, 60, 60)),
    "target": (0.05, (60, 200, 80)),
    "release_point": (0.04, (240, 200, 40)),
}


# --- geometry of one world, read from the Newton model -------------------------------------------------------------


@dataclass(frozen=True)
class Shape:
    """One collision shape in its body's frame."""

    kind: str
    """``capsule`` (radius, half height), ``cylinder`` (radius, half height), ``box`` (half extents), ``sphere``."""
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    """x, y, z, w."""


@dataclass(frozen=True)
class Body:
    name: str
    """``link0``…``link7``, ``tray`` or ``ball``."""
    path: str
    """Entity path below ``world_<k>``: ``robot/link_<i>``, ``tray`` or ``ball``."""
    color: tuple[int, int, int]
    shapes: tuple[Shape, ...] = field(default=())


def world_bodies(scene) -> list[Body]:
    """The bodies of one world (world 0's, the same in every world) with their shapes, in body order."""
    import newton

    m = scene.model
    nb = scene.bodies_per_world
    kinds = {
        int(newton.GeoType.CAPSULE): "capsule",
        int(newton.GeoType.CYLINDER): "cylinder",
        int(newton.GeoType.BOX): "box",
        int(newton.GeoType.SPHERE): "sphere",
    }
    shape_type = m.shape_type.numpy()
    shape_body = m.shape_body.numpy()
    shape_scale = m.shape_scale.numpy()
    shape_x = m.shape_transform.numpy()
    shapes: dict[int, list[Shape]] = {b: [] for b in range(nb)}
    for s in range(m.shape_count):
        b = int(shape_body[s])
        kind = kinds.get(int(shape_type[s]))
        if not 0 <= b < nb or kind is None:
            continue
        n_size = {"capsule": 2, "cylinder": 2, "box": 3, "sphere": 1}[kind]
        x = shape_x[s].astype(float)
        shapes[b].append(Shape(kind, tuple(float(v) for v in shape_scale[s][:n_size]), tuple(x[:3]), tuple(x[3:])))
    bodies = []
    for b in range(nb):
        name = str(m.body_label[b]).rsplit("/", 1)[-1]
        if name.startswith("link"):
            path, color = f"robot/link_{name[4:]}", _COLORS["link"]
        else:
            path, color = name, _COLORS.get(name, _COLORS["link"])
        bodies.append(Body(name, path, color, tuple(shapes[b])))
    return bodies


def _rotate(q: tuple[float, ...], v: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    u = np.array([x, y, z])
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


# --- one frame of the selected worlds on the host ------------------------------------------------------------------


@dataclass
class Frame:
    """The selected worlds after one control step (NumPy, host); index 0 = first selected world."""

    step: int
    body_q: np.ndarray  # (W, B, 7) world-frame body poses (x, y, z, qx, qy, qz, qw)
    joint_q: np.ndarray  # (W, 14) joint coordinates: 7 arm angles, ball position, ball quaternion (x, y, z, w)
    ball_pos: np.ndarray  # (W, 3)
    tray_pos: np.ndarray  # (W, 3)
    stage: np.ndarray  # (W,) int
    reward: np.ndarray  # (W,)
    reward_terms: np.ndarray  # (W, T)
    new_episode: np.ndarray  # (W,) bool: the world starts an episode (first frame, or reset in this step)
    target: np.ndarray  # (W, 3)
    launch_point: np.ndarray  # (W, 3)
    v_req: np.ndarray  # (W, 3)


class FrameGrabber:
    """Gathers the selected worlds' state into one tensor and copies it to the host once per step."""

    def __init__(self, env, worlds: list[int]):
        self.env = env
        nb = env.scene.bodies_per_world
        dev = env.device
        self.worlds = torch.tensor(worlds, dtype=torch.int64, device=dev)
        self.bodies = (self.worlds[:, None] * nb + torch.arange(nb, device=dev)[None, :]).reshape(-1)
        self.nb = nb
        self.nq = env.scene.coords_per_world
        self.terms = len(env.term_names)
        self._reward_terms = env.views.reward_terms
        self._reward = env.views.reward

    def grab(self, step: int, done: torch.Tensor | None) -> Frame:
        env, w = self.env, self.worlds
        v = env.scene.views
        body_q = wp.to_torch(env.scene.state_0.body_q)  # the current state object (Newton swaps states)
        joint_q = wp.to_torch(env.scene.state_0.joint_q).reshape(env.num_envs, self.nq)
        new = torch.ones(len(w), device=env.device) if done is None else done[w].float()
        parts = [
            body_q[self.bodies].reshape(len(w), -1),
            joint_q[w],
            v.ball_pos[w],
            v.tray_pos[w],
            env.views.stage[w, None].float(),
            self._reward[w, None],
            self._reward_terms[w],
            new[:, None],
            env.views.target[w],
            env.views.launch_point[w],
            env.views.v_req[w],
        ]
        a = torch.cat(parts, dim=1).cpu().numpy().astype(np.float64)
        nw, nbq = len(w), self.nb * 7
        o = nbq
        cut = {}
        for name, size in (("joint_q", self.nq), ("ball_pos", 3), ("tray_pos", 3), ("stage", 1), ("reward", 1),
                           ("reward_terms", self.terms), ("new", 1), ("target", 3),
                           ("launch_point", 3), ("v_req", 3)):  # fmt: skip
            cut[name] = a[:, o : o + size]
            o += size
        return Frame(
            step=step,
            body_q=a[:, :nbq].reshape(nw, self.nb, 7),
            joint_q=cut["joint_q"],
            ball_pos=cut["ball_pos"],
            tray_pos=cut["tray_pos"],
            stage=cut["stage"][:, 0].round().astype(int),
            reward=cut["reward"][:, 0],
            reward_terms=cut["reward_terms"],
            new_episode=cut["new"][:, 0] > 0.5,
            target=cut["target"],
            launch_point=cut["launch_point"],
            v_req=cut["v_req"],
        )


# --- Rerun ---------------------------------------------------------------------------------------------------------


def viewer_executable() -> str | None:
    """The ``rerun`` viewer executable: on PATH, or next to this Python (a venv that is not activated)."""
    exe = shutil.which("rerun")
    if exe is None:
        sibling = Path(sys.executable).with_name("rerun")
        exe = str(sibling) if sibling.is_file() and os.access(sibling, os.X_OK) else None
    return exe


def viewer_available() -> bool:
    """Whether a Rerun viewer window can open here: a display (X11/Wayland; always on macOS and Windows) and the
    ``rerun`` executable."""
    has_display = sys.platform in ("darwin", "win32") or bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )
    return has_display and viewer_executable() is not None


class RerunLogger:
    """Logs frames of the selected worlds to one Rerun recording (a spawned viewer and/or an ``.rrd`` file)."""

    def __init__(self, worlds: list[int], bodies: list[Body], term_names: tuple[str, ...], control_dt: float,
                 release_point, *, rrd: Path | None, spawn: bool):  # fmt: skip
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        self.worlds, self.bodies, self.term_names = worlds, bodies, term_names
        self.control_dt = control_dt
        self.release_point = np.asarray(release_point, dtype=np.float64)
        # A file alone needs no low latency: bigger chunks make a file several times smaller.
        batcher = None if spawn else rr.ChunkBatcherConfig(flush_tick=5.0, flush_num_bytes=8 << 20)
        self.rec = rr.RecordingStream("nonprehensile_play", batcher_config=batcher)
        blueprint = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="/", name="worlds"),
                rrb.Vertical(
                    *[rrb.TimeSeriesView(origin=f"/world_{k}/plots", name=f"world {k}") for k in worlds],
                    rrb.TextLogView(origin="/", name="events"),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=False,
        )
        sinks = []
        if spawn:
            from rerun.sinks import spawn as spawn_viewer

            spawn_viewer(connect=False, executable_path=viewer_executable(), recording=self.rec)
            sinks.append(rr.GrpcSink())
        if rrd is not None:
            sinks.append(rr.FileSink(str(rrd)))
        self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        self.trails = [[] for _ in worlds]
        self.prev_stage = [-1 for _ in worlds]
        self.episode = [0 for _ in worlds]
        self._log_static()

    def _log_static(self) -> None:
        rr, rec = self.rr, self.rec
        rec.log("/", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for j, k in enumerate(self.worlds):
            rec.log(f"world_{k}", rr.Transform3D(translation=(0.0, WORLD_SPACING * j, 0.0)), static=True)
            for body in self.bodies:
                for i, s in enumerate(body.shapes):
                    rec.log(f"world_{k}/{body.path}/geom_{i}", self._shape(s, body.color), static=True)

    def _shape(self, s: Shape, color):
        rr = self.rr
        q = rr.Quaternion(xyzw=s.quat)
        if s.kind == "capsule":
            r, hh = s.size
            base = np.asarray(s.pos) - _rotate(s.quat, np.array([0.0, 0.0, hh]))  # rerun's capsule starts at z = 0
            return rr.Capsules3D(lengths=[2 * hh], radii=[r], translations=[base], quaternions=[q], colors=[color])
        if s.kind == "cylinder":
            r, hh = s.size
            return rr.Cylinders3D(lengths=[2 * hh], radii=[r], centers=[s.pos], quaternions=[q], colors=[color],
                                  fill_mode="solid")  # fmt: skip
        if s.kind == "box":
            return rr.Boxes3D(half_sizes=[s.size], centers=[s.pos], quaternions=[q], colors=[color], fill_mode="solid")
        r = s.size[0]
        return rr.Ellipsoids3D(half_sizes=[(r, r, r)], centers=[s.pos], colors=[color], fill_mode="solid")

    def add(self, f: Frame) -> None:
        rr, rec = self.rr, self.rec
        rec.set_time("step", sequence=f.step)
        rec.set_time("sim_time", duration=f.step * self.control_dt)
        for j, k in enumerate(self.worlds):
            base = f"world_{k}"
            for b, body in enumerate(self.bodies):
                x = f.body_q[j, b]
                rec.log(f"{base}/{body.path}", rr.Transform3D(translation=x[:3], quaternion=rr.Quaternion(xyzw=x[3:])))
            if f.new_episode[j]:
                self.trails[j] = []
            trail = self.trails[j]
            if f.new_episode[j] or f.step % TRAIL_EVERY == 0:
                trail.append(f.ball_pos[j].copy())
                del trail[:-TRAIL_LENGTH]
                strip = np.asarray(trail if len(trail) > 1 else trail * 2)
                rec.log(f"{base}/ball_trail", rr.LineStrips3D([strip], radii=0.004, colors=[(120, 190, 255)]))
            if f.new_episode[j]:
                self._log_episode_markers(base, f, j)
            stage = int(f.stage[j])
            if stage != self.prev_stage[j]:
                rec.log(f"{base}/events", rr.TextLog(f"episode {self.episode[j]}: stage {STAGE_LABELS[stage]}",
                                                     level="INFO"))  # fmt: skip
                self.prev_stage[j] = stage
            rec.log(f"{base}/plots/stage", rr.Scalars(float(stage)))
            dist = float(np.linalg.norm(f.ball_pos[j] - f.tray_pos[j]))
            rec.log(f"{base}/plots/ball_tray_distance", rr.Scalars(dist))
            rec.log(f"{base}/plots/reward/total", rr.Scalars(float(f.reward[j])))
            for t, name in enumerate(self.term_names):
                rec.log(f"{base}/plots/reward/{name}", rr.Scalars(float(f.reward_terms[j, t])))

    def _log_episode_markers(self, base: str, f: Frame, j: int) -> None:
        rr, rec = self.rr, self.rec
        for name, point in (("launch_point", f.launch_point[j]), ("target", f.target[j]),
                            ("release_point", self.release_point)):  # fmt: skip
            radius, color = _MARKERS[name]
            rec.log(f"{base}/{name}", rr.Points3D([point], radii=radius, colors=[color], labels=[name]))
        rec.log(
            f"{base}/v_req",
            rr.Arrows3D(origins=[self.release_point], vectors=[0.2 * f.v_req[j]], colors=[(240, 200, 40)], radii=0.01),
        )

    def episode_end(self, j: int, step: int, end: EpisodeEnd) -> None:
        rr = self.rr
        self.rec.set_time("step", sequence=step)
        self.rec.log(f"world_{self.worlds[j]}/events", rr.TextLog(end.text, level="INFO" if end.success else "WARN"))
        self.episode[j] += 1
        self.prev_stage[j] = -1

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


# --- USD -----------------------------------------------------------------------------------------------------------


class UsdRecorder:
    """The selected worlds as a USD stage: one Xform per body with time-sampled translate and orient."""

    def __init__(self, path: Path, worlds: list[int], bodies: list[Body], control_dt: float, release_point):
        from pxr import Gf, Sdf, Usd, UsdGeom

        self.Gf, self.Sdf = Gf, Sdf
        self.path = path
        self.stage = stage = Usd.Stage.CreateNew(str(path))
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        rate = 1.0 / control_dt
        stage.SetTimeCodesPerSecond(rate)
        stage.SetFramesPerSecond(rate)
        stage.SetStartTimeCode(0)
        root = UsdGeom.Xform.Define(stage, "/World")
        stage.SetDefaultPrim(root.GetPrim())
        self.ops: list[list[tuple]] = []  # [world][body] -> (translate op, orient op)
        self.marker_ops: list[dict] = []
        self.last_step = 0
        for j, k in enumerate(worlds):
            w = UsdGeom.Xform.Define(stage, f"/World/world_{k}")
            w.AddTranslateOp().Set(Gf.Vec3d(0.0, WORLD_SPACING * j, 0.0))
            UsdGeom.Xform.Define(stage, f"/World/world_{k}/robot")
            body_ops = []
            for body in bodies:
                xf = UsdGeom.Xform.Define(stage, f"/World/world_{k}/{body.path}")
                body_ops.append((xf.AddTranslateOp(), xf.AddOrientOp()))
                for i, s in enumerate(body.shapes):
                    self._shape(f"/World/world_{k}/{body.path}/geom_{i}", s, body.color)
            self.ops.append(body_ops)
            markers = {}
            for name, (radius, color) in _MARKERS.items():
                xf = UsdGeom.Xform.Define(stage, f"/World/world_{k}/{name}")
                op = xf.AddTranslateOp()
                sphere = UsdGeom.Sphere.Define(stage, f"/World/world_{k}/{name}/sphere")
                sphere.GetRadiusAttr().Set(radius)
                sphere.GetDisplayColorAttr().Set([Gf.Vec3f(*(c / 255.0 for c in color))])
                markers[name] = op
            markers["release_point"].Set(Gf.Vec3d(*map(float, release_point)))
            self.marker_ops.append(markers)

    def _shape(self, prim_path: str, s: Shape, color) -> None:
        from pxr import UsdGeom

        Gf, stage = self.Gf, self.stage
        if s.kind == "capsule":
            g = UsdGeom.Capsule.Define(stage, prim_path)
            g.GetRadiusAttr().Set(s.size[0])
            g.GetHeightAttr().Set(2.0 * s.size[1])
            g.GetAxisAttr().Set(UsdGeom.Tokens.z)
        elif s.kind == "cylinder":
            g = UsdGeom.Cylinder.Define(stage, prim_path)
            g.GetRadiusAttr().Set(s.size[0])
            g.GetHeightAttr().Set(2.0 * s.size[1])
            g.GetAxisAttr().Set(UsdGeom.Tokens.z)
        elif s.kind == "box":
            g = UsdGeom.Cube.Define(stage, prim_path)
            g.GetSizeAttr().Set(2.0)
        else:
            g = UsdGeom.Sphere.Define(stage, prim_path)
            g.GetRadiusAttr().Set(s.size[0])
        g.AddTranslateOp().Set(Gf.Vec3d(*s.pos))
        x, y, z, w = s.quat
        g.AddOrientOp().Set(Gf.Quatf(w, x, y, z))
        if s.kind == "box":
            g.AddScaleOp().Set(Gf.Vec3f(*s.size))
        g.GetDisplayColorAttr().Set([Gf.Vec3f(*(c / 255.0 for c in color))])

    def add(self, f: Frame) -> None:
        Gf, t = self.Gf, float(f.step)
        with self.Sdf.ChangeBlock():
            for j, body_ops in enumerate(self.ops):
                for b, (translate, orient) in enumerate(body_ops):
                    x = f.body_q[j, b]
                    translate.Set(Gf.Vec3d(*x[:3]), t)
                    orient.Set(Gf.Quatf(float(x[6]), float(x[3]), float(x[4]), float(x[5])), t)
                if f.new_episode[j]:
                    for name, point in (("launch_point", f.launch_point[j]), ("target", f.target[j])):
                        op = self.marker_ops[j][name]
                        if t > 0:  # hold the last episode's marker until here (USD interpolates linearly)
                            op.Set(op.Get(t - 1.0), t - 1.0)
                        op.Set(Gf.Vec3d(*point), t)
        self.last_step = f.step

    def episode_end(self, j: int, step: int, end: EpisodeEnd) -> None:
        pass  # the stage shows a new episode by its markers moving

    def close(self) -> None:
        self.stage.SetEndTimeCode(self.last_step)
        self.stage.GetRootLayer().Save()


# --- how an episode ended, as the outputs say it -------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeEnd:
    """A shown world's episode end, worded once for every output."""

    text: str
    """The cause, the length, the stage reached and the throw-back's distance: the console's and Rerun's line."""
    success: bool
    caption: str
    """The cause and the stage reached, short enough for a video caption."""


def episode_end(ended: dict[str, np.ndarray], w: int, control_dt: float) -> EpisodeEnd:
    """How selected world ``w``'s episode ended, from ``EpisodeTracker.update``'s arrays on the host."""
    text, success = _end_text(ended, w, control_dt)
    return EpisodeEnd(text=text, success=success, caption=_end_caption(ended, w))


def _end_cause(ended: dict[str, np.ndarray], w: int) -> str:
    """How world w's episode ended: success, time-out or the termination's name."""
    if bool(ended["success"][w]):
        return "success"
    if bool(ended["time_out"][w]):
        return "time-out"
    return Termination(int(ended["cause"][w])).name.lower()


def _end_text(ended: dict[str, np.ndarray], w: int, control_dt: float) -> tuple[str, bool]:
    steps = int(ended["length"][w])
    reached = STAGE_LABELS[int(ended["reached"][w])]
    text = f"{_end_cause(ended, w)} after {steps} steps ({steps * control_dt:.2f} s), reached {reached}"
    if bool(ended["threw"][w]):
        text += (f", thrown {float(ended['throw_distance'][w]):.2f} m towards the thrower "
                 f"({float(ended['throw_short'][w]):.2f} m short of the thrower)")  # fmt: skip
    return text, bool(ended["success"][w])


def _end_caption(ended: dict[str, np.ndarray], w: int) -> str:
    """How an episode ended, short enough for a video caption."""
    return f"{_end_cause(ended, w).replace('_', ' ')}, reached {STAGE_LABELS[int(ended['reached'][w])]}"
