"""The servo simulator reports an arm driven into the torso (the robot's geoms pass through
each other in MuJoCo, so the overlap is found geometrically), and the standing pose reports
none; the end-effector filter, self-collision on by default, keeps the hand out."""

import numpy as np

from recal.digit import DigitSimulator, HandIK, Scene, WBCCommand, standing_configuration
from recal.digit.filters import end_effector_filter
from recal.digit.kinematics import DigitKinematics
from recal.safety import EndEffectorFilterConfig

ARMS = standing_configuration()[12:]




def test_standing_reports_no_self_contact():
    sim = DigitSimulator(Scene())
    for _ in range(20):
        result = sim.step(WBCCommand((0.0, 0.0), 0.0, 1.0, ARMS))
    assert not [c for c in result.collisions if c.obstacle in ("torso", "pelvis")]


def test_an_arm_swung_into_the_torso_is_reported_as_a_collision():
    sim = DigitSimulator(Scene())
    arms = ARMS.copy()
    # left shoulder roll, pitch, yaw, elbow: the forearm swung across the chest
    arms[:4] = (0.14, 0.48, 1.22, -0.96)  # a pose with the left hand 5 cm inside the torso
    arms[4:] = ARMS[4:]
    found = []
    for _ in range(60):
        found += [c for c in sim.step(WBCCommand((0.0, 0.0), 0.0, 1.0, arms)).collisions
                  if c.obstacle in ("torso", "pelvis")]
    assert found and all(c.region in ("arms", "hands") for c in found)


def test_digit_end_effector_filter_keeps_a_hand_target_inside_the_torso_out_of_it():
    """Self-collision on by default: a hand target at the chest is tracked only to the
    clearance; every self pair stays at h >= -1e-4 m."""
    kin = DigitKinematics()
    filt = end_effector_filter(kin, None, EndEffectorFilterConfig(), use_height=False)
    q = kin.to_pinocchio(standing_configuration())
    target = kin.hand_positions(standing_configuration()).copy()
    target[0] = (0.02, 0.0, 0.35)  # the chest
    worst = np.inf
    for _ in range(150):
        result = filt.filter(q, None, target)
        q[filt.arm_q] = result.arm_joint_targets
        worst = min(worst, filt.constants().self_rows.min_barrier())
    assert worst >= -1e-4
    assert np.linalg.norm(result.hand_positions[0] - target[0]) > 0.05
