"""Small programmatic Pinocchio models for tests, examples and benchmarks.

They are robot-agnostic stand-ins: a floating primitive, a planar arm, and a humanoid-like
collision set (torso box, two 4-joint arms of capsules with sphere hands, leg capsules) of
about 20 primitives with the proportions of a full-size humanoid.
"""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin


def _add_geom(gmodel, name, shape, joint, placement=None):
    placement = pin.SE3.Identity() if placement is None else placement
    obj = pin.GeometryObject(name, joint, placement, shape)
    gmodel.addGeometryObject(obj)


def _segment_placement(a, b):
    """SE3 placing a capsule's local z axis from a to b (centre at the midpoint)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    z = b - a
    length = float(np.linalg.norm(z))
    z = z / length
    helper = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return pin.SE3(np.column_stack([x, y, z]), 0.5 * (a + b)), length


def single_primitive(kind: str = "sphere", size=(0.1,)) -> tuple[pin.Model, pin.GeometryModel]:
    """A model with no joints and one primitive at the base origin (a 'floating point' robot
    whose only motion is the base motion). ``kind``: sphere (r,), capsule (r, length), box (sx, sy, sz)."""
    model = pin.Model()
    gmodel = pin.GeometryModel()
    if kind == "sphere":
        shape = coal.Sphere(*size)
    elif kind == "capsule":
        shape = coal.Capsule(*size)
    elif kind == "box":
        shape = coal.Box(*size)
    else:
        raise ValueError(f"kind: unknown primitive '{kind}'")
    _add_geom(gmodel, kind, shape, 0)
    return model, gmodel


def planar_arm(
    n_links: int = 3, link_length: float = 0.25, radius: float = 0.04, spatial: bool = False
) -> tuple[pin.Model, pin.GeometryModel]:
    """A serial arm of capsule links along x with a sphere hand (frame ``hand``).

    Joints ``joint1..n`` are revolute about z (``spatial``: alternating z / y axes).
    """
    model = pin.Model()
    gmodel = pin.GeometryModel()
    parent = 0
    placement = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.5]))
    for k in range(n_links):
        if spatial and k % 2 == 1:
            jtype = pin.JointModelRY()
        else:
            jtype = pin.JointModelRZ()
        j = model.addJoint(parent, jtype, placement, f"joint{k + 1}")
        model.lowerPositionLimit[j - 1] = -2.5
        model.upperPositionLimit[j - 1] = 2.5
        model.velocityLimit[j - 1] = 2.0
        model.appendBodyToJoint(j, pin.Inertia.FromSphere(1.0, 0.05), pin.SE3.Identity())
        model.addFrame(pin.Frame(f"link{k + 1}", j, model.getFrameId(f"joint{k + 1}"), pin.SE3.Identity(), pin.FrameType.BODY))
        pl, length = _segment_placement([0.0, 0, 0], [link_length, 0, 0])
        _add_geom(gmodel, f"link{k + 1}", coal.Capsule(radius, length), j, pl)
        parent = j
        placement = pin.SE3(np.eye(3), np.array([link_length, 0.0, 0.0]))
    hand = pin.SE3(np.eye(3), np.array([link_length, 0.0, 0.0]))
    model.addFrame(pin.Frame("hand", parent, model.getFrameId(f"joint{n_links}"), hand, pin.FrameType.OP_FRAME))
    _add_geom(gmodel, "hand", coal.Sphere(radius * 1.3), parent, hand)
    return model, gmodel


ARM_JOINTS = ("shoulder_roll", "shoulder_pitch", "shoulder_yaw", "elbow")


def toy_humanoid(height_joint: bool = True) -> tuple[pin.Model, pin.GeometryModel]:
    """A humanoid-like collision set in the pelvis (base) frame, about 20 primitives.

    Joints: optional prismatic ``base_height`` (z), then per side ``{left,right}_shoulder_roll,
    _pitch, _yaw, _elbow``; frames ``left_hand`` / ``right_hand``. Geometry: torso box,
    pelvis box, head sphere, per arm 3 capsules (upper arm split in two, forearm) plus a hand
    sphere and an elbow sphere, per leg 3 capsules (thigh, shin, foot) on the base.
    """
    model = pin.Model()
    gmodel = pin.GeometryModel()
    root = 0
    if height_joint:
        root = model.addJoint(0, pin.JointModelPZ(), pin.SE3.Identity(), "base_height")
        model.lowerPositionLimit[0] = -0.3
        model.upperPositionLimit[0] = 0.15
        model.velocityLimit[0] = 0.5
        model.appendBodyToJoint(root, pin.Inertia.FromBox(20.0, 0.3, 0.4, 0.5), pin.SE3.Identity())
    _add_geom(gmodel, "torso", coal.Box(0.24, 0.34, 0.42), root, pin.SE3(np.eye(3), np.array([0.0, 0, 0.25])))
    _add_geom(gmodel, "pelvis", coal.Box(0.2, 0.28, 0.12), root, pin.SE3(np.eye(3), np.array([0.0, 0, 0.0])))
    _add_geom(gmodel, "head", coal.Sphere(0.1), root, pin.SE3(np.eye(3), np.array([0.02, 0, 0.58])))
    for side, sy in (("left", 1.0), ("right", -1.0)):
        placement = pin.SE3(np.eye(3), np.array([0.0, sy * 0.2, 0.42]))
        parent = root
        axes = (pin.JointModelRX(), pin.JointModelRY(), pin.JointModelRZ(), pin.JointModelRY())
        limits = ((-1.3, 1.3), (-2.5, 2.5), (-1.7, 1.7), (-2.3, 0.2))
        js = []
        for name, axis, (lo, hi) in zip(ARM_JOINTS, axes, limits):
            j = model.addJoint(parent, axis, placement, f"{side}_{name}")
            if side == "right" and name in ("shoulder_roll", "shoulder_yaw"):
                lo, hi = -hi, -lo
            model.lowerPositionLimit[model.joints[j].idx_q] = lo
            model.upperPositionLimit[model.joints[j].idx_q] = hi
            model.velocityLimit[model.joints[j].idx_v] = 2.0
            model.appendBodyToJoint(j, pin.Inertia.FromSphere(1.0, 0.05), pin.SE3.Identity())
            js.append(j)
            parent = j
            placement = pin.SE3.Identity()
            if name == "shoulder_yaw":
                placement = pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.28]))
        roll, pitch, yaw, elbow = js
        pl, ln = _segment_placement([0, 0, 0], [0, 0, -0.14])
        _add_geom(gmodel, f"{side}_upper_arm_a", coal.Capsule(0.05, ln), yaw, pl)
        pl, ln = _segment_placement([0, 0, -0.14], [0, 0, -0.28])
        _add_geom(gmodel, f"{side}_upper_arm_b", coal.Capsule(0.045, ln), yaw, pl)
        _add_geom(gmodel, f"{side}_elbow", coal.Sphere(0.05), elbow)
        pl, ln = _segment_placement([0, 0, 0], [0, 0, -0.27])
        _add_geom(gmodel, f"{side}_forearm", coal.Capsule(0.04, ln), elbow, pl)
        hand = pin.SE3(np.eye(3), np.array([0.0, 0.0, -0.3]))
        model.addFrame(pin.Frame(f"{side}_hand", elbow, model.getFrameId(f"{side}_elbow"), hand, pin.FrameType.OP_FRAME))
        _add_geom(gmodel, f"{side}_hand", coal.Sphere(0.05), elbow, hand)
        # legs hang from the base (not from the height joint): what a pelvis-height command does
        # not move in the base frame of a walking robot is the ground, so legs are base-fixed here
        hip = np.array([0.0, sy * 0.1, -0.05])
        knee = np.array([0.03, sy * 0.11, -0.45])
        ankle = np.array([-0.02, sy * 0.11, -0.85])
        toe = np.array([0.15, sy * 0.11, -0.92])
        for part, a, b, r in (("thigh", hip, knee, 0.07), ("shin", knee, ankle, 0.05), ("foot", ankle, toe, 0.04)):
            pl, ln = _segment_placement(a, b)
            _add_geom(gmodel, f"{side}_{part}", coal.Capsule(r, ln), 0, pl)
    return model, gmodel


def toy_humanoid_arm_joints(side: str | None = None) -> list[str]:
    sides = ("left", "right") if side is None else (side,)
    return [f"{s}_{n}" for s in sides for n in ARM_JOINTS]


def neutral_arms(model: pin.Model) -> np.ndarray:
    """A configuration with elbows bent and hands forward at about waist height."""
    q = pin.neutral(model)
    for side, sy in (("left", 1.0), ("right", -1.0)):
        q[model.joints[model.getJointId(f"{side}_shoulder_pitch")].idx_q] = -0.5
        q[model.joints[model.getJointId(f"{side}_shoulder_roll")].idx_q] = sy * 0.15
        q[model.joints[model.getJointId(f"{side}_elbow")].idx_q] = -1.2
    return q
