"""The fixed 37-point query layout (DESIGN.md section 4).

Rows 0-12: body keypoints by forward kinematics (3 torso; shoulder, elbow, hand per arm;
both knees, both feet). Rows 13-20: corners of a bimanually carried box. Rows 21-28 and
29-36: corners of the box in the left and in the right hand. Object rows are masked out
(and zero) when that object is not held. All points in the base frame.
"""

from __future__ import annotations

import numpy as np

from .held_objects import SLOTS, HeldObjects
from .kinematics import DigitKinematics

BODY_KEYPOINTS: tuple[str, ...] = (
    "torso_low", "torso_mid", "torso_top",
    "left_shoulder", "left_elbow", "left_hand",
    "right_shoulder", "right_elbow", "right_hand",
    "left_knee", "right_knee", "left_foot", "right_foot",
)
QUERY_NAMES: tuple[str, ...] = BODY_KEYPOINTS + tuple(
    f"{slot}_corner_{k}" for slot in SLOTS for k in range(8)
)
N_BODY_QUERIES = len(BODY_KEYPOINTS)
OBJECT_QUERY_SLICES = {slot: slice(N_BODY_QUERIES + 8 * k, N_BODY_QUERIES + 8 * (k + 1)) for k, slot in enumerate(SLOTS)}

assert len(QUERY_NAMES) == 37


def hand_poses(kin: DigitKinematics) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(rotation, position) of the hand frames in the base frame, after ``kin.update``."""
    out = {}
    for name, fid in zip(("left_hand", "right_hand"), kin.hand_frame_ids):
        m = kin.data.oMf[fid]
        out[name] = (m.rotation.copy(), m.translation.copy())
    return out


def query_points(kin: DigitKinematics, q: np.ndarray, held: HeldObjects | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The 37 query points (37, 3) in the base frame and their mask (37,) for joints ``q``."""
    kin.update(q)
    points = np.zeros((len(QUERY_NAMES), 3))
    mask = np.zeros(len(QUERY_NAMES), dtype=bool)
    for k, name in enumerate(BODY_KEYPOINTS):
        points[k] = kin.data.oMf[kin.point_frame_ids[name]].translation
    mask[:N_BODY_QUERIES] = True
    if held is not None:
        poses = hand_poses(kin)
        for slot, box in held.boxes().items():
            r, p = poses[HeldObjects.hand_of(slot)]
            sl = OBJECT_QUERY_SLICES[slot]
            points[sl] = p + box.corners_in_hand() @ r.T
            mask[sl] = True
    return points, mask
