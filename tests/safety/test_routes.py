"""The route search's pieces that need no simulator: routes square to a wall, and a passage
anchored to an obstacle stays the same line in the world while the robot moves."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest

from recal.digit.collision import protected_geometry
from recal.safety import PredictiveFilterConfig
from recal.safety.obstacles import ObstacleBounds, PrimitiveObstacles
from recal.safety.predictive.routes import Route, RouteSearch, wrap_angle


def _yaw(a: float) -> np.ndarray:
    return pin.utils.rotate("z", a)


def _wall(yaw: float, centre=(2.0, 0.3)) -> PrimitiveObstacles:
    """A wall 3 m long, 10 cm thick, turned ``yaw`` [rad] from square across +x (its long side
    along y when yaw = 0)."""
    placement = pin.SE3(_yaw(yaw), np.array([centre[0], centre[1], 1.0]))
    return PrimitiveObstacles([coal.Box(0.1, 3.0, 2.0)], [placement])


def _in_base(obstacles: PrimitiveObstacles, base_xy, base_yaw) -> PrimitiveObstacles:
    """The same obstacles seen from a base at (base_xy, base_yaw) of the first frame."""
    base = pin.SE3(_yaw(base_yaw), np.array([base_xy[0], base_xy[1], 0.0]))
    placements = [base.inverse() * pin.SE3(tf.getRotation(), tf.getTranslation()) for tf in obstacles.transforms]
    return PrimitiveObstacles(obstacles.shapes, placements)


@pytest.fixture(scope="module")
def search():
    geometry = protected_geometry(None)
    geometry.update(pin.neutral(geometry.model))
    return RouteSearch(geometry, PredictiveFilterConfig())


@pytest.mark.parametrize("tilt_deg", [0.0, 12.0, -20.0])
def test_aligned_routes_cross_a_wall_along_its_normal_with_the_body_along_it(search, tilt_deg):
    tilt = np.deg2rad(tilt_deg)
    bounds = ObstacleBounds(_wall(tilt))
    routes = search._aligned(bounds, np.array([1.0, 0.0]))  # the command's motion: +x
    assert routes and all(r.passage for r in routes)
    directions = {round(r.direction, 3) for r in routes}
    assert directions == {round(tilt, 3)}  # the wall's normal nearest the motion
    for r in routes:
        body = r.direction + r.heading  # the body's heading from the motion: along the wall
        assert abs(abs(wrap_angle(body - tilt)) - np.pi / 2) < 1e-3  # directions are kept to 1 mrad


def test_no_aligned_route_for_a_wall_along_the_motion(search):
    bounds = ObstacleBounds(_wall(np.pi / 2))  # its normal across the motion
    assert search._aligned(bounds, np.array([1.0, 0.0])) == []


def test_an_anchored_passage_is_the_same_line_in_the_world_after_the_robot_moves(search):
    world = _wall(np.deg2rad(10.0))
    route = Route(0.12, np.pi / 2, np.deg2rad(10.0), True)
    ref = np.zeros((15, 3))
    ref[:, 0] = np.linspace(0.1, 1.5, 15)
    tangents = np.tile([1.0, 0.0], (15, 1))
    search.current = route
    search._anchor = search._anchor_of(route, ObstacleBounds(world), ref, tangents, np.array([5]))

    def line(r: Route, base_xy, base_yaw):
        """The route's line (a point on it, its direction) and the body's heading, in the first frame."""
        d = base_yaw + r.direction  # the motion is the base's +x here
        u = np.array([np.cos(d), np.sin(d)])
        c, s = np.cos(base_yaw), np.sin(base_yaw)
        point = np.asarray(base_xy) + np.array([[c, -s], [s, c]]) @ (r.lateral * np.array([-np.sin(r.direction),
                                                                                           np.cos(r.direction)]))
        return point, u, d + r.heading

    p0, u0, h0 = line(route, (0.0, 0.0), 0.0)
    for base_xy, base_yaw in (((0.4, -0.05), 0.3), ((1.1, 0.2), -0.5)):
        moved = search._anchored(ObstacleBounds(_in_base(world, base_xy, base_yaw)), np.array([1.0, 0.0]))
        assert moved is not None and moved.passage
        p, u, h = line(moved, base_xy, base_yaw)
        assert abs(u @ u0) == pytest.approx(1.0, abs=1e-9)             # the same direction
        off = p - p0
        assert abs(u0[0] * off[1] - u0[1] * off[0]) < 1e-3          # through the same points (rounded to 0.1 mm)
        assert abs(wrap_angle(h - h0)) < 1e-3                        # the body turned the same way in the world


def test_route_names_say_each_part():
    assert Route(0.5, None).name == "lateral+0.50"
    assert Route(0.0, np.pi / 2).name == "heading+90"
    assert Route(-0.03, -np.pi / 2, np.deg2rad(8.0), True).name == "heading-90,lateral-0.03,through+8"


def _doorway(width: float, tilt: float = 0.0, x: float = 1.5, offset: float = 0.0) -> PrimitiveObstacles:
    """A wall across +x at ``x`` with one opening ``width`` [m] wide centred ``offset`` off the x axis,
    turned ``tilt`` [rad] from square: two 3 m jambs, 10 cm thick."""
    along = np.array([-np.sin(tilt), np.cos(tilt)])
    centre = np.array([x, offset])
    placements = [pin.SE3(_yaw(tilt), np.array([*(centre + s * (0.5 * width + 1.5) * along), 1.0])) for s in (1.0, -1.0)]
    return PrimitiveObstacles([coal.Box(0.1, 3.0, 2.0), coal.Box(0.1, 3.0, 2.0)], placements)


def _straight_reference(n: int = 30, step: float = 0.05):
    ref = np.zeros((n, 3))
    ref[:, 0] = step * np.arange(1, n + 1)
    return ref, np.tile([1.0, 0.0], (n, 1))


@pytest.mark.parametrize("width, tilt_deg, offset", [(0.8, 0.0, 0.0), (0.82, 15.0, 0.08), (0.6, -20.0, -0.1)])
def test_the_narrowest_opening_is_the_doorway_the_reference_walks_into(search, width, tilt_deg, offset):
    ref, tangents = _straight_reference()
    bounds = ObstacleBounds(_doorway(width, np.deg2rad(tilt_deg), offset=offset))
    opening = search._narrowest_opening(bounds, ref, tangents, np.array([20]))  # first blocked node at x = 1.05 m
    assert opening == pytest.approx(width, abs=1e-9)  # the jambs' distance, whatever the wall's angle
    far = search._narrowest_opening(bounds, ref, tangents, np.array([0]))  # the doorway beyond the lookahead
    assert far == np.inf


def test_no_opening_where_obstacles_stand_on_one_side_or_on_the_line(search):
    ref, tangents = _straight_reference()
    one_side = PrimitiveObstacles([coal.Box(0.4, 0.4, 1.0)], [pin.SE3(np.eye(3), np.array([1.4, 0.5, 0.5]))])
    on_line = PrimitiveObstacles([coal.Cylinder(0.15, 2.0)], [pin.SE3(np.eye(3), np.array([1.4, 0.0, 1.0]))])
    for obstacles in (one_side, on_line):
        assert search._narrowest_opening(ObstacleBounds(obstacles), ref, tangents, np.array([20])) == np.inf
    # a corridor wider than the body is an opening, but no narrower one: lateral routes take it
    corridor = PrimitiveObstacles([coal.Box(3.0, 0.1, 2.0)] * 2, [pin.SE3(np.eye(3), np.array([2.0, s * 0.65, 1.0]))
                                                                    for s in (1.0, -1.0)])
    assert search._narrowest_opening(ObstacleBounds(corridor), ref, tangents, np.array([20])) == pytest.approx(1.2)
    assert search._unturned_width() + 2 * search.config.d_min < 1.2
