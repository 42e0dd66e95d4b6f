"""The simplified Agility Digit V3: one source of truth for kinematics, inertia and collision.

Every number comes from ``digit_v3_facts.md`` (the OSU ``digit-v3.xml`` model re-tabulated):
joint frames from table T1, masses and inertias from T3 / T3b (rods lumped into the composite
thigh and tarsus), actuators from T4 / T5, gains from section 9 (OSU policy gains), the
standing pose from section 6 (pose A), collision primitives from the mesh envelopes of T7.

Simplifications (facts section 7d): open-chain legs with the shin spring and heel spring
frozen at zero, the tarsus coupled to the knee (``tarsus = -knee``), and the foot actuated
directly in toe pitch / toe roll (a "virtual ankle") instead of the toe-a / toe-b motors.
The model has 20 actuated joints and 2 coupled (mimic) tarsus joints.

Only the left side is written out; the right side follows the mirror rule of the facts:
position y -> -y, quaternion (w, x, y, z) -> (w, -x, y, -z), COM y -> -y,
inertia Ixy and Iyz change sign, joint range [lo, hi] -> [-hi, -lo].
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

SIDES = ("left", "right")
BASE_LINK = "base"


@dataclass(frozen=True)
class BodySpec:
    """A rigid link: mass [kg], COM [m] and inertia about the COM [kg m^2], in its own frame."""

    name: str
    mass: float
    com: tuple[float, float, float]
    inertia: tuple[float, float, float, float, float, float]  # Ixx Iyy Izz Ixy Ixz Iyz


@dataclass(frozen=True)
class JointSpec:
    """A hinge about the child frame's z axis (times ``axis_sign``), placed in the parent frame.

    ``mimic`` names the joint this one copies (with multiplier -1): the tarsus follows the knee.
    Limits in [rad], effort in [N m], velocity in [rad/s], gains kp [N m/rad], kd [N m s/rad].
    """

    name: str
    parent: str
    child: str
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]  # w x y z, child frame in the parent frame
    axis_sign: float
    lower: float
    upper: float
    effort: float = 0.0
    velocity: float = 0.0
    armature: float = 0.0
    damping: float = 0.0
    frictionloss: float = 0.0
    kp: float = 0.0
    kd: float = 0.0
    mimic: str | None = None


GeomKind = Literal["capsule", "box", "sphere"]


@dataclass(frozen=True)
class CollisionSpec:
    """A collision primitive on a link.

    capsule: ``size = (radius, half_length)`` along the local z axis of (pos, quat);
    box: ``size`` = half-extents; sphere: ``size = (radius,)``.
    ``region`` is the body region used in contact reports.
    """

    name: str
    link: str
    kind: GeomKind
    size: tuple[float, ...]
    pos: tuple[float, float, float]
    quat: tuple[float, float, float, float]
    region: str


@dataclass(frozen=True)
class PointSpec:
    """A named point fixed on a link (keypoints, the hand point, camera mounts)."""

    name: str
    link: str
    pos: tuple[float, float, float]


# --------------------------------------------------------------------------------------
# Small helpers for the mirror rule and capsule placement.


def _normalise(q: tuple[float, ...]) -> tuple[float, float, float, float]:
    v = np.asarray(q, dtype=float)
    v = v / np.linalg.norm(v)
    return (float(v[0]), float(v[1]), float(v[2]), float(v[3]))


def _mirror_pos(p):
    return (p[0], -p[1], p[2])


def _mirror_quat(q):
    return (q[0], -q[1], q[2], -q[3])


def _mirror_inertia(i):
    return (i[0], i[1], i[2], -i[3], i[4], -i[5])


def _side_name(side: str, name: str) -> str:
    return f"{side}_{name}"


def capsule_between(p0, p1) -> tuple[tuple[float, float, float], tuple[float, float, float, float], float]:
    """Centre, quaternion (local z along p1 - p0) and half-length of a capsule between two points."""
    p0 = np.asarray(p0, dtype=float)
    p1 = np.asarray(p1, dtype=float)
    axis = p1 - p0
    half = 0.5 * float(np.linalg.norm(axis))
    z = axis / (2.0 * half)
    # Shortest rotation taking e_z to z.
    c = float(z[2])
    if c < -1.0 + 1e-12:
        quat = (0.0, 1.0, 0.0, 0.0)
    else:
        w = np.sqrt(0.5 * (1.0 + c))
        xyz = np.cross([0.0, 0.0, 1.0], z) / (2.0 * w)
        quat = _normalise((w, *xyz))
    centre = 0.5 * (p0 + p1)
    return (float(centre[0]), float(centre[1]), float(centre[2])), quat, half


# --------------------------------------------------------------------------------------
# Bodies (left side; facts T3 and the composites of T3b).

_TORSO = BodySpec(
    BASE_LINK,
    15.028392,
    (0.001636612541, 0.0002001180789, 0.2593064529),
    (0.375905, 0.344193, 0.0987323, -8.77673e-05, 0.00849861, 6.62161e-05),
)

_LEFT_BODIES = (
    BodySpec("hip_roll_link", 0.915088, (-0.001967, 0.000244, 0.031435),
             (0.001017, 0.001148, 0.000766, -3e-06, 1.3e-05, -4e-06)),
    BodySpec("hip_yaw_link", 0.818753, (1e-05, -0.001945, 0.042033),
             (0.001627, 0.001929, 0.00077, -1e-06, 2e-06, 5.3e-05)),
    # thigh = hip-pitch + achilles rod
    BodySpec("thigh_link", 6.422427, (0.059793, -0.006364, -0.036995),
             (0.0274037, 0.0343568, 0.049232, -0.0007265, 0.000502731, 0.00274871)),
    # shin = knee + shin (shin spring frozen at 0, so the shin frame is the knee frame shifted)
    BodySpec("shin_link", 2.122870, (0.125521, 0.048702, 0.001409),
             (0.00389585, 0.0461452, 0.0484917, -0.00225496, 0.000319537, 4.67163e-05)),
    # tarsus = tarsus + heel spring + toe cranks + toe rods
    BodySpec("tarsus_link", 2.002487, (0.091666, -0.034190, 0.000662),
             (0.00218898, 0.0290736, 0.0298172, 0.00305765, -1.38e-06, -2.32888e-05)),
    BodySpec("toe_pitch_link", 0.043881, (-0.000141, 2e-06, 3e-06), (5e-06, 8e-06, 4e-06, 0.0, 0.0, 0.0)),
    BodySpec("foot_link", 0.531283, (9e-06, -0.028084, -0.023204),
             (0.00187, 0.001616, 0.000843, 0.0, 0.0, 0.000566)),
    BodySpec("shoulder_roll_link", 0.535396, (-0.000819, -0.003158, 0.023405),
             (0.000704, 0.00075, 0.000298, 1.4e-05, 1.2e-05, 3.5e-05)),
    BodySpec("shoulder_pitch_link", 1.440357, (-4.2e-05, -0.061882, -0.073788),
             (0.006761, 0.002087, 0.005778, -6e-06, -3e-06, -0.002046)),
    BodySpec("shoulder_yaw_link", 1.065387, (-3e-05, 0.001937, 0.11407),
             (0.006967, 0.007003, 0.000673, -1e-06, -1e-06, -1.5e-05)),
    BodySpec("forearm_link", 0.550582, (0.107996, 0.000521, -0.017765),
             (0.000476, 0.009564, 0.009437, -2.9e-05, 0.001403, 9e-06)),
)

# --------------------------------------------------------------------------------------
# Joints (left side). Frames from T1; ranges in degrees there, radians here.
# Effort/velocity: T5 output-side limits (113 N m for the 80:1 joints, the MJCF value);
# the virtual ankle uses the toe torque/speed envelope of facts 7c.
# kp/kd: OSU policy gains (facts section 9). The virtual ankle's armature, kp and kd are the
# toe-motor values mapped through the toe Jacobian of facts 7c (K_joint = J^-T K_motor J^-1:
# about 1.83x the motor value in pitch and 0.18x in roll), rounded.

_deg = np.deg2rad

# The knee range is cut to keep the coupled tarsus (= -knee) inside its own range
# [-50.3, 71.6] deg: knee in [-71.6, 50.3] deg (the full knee range is [-80, 58.4]).
_LEFT_JOINTS = (
    JointSpec("hip_roll", BASE_LINK, "hip_roll_link", (-0.001, 0.091, 0.0),
              (0.694697, 0.131892, -0.694697, -0.131892), 1.0, _deg(-60), _deg(60),
              113.0, 4.5815, 0.173824, 1.0, 1.0, 80.0, 8.0),
    JointSpec("hip_yaw", "hip_roll_link", "hip_yaw_link", (-0.0505, 0.0, 0.044),
              (0.707107, 0.0, -0.707107, 0.0), 1.0, _deg(-40), _deg(40),
              79.177, 7.3304, 0.0679, 1.0, 1.0, 80.0, 8.0),
    JointSpec("hip_pitch", "hip_yaw_link", "thigh_link", (0.0, 0.004, 0.068),
              (0.270598, 0.270598, -0.653281, 0.653281), -1.0, _deg(-60), _deg(90),
              216.93, 8.5085, 0.120473, 1.0, 0.5, 110.0, 10.0),
    JointSpec("knee", "thigh_link", "shin_link", (0.12, 0.0, 0.0045),
              (0.707107, 0.0, 0.0, -0.707107), 1.0, _deg(-71.6), _deg(50.3),
              231.32, 8.5085, 0.120473, 1.0, 0.5, 140.0, 12.0),
    # knee -> shin offset (0.060677, 0.047406, 0) + shin -> tarsus (0.434759, 0.02, 0)
    JointSpec("tarsus", "shin_link", "tarsus_link", (0.495436, 0.067406, 0.0),
              (0.622515, 0.0, 0.0, 0.782608), 1.0, _deg(-50.3), _deg(71.6),
              0.0, 0.0, 0.0, 0.1, 0.0, mimic="knee"),
    JointSpec("toe_pitch", "tarsus_link", "toe_pitch_link", (0.408, -0.04, 0.0),
              (0.810297, 0.0, 0.0, 0.586019), 1.0, _deg(-44), _deg(34),
              79.9, 12.0, 0.066, 1.0, 1.0, 75.0, 11.0),
    JointSpec("toe_roll", "toe_pitch_link", "foot_link", (0.0, 0.0, 0.0),
              (0.707107, 0.0, 0.707107, 0.0), 1.0, _deg(-37), _deg(33),
              25.3, 38.0, 0.0066, 1.0, 1.0, 20.0, 1.1),
    JointSpec("shoulder_roll", BASE_LINK, "shoulder_roll_link", (-0.001, 0.12, 0.4),
              (0.704416, -0.061628, -0.704416, 0.061628), 1.0, _deg(-75), _deg(75),
              113.0, 4.5815, 0.173824, 2.0, 2.0, 80.0, 9.0),
    JointSpec("shoulder_pitch", "shoulder_roll_link", "shoulder_pitch_link", (-0.00317, -0.011055, 0.0555),
              (0.609264, 0.684584, 0.177045, -0.358884), -1.0, _deg(-145), _deg(145),
              113.0, 4.5815, 0.173824, 2.0, 2.0, 80.0, 9.0),
    JointSpec("shoulder_yaw", "shoulder_pitch_link", "shoulder_yaw_link", (0.0, -0.165, -0.1),
              (0.707107, 0.707107, 0.0, 0.0), 1.0, _deg(-100), _deg(100),
              79.177, 7.3304, 0.0679, 2.0, 2.0, 50.0, 7.0),
    JointSpec("elbow", "shoulder_yaw_link", "forearm_link", (0.0, -0.0385, 0.185),
              (0.69352, 0.69352, -0.13795, 0.13795), 1.0, _deg(-77.5), _deg(77.5),
              113.0, 4.5815, 0.173824, 2.0, 2.0, 80.0, 9.0),
)

# --------------------------------------------------------------------------------------
# Collision primitives (left side), from the mesh envelopes of T7 and the foot box of 4d.

_TORSO_COLLISION = (
    # The torso shell spans z -0.037 .. 0.527 in the base frame; split at z = 0.15 into a chest
    # box and a pelvis box that also covers the hip-roll housings (|y| up to 0.128).
    CollisionSpec("torso", BASE_LINK, "box", (0.123, 0.121, 0.19), (-0.017, 0.0, 0.34), (1.0, 0.0, 0.0, 0.0), "torso"),
    CollisionSpec("pelvis", BASE_LINK, "box", (0.123, 0.13, 0.095), (-0.017, 0.0, 0.055), (1.0, 0.0, 0.0, 0.0), "hips"),
)


def _capsule(name, link, p0, p1, radius, region):
    pos, quat, half = capsule_between(p0, p1)
    return CollisionSpec(name, link, "capsule", (radius, half), pos, quat, region)


_LEFT_COLLISION = (
    _capsule("thigh", "thigh_link", (0.0, 0.0, -0.035), (0.12, 0.0, -0.035), 0.068, "hips"),
    # shin capsule of T7, moved from the shin frame into the knee frame (+ (0.060677, 0.047406, 0))
    _capsule("shin", "shin_link", (-0.009323, 0.047406, -0.01), (0.470677, 0.047406, 0.0), 0.045, "legs"),
    _capsule("tarsus", "tarsus_link", (0.02, -0.028, 0.006), (0.377, -0.042, -0.002), 0.047, "legs"),
    CollisionSpec("foot", "foot_link", "box", (0.04, 0.1175, 0.0115), (0.0, -0.0437, -0.0255),
                  (0.866025, -0.5, 0.0, 0.0), "feet"),
    _capsule("upper_arm", "shoulder_pitch_link", (0.0, -0.012, -0.023), (0.0, -0.14, -0.095), 0.05, "arms"),
    _capsule("elbow_housing", "shoulder_yaw_link", (0.0, -0.02, 0.04), (0.0, -0.025, 0.18), 0.05, "arms"),
    _capsule("forearm", "forearm_link", (0.0, 0.0, 0.01), (0.33, 0.0, -0.055), 0.035, "arms"),
    CollisionSpec("hand", "forearm_link", "sphere", (0.03,), (0.37937, 0.0, -0.061912), (1.0, 0.0, 0.0, 0.0), "hands"),
)

# --------------------------------------------------------------------------------------
# Named points.

HAND_POINT = (0.37937, 0.0, -0.061912)  # centre of the hand sphere, elbow (forearm) frame

_LEFT_POINTS = (
    PointSpec("shoulder", "shoulder_pitch_link", (0.0, 0.0, 0.0)),
    PointSpec("elbow", "forearm_link", (0.0, 0.0, 0.0)),
    PointSpec("hand", "forearm_link", HAND_POINT),
    PointSpec("knee", "shin_link", (0.0, 0.0, 0.0)),
    PointSpec("foot", "foot_link", (0.0, -0.0437, -0.0255)),
)

_TORSO_POINTS = (
    PointSpec("torso_low", BASE_LINK, (0.0, 0.0, 0.05)),
    PointSpec("torso_mid", BASE_LINK, (0.0, 0.0, 0.27)),
    PointSpec("torso_top", BASE_LINK, (0.0, 0.0, 0.49)),
)

# --------------------------------------------------------------------------------------
# Standing pose A (facts section 6, OSU reset), left values; right = negated.
STANDING_HEIGHT = 1.00  # pelvis height above the floor [m]

_LEFT_STANDING = {
    "hip_roll": 0.33302,
    "hip_yaw": -0.02662,
    "hip_pitch": 0.19237,
    "knee": 0.22897,
    "toe_pitch": -0.00353,
    "toe_roll": -0.05550,
    "shoulder_roll": -0.10554,
    "shoulder_pitch": 0.89485,
    "shoulder_yaw": -0.00864,
    "elbow": 0.34478,
}

LEG_JOINTS = ("hip_roll", "hip_yaw", "hip_pitch", "knee", "toe_pitch", "toe_roll")
ARM_JOINTS = ("shoulder_roll", "shoulder_pitch", "shoulder_yaw", "elbow")

#: The 20 actuated joints in Agility's LLAPI order: left leg, right leg, left arm, right arm.
ACTUATED_JOINTS: tuple[str, ...] = tuple(
    [_side_name("left", j) for j in LEG_JOINTS]
    + [_side_name("right", j) for j in LEG_JOINTS]
    + [_side_name("left", j) for j in ARM_JOINTS]
    + [_side_name("right", j) for j in ARM_JOINTS]
)
#: The 8 arm joints of a ``WBCCommand`` (left shoulder roll, pitch, yaw, elbow, then right).
ARM_JOINT_NAMES: tuple[str, ...] = ACTUATED_JOINTS[12:]
LEG_JOINT_NAMES: tuple[str, ...] = ACTUATED_JOINTS[:12]
#: The coupled joints: (tarsus, knee) with tarsus = -knee.
COUPLED_JOINTS: tuple[tuple[str, str], ...] = (("left_tarsus", "left_knee"), ("right_tarsus", "right_knee"))

HAND_FRAMES = ("left_hand", "right_hand")


# --------------------------------------------------------------------------------------
# The assembled robot.


@dataclass(frozen=True)
class RobotSpec:
    bodies: tuple[BodySpec, ...]
    joints: tuple[JointSpec, ...]
    collisions: tuple[CollisionSpec, ...]
    points: tuple[PointSpec, ...]
    standing: dict[str, float]
    standing_height: float

    def joint(self, name: str) -> JointSpec:
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(name)

    def body(self, name: str) -> BodySpec:
        for b in self.bodies:
            if b.name == name:
                return b
        raise KeyError(name)

    @property
    def total_mass(self) -> float:
        return float(sum(b.mass for b in self.bodies))

    def children(self, link: str) -> list[JointSpec]:
        return [j for j in self.joints if j.parent == link]


def _mirror_body(b: BodySpec, side: str) -> BodySpec:
    if side == "left":
        return BodySpec(_side_name(side, b.name), b.mass, b.com, b.inertia)
    return BodySpec(_side_name(side, b.name), b.mass, _mirror_pos(b.com), _mirror_inertia(b.inertia))


def _link(side: str, name: str) -> str:
    return name if name == BASE_LINK else _side_name(side, name)


def _mirror_joint(j: JointSpec, side: str) -> JointSpec:
    pos, quat, lo, hi = j.pos, _normalise(j.quat), j.lower, j.upper
    if side == "right":
        pos, quat, lo, hi = _mirror_pos(pos), _mirror_quat(quat), -hi, -lo
    return JointSpec(
        _side_name(side, j.name), _link(side, j.parent), _link(side, j.child), pos, quat, j.axis_sign,
        float(lo), float(hi), j.effort, j.velocity, j.armature, j.damping, j.frictionloss, j.kp, j.kd,
        None if j.mimic is None else _side_name(side, j.mimic),
    )


def _mirror_collision(c: CollisionSpec, side: str) -> CollisionSpec:
    pos, quat = c.pos, _normalise(c.quat)
    if side == "right":
        pos, quat = _mirror_pos(pos), _mirror_quat(quat)
    return CollisionSpec(_side_name(side, c.name), _link(side, c.link), c.kind, c.size, pos, quat, c.region)


def _mirror_point(p: PointSpec, side: str) -> PointSpec:
    pos = p.pos if side == "left" else _mirror_pos(p.pos)
    return PointSpec(_side_name(side, p.name), _link(side, p.link), pos)


def build_spec() -> RobotSpec:
    """The full (both sides) simplified Digit V3."""
    bodies = [_TORSO] + [_mirror_body(b, s) for s in SIDES for b in _LEFT_BODIES]
    joints = [_mirror_joint(j, s) for s in SIDES for j in _LEFT_JOINTS]
    collisions = list(_TORSO_COLLISION) + [_mirror_collision(c, s) for s in SIDES for c in _LEFT_COLLISION]
    points = list(_TORSO_POINTS) + [_mirror_point(p, s) for s in SIDES for p in _LEFT_POINTS]
    standing = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        for name, value in _LEFT_STANDING.items():
            standing[_side_name(side, name)] = sign * value
    return RobotSpec(tuple(bodies), tuple(joints), tuple(collisions), tuple(points), standing, STANDING_HEIGHT)


SPEC = build_spec()
