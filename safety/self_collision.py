"""Self-collision barriers of the end-effector filter: arm links, hands and held boxes kept
``d_min`` away from the rest of the robot (torso, pelvis, head, legs, the other arm).

Pairs. :class:`SelfCollisionPairs` lists the (moving primitive, other primitive) pairs of a
:class:`~recal.safety.geometry.ProtectedGeometry`, where *moving* means moved by one of the
filter's arm joints (held boxes included). Excluded, as usual: two primitives on one joint or
on adjacent joints (one joint the parent of the other), pairs closer than ``d_min`` at a
reference configuration (they touch by design), held boxes against the arms (a box sits in its
hands), any pair in ``excluded`` (geometry or link names) and an SRDF's
``<disable_collisions>`` link pairs when given.

Rows. For a pair (i, j) at signed distance d (Coal, witnesses p_i, p_j, unit normal n from j
to i), both ends move with the step x: ``d(x) = d + n^T (A(p_i) - A(p_j)) x + O(|x|^2)``,
A(p) the point's displacement map (:mod:`recal.safety.barriers`). The discrete barrier
``h(x) >= (1 - gamma) h`` with ``h = d - d_min`` gives the row

    -n^T (A(p_i) - A(p_j)) x <= gamma (d - d_min).

A height change moves both ends alike (the columns cancel). The row is first order; the filter
then checks every pair in range at the exact forward kinematics of the step
(:meth:`SelfCollisionRows.step_is_safe`, Coal) and halves the step until each meets
``h_next >= min((1 - gamma) h, h)``, as for obstacles.
"""

from __future__ import annotations

from typing import Iterable

import coal
import numpy as np

from .distances import coal_witnesses
from .geometry import ProtectedGeometry
from .rows import Constraint

_REQUEST = coal.DistanceRequest()


class SelfCollisionPairs:
    """The self-collision pairs of a geometry (names), resolved to indices per primitive set.

    Args:
        reference_q: a configuration of the geometry's model at which nothing collides that
            should not (pairs within ``d_min`` there are excluded).
        d_min: clearance [m] of the self pairs.
        excluded: pairs of geometry or link names never checked.
        srdf: path to an SRDF whose ``disable_collisions`` link pairs are excluded.
    """

    def __init__(self, reference_q: np.ndarray, d_min: float = 0.02, excluded: Iterable[tuple[str, str]] = (),
                 srdf: str | None = None) -> None:
        if not (np.isfinite(d_min) and d_min >= 0.0):
            raise ValueError(f"d_min: expected a clearance >= 0 [m], got {d_min}")
        self.reference_q = np.asarray(reference_q, dtype=float).copy()
        self.d_min = float(d_min)
        self.excluded = {frozenset(p) for p in excluded}
        self.srdf = srdf
        self._cache: tuple | None = None

    def indices(self, geometry: ProtectedGeometry, moving: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(i, j) int arrays of the pairs for ``geometry``'s current primitive set; ``moving``
        (G,) bool marks the primitives the arm joints move (i is always one of them)."""
        key = (id(geometry), geometry.revision, moving.tobytes())
        if self._cache is None or self._cache[0] != key:
            self._cache = (key, self._build(geometry, moving))
        return self._cache[1]

    def _build(self, geometry: ProtectedGeometry, moving: np.ndarray):
        model = geometry.model
        excluded = set(self.excluded)
        if self.srdf is not None:
            from .enclosing import disabled_pairs_from_srdf

            excluded |= {frozenset(p) for p in disabled_pairs_from_srdf(model, self.srdf)}
        # distances at the reference configuration: pairs touching there are excluded
        data = model.createData()
        R, t, _ = geometry.poses_at(self.reference_q, data)
        tfs = [coal.Transform3s(R[k], t[k]) for k in range(geometry.size)]
        parents = model.parents
        pi, pj = [], []
        specs = geometry.specs
        for i in np.flatnonzero(moving).tolist():
            for j in range(geometry.size):
                if j == i or (moving[j] and j < i):
                    continue  # each moving-moving pair once
                si, sj = specs[i], specs[j]
                if (si.held and moving[j]) or (sj.held and moving[i]):
                    continue  # a held box rests in the hands that carry it
                a, b = si.parent_joint, sj.parent_joint
                if a == b or parents[a] == b or parents[b] == a:
                    continue
                names = {frozenset((si.name, sj.name)), frozenset((si.link, sj.link))}
                if names & excluded:
                    continue
                res = coal.DistanceResult()
                if coal.distance(geometry.shapes[i], tfs[i], geometry.shapes[j], tfs[j], _REQUEST, res) < self.d_min:
                    continue
                pi.append(i)
                pj.append(j)
        return np.array(pi, dtype=np.int64), np.array(pj, dtype=np.int64)

    def names(self, geometry: ProtectedGeometry, moving: np.ndarray) -> list[tuple[str, str]]:
        i, j = self.indices(geometry, moving)
        return [(geometry.names[a], geometry.names[b]) for a, b in zip(i.tolist(), j.tolist())]


class SelfPairDistances:
    """The self pairs in range at one configuration: indices (P,), signed distances (P,),
    witnesses p_i, p_j (P, 3) and normals j -> i (P, 3), base frame."""

    __slots__ = ("i", "j", "distance", "point_i", "point_j", "normal")

    def __init__(self, i, j, distance, point_i, point_j, normal) -> None:
        self.i, self.j, self.distance, self.point_i, self.point_j, self.normal = i, j, distance, point_i, point_j, normal

    def __len__(self) -> int:
        return len(self.distance)


class SelfCollisionRows:
    """Row source of the self-collision barriers for :class:`~recal.safety.ee_filter.ArmStep`
    (see the module docstring). Built by the end-effector filter.

    Args:
        geometry: the filter's geometry (updated at the step's q when rows are asked for).
        pairs: :class:`SelfCollisionPairs`.
        moving: (G,) bool, the primitives moved by the arm joints.
        gamma: the discrete barrier rate ``1 - exp(-alpha dt)``.
        detection_range: pairs farther apart [m] give no row.
        point_map: A(g, p) of the filter's decision.
    """

    def __init__(self, geometry: ProtectedGeometry, pairs: SelfCollisionPairs, moving: np.ndarray, gamma: float,
                 detection_range: float, point_map) -> None:
        self.geometry, self.pairs, self.moving = geometry, pairs, moving
        self.gamma, self.detection_range, self.point_map = float(gamma), float(detection_range), point_map
        self.last: SelfPairDistances | None = None  # the pairs in range at the last rows

    def distances(self, R: np.ndarray | None = None, t: np.ndarray | None = None,
                  only: SelfPairDistances | None = None, reach: np.ndarray | None = None) -> SelfPairDistances:
        """Self pairs in range at the geometry's poses (or at R (G, 3, 3), t (G, 3)); with
        ``only``, exactly those pairs (whatever their distance). ``reach`` (G,) [m]: the most
        any point of each primitive moves over a step; a pair farther apart than ``d_min`` plus
        both reaches cannot come within ``d_min`` in one step, so it gives no row (the range
        is at most ``detection_range``)."""
        geo = self.geometry
        if R is None:
            R, t = geo.rotations, geo.positions
        if only is not None:
            i, j = only.i, only.j
            limit = None
        else:
            i, j = self.pairs.indices(geo, self.moving)
            limit = np.full(len(i), self.detection_range)
            if reach is not None:
                limit = np.minimum(limit, self.pairs.d_min + reach[i] + reach[j] + 1e-3)
            if len(i):  # bounding spheres: a lower bound on every distance
                gap = np.linalg.norm(t[i] - t[j], axis=1) - geo.bounding_radii[i] - geo.bounding_radii[j]
                near = gap <= limit
                i, j, limit = i[near], j[near], limit[near]
        d, w = np.empty(len(i)), np.empty((len(i), 3, 3))
        res = coal.DistanceResult()
        tfs = {}
        for a in set(i.tolist()) | set(j.tolist()):
            tfs[a] = coal.Transform3s(R[a], t[a])
        shapes = geo.shapes
        for k, (a, b) in enumerate(zip(i.tolist(), j.tolist())):
            res.clear()
            d[k] = coal.distance(shapes[a], tfs[a], shapes[b], tfs[b], _REQUEST, res)
            w[k] = (res.getNearestPoint1(), res.getNearestPoint2(), res.normal)
        if limit is not None and len(i):
            keep = d <= limit
            i, j, d, w = i[keep], j[keep], d[keep], w[keep]
        p1, p2, n, _ = coal_witnesses(w, d, np.zeros(len(d)))
        return SelfPairDistances(i, j, d, p1, p2, n)

    def compute_qp_inequalities(self, step) -> Constraint | None:
        """``-n^T (A(p_i) - A(p_j)) x <= gamma (d - d_min)`` per self pair in range at step.q
        (the geometry is at step.q with Jacobians)."""
        reach = None
        if step.max_displacement is not None and np.ndim(step.max_displacement) == 2:
            reach = np.asarray(step.max_displacement).max(axis=1)
        pairs = self.last = self.distances(reach=reach)
        if not len(pairs):
            return None
        Ai = self.point_map(pairs.i, pairs.point_i)
        Aj = self.point_map(pairs.j, pairs.point_j)
        G = -np.einsum("pa,pax->px", pairs.normal, Ai - Aj)
        h = self.gamma * (pairs.distance - self.pairs.d_min)
        return Constraint(G, h, "self-collision barrier")

    def step_is_safe(self, R: np.ndarray, t: np.ndarray) -> bool:
        """Whether every self pair in range at the last rows meets ``h_next >= min((1 -
        gamma) h, h)`` at the poses R, t of the step's exact forward kinematics."""
        last = self.last
        if last is None or not len(last):
            return True
        h = last.distance - self.pairs.d_min
        floor = np.minimum((1.0 - self.gamma) * h, h) - 1e-12
        after = self.distances(R, t, only=last)
        return bool(np.all(after.distance - self.pairs.d_min >= floor))

    def min_barrier(self) -> float:
        """min (d - d_min) over the self pairs in range at the last rows (inf: none)."""
        last = self.last
        return float(last.distance.min() - self.pairs.d_min) if last is not None and len(last) else float("inf")
