"""Enclosing primitives for any robot's collision geometry (URDF, MJCF, or a Pinocchio model).

The filters protect convex primitives (sphere, capsule, box; see
:mod:`recal.safety.geometry`). A robot description carries meshes, cylinders and primitives;
:func:`enclosing_geometry_model` turns each collision object into a primitive that *contains*
it, so a barrier that keeps the primitive clear keeps the real part clear:

==============  ======================================================================
source          protected primitive
==============  ======================================================================
sphere, box,    kept as it is
capsule
cylinder        the capsule of the same radius and axis segment (contains it: a cylinder
                is its segment swept by a disc of radius r, a subset of the ball sweep)
mesh / convex   the smaller (by volume) of the smallest capsule and smallest box found
                over a few candidate axes (principal axes of the hull, the link frame);
                every vertex lies inside (checked, to 1e-9 m)
==============  ======================================================================

Frames and conventions. A primitive's placement is its pose in its parent *joint* frame (as
Pinocchio's ``GeometryObject.placement``). A capsule's local z axis runs along the link: the
segment is ``(0, 0, +-L/2)`` and coal's ``Capsule(radius, L)`` takes the full segment length L
(:func:`capsule_between` builds one from two points). A box is centred, half-sides along its
local axes. Meshes are read in their own frame with the description's scale applied.

Per-link overrides (:class:`LinkOverride`, keyed by link name, the collision object's parent
frame): skip the link, force the kind fitted to its meshes and cylinders, inflate it by a
margin [m], or replace its objects by primitives of your own (placed in the link frame).
The volume overhead of each fit (primitive volume / source volume - 1; a mesh's source volume
is its convex hull's) is reported in :class:`FittedPrimitive` per object.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, NamedTuple

import coal
import numba as nb
import numpy as np
import pinocchio as pin
from scipy.optimize import minimize
from scipy.spatial import ConvexHull, QhullError

#: [m] slack added to a fitted mesh primitive so that rounding never leaves a vertex outside
FIT_SLACK = 1e-9


@dataclass(frozen=True)
class LinkOverride:
    """How to protect one link (every collision object whose parent frame is that link).

    ``skip``: protect nothing of it. ``kind``: ``"capsule"``, ``"box"`` or ``"sphere"`` for the
    primitive fitted to its meshes and cylinders (None: the smaller of capsule and box; a
    cylinder becomes a capsule). ``inflation`` [m]: grows every primitive of the link (radius,
    or box half-sides). ``primitives``: (coal shape, placement in the link frame) pairs that
    replace the link's own objects (sphere, capsule or box).
    """

    skip: bool = False
    kind: str | None = None
    inflation: float = 0.0
    primitives: tuple = ()

    def __post_init__(self) -> None:
        if self.kind not in (None, "capsule", "box", "sphere"):
            raise ValueError(f"kind: expected 'capsule', 'box', 'sphere' or None, got {self.kind!r}")
        if not (np.isfinite(self.inflation) and self.inflation >= 0.0):
            raise ValueError(f"inflation: expected a finite margin >= 0 [m], got {self.inflation}")


class FittedPrimitive(NamedTuple):
    """One protected primitive made from one collision object (or a user primitive)."""

    name: str  # geometry name in the returned model
    link: str  # its link (parent frame) name
    source: str  # "sphere", "box", "capsule", "cylinder", "mesh" or "user"
    kind: str  # "sphere", "capsule" or "box"
    source_volume: float  # [m^3] (a mesh: its convex hull's)
    volume: float  # [m^3] of the primitive

    @property
    def overhead(self) -> float:
        """Relative volume added by the enclosure (0: exact)."""
        return self.volume / self.source_volume - 1.0 if self.source_volume > 0 else 0.0


def capsule_between(a, b, radius: float) -> tuple[coal.Capsule, pin.SE3]:
    """A capsule of ``radius`` [m] whose segment runs from point a to point b (in some frame),
    and its placement in that frame: local z from a to b, centre at the midpoint."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    z = b - a
    length = float(np.linalg.norm(z))
    return coal.Capsule(float(radius), length), pin.SE3(_frame_with_z(z), 0.5 * (a + b))


def _frame_with_z(z: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the direction of z (any, for z = 0)."""
    n = float(np.linalg.norm(z))
    z = np.array([0.0, 0.0, 1.0]) if n < 1e-15 else z / n
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def primitive_volume(shape) -> float:
    """Volume [m^3] of a coal Sphere, Capsule, Box or Cylinder."""
    if isinstance(shape, coal.Sphere):
        return 4.0 / 3.0 * np.pi * shape.radius ** 3
    if isinstance(shape, coal.Capsule):
        return np.pi * shape.radius ** 2 * 2.0 * shape.halfLength + 4.0 / 3.0 * np.pi * shape.radius ** 3
    if isinstance(shape, coal.Box):
        return float(np.prod(2.0 * np.asarray(shape.halfSide)))
    if isinstance(shape, coal.Cylinder):
        return np.pi * shape.radius ** 2 * 2.0 * shape.halfLength
    raise ValueError(f"no volume for {type(shape).__name__}")


def _hull(points: np.ndarray) -> tuple[np.ndarray, float]:
    """(hull vertices, hull volume) of a point set (the points themselves if flat)."""
    try:
        hull = ConvexHull(points)
        return points[hull.vertices], float(hull.volume)
    except (QhullError, ValueError):
        return points, 0.0


@nb.njit(cache=True)
def _circle_of_three(ax, ay, bx, by, cx, cy):
    """(centre x, centre y, radius^2) of the smallest circle through three points of the plane
    (the widest pair's circle when they are collinear)."""
    d = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    if abs(d) < 1e-18:
        best = (0.0, 0.0, -1.0)
        for px, py, qx, qy in ((ax, ay, bx, by), (ax, ay, cx, cy), (bx, by, cx, cy)):
            mx, my = 0.5 * (px + qx), 0.5 * (py + qy)
            r2 = (px - mx) ** 2 + (py - my) ** 2
            if r2 > best[2]:
                best = (mx, my, r2)
        return best
    sa, sb, sc = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    ux = (sa * (by - cy) + sb * (cy - ay) + sc * (ay - by)) / d
    uy = (sa * (cx - bx) + sb * (ax - cx) + sc * (bx - ax)) / d
    return ux, uy, (ax - ux) ** 2 + (ay - uy) ** 2


@nb.njit(cache=True)
def _smallest_circle(p):
    """Centre (2,) of the smallest circle containing the points p (N, 2), by the incremental
    algorithm (a point outside the current circle lies on the boundary of the next one); p in
    a shuffled order makes it expected linear time."""
    tol = 1e-12
    cx, cy, r2 = p[0, 0], p[0, 1], 0.0
    for i in range(1, p.shape[0]):
        if (p[i, 0] - cx) ** 2 + (p[i, 1] - cy) ** 2 <= r2 + tol:
            continue
        cx, cy, r2 = p[i, 0], p[i, 1], 0.0
        for j in range(i):
            if (p[j, 0] - cx) ** 2 + (p[j, 1] - cy) ** 2 <= r2 + tol:
                continue
            cx, cy = 0.5 * (p[i, 0] + p[j, 0]), 0.5 * (p[i, 1] + p[j, 1])
            r2 = (p[i, 0] - cx) ** 2 + (p[i, 1] - cy) ** 2
            for k in range(j):
                if (p[k, 0] - cx) ** 2 + (p[k, 1] - cy) ** 2 > r2 + tol:
                    cx, cy, r2 = _circle_of_three(p[i, 0], p[i, 1], p[j, 0], p[j, 1], p[k, 0], p[k, 1])
    return np.array([cx, cy])


def _smallest_circle_centre(xy: np.ndarray) -> np.ndarray:
    """The centre of the smallest circle containing the points (N, 2), over their 2-D hull
    in a fixed shuffled order."""
    try:
        xy = xy[ConvexHull(xy).vertices]
    except (QhullError, ValueError):
        pass
    return _smallest_circle(np.ascontiguousarray(xy[np.random.default_rng(0).permutation(len(xy))]))


def enclosing_capsule(points: np.ndarray, axes: list[np.ndarray]) -> tuple[coal.Capsule, pin.SE3]:
    """The smallest-volume capsule found containing every point (N, 3), over the candidate
    axis directions ``axes``: per axis u, the centre line through the smallest circle of the
    points projected across u, then the radius r >= max radial distance that minimises
    ``pi r^2 L + 4/3 pi r^3`` with the segment ``[min_i (t_i + s_i), max_i (t_i - s_i)]``
    (``t_i`` axial coordinate, ``s_i = sqrt(r^2 - rho_i^2)``: a point is within r of the
    segment iff its axial coordinate is within ``s_i`` of it)."""
    best = None
    for u in axes:
        R = _frame_with_z(u)
        local = points @ R
        c = _smallest_circle_centre(local[:, :2])
        rho2 = np.sum((local[:, :2] - c) ** 2, axis=1)
        t = local[:, 2]
        r_min = float(np.sqrt(rho2.max()))
        for r in r_min * (1.0 + np.linspace(0.0, 1.0, 41) ** 2) + FIT_SLACK:
            s = np.sqrt(np.maximum(r * r - rho2, 0.0))
            lo, hi = float(np.max(t - s)), float(np.min(t + s))  # segment [hi, lo] when hi <= lo
            a, b = min(hi, lo), max(hi, lo)
            if hi > lo:  # every point fits a sphere: the segment shrinks to its middle
                a = b = 0.5 * (hi + lo)
            length = b - a
            volume = np.pi * r * r * length + 4.0 / 3.0 * np.pi * r ** 3
            if best is None or volume < best[0]:
                centre = R @ np.array([c[0], c[1], 0.5 * (a + b)])
                best = (volume, r, length, pin.SE3(R, centre))
    _, r, length, placement = best
    return coal.Capsule(r, length), placement


def enclosing_box(points: np.ndarray, frames: list[np.ndarray]) -> tuple[coal.Box, pin.SE3]:
    """The smallest-volume box found containing every point (N, 3), over the candidate
    orientations ``frames`` (rotations; per frame the tight box of the points' coordinates)."""
    best = None
    for R in frames:
        local = points @ R
        lo, hi = local.min(axis=0), local.max(axis=0)
        sides = hi - lo + 2.0 * FIT_SLACK
        volume = float(np.prod(sides))
        if best is None or volume < best[0]:
            best = (volume, sides, pin.SE3(R, R @ (0.5 * (lo + hi))))
    _, sides, placement = best
    return coal.Box(*sides), placement


def _candidate_frames(points: np.ndarray) -> list[np.ndarray]:
    """The link frame and the principal axes of the points (each a rotation)."""
    centred = points - points.mean(axis=0)
    _, vecs = np.linalg.eigh(centred.T @ centred)
    pca = vecs[:, ::-1].copy()
    if np.linalg.det(pca) < 0:
        pca[:, 2] *= -1.0
    return [np.eye(3), pca]


def _inside(points: np.ndarray, shape, placement: pin.SE3, tol: float = 1e-9) -> bool:
    """Whether every point (N, 3), in the placement's parent frame, lies in the primitive."""
    local = (points - placement.translation) @ placement.rotation
    if isinstance(shape, coal.Box):
        return bool(np.all(np.abs(local) <= np.asarray(shape.halfSide) + tol))
    if isinstance(shape, coal.Capsule):
        z = np.clip(local[:, 2], -shape.halfLength, shape.halfLength)
        return bool(np.all(np.hypot(np.hypot(local[:, 0], local[:, 1]), local[:, 2] - z) <= shape.radius + tol))
    return bool(np.all(np.linalg.norm(local, axis=1) <= shape.radius + tol))


def fit_points(points: np.ndarray, kind: str | None) -> tuple[object, pin.SE3, float]:
    """(primitive, its placement in the points' frame, the points' hull volume): the smallest
    enclosing ``kind`` (None: the smaller of capsule and box) of a point set (N, 3)."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    hull, hull_volume = _hull(points)
    frames = _candidate_frames(hull)
    fits = []
    if kind in (None, "capsule"):
        fits.append(enclosing_capsule(hull, [R[:, k] for R in frames for k in range(3)]))
    if kind in (None, "box"):
        fits.append(enclosing_box(hull, frames))
    if kind == "sphere":
        c = 0.5 * (hull.min(axis=0) + hull.max(axis=0))
        fits.append((coal.Sphere(float(np.max(np.linalg.norm(hull - c, axis=1))) + FIT_SLACK), pin.SE3(np.eye(3), c)))
    shape, placement = min(fits, key=lambda f: primitive_volume(f[0]))
    if not _inside(points, shape, placement):  # pragma: no cover - a fit is built to contain its points
        raise RuntimeError("fit_points: a fitted primitive does not contain every vertex")
    return shape, placement, hull_volume


def mesh_vertices(shape) -> np.ndarray:
    """(N, 3) vertices of a coal mesh (BVHModel) or Convex, in its own frame."""
    if hasattr(shape, "vertices"):
        v = shape.vertices()
    elif hasattr(shape, "points"):
        v = shape.points()
    else:
        raise ValueError(f"no vertices for {type(shape).__name__}")
    return np.asarray(v, dtype=float).reshape(-1, 3)


def _inflated(shape, margin: float):
    if margin == 0.0:
        return shape
    if isinstance(shape, coal.Sphere):
        return coal.Sphere(shape.radius + margin)
    if isinstance(shape, coal.Capsule):
        return coal.Capsule(shape.radius + margin, 2.0 * shape.halfLength)
    return coal.Box(*(2.0 * (np.asarray(shape.halfSide) + margin)))


def _enclose(shape, kind: str | None):
    """(primitive, placement in the object's frame, source name, source volume)."""
    if isinstance(shape, (coal.Sphere, coal.Box, coal.Capsule)) and kind in (None, _kind(shape)):
        name = type(shape).__name__.lower()
        return shape, pin.SE3.Identity(), name, primitive_volume(shape)
    if isinstance(shape, coal.Sphere):
        return shape, pin.SE3.Identity(), "sphere", primitive_volume(shape)
    if isinstance(shape, coal.Cylinder) and kind in (None, "capsule"):
        return coal.Capsule(shape.radius, 2.0 * shape.halfLength), pin.SE3.Identity(), "cylinder", primitive_volume(shape)
    if isinstance(shape, (coal.Box, coal.Capsule, coal.Cylinder)):
        # a primitive forced to another kind: fit its extreme points (box corners; capsule /
        # cylinder rims sampled finely, then the fit's slack grows by the sampling error)
        points, source, extra = _primitive_points(shape)
        fitted, placement, _ = fit_points(points, kind)
        return _inflated(fitted, extra), placement, source, primitive_volume(shape)
    try:
        points = mesh_vertices(shape)
    except ValueError:
        raise ValueError(f"unsupported collision shape {type(shape).__name__} (sphere, box, capsule, cylinder, "
                         "mesh or convex expected)") from None
    fitted, placement, hull_volume = fit_points(points, kind)
    return fitted, placement, "mesh", hull_volume


def _primitive_points(shape) -> tuple[np.ndarray, str, float]:
    """Points whose hull, grown by the returned margin [m], contains the primitive."""
    if isinstance(shape, coal.Box):
        h = np.asarray(shape.halfSide)
        return np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h, "box", 0.0
    n = 64
    th = np.linspace(0.0, 2.0 * np.pi, n, endpoint=False)
    r, l = shape.radius, shape.halfLength
    ring = np.column_stack([np.cos(th), np.sin(th)]) * r
    # a polygon of n sides inscribed in a circle of radius r is within r (1 - cos(pi / n)) of it
    extra = r * (1.0 - np.cos(np.pi / n))
    if isinstance(shape, coal.Cylinder):
        pts = np.vstack([np.column_stack([ring, np.full(n, z)]) for z in (-l, l)])
        return pts, "cylinder", extra
    phi = np.linspace(0.0, 0.5 * np.pi, 9)
    pts = [np.column_stack([ring * np.cos(p), np.full(n, s * (l + r * np.sin(p)))]) for p in phi for s in (-1, 1)]
    return np.vstack(pts), "capsule", extra + r * (1.0 - np.cos(np.pi / 16))


def enclosing_geometry_model(
    model: pin.Model,
    geometry_model: pin.GeometryModel,
    overrides: Mapping[str, LinkOverride] | None = None,
    default: LinkOverride | None = None,
) -> tuple[pin.GeometryModel, list[FittedPrimitive]]:
    """A geometry model of spheres, capsules and boxes enclosing every collision object of
    ``geometry_model`` (see the module docstring), and a report per primitive.

    ``overrides``: per link name (a frame of ``model``); ``default`` applies to the other
    links. Names are kept (``<object>``); user primitives are named ``<link>_user_<k>``.
    ``ValueError`` names an override for a link the model does not have, or an unsupported
    shape."""
    overrides = dict(overrides or {})
    default = default or LinkOverride()
    for link in overrides:
        if not model.existFrame(link):
            raise ValueError(f"overrides: '{link}' is not a link (frame) of the model")
    out = pin.GeometryModel()
    report: list[FittedPrimitive] = []
    replaced: set[str] = set()
    for g in geometry_model.geometryObjects:
        link = model.frames[g.parentFrame].name if g.parentFrame < len(model.frames) else ""
        rule = overrides.get(link, default)
        if rule.skip:
            continue
        if rule.primitives:
            if link not in replaced:
                replaced.add(link)
                frame = model.frames[g.parentFrame]
                for k, (shape, placement_link) in enumerate(rule.primitives):
                    if not isinstance(shape, (coal.Sphere, coal.Capsule, coal.Box)):
                        raise ValueError(f"overrides['{link}'].primitives: expected coal Sphere, Capsule or Box, "
                                         f"got {type(shape).__name__}")
                    fitted = _inflated(shape, rule.inflation)
                    name = f"{link}_user_{k}"
                    obj = pin.GeometryObject(name, int(frame.parentJoint), int(g.parentFrame),
                                             frame.placement * _as_se3(placement_link), fitted)
                    out.addGeometryObject(obj)
                    report.append(FittedPrimitive(name, link, "user", _kind(fitted), primitive_volume(shape),
                                                  primitive_volume(fitted)))
            continue
        shape = g.geometry
        fitted, placement, source, source_volume = _enclose(shape, rule.kind)
        fitted = _inflated(fitted, rule.inflation)
        obj = pin.GeometryObject(g.name, int(g.parentJoint), int(g.parentFrame), g.placement * placement, fitted)
        out.addGeometryObject(obj)
        report.append(FittedPrimitive(g.name, link, source, _kind(fitted), source_volume, primitive_volume(fitted)))
    return out, report


def _kind(shape) -> str:
    return type(shape).__name__.lower()


def _as_se3(placement) -> pin.SE3:
    if isinstance(placement, pin.SE3):
        return placement
    m = np.asarray(placement, dtype=float)
    if m.shape == (3,):
        return pin.SE3(np.eye(3), m)
    if m.shape != (4, 4):
        raise ValueError("placement: expected pin.SE3, a 4 x 4 matrix or a (3,) position")
    return pin.SE3(m[:3, :3], m[:3, 3])


def fixed_base(model: pin.Model, geometry_model: pin.GeometryModel) -> tuple[pin.Model, pin.GeometryModel]:
    """The model with a free-flyer root joint locked at identity (the filters work in the base
    frame of a fixed-base model); the model itself when it has none."""
    if model.njoints > 1 and model.joints[1].shortname() == "JointModelFreeFlyer":
        q = pin.neutral(model)
        return pin.buildReducedModel(model, geometry_model, [1], q)
    return model, geometry_model


def disabled_pairs_from_srdf(model: pin.Model, srdf_path: str) -> list[tuple[str, str]]:
    """The (link, link) pairs of an SRDF's ``<disable_collisions link1= link2=/>`` entries
    whose links are frames of ``model``."""
    import xml.etree.ElementTree as ET

    root = ET.parse(srdf_path).getroot()
    pairs = []
    for e in root.iter("disable_collisions"):
        a, b = e.get("link1"), e.get("link2")
        if a and b and model.existFrame(a) and model.existFrame(b):
            pairs.append((a, b))
    return pairs
