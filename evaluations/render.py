"""Episodes as pictures: ``recal render`` (a video or one still) and ``recal view`` (MuJoCo's viewer).

An episode plays through the one control loop (``runner.run_episode`` with an ``on_step``
callback); every ``stride``-th control step becomes a frame. Frames come from MuJoCo's own
renderer, offscreen and headless: an EGL context first (a GPU, or Mesa's software EGL), OSMesa
second (``MUJOCO_GL=osmesa`` puts it first). Where no OpenGL context opens, a matplotlib sketch
of the same moment (every MuJoCo geom projected from above and from the side) stands in, so a
picture can always be made; ``backend`` in the summary says which one drew.

Overlays, all drawn in the world from what the step itself carried:

- ``cloud``: the perceived point cloud P_t the adapter saw (cyan), empty for methods that do not
  perceive (the simulator runs the depth cameras only for those);
- ``barriers``: for each robot primitive, its nearest obstacle within the base filter's
  detection range, the two witness points joined by a line coloured by the barrier value
  h = d - d_min (red at h <= 0, through yellow, to green at h >= 0.3 m): the pairs whose rows
  the filters build, measured on the exact scene with the filters' own distance code;
- ``targets``: the upstream hand targets e_L, e_R (magenta);
- ``command``: the upstream planar velocity (white arrow) and the executed one (yellow), from
  the pelvis, 1 s of motion long.

Videos are encoded by imageio's ffmpeg plugin (``pip install "recal[render]"``: imageio and
imageio-ffmpeg, which brings its own ffmpeg binary); a ``.gif`` needs only Pillow, a ``.png``
is the one frame of the episode's closest approach to an obstacle.
"""

from __future__ import annotations

import importlib
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

OVERLAYS = ("cloud", "barriers", "targets", "command")
GL_BACKENDS = ("egl", "osmesa")
#: RGBA of each overlay; tests look for these colours in the frames
COLOURS = {
    "cloud": (0.0, 0.9, 1.0, 1.0),
    "targets": (1.0, 0.0, 1.0, 1.0),
    "command": (1.0, 1.0, 1.0, 1.0),
    "executed": (1.0, 0.85, 0.0, 1.0),
}
BARRIER_GREEN_AT = 0.3  # h [m] at and above which a barrier line is drawn fully green
CLOUD_RADIUS = 0.012  # [m]: small enough to read a shelf's edge, large enough to see at 640 px


@dataclass(frozen=True)
class RenderConfig:
    """How an episode is drawn.

    width, height: frame size [px]; stride: control steps per frame (2 at the 50 Hz control rate:
    25 frames per second of episode); overlays: a subset of ``OVERLAYS``; distance [m],
    elevation [deg, negative looks down] and azimuth [deg, relative to the robot's smoothed
    heading; 0 looks along it from behind] place the chase camera; max_steps: stop the episode
    early (None: play it whole); backend: "auto" (GL, else the sketch), "gl" (refuse without
    OpenGL) or "sketch"."""

    width: int = 640
    height: int = 480
    stride: int = 2
    overlays: tuple[str, ...] = OVERLAYS
    distance: float = 3.6
    elevation: float = -28.0
    azimuth: float = 35.0
    max_steps: int | None = None
    backend: str = "auto"

    def __post_init__(self):
        unknown = set(self.overlays) - set(OVERLAYS)
        if unknown:
            raise ValueError(f"overlays: unknown {sorted(unknown)}; expected a subset of {OVERLAYS}")
        if self.width < 16 or self.height < 16:
            raise ValueError(f"width, height: at least 16 px, got {self.width} x {self.height}")
        if self.stride < 1:
            raise ValueError(f"stride: at least 1, got {self.stride}")
        if self.backend not in ("auto", "gl", "sketch"):
            raise ValueError(f"backend: 'auto', 'gl' or 'sketch', got {self.backend!r}")


@dataclass
class Overlay:
    """What one frame draws on top of the scene, in the world frame [m]."""

    cloud: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    barriers: list = field(default_factory=list)  # (robot point, obstacle point, h)
    targets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    arrows: list = field(default_factory=list)  # (start, end, colour key)
    min_distance: float = np.inf


def base_to_world(base_pose: np.ndarray):
    """(R, p) of the base frame (the pelvis at x, y, z, yaw) in the world."""
    x, y, z, yaw = base_pose
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([x, y, z])


def barrier_colour(h: float) -> tuple[float, float, float, float]:
    """Red at h <= 0, yellow at half ``BARRIER_GREEN_AT``, green from ``BARRIER_GREEN_AT`` on."""
    f = float(np.clip(h / BARRIER_GREEN_AT, 0.0, 1.0))
    return (min(1.0, 2.0 * (1.0 - f)), min(1.0, 2.0 * f), 0.0, 1.0)


class OverlayBuilder:
    """Builds a step's ``Overlay`` from the control step and the simulator."""

    def __init__(self, sim, overlays=OVERLAYS):
        from recal.digit.collision import WorldObstacles, protected_geometry
        from recal.safety import BaseFilterConfig

        self.sim = sim
        self.overlays = tuple(overlays)
        base = BaseFilterConfig()
        self.d_min, self.detection_range = base.d_min, base.detection_range
        self.geometry = protected_geometry(sim.held, model_and_geometry=(sim.kin.model, sim.kin.geometry))
        self.world = WorldObstacles(sim.scene.obstacles)

    def __call__(self, step) -> Overlay:
        from recal.safety.distances import compute_distances

        pose = self.sim.state().base_pose
        rot, pos = base_to_world(pose)
        out = Overlay()
        if "cloud" in self.overlays:
            obs = step.observation
            out.cloud = obs.points[obs.points_mask].astype(float) @ rot.T + pos
        if self.world.source:
            self.geometry.update(self.sim.kin.to_pinocchio(self.sim.joint_positions()), jacobians=False)
            pairs = compute_distances(self.geometry, self.world.in_base(pose), None, self.detection_range)
            if len(pairs):
                out.min_distance = float(pairs.distance.min())
                if "barriers" in self.overlays:
                    for g in np.unique(pairs.geometry):  # the nearest pair of each robot primitive
                        k = np.flatnonzero(pairs.geometry == g)
                        k = k[np.argmin(pairs.distance[k])]
                        out.barriers.append((rot @ pairs.robot_point[k] + pos, rot @ pairs.obstacle_point[k] + pos,
                                             float(pairs.distance[k] - self.d_min)))
        if "targets" in self.overlays:
            out.targets = np.array([step.command.hand_left, step.command.hand_right], dtype=float) @ rot.T + pos
        if "command" in self.overlays:
            start = pos - np.array([0.0, 0.0, 0.45])  # at hip height, below the arms
            for v, key in ((step.command.v, "command"), (step.wbc_command.v, "executed")):
                end = start + rot @ np.array([v[0], v[1], 0.0])  # 1 s of motion
                if np.linalg.norm(end - start) > 1e-3:
                    out.arrows.append((start, end, key))
        return out


# -- MuJoCo offscreen ---------------------------------------------------------------------------


def open_gl_context(width: int, height: int):
    """(backend name, current GL context) of the first headless backend that opens, in
    ``MUJOCO_GL``'s order when it names one of ``GL_BACKENDS``; (None, reasons) when none does.
    PyOpenGL binds one platform per process, so a backend tried after another may fail where it
    alone would open: ``MUJOCO_GL=osmesa`` tries OSMesa first."""
    first = os.environ.get("MUJOCO_GL", "").lower()
    order = ((first,) if first in GL_BACKENDS else ()) + tuple(b for b in GL_BACKENDS if b != first)
    reasons = []
    for name in order:
        try:
            module = importlib.import_module(f"mujoco.{name}")
            context = module.GLContext(width, height)
            context.make_current()
            return name, context
        except Exception as exc:  # a missing library, an import refused by another platform
            reasons.append(f"{name}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")
    alone = [name for name in order[1:] if _opens_alone(name)]
    if alone:
        reasons.append(f"{alone[0]} opens in a fresh process: run with MUJOCO_GL={alone[0]}")
    return None, "; ".join(reasons)


def _opens_alone(backend: str) -> bool:
    """Whether ``backend`` opens a context in a fresh Python process (where no other platform
    was bound first)."""
    import subprocess

    code = f"import mujoco.{backend} as m; c = m.GLContext(16, 16); c.make_current(); c.free()"
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    try:
        return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def add_overlay_geoms(scene, overlay: Overlay) -> None:
    """Append the overlay to an ``mjvScene`` (the renderer's or the viewer's ``user_scn``), as
    far as the scene's ``maxgeom`` allows."""
    import mujoco

    def slot():
        if scene.ngeom >= scene.maxgeom:
            return None
        scene.ngeom += 1
        return scene.geoms[scene.ngeom - 1]

    def sphere(p, radius, rgba):
        g = slot()
        if g is not None:
            mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_SPHERE, np.array([radius, 0.0, 0.0]), np.asarray(p, float),
                                np.eye(3).ravel(), np.asarray(rgba, np.float32))

    def connector(kind, a, b, width, rgba):
        g = slot()
        if g is not None:
            mujoco.mjv_initGeom(g, kind, np.zeros(3), np.zeros(3), np.eye(3).ravel(), np.asarray(rgba, np.float32))
            mujoco.mjv_connector(g, kind, width, np.asarray(a, float), np.asarray(b, float))

    for a, b, h in overlay.barriers:
        connector(mujoco.mjtGeom.mjGEOM_CAPSULE, a, b, 0.008, barrier_colour(h))
        sphere(b, 0.018, barrier_colour(h))
    for p in overlay.targets:
        sphere(p, 0.035, COLOURS["targets"])
    for a, b, key in overlay.arrows:
        connector(mujoco.mjtGeom.mjGEOM_ARROW, a, b, 0.025, COLOURS[key])
    for p in overlay.cloud:
        sphere(p, CLOUD_RADIUS, COLOURS["cloud"])


class MujocoFrames:
    """MuJoCo's renderer on its own offscreen GL context, with a chase camera on the pelvis."""

    def __init__(self, model, config: RenderConfig, backend: str, context):
        import copy

        import mujoco

        self.config = config
        self.backend = backend
        self._context = context
        # a copy only for drawing: a headlight (the scenes define no lights) and a buffer as large
        # as the frame; the simulator's model is not touched
        self.model = copy.copy(model)
        vis = self.model.vis
        vis.headlight.ambient[:] = 0.35
        vis.headlight.diffuse[:] = 0.65
        vis.headlight.specular[:] = 0.1
        vis.global_.offwidth = max(vis.global_.offwidth, config.width)
        vis.global_.offheight = max(vis.global_.offheight, config.height)
        self.scene = mujoco.MjvScene(self.model, maxgeom=self.model.ngeom + 4096)
        self.option = mujoco.MjvOption()
        self.option.geomgroup[3] = 1  # held objects (group 3, hidden by MuJoCo's default groups 0-2)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.camera.distance = config.distance
        self.camera.elevation = config.elevation
        self.mjr = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.mjr)
        self.viewport = mujoco.MjrRect(0, 0, config.width, config.height)
        self._heading = None
        self._rgb = np.empty((config.height, config.width, 3), dtype=np.uint8)

    def __call__(self, sim, overlay: Overlay) -> np.ndarray:
        import mujoco

        x, y, _, yaw = sim.state().base_pose
        # the camera turns with the robot, low-passed so that a gait's yaw wobble does not shake it
        self._heading = yaw if self._heading is None else self._heading + 0.1 * np.angle(
            np.exp(1j * (yaw - self._heading)))
        self.camera.lookat[:] = (x, y, 0.7)
        self.camera.azimuth = np.degrees(self._heading) + self.config.azimuth
        self._context.make_current()
        mujoco.mjv_updateScene(self.model, sim.data, self.option, None, self.camera, mujoco.mjtCatBit.mjCAT_ALL,
                               self.scene)
        add_overlay_geoms(self.scene, overlay)
        mujoco.mjr_render(self.viewport, self.scene, self.mjr)
        mujoco.mjr_readPixels(self._rgb, None, self.viewport, self.mjr)
        return np.flipud(self._rgb).copy()  # OpenGL's rows run bottom to top

    def project(self, points: np.ndarray) -> np.ndarray:
        """(N, 2) pixel (column, row) of world points in the last frame drawn (pinhole model of
        the free camera: the model's vertical field of view, the frame's aspect)."""
        cam = self.scene.camera[0]
        pos, forward, up = np.array(cam.pos), np.array(cam.forward), np.array(cam.up)
        right = np.cross(forward, up)
        d = np.asarray(points, float) - pos
        depth = d @ forward
        f = 0.5 * self.config.height / np.tan(np.radians(self.model.vis.global_.fovy) / 2)
        return np.stack([0.5 * self.config.width + f * (d @ right) / depth,
                         0.5 * self.config.height - f * (d @ up) / depth], axis=1)

    def close(self) -> None:
        self.mjr.free()
        self._context.free()


# -- matplotlib sketch (no GL) ------------------------------------------------------------------

_UNIT_DIRECTIONS = np.array([(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1)
                             if (i, j, k) != (0, 0, 0)], dtype=float)
_UNIT_DIRECTIONS /= np.linalg.norm(_UNIT_DIRECTIONS, axis=1, keepdims=True)
_BOX_CORNERS = np.array([(i, j, k) for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=float)


def geom_outline_points(model, data, g: int) -> np.ndarray | None:
    """Points on (or enclosing) MuJoCo geom ``g`` in the world; their convex hull in a projection
    is the geom's silhouette there (boxes, spheres, capsules, cylinders exactly enough; meshes
    and ellipsoids by their bounding box). None for planes and heightfields."""
    import mujoco

    kind, size = int(model.geom_type[g]), model.geom_size[g]  # enum members compare as ints
    pos, rot = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3)
    t = mujoco.mjtGeom
    if kind in (int(t.mjGEOM_PLANE), int(t.mjGEOM_HFIELD)):
        return None
    if kind == int(t.mjGEOM_SPHERE):
        local = _UNIT_DIRECTIONS * size[0]
    elif kind in (int(t.mjGEOM_CAPSULE), int(t.mjGEOM_CYLINDER)):
        ends = np.array([[0.0, 0.0, -size[1]], [0.0, 0.0, size[1]]])
        local = (ends[:, None, :] + _UNIT_DIRECTIONS[None] * size[0]).reshape(-1, 3)
    elif kind == int(t.mjGEOM_BOX):
        local = _BOX_CORNERS * size
    else:
        aabb = model.geom_aabb[g]
        local = aabb[:3] + _BOX_CORNERS * aabb[3:]
    return local @ rot.T + pos


class SketchFrames:
    """The no-GL stand-in: the robot (blue) and obstacles (brown) as projected silhouettes from
    above and from the side, with the same overlays."""

    backend = "sketch"
    reason: str | None = None  # why no GL context opened, when the sketch stands in for one

    def __init__(self, model, config: RenderConfig):
        import mujoco

        self.model = model
        self.config = config
        bodies = model.geom_bodyid
        self.robot = model.body_rootid[bodies] != 0  # obstacles hang from the world body
        flat = (int(mujoco.mjtGeom.mjGEOM_PLANE), int(mujoco.mjtGeom.mjGEOM_HFIELD))
        self.visible = np.array([int(model.geom_type[g]) not in flat and model.geom_rgba[g, 3] > 0
                                 for g in range(model.ngeom)], dtype=bool)

    def __call__(self, sim, overlay: Overlay) -> np.ndarray:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Polygon
        from scipy.spatial import ConvexHull, QhullError

        c = self.config
        fig = Figure(figsize=(c.width / 100, c.height / 100), dpi=100)
        canvas = FigureCanvasAgg(fig)
        x, y, _, _ = sim.state().base_pose
        views = (("from above", (0, 1), (x - 2.0, x + 2.0), (y - 1.5, y + 1.5)),
                 ("from the side", (0, 2), (x - 2.0, x + 2.0), (0.0, 2.2)))
        for index, (title, axes, xlim, ylim) in enumerate(views):
            ax = fig.add_subplot(1, 2, index + 1)
            ax.set_title(title, fontsize=8)
            ax.set_xlim(*xlim), ax.set_ylim(*ylim), ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            for g in np.flatnonzero(self.visible):
                points = geom_outline_points(self.model, sim.data, g)
                if points is None:
                    continue
                flat = points[:, axes]
                try:
                    flat = flat[ConvexHull(flat).vertices]
                except (QhullError, ValueError):  # a degenerate silhouette: skip it
                    continue
                colour = (0.25, 0.35, 0.75, 0.8) if self.robot[g] else (0.55, 0.35, 0.2, 0.6)
                ax.add_patch(Polygon(flat, closed=True, facecolor=colour, edgecolor="none"))
            if len(overlay.cloud):
                ax.scatter(overlay.cloud[:, axes[0]], overlay.cloud[:, axes[1]], s=1.5, c=[COLOURS["cloud"]],
                           linewidths=0)
            for a, b, h in overlay.barriers:
                ax.plot([a[axes[0]], b[axes[0]]], [a[axes[1]], b[axes[1]]], color=barrier_colour(h), lw=1.2)
            if len(overlay.targets):
                ax.scatter(overlay.targets[:, axes[0]], overlay.targets[:, axes[1]], s=20, c=[COLOURS["targets"]])
            for a, b, key in overlay.arrows:
                ax.annotate("", xy=(b[axes[0]], b[axes[1]]), xytext=(a[axes[0]], a[axes[1]]),
                            arrowprops=dict(arrowstyle="->", color=COLOURS[key] if key != "command" else "0.4"))
        fig.tight_layout()
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        """Nothing to release: each frame's figure is made and dropped within that frame (the
        MuJoCo renderer beside it frees its GL context here)."""


def open_frames(model, config: RenderConfig):
    """The frame source ``config.backend`` asks for: MuJoCo offscreen where a GL context opens
    ("auto", "gl"), else the matplotlib sketch ("auto", "sketch"). "gl" without GL raises
    ``RuntimeError`` with each backend's reason."""
    if config.backend != "sketch":
        backend, context = open_gl_context(config.width, config.height)
        if backend is not None:
            return MujocoFrames(model, config, backend, context)
        if config.backend == "gl":
            raise RuntimeError(f"no headless OpenGL context opened ({context})")
        sketch = SketchFrames(model, config)
        sketch.reason = context  # why GL did not open, for the caller's summary
        return sketch
    return SketchFrames(model, config)


# -- writing ------------------------------------------------------------------------------------


class FrameWriter:
    """Frames to a file by its suffix: ``.mp4`` (imageio's ffmpeg plugin, H.264), ``.gif``
    (Pillow) or ``.png`` (one frame: the one passed with the smallest ``score``, i.e. the
    closest approach when the score is the clearance)."""

    SUFFIXES = (".mp4", ".gif", ".png")

    def __init__(self, path, fps: float):
        self.path = Path(path)
        self.fps = fps
        self.suffix = self.path.suffix.lower()
        if self.suffix not in self.SUFFIXES:
            raise ValueError(f"out: {self.path.name} should end in one of {', '.join(self.SUFFIXES)}")
        self.count = 0
        self._gif: list = []
        self._best = (np.inf, None)
        self._mp4 = None
        if self.suffix == ".mp4":
            try:
                import imageio.v2 as imageio
                import imageio_ffmpeg  # noqa: F401  (the ffmpeg binary imageio writes MP4 with)
            except ImportError as exc:
                raise ValueError(f"out: MP4 needs imageio and imageio-ffmpeg ({exc.name} is missing): "
                                 "pip install \"recal[render]\", or write a .gif") from None
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._mp4 = imageio.get_writer(self.path, fps=fps, codec="libx264", quality=7, macro_block_size=8,
                                           ffmpeg_log_level="error")

    def add(self, frame: np.ndarray, score: float = 0.0) -> None:
        self.count += 1
        if self._mp4 is not None:
            self._mp4.append_data(frame)
        elif self.suffix == ".gif":
            self._gif.append(frame)
        elif score <= self._best[0]:
            self._best = (score, frame)

    def close(self) -> None:
        from PIL import Image

        if self._mp4 is not None:
            self._mp4.close()
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.suffix == ".gif" and self._gif:
            first, *rest = [Image.fromarray(f).quantize(colors=128) for f in self._gif]
            first.save(self.path, save_all=True, append_images=rest, duration=round(1000 / self.fps), loop=0)
        elif self.suffix == ".png" and self._best[1] is not None:
            Image.fromarray(self._best[1]).save(self.path, optimize=True)


# -- episodes -----------------------------------------------------------------------------------


class _StopEpisode(Exception):
    """Raised from a step callback to end an episode early (max_steps, a closed viewer)."""


def render_episode(task: str, level: str, seed: int, method: str, out, config: RenderConfig = RenderConfig(),
                   eval_config=None) -> dict:
    """Play one episode and write it to ``out`` (see ``FrameWriter``); returns a summary: the
    file, frames written, the drawing backend and the episode's record (None when stopped early
    by ``max_steps``)."""
    from .methods import EvalConfig
    from .runner import run_episode

    from recal.digit import SimConfig

    state: dict = {}
    writer = FrameWriter(out, fps=1.0 / (SimConfig().control_dt * config.stride))

    def on_step(step, sim):
        if "frames" not in state:
            state["frames"] = open_frames(sim.model, config)
            state["overlay"] = OverlayBuilder(sim, config.overlays)
        if config.max_steps is not None and step.index >= config.max_steps:
            raise _StopEpisode
        if step.index % config.stride == 0:
            overlay = state["overlay"](step)
            writer.add(state["frames"](sim, overlay), overlay.min_distance)

    record = None
    try:
        record = run_episode(task, level, seed, method, config=eval_config or EvalConfig(), on_step=on_step)
    except _StopEpisode:
        pass
    finally:
        writer.close()
        if "frames" in state:
            state["frames"].close()
    frames = state.get("frames")
    summary = {"out": str(writer.path), "frames": writer.count, "backend": frames.backend if frames else None,
               "record": record}
    if getattr(frames, "reason", None):
        summary["no_gl"] = frames.reason
    return summary


def display_available() -> bool:
    """Whether an interactive window can open: a display on Linux (X11 or Wayland); macOS and
    Windows always have one."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def view_episode(task: str, level: str, seed: int, method: str, overlays=OVERLAYS, eval_config=None) -> dict | None:
    """Play one episode in MuJoCo's passive viewer at real time, the overlays in its user scene.
    Closing the window ends the episode (returns None); raises ``RuntimeError`` where no
    display exists."""
    import time

    if not display_available():
        raise RuntimeError("no display here (DISPLAY and WAYLAND_DISPLAY are unset): record the episode instead, "
                           f"recal render --task {task} --level {level} --seed {seed} --method {method} "
                           "--out episode.mp4")
    import mujoco.viewer

    from .methods import EvalConfig
    from .runner import run_episode

    state: dict = {}

    def on_step(step, sim):
        if "viewer" not in state:
            state["viewer"] = mujoco.viewer.launch_passive(sim.model, sim.data)
            state["overlay"] = OverlayBuilder(sim, overlays)
            state["t0"] = time.perf_counter()
        viewer = state["viewer"]
        if not viewer.is_running():
            raise _StopEpisode
        with viewer.lock():
            viewer.user_scn.ngeom = 0
            add_overlay_geoms(viewer.user_scn, state["overlay"](step))
        viewer.sync()
        time.sleep(max(0.0, state["t0"] + step.t + sim.config.control_dt - time.perf_counter()))

    try:
        return run_episode(task, level, seed, method, config=eval_config or EvalConfig(), on_step=on_step)
    except _StopEpisode:
        return None
    finally:
        if "viewer" in state:
            state["viewer"].close()


def render_side_by_side(task: str, level: str, seed: int, methods, out, config: RenderConfig = RenderConfig(),
                        eval_config=None) -> dict:
    """The same episode under several methods, played in lockstep and written as one video with
    the methods side by side (each ``config.width`` wide; a method whose episode ended keeps its
    last frame). ``recal demo --video DIR`` writes blind and RECAL this way."""
    import itertools

    from recal.digit import DigitKinematics

    from .methods import EvalConfig, make_adapter
    from .runner import make_simulator, play
    from .tasks import make_episode

    eval_config = eval_config or EvalConfig()
    kin = DigitKinematics()
    lanes = []
    for method in methods:
        episode = make_episode(task, level, seed, kin)
        sim = make_simulator(episode, method, seed, eval_config)
        adapter = make_adapter(method, episode.spec, kin, eval_config)
        lanes.append({"sim": sim, "steps": play(episode, sim, adapter), "frames": None, "last": None,
                      "method": method})
    writer = FrameWriter(out, fps=1.0 / (lanes[0]["sim"].config.control_dt * config.stride))
    try:
        for index in itertools.count():
            if config.max_steps is not None and index >= config.max_steps:
                break
            alive = 0
            for lane in lanes:
                step = next(lane["steps"], None)
                if step is None:
                    continue
                alive += 1
                if lane["frames"] is None:
                    lane["frames"] = open_frames(lane["sim"].model, config)
                    lane["overlay"] = OverlayBuilder(lane["sim"], config.overlays)
                if index % config.stride == 0:
                    lane["last"] = _labelled(lane["frames"](lane["sim"], lane["overlay"](step)), lane["method"])
            if not alive:
                break
            if index % config.stride == 0:
                blank = np.zeros((config.height, config.width, 3), dtype=np.uint8)
                writer.add(np.concatenate([lane["last"] if lane["last"] is not None else blank for lane in lanes],
                                          axis=1))
    finally:
        writer.close()
        for lane in lanes:
            if lane["frames"] is not None:
                lane["frames"].close()
    backends = {lane["frames"].backend for lane in lanes if lane["frames"] is not None}
    return {"out": str(writer.path), "frames": writer.count, "backend": ",".join(sorted(backends)),
            "methods": list(methods)}


def _labelled(frame: np.ndarray, text: str) -> np.ndarray:
    """The frame with ``text`` in its top-left corner (Pillow's default font)."""
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    ImageDraw.Draw(image).text((6, 4), text, fill=(255, 255, 255))
    return np.asarray(image)
