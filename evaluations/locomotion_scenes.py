"""Procedural locomotion areas: a floor with obstacles along a reference base path.

A scene is a reference path (a polyline of straight segments joined by turns) and obstacles
placed beside it. Each obstacle's nearest surface is at a sampled *clearance* from the path
centreline (the base centre's track), and the clearance shrinks with the level. Obstacles are
boxes (crates), pillars, walls with doorways (narrow passages), and obstacles at arm and
torso height (bars, table edges, shelf corners), so arms and held boxes matter, not only the
base footprint.

Every scene is checked feasible when generated: a dynamic programme over lateral offsets from
the path finds a smooth collision-free track for the robot's footprint (conservatively, every
obstacle counts at every height), or the scene is re-drawn.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recal.digit import Obstacle, Scene
from recal.digit.scene import yaw_rotation

LEVELS = ("easy", "medium", "hard")

#: Clearance from the path centreline to an obstacle's nearest surface [m], (mean, spread) per
#: level. The robot is 0.24 m wide at the torso and about 0.68 m across the arms in its
#: nominal pose: Easy clears the arms most of the time, Hard only the torso.
CLEARANCE = {"easy": (0.63, 0.07), "medium": (0.53, 0.05), "hard": (0.37, 0.05)}


@dataclass(frozen=True)
class Footprint:
    """The robot's planar footprint as circles (x forward, y left, radius) in the base frame."""

    circles: tuple[tuple[float, float, float], ...]


#: Footprints for the feasibility check, measured on the collision primitives: the arms'
#: half-width in the nominal pose (0.39 m; adaptive arms can tuck), the widest frozen pose
#: (0.43 m), and the carrying pose with the box in front (0.43 m; box front at x = 0.48 m).
FOOTPRINTS = {
    "adaptive-arm": Footprint(((0.0, 0.0, 0.40),)),
    "frozen-arm": Footprint(((0.0, 0.0, 0.43),)),
    "carrying": Footprint(((0.0, 0.0, 0.43), (0.30, 0.0, 0.25))),
}
#: Clearance the feasible track keeps from every obstacle [m] (the teacher's d_min).
FEASIBILITY_MARGIN = 0.06


@dataclass(frozen=True)
class LocomotionScene:
    """A generated scene: obstacles, the reference path (K, 2) in the world, start pose."""

    scene: Scene
    path: np.ndarray
    start_yaw: float
    level: str
    seed: int
    offsets: np.ndarray  # the feasible lateral offsets found by the check, per path sample
    #: whether a collision-free track exists (the feasibility check found one; every scene the
    #: generator returns is passable, a hand-built blocked scene says False): a correct stop
    #: in front of an impassable scene is a success, a stop on a passable one is a stall
    passable: bool = True

    @property
    def obstacles(self) -> list[Obstacle]:
        return self.scene.obstacles


# ------------------------------------------------------------------------------ the path


def _sample_path(rng: np.random.Generator) -> np.ndarray:
    """Waypoints: 3 straight segments of 2 to 3 m joined by turns of 15 to 45 degrees."""
    points = [np.zeros(2)]
    heading = 0.0
    for k in range(3):
        if k > 0:
            heading += rng.choice([-1.0, 1.0]) * np.deg2rad(rng.uniform(15, 45))
        length = rng.uniform(2.0, 3.0)
        points.append(points[-1] + length * np.array([np.cos(heading), np.sin(heading)]))
    return np.array(points)


def resample(path: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points every ``spacing`` [m] along a polyline, their unit tangents and arc lengths."""
    seg = np.diff(path, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    s = np.arange(0.0, cum[-1] + 1e-9, spacing)
    idx = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(seg) - 1)
    t = (s - cum[idx]) / lengths[idx]
    points = path[idx] + t[:, None] * seg[idx]
    tangents = seg[idx] / lengths[idx, None]
    return points, tangents, s


# ------------------------------------------------------------------------------ obstacles


def _planar_distance(points: np.ndarray, o: Obstacle) -> np.ndarray:
    """Distance in the floor plane from points (K, 2) to an obstacle's footprint."""
    rel = points - o.position[:2]
    if o.kind == "cylinder" or o.kind == "sphere":
        return np.linalg.norm(rel, axis=1) - o.size[0]
    local = rel @ o.rotation[:2, :2]  # world -> box frame (yaw only)
    q = np.abs(local) - o.size[:2]
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(np.max(q, axis=1), 0.0)
    return outside + inside


def _place(kind: str, name: str, anchor: np.ndarray, tangent: np.ndarray, side: float, clearance: float,
           rng: np.random.Generator) -> list[Obstacle]:
    """Obstacles of one kind whose nearest face is ``clearance`` from the path at ``anchor``."""
    normal = side * np.array([-tangent[1], tangent[0]])
    yaw = float(np.arctan2(tangent[1], tangent[0]))
    rot = yaw_rotation(yaw)

    def box(label, along, across, height, bottom=0.0, shift_along=0.0):
        centre = anchor + shift_along * tangent + (clearance + across) * normal
        return Obstacle(f"{name}_{label}", "box", (along, across, 0.5 * height),
                        (centre[0], centre[1], bottom + 0.5 * height), rot)

    if kind == "crate":
        return [box("crate", rng.uniform(0.15, 0.35), rng.uniform(0.15, 0.3), rng.uniform(0.5, 1.2))]
    if kind == "pillar":
        r = rng.uniform(0.08, 0.2)
        centre = anchor + (clearance + r) * normal
        return [Obstacle(f"{name}_pillar", "cylinder", (r, 1.0), (centre[0], centre[1], 1.0))]
    if kind == "bar":  # a bar or rail at hand / arm height sticking in from the side
        z = rng.uniform(0.95, 1.25)
        return [box("bar", rng.uniform(0.03, 0.06), 0.4, 0.06, bottom=z - 0.03)]
    if kind == "table":  # a table top edge at hip height, on legs
        top = rng.uniform(0.72, 0.85)
        along, across = rng.uniform(0.3, 0.5), rng.uniform(0.25, 0.4)
        return [box("table", along, across, 0.04, bottom=top - 0.04)]
    if kind == "shelf":  # a tall shelf unit's corner
        return [box("shelf", rng.uniform(0.2, 0.4), rng.uniform(0.15, 0.25), rng.uniform(1.6, 2.0))]
    if kind == "doorway":  # a wall across the path with an opening; both jambs at the clearance
        offset = side * rng.uniform(0.0, 0.08)
        # A narrow passage, not a wall: at least 1.0 m, a little wider than the arm span.
        half_gap = max(clearance + 0.2, 0.50)
        wall = []
        for s, label in ((1.0, "left"), (-1.0, "right")):
            n = np.array([-tangent[1], tangent[0]])
            inner = anchor + (offset + s * half_gap) * n
            outer = inner + s * 1.2 * n
            centre = 0.5 * (inner + outer)
            wall.append(Obstacle(f"{name}_jamb_{label}", "box", (0.06, 0.6, 1.0), (centre[0], centre[1], 1.0), rot))
        return wall
    raise ValueError(f"kind: unknown obstacle kind {kind!r}")


KINDS = ("crate", "pillar", "bar", "table", "shelf", "doorway")


def _feasible_offsets(points: np.ndarray, tangents: np.ndarray, obstacles: list[Obstacle], footprint: Footprint,
                      margin: float = FEASIBILITY_MARGIN, max_offset: float = 1.0, step: float = 0.04) -> np.ndarray | None:
    """Smooth lateral offsets (one per path sample) keeping the footprint ``margin`` clear of
    every obstacle, by dynamic programming; None if there is none.

    The offset may change by at most one grid step (``step``) per sample, a slope of 0.4 at a
    0.1 m spacing, and starts and ends at zero (on the path)."""
    offsets = np.arange(-max_offset, max_offset + 1e-9, step)
    normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
    k, m = len(points), len(offsets)
    free = np.ones((k, m), dtype=bool)
    for cx, cy, r in footprint.circles:
        centres = points[:, None, :] + cx * tangents[:, None, :] + cy * normals[:, None, :] + offsets[None, :, None] * normals[:, None, :]
        flat = centres.reshape(-1, 2)
        for o in obstacles:
            free &= (_planar_distance(flat, o) >= r + margin).reshape(k, m)
    zero = int(np.argmin(np.abs(offsets)))
    reach = np.zeros((k, m), dtype=bool)
    reach[0, zero] = free[0, zero]
    parent = np.zeros((k, m), dtype=int)
    for i in range(1, k):
        prev = reach[i - 1]
        best = np.full(m, -1)
        for shift in (0, -1, 1):
            src = np.roll(np.arange(m), shift)
            ok = prev[src] & (best < 0)
            if shift == -1:
                ok[-1] = False
            if shift == 1:
                ok[0] = False
            best[ok] = src[ok]
        reach[i] = (best >= 0) & free[i]
        parent[i] = best
    if not reach[-1, zero]:
        return None
    track = np.empty(k, dtype=int)
    track[-1] = zero
    for i in range(k - 1, 0, -1):
        track[i - 1] = parent[i, track[i]]
    return offsets[track]


def generate_locomotion_scene(level: str, seed: int, task: str = "adaptive-arm",
                              spacing: float = 1.3, max_tries: int = 50) -> LocomotionScene:
    """A feasible locomotion scene for ``level`` and ``seed`` (deterministic)."""
    if level not in CLEARANCE:
        raise ValueError(f"level: expected one of {LEVELS}, got {level!r}")
    footprint = FOOTPRINTS.get(task, FOOTPRINTS["adaptive-arm"])
    rng = np.random.default_rng([seed, LEVELS.index(level), 7])
    mean, spread = CLEARANCE[level]
    for _ in range(max_tries):
        path = _sample_path(rng)
        points, tangents, s = resample(path, 0.1)
        obstacles: list[Obstacle] = []
        # Obstacles start 1.2 m along the path (the robot gets up to speed first) and stop
        # 0.6 m before its end.
        anchors = np.arange(1.2, s[-1] - 0.6, spacing)
        anchors = anchors + rng.uniform(-0.2, 0.2, size=len(anchors))
        for k, a in enumerate(anchors):
            i = int(np.clip(np.searchsorted(s, a), 0, len(s) - 1))
            kind = KINDS[rng.integers(len(KINDS))]
            clearance = max(0.14, rng.normal(mean, spread))
            side = float(rng.choice([-1.0, 1.0]))
            obstacles.extend(_place(kind, f"o{k}", points[i], tangents[i], side, clearance, rng))
        offsets = _feasible_offsets(points, tangents, obstacles, footprint)
        if offsets is None:
            continue
        scene = Scene(obstacles=[])
        for o in obstacles:
            scene.add(o)
        return LocomotionScene(scene, path, 0.0, level, seed, offsets)
    raise RuntimeError(f"no feasible scene for level={level} seed={seed} in {max_tries} tries")
