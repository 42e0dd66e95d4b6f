"""Procedural reach furniture: cabinets and open shelves in front of a standing robot.

The robot stands at the world origin facing +x with the pelvis at 1.0 m. A furniture unit
(randomised width, depth, height, shelf count, partitions; a cabinet has side and back
panels, an open shelf only a back) stands in front of it. One compartment is the target: its
shelf-clearance gap (between the boards above and below) shrinks with the level. Goals are
sampled inside it for the left hand, the right hand, or both; a goal is kept only if the
hand IK reaches it with the arm clear of the furniture (a collision-free final pose exists).
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from recal.digit import DigitKinematics, HandIK, HeldBox, HeldObjects, Obstacle, Scene, standing_configuration

from .commands import REACH_START_LEFT, REACH_START_RIGHT

#: Target-compartment gap [m] (mean, spread) per level.
GAP = {"easy": (0.50, 0.04), "medium": (0.34, 0.03), "hard": (0.23, 0.015)}
#: How far past the front edge the goals lie [m] (min, max) per level: deeper goals need the
#: forearm inside the compartment too.
DEPTH = {"easy": (0.04, 0.12), "medium": (0.06, 0.16), "hard": (0.10, 0.20)}
BOARD = 0.025  # board and panel thickness [m]
PELVIS_HEIGHT = 1.0


@dataclass(frozen=True)
class ReachScene:
    scene: Scene
    goals: np.ndarray  # (2, 3) left, right hand goals in the base frame (start where not reaching)
    reaching: tuple[bool, bool]  # which hands reach
    held: HeldObjects
    level: str
    seed: int
    gap: float


def _box(name, lo, hi) -> Obstacle:
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    return Obstacle(name, "box", 0.5 * (hi - lo), 0.5 * (hi + lo))


def _furniture(rng: np.random.Generator, gap: float) -> tuple[list[Obstacle], dict]:
    """Boxes of one unit (world frame) and its target compartment."""
    cabinet = bool(rng.random() < 0.5)
    front = rng.uniform(0.36, 0.46)
    depth = rng.uniform(0.30, 0.45)
    width = rng.uniform(0.7, 1.2)
    y0 = rng.uniform(-0.1, 0.1)
    back = front + depth
    # Target compartment: its lower board top between 0.88 and 1.18 m (hands reach it
    # standing or with a small height change).
    target_lo = rng.uniform(0.88, 1.18)
    target_hi = target_lo + gap
    boards = [target_lo - BOARD, target_hi]
    z = target_lo - BOARD
    while z > 0.35:
        z -= rng.uniform(0.3, 0.45) + BOARD
        if z > 0.05:
            boards.append(z)
    z = target_hi
    top = rng.uniform(1.6, 1.95)
    while z + BOARD + 0.3 < top:
        z += BOARD + rng.uniform(0.3, 0.45)
        if z < top:
            boards.append(z)
    height = max(boards) + BOARD
    ylo, yhi = y0 - 0.5 * width, y0 + 0.5 * width
    obstacles = [_box("back", (back, ylo, 0.0), (back + BOARD, yhi, height))]
    if cabinet:
        obstacles.append(_box("side_left", (front, yhi, 0.0), (back, yhi + BOARD, height)))
        obstacles.append(_box("side_right", (front, ylo - BOARD, 0.0), (back, ylo, height)))
    for k, zb in enumerate(sorted(boards)):
        obstacles.append(_box(f"board_{k}", (front, ylo, zb), (back, yhi, zb + BOARD)))
    # Partitions split the target compartment into bays.
    n_part = int(rng.integers(0, 3))
    cuts = np.sort(rng.uniform(ylo + 0.25, yhi - 0.25, size=n_part)) if n_part else np.zeros(0)
    cuts = cuts[np.concatenate([[True], np.diff(cuts) > 0.3])] if n_part else cuts
    for k, yc in enumerate(cuts):
        obstacles.append(_box(f"partition_{k}", (front, yc - 0.5 * BOARD, target_lo), (back, yc + 0.5 * BOARD, target_hi)))
    bays = np.concatenate([[ylo], cuts, [yhi]])
    return obstacles, {"front": front, "back": back, "lo": target_lo, "hi": target_hi, "bays": bays}


def _coal_obstacles(obstacles: list[Obstacle]):
    out = []
    for o in obstacles:
        pos = o.position - np.array([0.0, 0.0, PELVIS_HEIGHT])  # world -> base frame
        out.append((coal.Box(*(2 * o.size)), coal.Transform3s(o.rotation, pos)))
    return out


def arm_clearance(kin: DigitKinematics, q: np.ndarray, obstacles, held: HeldObjects | None = None) -> float:
    """Smallest distance [m] from the arm and hand primitives (and held boxes) to ``obstacles``
    ((coal shape, base-frame transform) pairs) at joints ``q``."""
    model, geom = kin.model, kin.geometry
    data = kin.data
    kin.update(q)
    gdata = geom.createData()
    pin.updateGeometryPlacements(model, data, geom, gdata)
    shapes = []
    for k, obj in enumerate(geom.geometryObjects):
        if any(part in obj.name for part in ("arm", "elbow", "forearm", "hand")):
            m = gdata.oMg[k]
            shapes.append((obj.geometry, coal.Transform3s(m.rotation, m.translation)))
    if held is not None:
        from recal.digit.queries import hand_poses

        poses = hand_poses(kin)
        for slot, box in held.boxes().items():
            r, p = poses[HeldObjects.hand_of(slot)]
            shapes.append((coal.Box(*(2 * np.asarray(box.half_extents))),
                           coal.Transform3s(r @ box.rotation, p + r @ np.asarray(box.position))))
    best = np.inf
    req, res = coal.DistanceRequest(), coal.DistanceResult()
    for shape, tf in shapes:
        for o_shape, o_tf in obstacles:
            res.clear()
            best = min(best, coal.distance(shape, tf, o_shape, o_tf, req, res))
    return float(best)


def generate_reach_scene(level: str, seed: int, held_object: bool = False, max_tries: int = 60,
                         kin: DigitKinematics | None = None) -> ReachScene:
    """A reach scene with at least one reachable, collision-free goal (deterministic in seed)."""
    if level not in GAP:
        raise ValueError(f"level: expected one of {tuple(GAP)}, got {level!r}")
    kin = kin or DigitKinematics()
    ik = HandIK(kin)
    rng = np.random.default_rng([seed, list(GAP).index(level), 11, int(held_object)])
    mean, spread = GAP[level]
    for _ in range(max_tries):
        gap = float(np.clip(rng.normal(mean, spread), mean - 2 * spread, mean + 2 * spread))
        obstacles, target = _furniture(rng, gap)
        held = HeldObjects()
        extents = [np.zeros(3), np.zeros(3)]
        if held_object:
            for k, side in enumerate(("left", "right")):
                he = rng.uniform([0.03, 0.03, 0.03], [0.06, 0.06, 0.07])
                extents[k] = he
                held = held.attach(side, HeldBox.in_hand(tuple(he)))
        mode = rng.choice(["left", "right", "both"])
        reaching = (mode in ("left", "both"), mode in ("right", "both"))
        bays = target["bays"]
        goals = np.stack([REACH_START_LEFT, REACH_START_RIGHT]).astype(float)
        for k, active in enumerate(reaching):
            if not active:
                continue
            side = 1.0 if k == 0 else -1.0
            # A bay on the hand's own side of the body, else the nearest one.
            centres = 0.5 * (bays[:-1] + bays[1:])
            own = [i for i, c in enumerate(centres) if side * c > -0.05] or [int(np.argmax(side * centres))]
            bay = own[int(rng.integers(len(own)))]
            y_lo, y_hi = bays[bay] + 0.08, bays[bay + 1] - 0.08
            y = rng.uniform(min(y_lo, y_hi), max(y_lo, y_hi))
            y = float(np.clip(y, -0.45, 0.45)) if side > 0 else float(np.clip(y, -0.45, 0.45))
            margin_z = 0.045 + extents[k][2]
            z = rng.uniform(target["lo"] + margin_z, max(target["lo"] + margin_z, target["hi"] - margin_z))
            lo_depth, hi_depth = DEPTH[level]
            x = target["front"] + rng.uniform(lo_depth, min(hi_depth, target["back"] - target["front"] - 0.08))
            goals[k] = (x, y, z - PELVIS_HEIGHT)
        # Keep the scene only if a collision-free final pose reaches the goals.
        ik.reset()
        for _ in range(4):
            u = ik.solve(goals)
        q = standing_configuration()
        q[12:] = u
        reached = np.linalg.norm(kin.hand_positions(q) - goals, axis=1)
        if np.any(reached[list(np.flatnonzero(reaching))] > 0.01):
            continue
        if arm_clearance(kin, q, _coal_obstacles(obstacles), held) < 0.01:
            continue
        # The start pose must be clear of the furniture too.
        ik.reset()
        for _ in range(4):
            u0 = ik.solve(np.stack([REACH_START_LEFT, REACH_START_RIGHT]))
        q0 = standing_configuration()
        q0[12:] = u0
        if arm_clearance(kin, q0, _coal_obstacles(obstacles), held) < 0.05:
            continue
        scene = Scene()
        for o in obstacles:
            scene.add(o)
        return ReachScene(scene, goals, reaching, held, level, seed, gap)
    raise RuntimeError(f"no feasible reach scene for level={level} seed={seed}")
