"""Which way around: the route a plan's reference takes past a blocked stretch.

A local plan cannot tell that sliding sideways along a wide wall,
or turning sideways in a doorway, leads anywhere: tracking the blocked reference is a local
minimum (a stall). When the reference poses themselves are blocked (closer than ``d_min +
route_margin``), the filter looks for the cheapest shifted reference that is clear at the
blocked nodes: lateral offsets across the motion and headings turned by +-90 degrees to it
(cost: metres of offset + ``heading_cost`` per radian of turning), with hysteresis (the
previous heading is ``route_hysteresis`` cheaper; the previous route needs only ``d_min -
route_margin``; when nothing is clear the previous route is kept). A turned route holds the
reference's progress along the motion at the last clear node (go around first, then go on);
a turned route lets go once the body is within ``heading_hold`` of its heading (a body that
turns inside the opening wedges itself). The plan then tracks that reference. This only shapes
the cost: the barriers are the same.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..geometry import ProtectedGeometry
from ..obstacles import ObstacleBounds
from .config import PredictiveFilterConfig
from .horizon_model import first_clear


class Route(NamedTuple):
    """A shifted reference: ``lateral`` [m] across the motion (+ to its left), and the body
    turned to ``heading`` [rad] from the motion direction (None: the commanded heading)."""

    lateral: float
    heading: float | None

    @property
    def name(self) -> str:
        if self.heading is None:
            return f"lateral{self.lateral:+.2f}"
        head = f"heading{np.degrees(self.heading):+.0f}"
        return head if self.lateral == 0.0 else f"{head},lateral{self.lateral:+.2f}"


class RouteSearch:
    """The route the plan follows, kept from one control step to the next.

    ``current`` is the route chosen (None: the command's own line); :meth:`update` searches
    again when the reference is blocked and returns the route's name and shifted reference.
    """

    def __init__(self, geometry: ProtectedGeometry, config: PredictiveFilterConfig) -> None:
        self.geometry, self.config = geometry, config
        self.candidates = self._candidates()
        self.reset()

    def reset(self) -> None:
        """Forget the route (a new episode)."""
        self.current: Route | None = None
        self._wait = 0  # control steps to keep a blocked route before searching again

    def drop(self) -> None:
        """The command's own line is clear: no route."""
        self.current = None

    def update(self, bounds: ObstacleBounds, ref: np.ndarray, tangents: np.ndarray,
               blocked: np.ndarray) -> tuple[str, np.ndarray]:
        """(route name, reference) at a step whose reference poses are ``blocked`` (N,) at
        some node: the cheapest clear route (or, when nothing is clear, the previous route
        kept, ``" (blocked)"``, or ``"blocked"`` and the reference unchanged)."""
        c = self.config
        if self.current is not None and self._wait > 0:
            self._wait -= 1  # a search found nothing clear a moment ago: keep the route
            chosen = None
        else:
            chosen = self._choose(bounds, ref, tangents, blocked)
            self._wait = c.route_retry if chosen is None else 0
        if chosen is not None:
            self.current, name = chosen, chosen.name
        elif self.current is not None:  # nothing clear now: keep going the way chosen before
            name = f"{self.current.name} (blocked)"
        else:
            name = "blocked"
        if self.current is not None:
            ref = self.apply(self.current, ref, tangents, int(np.flatnonzero(blocked)[0]))
        return name, ref

    def _candidates(self) -> list[Route]:
        """Lateral offsets at the commanded heading, and turned headings with small offsets
        (a turned body fits a gap only near its centre)."""
        c = self.config
        out = [Route(s * a, None) for a in c.lateral_offsets for s in (1.0, -1.0)]
        small = [0.0] + [s * a for a in c.heading_lateral_offsets for s in (1.0, -1.0)]
        for h in c.heading_offsets:
            out += [Route(s, sign * h) for sign in (1.0, -1.0) for s in small]
        return out

    def _choose(self, bounds, ref, tangents, blocked: np.ndarray) -> Route | None:
        """The cheapest route whose shifted reference is clear at (up to 3 of) the blocked
        nodes, None if none is. Cost: |lateral| + heading_cost x the turn from the reference
        heading. Hysteresis: a route with the previous route's heading is cheaper by
        ``route_hysteresis`` (a turned body does not flip to the other side), and the previous
        route itself only needs ``d_min - route_margin`` (no flicker at the clearance limit)."""
        c = self.config
        nodes = np.flatnonzero(blocked)
        sample = nodes[np.unique(np.linspace(0, len(nodes) - 1, min(3, len(nodes))).round().astype(int))]
        normals = np.column_stack([-tangents[sample, 1], tangents[sample, 0]])
        motion = np.arctan2(tangents[sample, 1], tangents[sample, 0])
        routes = self.candidates
        lateral = np.array([r.lateral for r in routes])
        heading = np.array([np.nan if r.heading is None else r.heading for r in routes])
        turn = np.where(np.isnan(heading)[:, None], 0.0, wrap_angle(motion[None, :] + np.nan_to_num(heading)[:, None]
                                                                    - ref[sample, 2][None, :]))  # (C, S)
        cost = np.abs(lateral) + c.heading_cost * np.mean(np.abs(turn), axis=1)
        clearance = np.full(len(routes), c.d_min + c.route_margin)
        if self.current is not None:
            same = np.array([r.heading == self.current.heading for r in routes])
            cost[same] -= c.route_hysteresis
            if self.current in routes:
                clearance[routes.index(self.current)] = c.d_min - c.route_margin
        order = np.argsort(cost, kind="stable")
        poses = np.repeat(ref[sample][None], len(routes), axis=0)
        poses[:, :, :2] += lateral[:, None, None] * normals[None]
        poses[:, :, 2] += turn
        best = first_clear(self.geometry, bounds, poses[order], clearance[order])
        return None if best is None else routes[int(order[best])]

    def apply(self, r: Route, ref, tangents, first: int) -> np.ndarray:
        """The reference shifted by route r, ramped in up to the first blocked node, with its
        progress along the motion held at the last clear node: go around first, then go on
        (the reference is re-made from the robot every step, so a lateral route keeps holding
        until the command's own line is clear and the route is dropped). A turned route lets
        go once the body (heading 0 in the start frame) is within ``heading_hold`` of the
        route's heading there; a body that turns inside an opening wedges itself."""
        N = self.config.horizon
        ramp = np.minimum(1.0, (np.arange(N) + 1.0) / (first + 1.0))
        normals = np.column_stack([-tangents[:, 1], tangents[:, 0]])
        out = ref.copy()
        out[:, :2] += (ramp * r.lateral)[:, None] * normals
        hold = True
        if r.heading is not None:
            turn = wrap_angle(np.arctan2(tangents[:, 1], tangents[:, 0]) + r.heading - ref[:, 2])
            out[:, 2] += ramp * turn
            hold = abs(float(wrap_angle(out[first, 2]))) > self.config.heading_hold
        if hold:
            limit = float(tangents[first] @ ref[first - 1, :2]) if first > 0 else 0.0
            excess = np.maximum(np.einsum("ki,ki->k", tangents[first:], ref[first:, :2]) - limit, 0.0)
            out[first:, :2] -= excess[:, None] * tangents[first:]
        return out


def wrap_angle(a):
    """Angles [rad] wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
