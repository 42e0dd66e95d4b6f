"""Forward kinematics of the simplified Digit on Pinocchio, in the base (pelvis) frame.

The canonical joint vector of the project is the 20 actuated joints in Agility's LLAPI order
(``ACTUATED_JOINTS``). Pinocchio orders its coordinates by tree traversal and MuJoCo adds the
servoed pelvis and the coupled tarsus joints; this module owns those index maps.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from .model import load_pinocchio
from .spec import ACTUATED_JOINTS, ARM_JOINT_NAMES, HAND_FRAMES, SPEC


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper limits (20,) [rad] of the actuated joints, LLAPI order."""
    lo = np.array([SPEC.joint(n).lower for n in ACTUATED_JOINTS])
    hi = np.array([SPEC.joint(n).upper for n in ACTUATED_JOINTS])
    return lo, hi


def standing_configuration() -> np.ndarray:
    """The default standing pose (facts section 6, pose A), LLAPI order."""
    return np.array([SPEC.standing[n] for n in ACTUATED_JOINTS])


class DigitKinematics:
    """Pinocchio model + data with index maps from the LLAPI joint vector.

    Not thread-safe (one ``pin.Data``); make one per process or per user.
    """

    def __init__(self):
        self.model, self.geometry = load_pinocchio()
        self.data = self.model.createData()
        self.pin_index = np.array([self.model.joints[self.model.getJointId(n)].idx_q for n in ACTUATED_JOINTS])
        self.arm_index = self.pin_index[12:]
        self.hand_frame_ids = tuple(self.model.getFrameId(f, pin.BODY) for f in HAND_FRAMES)
        self.point_frame_ids = {p.name: self.model.getFrameId(p.name, pin.BODY) for p in SPEC.points}
        self._q = np.zeros(self.model.nq)

    def to_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """Pinocchio configuration (nq = 20) from the LLAPI joint vector."""
        out = np.empty(self.model.nq)
        out[self.pin_index] = q
        return out

    def update(self, q: np.ndarray) -> None:
        """Forward kinematics and frame placements for the LLAPI joint vector ``q``."""
        self._q[self.pin_index] = q
        pin.framesForwardKinematics(self.model, self.data, self._q)

    def frame_position(self, frame_id: int) -> np.ndarray:
        return self.data.oMf[frame_id].translation.copy()

    def hand_positions(self, q: np.ndarray | None = None) -> np.ndarray:
        """(2, 3) positions of the left and right hand points in the base frame."""
        if q is not None:
            self.update(q)
        return np.array([self.data.oMf[f].translation for f in self.hand_frame_ids])

    def hand_jacobians(self) -> np.ndarray:
        """(2, 3, 4) translation Jacobians of each hand point w.r.t. its own 4 arm joints.

        Call :meth:`update` first. Columns in ``ARM_JOINT_NAMES`` order of that arm.
        """
        pin.computeJointJacobians(self.model, self.data, self._q)
        out = np.empty((2, 3, 4))
        for k, f in enumerate(self.hand_frame_ids):
            jac = pin.getFrameJacobian(self.model, self.data, f, pin.LOCAL_WORLD_ALIGNED)[:3]
            out[k] = jac[:, self.arm_index[4 * k : 4 * k + 4]]
        return out


ARM_SLICES = {"left": slice(0, 4), "right": slice(4, 8)}
__all__ = [
    "ARM_JOINT_NAMES",
    "ARM_SLICES",
    "DigitKinematics",
    "joint_limits",
    "standing_configuration",
]
