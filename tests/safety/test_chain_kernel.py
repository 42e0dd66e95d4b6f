"""The compiled joint chain reproduces Pinocchio's forward kinematics, or declines."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from recal.digit import load_pinocchio
from recal.safety.chain_kernel import JointChain
from recal.safety.geometry import ProtectedGeometry
from recal.safety.toy_models import planar_arm, toy_humanoid


def _random_q(model: pin.Model, rng: np.random.Generator) -> np.ndarray:
    lo = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -1.0)
    hi = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, 1.0)
    return rng.uniform(np.maximum(lo, -3.0), np.minimum(hi, 3.0))


@pytest.mark.parametrize("robot", ["digit", "toy_humanoid", "planar_arm"])
def test_every_joint_pose_matches_pinocchio(robot):
    """Digit (revolute, unaligned revolute and mimic joints), a humanoid with a prismatic height
    joint, a planar arm: every joint pose equals Pinocchio's at 50 random configurations."""
    model = {"digit": lambda: load_pinocchio()[0], "toy_humanoid": lambda: toy_humanoid(height_joint=True)[0],
             "planar_arm": lambda: planar_arm(3)[0]}[robot]()
    chain = JointChain.from_model(model)
    assert chain is not None
    data = model.createData()
    rng = np.random.default_rng(1)
    for _ in range(50):
        q = _random_q(model, rng)
        pin.forwardKinematics(model, data, q)
        T = chain.poses(q)
        for j in range(model.njoints):
            np.testing.assert_allclose(T[j], data.oMi[j].homogeneous, atol=1e-12)


def test_a_joint_it_cannot_compile_gives_none_and_the_geometry_reads_pinocchio():
    """A spherical joint is not a 1-dof joint: no chain; ProtectedGeometry then reads
    Pinocchio's placements and gives the same primitive poses as a model it can compile."""
    model, gmodel = planar_arm(2)
    assert JointChain.from_model(model) is not None
    ball = pin.Model()
    j = ball.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    ball.appendBodyToJoint(j, pin.Inertia.Random(), pin.SE3.Identity())
    assert JointChain.from_model(ball) is None
    geo = ProtectedGeometry(model, gmodel)
    slow = ProtectedGeometry(model, gmodel)
    slow.chain = None
    rng = np.random.default_rng(2)
    for _ in range(10):
        q = _random_q(model, rng)
        geo.update(q)
        slow.update(q)
        np.testing.assert_allclose(geo.vertices, slow.vertices, atol=1e-12)
        np.testing.assert_allclose(geo.rotations, slow.rotations, atol=1e-12)
        data = model.createData()
        np.testing.assert_allclose(geo.poses_at(q + 0.1, data, 0.05)[2], slow.poses_at(q + 0.1, data, 0.05)[2],
                                   atol=1e-12)


def test_a_wrong_table_is_caught_by_the_check(monkeypatch):
    """The check against Pinocchio is real: with the z axis read flipped, from_model declines."""
    import recal.safety.chain_kernel as chain_kernel

    model = planar_arm(3)[0]
    assert JointChain.from_model(model) is not None
    monkeypatch.setitem(chain_kernel._AXES, "Z", (0.0, 0.0, -1.0))
    assert JointChain.from_model(model) is None


def test_a_checked_chain_is_reused_only_for_the_same_joints():
    model = planar_arm(3)[0]
    first = JointChain.from_model(model)
    assert JointChain.from_model(model) is first                  # same joints: the checked chain
    moved = planar_arm(3)[0]
    placement = moved.jointPlacements[2]
    placement.translation = placement.translation + np.array([0.0, 0.05, 0.0])
    moved.jointPlacements[2] = placement
    other = JointChain.from_model(moved)
    assert other is not None and other is not first               # a changed joint: built and checked anew
    data, q = moved.createData(), np.array([0.3, -0.4, 0.5])
    pin.forwardKinematics(moved, data, q)
    np.testing.assert_allclose(other.poses(q)[3], data.oMi[3].homogeneous, atol=1e-12)
