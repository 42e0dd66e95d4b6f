"""Digit's safety filters, built one way for every teacher and the shield.

A filter protects Digit's primitives (``protected``: names of ``SPEC.collisions``, all of them
by default) plus the held boxes, grown by ``held_inflation`` [m]. The end-effector filter
moves the eight arm joints (``ARM_JOINT_NAMES``) toward the two hand targets and keeps the
arms near the standing posture; ``use_height`` adds the pelvis height as a virtual decision.
Each filter gets its own :class:`recal.safety.ProtectedGeometry` (a geometry caches the
configuration it was last updated at, and the two filters update at different ones).
The end-effector filter keeps the arms, hands and held boxes ``SELF_CLEARANCE`` from the
torso, pelvis, legs and the other arm by default (:mod:`recal.safety.self_collision`; pairs
touching at the standing pose, adjacent links and held boxes against the arms are excluded).
"""

from __future__ import annotations

import numpy as np

from recal.safety import BaseFilterConfig, BaseVelocityFilter, EndEffectorFilter, EndEffectorFilterConfig
from recal.safety.self_collision import SelfCollisionPairs

from .collision import ALL_GEOMETRY, protected_geometry
from .gait import GaitMotionBound
from .kinematics import DigitKinematics, standing_configuration
from .spec import ARM_JOINT_NAMES

HANDS = ("left_hand", "right_hand")

#: [m] clearance kept between an arm (hand, held box) and the rest of Digit: below the 3 cm
#: obstacle margin, since the standing arms hang about 5 cm beside the torso and hips
SELF_CLEARANCE = 0.01


def base_velocity_filter(kin: DigitKinematics, held: np.ndarray | None, config: BaseFilterConfig,
                         protected: tuple[str, ...] = ALL_GEOMETRY, held_inflation: float = 0.0,
                         gait: bool = True) -> BaseVelocityFilter:
    """The base-velocity CBF filter on Digit's ``protected`` primitives and the held boxes;
    with ``gait``, its legs move relative to the pelvis as the servo WBC's gait moves them
    (:class:`~recal.digit.gait.GaitMotionBound`: the swing foot runs ahead of the base)."""
    geometry = protected_geometry(held, protected, (kin.model, kin.geometry), held_inflation)
    return BaseVelocityFilter(geometry, config, relative_motion=GaitMotionBound(geometry) if gait else None)


def end_effector_filter(kin: DigitKinematics, held: np.ndarray | None, config: EndEffectorFilterConfig,
                        use_height: bool, protected: tuple[str, ...] = ALL_GEOMETRY,
                        held_inflation: float = 0.0, self_collision: bool = True) -> EndEffectorFilter:
    """The differential-IK filter of Digit's arms (and, with ``use_height``, its pelvis height)
    toward the hand targets, protecting ``protected`` and the held boxes; with
    ``self_collision``, also against the rest of the robot (``SELF_CLEARANCE``)."""
    geometry = protected_geometry(held, protected, (kin.model, kin.geometry), held_inflation)
    pairs = SelfCollisionPairs(kin.to_pinocchio(standing_configuration()), SELF_CLEARANCE) if self_collision else None
    return EndEffectorFilter(geometry, list(ARM_JOINT_NAMES), list(HANDS), config=config, use_height=use_height,
                             posture=standing_configuration()[12:], self_collision=pairs)
