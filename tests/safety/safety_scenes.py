"""Shared helpers for the safety tests: exact planar kinematics and small scenes."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin

from recal.safety import PrimitiveObstacles, ProtectedGeometry
from recal.safety.toy_models import toy_humanoid


def se2_step(pose: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
    """Exact SE(2) integration of a constant body twist u = (v_x, v_y, omega) over dt."""
    x, y, yaw = pose
    th = u[2] * dt
    if abs(th) > 1e-12:
        a, b = np.sin(th) / th, (1.0 - np.cos(th)) / th
    else:
        a, b = 1.0 - th * th / 6.0, th / 2.0
    dxb = dt * (a * u[0] - b * u[1])
    dyb = dt * (b * u[0] + a * u[1])
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([x + c * dxb - s * dyb, y + s * dxb + c * dyb, yaw + th])


def world_to_base(obstacles, pose):
    """Obstacles given in the world, seen from a base at pose (x, y, yaw)."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    t = np.array([pose[0], pose[1], 0.0])
    return obstacles.transformed(R.T, -R.T @ t)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def random_shape(rng: np.random.Generator, kind: str | None = None):
    kind = kind or rng.choice(["box", "sphere", "capsule"])
    if kind == "box":
        return coal.Box(*rng.uniform(0.05, 0.5, 3))
    if kind == "sphere":
        return coal.Sphere(rng.uniform(0.03, 0.25))
    return coal.Capsule(rng.uniform(0.03, 0.15), rng.uniform(0.05, 0.5))


def random_obstacles(rng, n, centre_radius=(0.4, 1.2), z=(-0.2, 0.2)):
    shapes, placements = [], []
    for _ in range(n):
        r = rng.uniform(*centre_radius)
        a = rng.uniform(-np.pi, np.pi)
        T = np.eye(4)
        T[:3, :3] = random_rotation(rng)
        T[:3, 3] = [r * np.cos(a), r * np.sin(a), rng.uniform(*z)]
        shapes.append(random_shape(rng))
        placements.append(T)
    return PrimitiveObstacles(shapes, placements)




def safe_start(rng: np.random.Generator, nq: int, is_safe, tries: int = 10, bound: float = 2.0):
    """A configuration uniform in [-bound, bound]^nq with ``is_safe(q)``, or None after ``tries``."""
    for _ in range(tries):
        q = rng.uniform(-bound, bound, nq)
        if is_safe(q):
            return q
    return None


def surface_points(rng, n, centre, normal, extent, noise):
    """n noisy points on a square patch of side 2*extent through centre, facing normal."""
    normal = normal / np.linalg.norm(normal)
    a = np.cross(normal, [0.0, 0.0, 1.0] if abs(normal[2]) < 0.9 else [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-extent, extent, (n, 2))
    return centre + uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0.0, noise, (n, 3))


def cloud_scene(rng, around: np.ndarray, reach: float):
    """Walls (noisy planar patches) and clutter (a few loose points) around a point."""
    parts = []
    for _ in range(int(rng.integers(1, 3))):
        direction = rng.normal(size=3)
        direction[2] *= 0.3
        direction /= np.linalg.norm(direction)
        centre = around + direction * rng.uniform(0.3, reach)
        parts.append(surface_points(rng, int(rng.integers(40, 150)), centre, -direction, rng.uniform(0.1, 0.5),
                                     rng.choice([0.0, 0.003])))
    parts.append(around + rng.uniform(-reach, reach, (int(rng.integers(0, 20)), 3)))
    return np.vstack(parts)


def points_to_base(points_world, pose):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (points_world - np.array([pose[0], pose[1], 0.0])) @ R


def humanoid_geometry(held_box: bool):
    """The toy humanoid with a height joint (model, geometry), with a box held in the left hand
    (named "box") if ``held_box``: the batched filters' test robots."""
    model, gmodel = toy_humanoid(height_joint=True)
    geo = ProtectedGeometry(model, gmodel)
    if held_box:
        geo.attach_box("box", "left_hand", (0.15, 0.2, 0.1), pin.SE3(np.eye(3), np.array([0.1, -0.15, 0.0])))
    return model, geo
