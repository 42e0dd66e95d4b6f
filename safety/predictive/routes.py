"""Which way around: the route a plan's reference takes past a blocked stretch.

A local plan cannot tell that sliding sideways along a wide wall, or turning sideways in a
doorway, leads anywhere: tracking the blocked reference is a local minimum (a stall). When the
reference poses themselves are blocked (closer than ``d_min + route_margin``), the filter looks
for a shifted reference that is clear at the blocked nodes: lateral offsets across the motion,
and the body turned by ``heading_offsets`` from the motion with small offsets. Choice: the
cheapest clear route (metres of offset + ``heading_cost`` per radian of turning), with
hysteresis (routes turned to the current route's side ``route_hysteresis`` cheaper; the current
route clear at ``d_min - route_margin``; when nothing is clear the previous route is kept).
Following it: a route's offset and heading are ramped in up to the first blocked node; its
progress along the motion is held at the last clear node (go around first, then go on) until a
turned body is within ``heading_hold`` of the route's heading. This only shapes the cost: the
barriers are the same.

Passages (``passages``, on by default): where no lateral route stays clear for ``route_lookahead``
beyond the first blocked node (clear at the nodes alone, a body can still wedge itself one step
into an opening: the nodes end where the horizon does, not where the obstacle does) and the
reference walks into an opening narrower than the unturned body plus 2 d_min (two obstacles on
either side of its line closer than that: clutter beside the path is no doorway, and there the
turned routes above do), the route is a passage through an opening only a turned body fits.
The candidates: turned by ``passage_headings``, and square to the box obstacles in reach (the
motion along a box's normal, the body along its sides: an opening in a wall that is not square
to the path fits a body crossing it square to within a few degrees, not one turned square to
the motion). The roomiest (least clearance) is chosen, centred in its clear stretch and kept in
the frame of the obstacle nearest to it while it keeps ``d_min - passage_tolerance`` (the same
passage at the next steps, wherever the robot has got to), its side for ``side_commit`` steps of
nothing clear on it, and for ``passage_memory`` steps after the command's line clears; it holds
back by the room the body's corners need to swing through the turn still to make, lets go
within ``passage_hold``, and moves at most ``route_speed``; ``route_keep`` makes it cheaper
than its neighbours.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ..geometry import ProtectedGeometry
from ..obstacles import ObstacleBounds
from .config import PredictiveFilterConfig
from .horizon_model import clear_mask, first_clear, worst_clearance


class Route(NamedTuple):
    """A shifted reference: the reference's motion turned by ``direction`` [rad] (about the
    robot; 0: the commanded direction), moved ``lateral`` [m] across that motion (+ to its
    left), and the body turned to ``heading`` [rad] from that motion (None: the commanded
    heading)."""

    lateral: float
    heading: float | None
    direction: float = 0.0
    passage: bool = False  # through an opening only a turned body fits (RouteSearch._passage)

    @property
    def name(self) -> str:
        parts = []
        if self.heading is not None:
            parts.append(f"heading{np.degrees(self.heading):+.0f}")
        if self.lateral != 0.0 or self.heading is None:
            parts.append(f"lateral{self.lateral:+.2f}")
        if self.direction != 0.0:
            parts.append(f"through{np.degrees(self.direction):+.0f}")
        return ",".join(parts)


class RouteSearch:
    """The route the plan follows, kept from one control step to the next.

    ``current`` is the route chosen (None: the command's own line); :meth:`update` searches
    again when the reference is blocked and returns the route's name and shifted reference.
    """

    def __init__(self, geometry: ProtectedGeometry, config: PredictiveFilterConfig) -> None:
        self.geometry, self.config = geometry, config
        # a turned route's offsets: a turned body fits a gap only near its centre
        self.turned_offsets = [0.0] + [s * a for a in config.heading_lateral_offsets for s in (1.0, -1.0)]
        self.candidates = self._candidates()
        self.reset()

    def reset(self) -> None:
        """Forget the route (a new episode)."""
        self.current: Route | None = None
        self._anchor: tuple | None = None  # a turned route's line, in the frame of an obstacle
        self._dormant: tuple | None = None  # a passage dropped a moment ago: (route, anchor, steps left)
        self._wait = 0  # control steps to keep a blocked route before searching again
        self._stuck = 0  # control steps the current turned route has found nothing clear on its side

    def drop(self) -> None:
        """The command's own line is clear: no route. A passage is remembered for
        ``passage_memory`` steps: the command's line is often clear for a moment with the body
        half through an opening, and the body must still leave it the way it came in."""
        if self.current is not None and self.current.passage:
            self._dormant = (self.current, self._anchor, self.config.passage_memory)
        elif self._dormant is not None:
            route, anchor, left = self._dormant
            self._dormant = (route, anchor, left - 1) if left > 1 else None
        self.current = self._anchor = None

    def update(self, bounds: ObstacleBounds, ref: np.ndarray, tangents: np.ndarray, v_ref: np.ndarray,
               blocked: np.ndarray) -> tuple[str, np.ndarray, np.ndarray, np.ndarray]:
        """(route name, reference, its motion directions, its velocity) at a step whose
        reference poses are ``blocked`` (N,) at some node: the cheapest clear route (or, when
        nothing is clear, the previous route kept, ``" (blocked)"``, or ``"blocked"`` and the
        reference unchanged)."""
        c = self.config
        if self.current is not None and self._wait > 0:
            self._wait -= 1  # a search found nothing clear a moment ago: keep the route
            chosen = None
        else:
            chosen = self._choose(bounds, ref, tangents, blocked)
            self._wait = c.route_retry if chosen is None else 0
            self._stuck = self._stuck + c.route_retry + 1 if chosen is None else 0
        if chosen is not None:
            self.current, name = chosen, chosen.name
        elif self.current is not None:  # nothing clear now: keep going the way chosen before
            name = f"{self.current.name} (blocked)"
        else:
            name = "blocked"
        if self.current is not None:
            ref, tangents, v_ref = self.apply(self.current, ref, tangents, v_ref, int(np.flatnonzero(blocked)[0]))
        return name, ref, tangents, v_ref

    def _candidates(self) -> list[Route]:
        """Lateral offsets at the commanded heading, and turned headings with small offsets
        (a turned body fits a gap only near its centre)."""
        c = self.config
        out = [Route(s * a, None) for a in c.lateral_offsets for s in (1.0, -1.0)]
        for h in c.heading_offsets:
            out += [Route(s, sign * h) for sign in (1.0, -1.0) for s in self.turned_offsets]
        return out

    def _choose(self, bounds, ref, tangents, blocked: np.ndarray) -> Route | None:
        """The cheapest route whose shifted reference is clear at the blocked nodes, None if
        none is (cost: |lateral| + heading_cost x the mean turn from the reference heading).
        Hysteresis: a route turned to the current route's side is ``route_hysteresis``
        cheaper, the current route ``route_keep`` more, and it only needs ``d_min -
        route_margin`` (no flicker at the clearance limit). Where no lateral route stays
        clear for ``route_lookahead`` beyond the first blocked node (a wall across the way,
        an opening only a turned body fits), the route is a passage instead
        (:meth:`_passage`), kept while it stays clear."""
        c = self.config
        nodes = np.flatnonzero(blocked)
        if self.current is None and self._dormant is not None:
            self.current, self._anchor, _ = self._dormant  # back into the opening's passage
        self._dormant = None
        if self.current is not None and self.current.passage:
            # a passage is a way through chosen in the world: kept while it stays clear, else
            # another passage (or none: the current one is kept), until the command's own
            # line is clear again (drop)
            kept = self._anchored(bounds, tangents[nodes[0]])
            if kept is not None and first_clear(self.geometry, bounds, self._poses([kept], ref, tangents, nodes, True)[0],
                                                c.d_min - c.passage_tolerance) is not None:
                return kept
            return self._passage(bounds, ref, tangents, nodes)
        routes = list(self.candidates)
        if self.current is not None and self.current not in routes:
            routes.append(self.current)
        poses, turns = self._poses(routes, ref, tangents, nodes)
        cost = np.abs([r.lateral for r in routes]) + c.heading_cost * np.mean(np.abs(turns), axis=1)
        clearance = self._hysteresis(routes, cost, passage=False)
        order = np.argsort(cost, kind="stable")
        best = first_clear(self.geometry, bounds, poses[order], clearance[order])
        route = None if best is None else routes[int(order[best])]
        if not c.passages:
            return route
        lateral = np.array([r.heading is None for r in routes])
        through = self._poses(routes, ref, tangents, nodes, True)[0]
        if route is not None and route.heading is None and first_clear(
                self.geometry, bounds, through[int(order[best])][None], clearance[int(order[best])]) is not None:
            self._anchor = None
            return route
        # no lateral way that stays clear beyond the blocked nodes, and an opening across the
        # way narrower than the unturned body with the clearance a lateral route must keep
        # (d_min + route_margin a side): one only a turned body fits?
        if (not clear_mask(self.geometry, bounds, through[lateral], clearance[lateral]).any()
                and self._narrowest_opening(bounds, ref, tangents, nodes)
                < self._unturned_width() + 2 * (c.d_min + c.route_margin)):
            passage = self._passage(bounds, ref, tangents, nodes)
            if passage is not None:
                return passage
        self._anchor = None
        return route

    def _hysteresis(self, routes: list[Route], cost: np.ndarray, passage: bool) -> np.ndarray:
        """Apply the hysteresis to ``cost`` (in place); returns each route's clearance. A
        passage keeps its side for ``side_commit`` steps with nothing clear on it (a body
        turning one way keeps turning that way)."""
        c = self.config
        clearance = np.full(len(routes), c.d_min + c.route_margin)
        current = self.current
        if current is None:
            return clearance
        side = None if current.heading is None else np.sign(current.heading)
        same = np.array([(r.heading is None) if side is None else (r.heading is not None and np.sign(r.heading) == side)
                         for r in routes])
        cost[same] -= c.route_hysteresis
        if passage and current.passage and self._stuck < c.side_commit:
            clearance[~same] = np.inf
        if current in routes:
            keep = routes.index(current)
            clearance[keep] = c.d_min - c.route_margin
            if current.passage:
                cost[keep] -= c.route_keep
        return clearance

    def _passage(self, bounds, ref, tangents, nodes) -> Route | None:
        """The route through an opening that only a turned body fits: of the turned routes
        (``passage_headings`` from the motion, and square to the box obstacles in reach)
        clear at the blocked nodes and for ``route_lookahead`` beyond, the roomiest (least
        clearance up to ``route_room``, square-to-a-wall ones preferred; the cheapest clear
        one grazes a side and loses its clearance as the body gets there), centred in its
        clear stretch and anchored to the nearest obstacle."""
        c = self.config
        routes = [Route(s, sign * h, 0.0, True) for h in c.passage_headings for sign in (1.0, -1.0)
                  for s in self.turned_offsets]
        routes += self._aligned(bounds, tangents[nodes[0]])
        poses, turns = self._poses(routes, ref, tangents, nodes, True)
        cost = np.abs([r.lateral for r in routes]) + c.heading_cost * (np.mean(np.abs(turns), axis=1)
                                                                        + np.abs([r.direction for r in routes]))
        clearance = self._hysteresis(routes, cost, passage=True)
        ok = np.isfinite(clearance)
        room = np.full(len(routes), -np.inf)
        room[ok] = worst_clearance(self.geometry, bounds, poses[ok], c.d_min + c.route_room)
        fits = room >= clearance
        if not fits.any():
            return None
        room = np.where(fits, room - c.route_room_cost * cost, -np.inf)
        room[[r.direction != 0.0 for r in routes]] += c.aligned_bonus  # square to a wall: the passage's own frame
        best = int(np.argmax(room))
        route = self._centred(routes[best], bounds, ref, tangents, nodes, float(clearance[best]))
        self._anchor = self._anchor_of(route, bounds, ref, tangents, nodes)
        return route

    def _unturned_width(self) -> float:
        """The body's extent [m] across its heading (base-frame y) as it stands now, held
        objects included: its primitives' core vertices plus their radii."""
        lower, upper = self.geometry.extent()
        return float(upper[1] - lower[1])

    def _narrowest_opening(self, bounds, ref, tangents, nodes) -> float:
        """The narrowest opening [m] the reference walks into within ``route_lookahead`` of the
        first blocked node: the least floor-plan distance between two obstacles on either side
        of its line (each wholly on its side, within ``opening_span`` of the line, and reaching
        that stretch of it); inf where no obstacle stands on both sides. Two jambs give their
        doorway's width whatever the wall's angle; an obstacle on one side only, or on the line,
        is one to go round."""
        c = self.config
        first = int(nodes[0])
        t = tangents[first]
        n = np.array([-t[1], t[0]])
        R, centre = bounds.rotations[:, :2, :2], bounds.centres[:, :2]
        half = bounds.half[:, :2]
        corners = centre[:, None] + np.einsum("oij,okj->oki", R, half[:, None] * _CORNERS)  # (O, 4, 2)
        rel = corners - ref[first, :2]
        along, across = rel @ t, rel @ n
        r = bounds.radius
        near = (along.max(axis=1) + r >= 0.0) & (along.min(axis=1) - r <= c.route_lookahead)
        lo, hi = across.min(axis=1) - r, across.max(axis=1) + r
        left = np.flatnonzero(near & (lo > 0.0) & (lo <= c.opening_span))  # wholly on one side, within reach
        right = np.flatnonzero(near & (hi < 0.0) & (hi >= -c.opening_span))
        if not len(left) or not len(right):
            return float("inf")
        gaps = _rectangle_gaps(R[left], centre[left], half[left], corners[left], R[right], centre[right], half[right],
                               corners[right])
        gaps -= r[left][:, None] + r[right][None, :]
        return float(gaps.min())

    def _turn_room(self, tangent) -> float:
        """How much further back [m] than an unturned body a body must stop to turn in place:
        the radius its primitives sweep about the base, less their reach along the motion
        (turning at the last clear node of the unturned body swings its corners into the
        obstacle, and the barrier then wedges it)."""
        geo = self.geometry
        sweep = float(np.max(np.hypot(geo.positions[:, 0], geo.positions[:, 1]) + geo.bounding_radii))
        front = float(np.max(geo.positions[:, :2] @ tangent + geo.bounding_radii))
        return max(sweep - front, 0.0)

    def _anchor_of(self, route: Route, bounds, ref, tangents, nodes) -> tuple:
        """A turned route's line (a point and direction) and heading in the frame of the
        obstacle nearest to the first blocked node: the same passage at the next steps, as
        the robot moves (the reference is re-made from the robot every step)."""
        first = int(nodes[0])
        local = np.einsum("kji,kj->ki", bounds.rotations, ref[first, :3][None] * [1, 1, 0] - bounds.centres * [1, 1, 0])
        k = int(np.argmin(np.linalg.norm(np.maximum(np.abs(local) - bounds.half, 0.0)[:, :2], axis=1) - bounds.radius))
        psi = float(np.arctan2(bounds.rotations[k, 1, 0], bounds.rotations[k, 0, 0]))
        d = float(np.arctan2(tangents[first, 1], tangents[first, 0])) + route.direction
        u = np.array([np.cos(d), np.sin(d)])
        point = route.lateral * np.array([-u[1], u[0]]) - bounds.centres[k, :2]
        cp, sp = np.cos(-psi), np.sin(-psi)
        rot = np.array([[cp, -sp], [sp, cp]])
        return int(bounds.index[k]), rot @ point, d - psi, d + route.heading - psi

    def _anchored(self, bounds, tangent) -> Route | None:
        """The current turned route at this step, from its anchor (None: none, or its
        obstacle is out of reach)."""
        if self.current is None or not self.current.passage or self._anchor is None:
            return None
        obstacle, point, direction, heading = self._anchor
        at = np.flatnonzero(bounds.index == obstacle)
        if not len(at):
            return None
        k = int(at[0])
        psi = float(np.arctan2(bounds.rotations[k, 1, 0], bounds.rotations[k, 0, 0]))
        cp, sp = np.cos(psi), np.sin(psi)
        p = np.array([[cp, -sp], [sp, cp]]) @ point + bounds.centres[k, :2]
        d = direction + psi
        n = np.array([-np.sin(d), np.cos(d)])
        motion = float(np.arctan2(tangent[1], tangent[0]))
        return Route(round(float(n @ p), 4), float(wrap_angle(heading - direction)),
                     round(float(wrap_angle(d - motion)), 4), True)

    def _aligned(self, bounds, tangent) -> list[Route]:
        """Routes square to the nearby box obstacles: the motion along a box's normal (where
        that is within ``aligned_range`` of the commanded motion) and the body turned along
        its sides. An opening in a wall that is not square to the motion fits a body that
        crosses it square, to within a few degrees, not a body turned square to the motion."""
        c = self.config
        R, half = bounds.rotations, bounds.half
        boxes = np.flatnonzero((half > 0).all(axis=1) & (bounds.radius == 0) & (np.abs(R[:, 2, 2]) > 0.999))
        if not len(boxes):
            return []
        motion = float(np.arctan2(tangent[1], tangent[0]))
        side = np.where(half[boxes, 0] >= half[boxes, 1], 0, 1)  # the box's longer side: the wall
        along = np.arctan2(R[boxes, 1, side], R[boxes, 0, side])
        through = wrap_angle(along[:, None] + np.array([0.5, -0.5])[None, :] * np.pi - motion).ravel()
        through = np.unique(np.round(through[np.abs(through) <= c.aligned_range], 3))
        return [Route(s, sign * np.pi / 2, float(d), True) for d in through for sign in (1.0, -1.0)
                for s in self.turned_offsets]

    def _centred(self, route: Route, bounds, ref, tangents, nodes, clearance: float) -> Route:
        """``route`` moved across its motion to the middle of the clear stretch around it
        (``centring_step`` apart, up to ``centring_span`` either way): a body turned to pass
        an opening with centimetres to spare keeps them on both sides, not d_min on one."""
        c = self.config
        offsets = np.arange(-c.centring_span, c.centring_span + 1e-9, c.centring_step)
        trial = [route._replace(lateral=round(route.lateral + float(d), 4)) for d in offsets]
        clear = clear_mask(self.geometry, bounds, self._poses(trial, ref, tangents, nodes, True)[0], clearance)
        mid = int(np.argmin(np.abs(offsets)))
        if not clear[mid]:
            return route
        lo = hi = mid
        while lo > 0 and clear[lo - 1]:
            lo -= 1
        while hi < len(trial) - 1 and clear[hi + 1]:
            hi += 1
        return route._replace(lateral=round(0.5 * (trial[lo].lateral + trial[hi].lateral), 4))

    def _poses(self, routes: list[Route], ref, tangents, nodes, through: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(C, S, 3) the poses each route must keep clear, and (C, S) the yaw it turns the
        reference by there. The poses: (up to 3 of) the blocked nodes, and the reference
        carried on from the first blocked node along the route's motion for
        ``route_lookahead`` every ``route_lookahead_step`` (clear at the blocked nodes alone,
        a turned body may still wedge itself one step further into an opening: the nodes end
        where the horizon does, not where the obstacle does)."""
        c = self.config
        sample = nodes[np.unique(np.linspace(0, len(nodes) - 1, min(3, len(nodes))).round().astype(int))]
        first = int(nodes[0])
        along = np.arange(c.route_lookahead_step, c.route_lookahead + 1e-9, c.route_lookahead_step) if through else np.zeros(0)
        xy = np.vstack([ref[sample, :2], ref[first, :2] + along[:, None] * tangents[first]])  # (S, 2)
        t = np.vstack([tangents[sample], np.repeat(tangents[first][None], len(along), axis=0)])
        yaw = np.concatenate([ref[sample, 2], np.full(len(along), ref[first, 2])])
        d = np.array([r.direction for r in routes])
        cd, sd = np.cos(d)[:, None], np.sin(d)[:, None]
        rx, ry = cd * xy[None, :, 0] - sd * xy[None, :, 1], sd * xy[None, :, 0] + cd * xy[None, :, 1]
        tx, ty = cd * t[None, :, 0] - sd * t[None, :, 1], sd * t[None, :, 0] + cd * t[None, :, 1]
        lateral = np.array([r.lateral for r in routes])[:, None]
        heading = np.array([np.nan if r.heading is None else r.heading for r in routes])[:, None]
        turns = np.where(np.isnan(heading), 0.0, wrap_angle(np.arctan2(ty, tx) + np.nan_to_num(heading) - yaw[None]))
        return np.stack([rx - lateral * ty, ry + lateral * tx, yaw[None] + turns], axis=-1), turns

    def apply(self, r: Route, ref, tangents, v_ref, first: int):
        """The reference (and its motion directions and velocity) shifted by route r: its
        motion turned by the route's direction about the robot, the lateral offset and the
        heading ramped in up to the first blocked node, its progress along the motion held at
        the last clear node: go around first, then go on (the reference is re-made from the
        robot every step, so a lateral route keeps holding until the command's own line is
        clear and the route is dropped). A turned route lets go once the body (heading 0 in
        the start frame) is within ``heading_hold`` of the route's heading there; a body that
        turns inside an opening wedges itself."""
        N = self.config.horizon
        out, v_ref = ref.copy(), v_ref.copy()
        if r.direction != 0.0:
            cd, sd = np.cos(r.direction), np.sin(r.direction)
            turn = np.array([[cd, -sd], [sd, cd]])
            out[:, :2] = ref[:, :2] @ turn.T
            tangents = tangents @ turn.T
            v_ref[:, :2] = v_ref[:, :2] @ turn.T
        if r.passage:
            # through an opening turned sideways: no faster than route_speed along the motion
            speed = float(np.hypot(v_ref[0, 0], v_ref[0, 1]))
            slow = min(1.0, self.config.route_speed / speed) if speed > 1e-9 else 1.0
            if slow < 1.0:
                along = np.einsum("ki,ki->k", tangents, out[:, :2])
                out[:, :2] -= ((1.0 - slow) * along)[:, None] * tangents
                v_ref[:, :2] *= slow
        line = out.copy()  # the progress along the motion is read off the reference before the offset
        ramp = np.minimum(1.0, (np.arange(N) + 1.0) / (first + 1.0))
        normals = np.column_stack([-tangents[:, 1], tangents[:, 0]])
        out[:, :2] += (ramp * r.lateral)[:, None] * normals
        hold = True
        if r.heading is not None:
            yaw = wrap_angle(np.arctan2(tangents[:, 1], tangents[:, 0]) + r.heading - ref[:, 2])
            out[:, 2] += ramp * yaw
            left = abs(float(wrap_angle(out[first, 2])))  # the turn still to make
            hold = left > (self.config.passage_hold if r.passage else self.config.heading_hold)
        if hold:
            limit = float(tangents[first] @ line[first - 1, :2]) if first > 0 else 0.0
            if r.passage:  # room to swing the corners through the turn left
                limit -= self._turn_room(tangents[first]) * min(1.0, left / (np.pi / 2))
            excess = np.maximum(np.einsum("ki,ki->k", tangents[first:], line[first:, :2]) - limit, 0.0)
            out[first:, :2] -= excess[:, None] * tangents[first:]
        return out, tangents, v_ref


_CORNERS = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])


def _point_rectangle(points, R, centre, half) -> np.ndarray:
    """(A, B, 4) distances of every corner of A rectangles (points: (A, 4, 2)) to B rectangles."""
    local = np.einsum("bji,akbj->abki", R, points[:, None] - centre[None, :, None])  # (A, B, 4, 2)
    return np.linalg.norm(np.maximum(np.abs(local) - half[None, :, None], 0.0), axis=-1)


def _rectangle_gaps(Ra, ca, ha, corners_a, Rb, cb, hb, corners_b) -> np.ndarray:
    """(A, B) floor-plan distances between rectangles (0 where they overlap): two disjoint convex
    polygons are nearest at a corner of one of them."""
    return np.minimum(_point_rectangle(corners_a, Rb, cb, hb).min(axis=2),
                      _point_rectangle(corners_b, Ra, ca, ha).min(axis=2).T)


def wrap_angle(a):
    """Angles [rad] wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
