"""Held objects: a box carried between both hands, or a box in either hand.

A ``HeldBox`` is a cuboid rigidly fixed to a hand frame (``left_hand`` / ``right_hand``: at the
hand-sphere centre, oriented like the forearm). A bimanually carried box is expressed in the
left hand frame. ``HeldObjects`` is immutable: ``attach_*`` and ``detach`` return a new one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from .model import quat_to_matrix
from .types import HELD_OBJECT_DIM

#: Corner sign pattern, fixed order (x fastest): used by the query layout.
CORNER_SIGNS = np.array([[sx, sy, sz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)], dtype=float)
SLOTS = ("bimanual", "left", "right")


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    m = np.asarray(r, dtype=float)
    t = np.trace(m)
    if t > 0:
        s = 2.0 * np.sqrt(1.0 + t)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    return q / np.linalg.norm(q) * (1.0 if q[0] >= 0 else -1.0)


@dataclass(frozen=True)
class HeldBox:
    """A box in a hand frame: centre ``position`` [m], orientation ``quat`` (w x y z),
    ``half_extents`` [m], ``mass`` [kg]."""

    half_extents: tuple[float, float, float]
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quat: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    mass: float = 1.0

    def __post_init__(self):
        he = np.asarray(self.half_extents, dtype=float)
        if he.shape != (3,) or not np.all(np.isfinite(he)) or np.any(he <= 0):
            raise ValueError(f"half_extents: expected 3 positive finite values, got {self.half_extents}")
        pos = np.asarray(self.position, dtype=float)
        if pos.shape != (3,) or not np.all(np.isfinite(pos)):
            raise ValueError(f"position: expected 3 finite values, got {self.position}")
        q = np.asarray(self.quat, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise ValueError(f"quat: expected a non-zero finite quaternion, got {self.quat}")
        if not (np.isfinite(self.mass) and self.mass > 0):
            raise ValueError(f"mass: must be positive, got {self.mass}")
        object.__setattr__(self, "half_extents", tuple(float(x) for x in he))
        object.__setattr__(self, "position", tuple(float(x) for x in pos))
        object.__setattr__(self, "quat", tuple(float(x) for x in q / np.linalg.norm(q)))

    @property
    def rotation(self) -> np.ndarray:
        return quat_to_matrix(self.quat)

    def corners_in_hand(self) -> np.ndarray:
        """(8, 3) corners in the hand frame, ``CORNER_SIGNS`` order."""
        return np.asarray(self.position) + (CORNER_SIGNS * np.asarray(self.half_extents)) @ self.rotation.T

    def row(self) -> np.ndarray:
        """The (11,) observation row: position, quaternion, half-extents, active = 1."""
        return np.concatenate([self.position, self.quat, self.half_extents, [1.0]])

    @staticmethod
    def in_hand(half_extents, reach: float = 0.0) -> "HeldBox":
        """A box gripped at its centre by the hand, shifted ``reach`` [m] along the forearm axis."""
        return HeldBox(half_extents, (float(reach), 0.0, 0.0))


@dataclass(frozen=True)
class HeldObjects:
    """What the robot holds: a bimanual box (left hand frame) and/or one box per hand."""

    bimanual: HeldBox | None = None
    left: HeldBox | None = None
    right: HeldBox | None = None

    def boxes(self) -> dict[str, HeldBox]:
        """Active boxes by slot name."""
        return {s: getattr(self, s) for s in SLOTS if getattr(self, s) is not None}

    def array(self) -> np.ndarray:
        """(3, 11) rows bimanual, left, right; inactive rows are zeros."""
        out = np.zeros((3, HELD_OBJECT_DIM))
        for k, slot in enumerate(SLOTS):
            box = getattr(self, slot)
            if box is not None:
                out[k] = box.row()
        return out

    @staticmethod
    def hand_of(slot: str) -> str:
        """The hand frame a slot is attached to."""
        return "right_hand" if slot == "right" else "left_hand"

    def attach(self, side: str, box: HeldBox) -> "HeldObjects":
        if side not in ("left", "right"):
            raise ValueError(f"side: expected 'left' or 'right', got {side!r}")
        return replace(self, **{side: box})

    def attach_bimanual(self, hand_poses: tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
                        half_extents, mass: float = 2.0, hand_radius: float = 0.03) -> "HeldObjects":
        """Carry a box between the hands, axis-aligned with the base frame.

        ``hand_poses``: ((R_left, p_left), (R_right, p_right)) in the base frame. The box is
        centred between the hands; if ``half_extents[1]`` is None it is sized so its sides
        touch both hand spheres.
        """
        (r_l, p_l), (_, p_r) = hand_poses
        he = list(half_extents)
        if he[1] is None:
            he[1] = 0.5 * abs(p_l[1] - p_r[1]) - hand_radius
        centre = 0.5 * (np.asarray(p_l) + np.asarray(p_r))
        # Box pose in the left hand frame: R_l^T (centre - p_l), R_l^T.
        pos = r_l.T @ (centre - p_l)
        quat = matrix_to_quat(r_l.T)
        return replace(self, bimanual=HeldBox(tuple(he), tuple(pos), tuple(quat), mass))

    def detach(self, slot: str) -> "HeldObjects":
        if slot not in SLOTS:
            raise ValueError(f"slot: expected one of {SLOTS}, got {slot!r}")
        return replace(self, **{slot: None})
