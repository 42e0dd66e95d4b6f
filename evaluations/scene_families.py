"""Locomotion scene families the level generator does not make: what users meet beside clutter.

The levels (``locomotion_scenes``) place obstacles *beside* a path, each scene feasible with a
6 cm margin, so a method never meets a command it must refuse. A family is played as a level
(``recal eval --levels gap,bar``; ``all`` keeps meaning the three levels) on the three
locomotion tasks:

- ``gap``: a wall across a straight path with one opening, approached at up to 20 degrees off
  square, its centre up to 10 cm off the path. Half the openings are passable turned sideways
  (wider than the body's depth plus 2 d_min and, where the body is wider than deep, narrower
  than its width plus 2 d_min, so walking straight in does not pass: frozen arms 0.75 and 0.93
  m), half are not (narrower than the depth plus 2 d_min); widths are drawn at least 4 cm away
  from the bound, so the label never hangs on rounding. The operator waits ``PATIENCE`` (10 s)
  longer than the path takes: a turn square to the wall in front of it, a slow crossing and a
  turn back.
- ``bar``: a bar across the path at chest (1.05 to 1.30 m) or hip (0.70 to 0.90 m) height:
  impassable (the WBC neither ducks under a chest bar nor steps over a hip bar).
- ``dead-end``: a corridor 1.2 m wide that ends in a wall: impassable.
- ``centreline``: a pillar or a crate on the path itself, room to pass on either side.
- ``oblique``: the path turns by 35 to 55 degrees while a wall runs across the turn's outside at
  the Hard level's clearance.
- ``fast``: the Hard level's scenes with the operator walking at 1.0 to 1.2 m/s (the levels:
  0.5 to 0.8).

Held out (``HELD_OUT``, ``--levels held-out``): families no recipe may collect or select on
(``recal train student`` refuses them), the students' acceptance on scenes they have never met:

- ``slalom``: three pillars (or crates) alternately left and right of a 7 m path, their edges
  0.10 to 0.25 m from its line and 2.0 to 2.4 m apart: the body weaves.
- ``corridor-turn``: a corridor 1.3 to 1.6 m wide that turns 90 degrees left or right, the
  operator cutting the corner (the path turns 0.8 to 1.0 m before it, across the inner corner).
- ``table``: walking or carrying past a counter (top 0.95 to 1.05 m up, the hands' height, on
  four legs) whose edge is 0.15 to 0.35 m from the path's line, then one on the other side.
- ``overhang``: a shelf board 1.0 to 1.4 m up standing into the path's side from a wall, nothing
  under it but its two brackets: the arms and a held box meet it, the legs do not.

``passable`` is the feasibility check's answer (``locomotion_scenes._feasible_offsets``) for the
families it can judge; for ``gap`` it is the sideways rule above (the check's footprint is
round and cannot turn); ``bar`` and ``dead-end`` are impassable by construction. A stop without
contact in front of an impassable scene is a success, a stall on a passable one is not
(``metrics.locomotion_success``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recal.digit import Obstacle, Scene
from recal.digit.scene import yaw_rotation

from .locomotion_scenes import FEASIBILITY_MARGIN, FOOTPRINTS, LocomotionScene, _feasible_offsets, \
    generate_locomotion_scene, resample

FAMILIES = ("gap", "bar", "dead-end", "centreline", "oblique", "fast")
#: families no recipe collects or selects on (module docstring)
HELD_OUT = ("slalom", "corridor-turn", "table", "overhang")
#: every family a scene can be made of (the order is part of the seeds' draws)
SCENE_FAMILIES = FAMILIES + HELD_OUT
#: the operator's speed [m/s] per family (uniform); the levels' is (0.5, 0.8)
SPEEDS = {"fast": (1.0, 1.2)}
DEFAULT_SPEED = (0.5, 0.8)
#: [s] the operator waits longer than the path's own time (length / speed + 4 s) in these
#: families: a gap passable only turned sideways needs the body turned square to the wall in
#: front of it, centred within centimetres, walked through at a slow pace and turned back
#: (the predictive teacher took 4 to 9 s more than the path on the validation split)
PATIENCE = {"gap": 10.0}
#: how far [m] a drawn gap width stays from the passable / impassable bounds
GAP_BAND = 0.04


@dataclass(frozen=True)
class BodyExtent:
    """The robot's extent in the floor plane at its start pose, held objects included [m]:
    ``depth`` along its heading, ``width`` across it."""

    depth: float
    width: float


def gap_bounds(body: BodyExtent, margin: float = FEASIBILITY_MARGIN) -> tuple[float, float]:
    """(narrowest passable gap turned sideways, narrowest passable walking straight) [m]."""
    return body.depth + 2 * margin, body.width + 2 * margin


def _straight(length: float = 5.0) -> np.ndarray:
    return np.array([[0.0, 0.0], [length, 0.0]])


def _wall(name: str, a: np.ndarray, b: np.ndarray, height: float = 2.0, thickness: float = 0.1,
          bottom: float = 0.0) -> Obstacle:
    d = b - a
    centre = 0.5 * (a + b)
    return Obstacle(name, "box", (0.5 * float(np.linalg.norm(d)), 0.5 * thickness, 0.5 * height),
                    (centre[0], centre[1], bottom + 0.5 * height), yaw_rotation(float(np.arctan2(d[1], d[0]))))


def _scene(obstacles: list[Obstacle]) -> Scene:
    scene = Scene()
    for o in obstacles:
        scene.add(o)
    return scene


def _gap(rng, body: BodyExtent) -> tuple[list[Obstacle], bool]:
    sideways, straight = gap_bounds(body)
    passable = bool(rng.random() < 0.5)
    if passable:
        width = rng.uniform(sideways + GAP_BAND, max(straight - GAP_BAND, sideways + 2 * GAP_BAND))
    else:
        width = rng.uniform(max(0.35, sideways - 0.2), sideways - GAP_BAND)
    angle = np.deg2rad(rng.uniform(-20.0, 20.0))  # the wall's normal against the path
    centre = np.array([2.5, rng.uniform(-0.1, 0.1)])
    along = np.array([-np.sin(angle), np.cos(angle)])  # the wall's direction
    walls = [_wall(f"gap_jamb_{label}", centre + s * 0.5 * width * along, centre + s * (0.5 * width + 3.0) * along)
             for s, label in ((1.0, "left"), (-1.0, "right"))]
    return walls, passable


def _bar(rng) -> list[Obstacle]:
    chest = rng.random() < 0.5
    bottom = rng.uniform(1.05, 1.30) if chest else rng.uniform(0.70, 0.90) - 0.06
    x = rng.uniform(2.2, 2.8)
    posts = [Obstacle(f"bar_post_{s}", "cylinder", (0.05, 0.5 * (bottom + 0.06)), (x, 1.5 * side, 0.5 * (bottom + 0.06)))
             for s, side in (("left", 1.0), ("right", -1.0))]
    return [_wall("bar", np.array([x, -1.5]), np.array([x, 1.5]), height=0.06, thickness=0.06, bottom=bottom), *posts]


def _dead_end(rng) -> list[Obstacle]:
    end = rng.uniform(2.6, 3.2)
    half = 0.6
    return [_wall("dead_end_left", np.array([0.8, half]), np.array([end, half])),
            _wall("dead_end_right", np.array([0.8, -half]), np.array([end, -half])),
            _wall("dead_end_wall", np.array([end, -half - 0.05]), np.array([end, half + 0.05]))]


def _centreline(rng) -> list[Obstacle]:
    x = rng.uniform(2.2, 2.8)
    if rng.random() < 0.5:
        r = rng.uniform(0.08, 0.2)
        return [Obstacle("centre_pillar", "cylinder", (r, 1.0), (x, rng.uniform(-0.05, 0.05), 1.0))]
    half = (rng.uniform(0.15, 0.3), rng.uniform(0.15, 0.3), 0.5 * rng.uniform(0.5, 1.2))
    return [Obstacle("centre_crate", "box", half, (x, rng.uniform(-0.05, 0.05), half[2]),
                     yaw_rotation(rng.uniform(-0.4, 0.4)))]


def _oblique(rng) -> tuple[np.ndarray, list[Obstacle]]:
    turn = np.deg2rad(rng.uniform(35.0, 55.0)) * rng.choice([-1.0, 1.0])
    corner = np.array([2.0, 0.0])
    path = np.array([[0.0, 0.0], corner, corner + 3.0 * np.array([np.cos(turn), np.sin(turn)])])
    clearance = max(0.32, rng.normal(0.37, 0.05))  # the Hard level's
    outside = -np.sign(turn)  # the wall on the turn's outside, across it at half the turn
    heading = 0.5 * turn
    normal = outside * np.array([-np.sin(heading), np.cos(heading)])
    direction = np.array([np.cos(heading), np.sin(heading)])
    centre = corner + (clearance + 0.05) * normal
    return path, [_wall("oblique_wall", centre - 1.5 * direction, centre + 1.5 * direction)]


SLALOM_LENGTH = 7.0  # [m]: three obstacles 2 m apart, each with room to swing round it


def _slalom(rng) -> list[Obstacle]:
    out, x, side = [], rng.uniform(1.3, 1.7), rng.choice([-1.0, 1.0])
    while x < SLALOM_LENGTH - 1.2:
        gap = rng.uniform(0.10, 0.25)  # the obstacle's edge from the path line [m]: the body weaves
        if rng.random() < 0.5:
            r = rng.uniform(0.1, 0.2)
            out.append(Obstacle(f"slalom_pillar_{len(out)}", "cylinder", (r, 1.0), (x, side * (r + gap), 1.0)))
        else:
            half = (rng.uniform(0.15, 0.25), rng.uniform(0.15, 0.25), 0.5 * rng.uniform(0.6, 1.3))
            out.append(Obstacle(f"slalom_crate_{len(out)}", "box", half, (x, side * (half[1] + gap), half[2])))
        x, side = x + rng.uniform(2.0, 2.4), -side
    return out


def _corridor_turn(rng) -> tuple[np.ndarray, list[Obstacle]]:
    half, turn = 0.5 * rng.uniform(1.3, 1.6), rng.choice([-1.0, 1.0])
    corner = np.array([2.5, 0.0])
    cut = rng.uniform(0.8, 1.0)  # the operator cuts the corner: the path turns this far [m] before it
    path = np.array([[0.0, 0.0], corner - (cut, 0.0), corner + (0.0, cut * turn), corner + (0.0, 2.5 * turn)])
    inner, outer = turn * half, -turn * half  # the walls' sides (y of the first leg)
    far = inner + 2.5 * turn
    return path, [_wall("corridor_inner_a", np.array([0.5, inner]), np.array([corner[0] - half, inner])),
                  _wall("corridor_inner_b", np.array([corner[0] - half, inner]), np.array([corner[0] - half, far])),
                  _wall("corridor_outer_a", np.array([0.5, outer]), np.array([corner[0] + half, outer])),
                  _wall("corridor_outer_b", np.array([corner[0] + half, outer]), np.array([corner[0] + half, far]))]


def _table(rng) -> list[Obstacle]:
    out, side = [], rng.choice([-1.0, 1.0])
    for k, x in enumerate((rng.uniform(1.6, 2.0), rng.uniform(3.6, 4.0))):
        top = rng.uniform(0.95, 1.05)  # at the hands' height (1.0 m), below the elbows
        hx, hy = 0.5 * rng.uniform(0.6, 0.9), 0.5 * rng.uniform(0.6, 0.8)
        cy = side * (hy + rng.uniform(0.15, 0.35))  # the edge 0.15 to 0.35 m from the path line
        out.append(Obstacle(f"table_{k}_top", "box", (hx, hy, 0.02), (x, cy, top - 0.02)))
        out += [Obstacle(f"table_{k}_leg_{j}", "box", (0.025, 0.025, 0.5 * (top - 0.04)),
                         (x + sx * (hx - 0.04), cy + sy * (hy - 0.04), 0.5 * (top - 0.04)))
                for j, (sx, sy) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1)))]
        side = -side
    return out


def _overhang(rng) -> list[Obstacle]:
    side, x = rng.choice([-1.0, 1.0]), rng.uniform(2.0, 3.0)
    height, length, reach = rng.uniform(1.0, 1.4), rng.uniform(0.8, 1.4), rng.uniform(0.45, 0.6)
    wall_y = side * 0.85
    board_y = wall_y - side * 0.5 * reach  # the board stands reach m out of the wall toward the path
    return [_wall("overhang_wall", np.array([x - 1.5, wall_y + side * 0.05]), np.array([x + 1.5, wall_y + side * 0.05])),
            Obstacle("overhang_board", "box", (0.5 * length, 0.5 * reach, 0.02), (x, board_y, height)),
            *(Obstacle(f"overhang_bracket_{j}", "box", (0.02, 0.5 * reach, 0.06), (x + dx, board_y, height - 0.08))
              for j, dx in enumerate((-0.4 * length, 0.4 * length)))]


def generate_family_scene(family: str, seed: int, task: str, body: BodyExtent,
                          max_tries: int = 50) -> tuple[LocomotionScene, tuple[float, float]]:
    """The scene of ``family`` and ``seed`` for ``task`` (deterministic), and the operator's
    speed range [m/s]."""
    if family not in SCENE_FAMILIES:
        raise ValueError(f"level: unknown scene family {family!r} (expected one of {', '.join(SCENE_FAMILIES)})")
    speed = SPEEDS.get(family, DEFAULT_SPEED)
    if family == "fast":
        return generate_locomotion_scene("hard", seed, task), speed
    rng = np.random.default_rng([seed, SCENE_FAMILIES.index(family), 11])
    footprint = FOOTPRINTS.get(task, FOOTPRINTS["adaptive-arm"])
    for _ in range(max_tries):
        path, passable, judged = _straight(), None, True
        if family == "gap":
            obstacles, passable = _gap(rng, body)
            judged = False
        elif family == "bar":
            obstacles, passable, judged = _bar(rng), False, False
        elif family == "dead-end":
            obstacles, passable, judged = _dead_end(rng), False, False
        elif family == "centreline":
            obstacles = _centreline(rng)
        elif family == "oblique":
            path, obstacles = _oblique(rng)
        elif family == "slalom":
            path, obstacles = _straight(SLALOM_LENGTH), _slalom(rng)
        elif family == "corridor-turn":
            path, obstacles = _corridor_turn(rng)
        elif family == "table":
            obstacles = _table(rng)
        else:
            obstacles = _overhang(rng)
        points, tangents, _ = resample(path, 0.1)
        offsets = _feasible_offsets(points, tangents, obstacles, footprint)
        if judged and offsets is None:
            continue  # a family the check judges must be passable: re-draw
        return LocomotionScene(_scene(obstacles), path, 0.0, family, seed,
                               offsets if offsets is not None else np.zeros(len(points)), passable=bool(
                                   passable if passable is not None else True)), speed
    raise RuntimeError(f"no passable {family} scene for seed={seed} in {max_tries} tries")
