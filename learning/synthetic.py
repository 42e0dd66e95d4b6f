"""Synthetic observations, no simulator needed: the inputs of the benchmarks and of the tests.

``synthetic_observation`` is a fresh random cloud each call (an encoder's cost at a given point
count); ``walking_observations`` is a moving view of one fixed scene, the input a cloud memory
needs (a fresh random cloud every step would fill it with new cells).
"""

from __future__ import annotations

import numpy as np

from recal.digit.types import HELD_OBJECT_DIM, Observation


def synthetic_observation(n_points: int = 1024, rng: np.random.Generator | None = None,
                          valid_fraction: float = 0.9) -> Observation:
    """A plausible random Observation (points around the robot, body queries active) for
    benchmarks and tests."""
    rng = rng or np.random.default_rng(0)
    points = rng.uniform([-1.0, -1.0, -1.0], [2.0, 1.0, 1.0], size=(n_points, 3)).astype(np.float32)
    mask = rng.random(n_points) < valid_fraction
    points[~mask] = 0.0
    queries = np.zeros((37, 3))
    queries[:13] = rng.uniform([-0.2, -0.4, -1.0], [0.4, 0.4, 0.6], size=(13, 3))
    qmask = np.zeros(37, dtype=bool)
    qmask[:13] = True
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    return Observation(rng.normal(0, 0.3, 20), rng.normal(0, 0.1, 20), rng.normal(0, 0.05, 3), quat,
                       points, mask, np.zeros((3, HELD_OBJECT_DIM)), queries, qmask)


def walking_observations(n_points: int = 1024, steps: int = 64, speed: float = 0.5, turn: float = 0.2,
                         dt: float = 0.02, seed: int = 0) -> list[Observation]:
    """Observations of one static random scene (pillars and boards, 20 000 surface points)
    seen from a base walking at ``speed`` [m/s] and turning at ``turn`` [rad/s]: the points in
    front of it (0.1 to 3 m ahead, a 87 deg wide view) in the base frame, ``n_points`` of them at
    most. A moving view of a fixed world, which a cloud memory thins as a real one (a fresh random
    cloud every step would fill it with new cells)."""
    rng = np.random.default_rng(seed)
    world = np.concatenate([
        rng.uniform([0.0, -2.0, -0.9], [6.0, 2.0, 0.6], size=(10_000, 3)).round(1),   # a lattice of posts
        rng.uniform([0.0, -2.0, -0.2], [6.0, 2.0, -0.2], size=(10_000, 3)),          # a board
    ])
    base = synthetic_observation(n_points, rng)
    out, x, y, yaw = [], 0.0, 0.0, 0.0
    for _ in range(steps):
        c, s = np.cos(yaw), np.sin(yaw)
        rel = world - [x, y, 0.0]
        local = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]])
        view = local[(local[:, 0] > 0.1) & (local[:, 0] < 3.0) & (np.abs(local[:, 1]) < 0.95 * local[:, 0])]
        view = view[rng.permutation(len(view))[:n_points]]
        points = np.zeros((n_points, 3), np.float32)
        mask = np.zeros(n_points, dtype=bool)
        points[:len(view)], mask[:len(view)] = view, True
        quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
        out.append(Observation(base.joint_pos, base.joint_vel, base.base_ang_vel, quat, points, mask,
                               base.held_objects, base.queries, base.query_mask))
        x, y, yaw = x + c * speed * dt, y + s * speed * dt, yaw + turn * dt
    return out
