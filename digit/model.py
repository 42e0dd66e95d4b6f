"""Emit the Digit spec as URDF (for Pinocchio) and MJCF (for MuJoCo), and load both.

Both texts come from :data:`recal.digit.spec.SPEC`, so the two models share every frame,
mass, limit and collision primitive. The Pinocchio model is fixed-base: its root is the
pelvis ("base"), the frame all queries and filters work in. The MuJoCo model carries the
pelvis on four servoed joints (``base_x``, ``base_y``, ``base_z`` slides in the world, then
``base_yaw``), which the reference blind WBC drives.
"""

from __future__ import annotations

from functools import lru_cache

import coal
import mujoco
import numpy as np
import pinocchio as pin

from .spec import ACTUATED_JOINTS, BASE_LINK, SPEC, CollisionSpec, JointSpec, RobotSpec

#: Geom groups in the MuJoCo model (used to exclude the robot from ray casting).
GROUP_OBSTACLE, GROUP_ROBOT, GROUP_FLOOR, GROUP_HELD = 0, 1, 2, 3
#: Contact filtering: the robot (and what it holds) touches the environment, never itself.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 2, 1
WORLD_CONTYPE, WORLD_CONAFFINITY = 1, 2

BASE_JOINTS = ("base_x", "base_y", "base_z", "base_yaw")


def _f(x: float) -> str:
    return repr(float(x))


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rpy(q) -> np.ndarray:
    return pin.rpy.matrixToRpy(quat_to_matrix(q))


def _inertia_matrix(i) -> np.ndarray:
    ixx, iyy, izz, ixy, ixz, iyz = i
    return np.array([[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]])


# --------------------------------------------------------------------------------------
# URDF


def _urdf_collisions(c: CollisionSpec) -> list[str]:
    """URDF collision elements of one primitive.

    urdfdom has no capsule, so a capsule is written as its exact decomposition: a cylinder
    plus a sphere at each end (``<name>``, ``<name>_cap0``, ``<name>_cap1``).
    """
    rpy = _vec(_rpy(c.quat))
    if c.kind == "box":
        shapes = [(c.name, c.pos, f'<box size="{_vec(2 * np.asarray(c.size))}"/>')]
    elif c.kind == "sphere":
        shapes = [(c.name, c.pos, f'<sphere radius="{_f(c.size[0])}"/>')]
    else:
        radius, half = c.size
        axis = quat_to_matrix(c.quat)[:, 2]
        centre = np.asarray(c.pos, dtype=float)
        shapes = [
            (c.name, c.pos, f'<cylinder radius="{_f(radius)}" length="{_f(2 * half)}"/>'),
            (f"{c.name}_cap0", centre - half * axis, f'<sphere radius="{_f(radius)}"/>'),
            (f"{c.name}_cap1", centre + half * axis, f'<sphere radius="{_f(radius)}"/>'),
        ]
    lines = []
    for name, pos, geometry in shapes:
        lines.append(f'    <collision name="{name}">')
        lines.append(f'      <origin xyz="{_vec(pos)}" rpy="{rpy}"/>')
        lines.append(f"      <geometry>{geometry}</geometry>")
        lines.append("    </collision>")
    return lines


def _urdf(spec: RobotSpec) -> str:
    lines = ['<?xml version="1.0"?>', '<robot name="digit_v3_simplified">']
    for b in spec.bodies:
        ixx, iyy, izz, ixy, ixz, iyz = b.inertia
        lines.append(f'  <link name="{b.name}">')
        lines.append("    <inertial>")
        lines.append(f'      <origin xyz="{_vec(b.com)}" rpy="0 0 0"/>')
        lines.append(f'      <mass value="{_f(b.mass)}"/>')
        lines.append(
            f'      <inertia ixx="{_f(ixx)}" iyy="{_f(iyy)}" izz="{_f(izz)}" '
            f'ixy="{_f(ixy)}" ixz="{_f(ixz)}" iyz="{_f(iyz)}"/>'
        )
        lines.append("    </inertial>")
        for c in spec.collisions:
            if c.link == b.name:
                lines.extend(_urdf_collisions(c))
        lines.append("  </link>")
    for j in spec.joints:
        lines.append(f'  <joint name="{j.name}" type="revolute">')
        lines.append(f'    <parent link="{j.parent}"/>')
        lines.append(f'    <child link="{j.child}"/>')
        lines.append(f'    <origin xyz="{_vec(j.pos)}" rpy="{_vec(_rpy(j.quat))}"/>')
        lines.append(f'    <axis xyz="0 0 {_f(j.axis_sign)}"/>')
        lines.append(
            f'    <limit lower="{_f(j.lower)}" upper="{_f(j.upper)}" '
            f'effort="{_f(j.effort)}" velocity="{_f(j.velocity)}"/>'
        )
        lines.append(f'    <dynamics damping="{_f(j.damping)}" friction="{_f(j.frictionloss)}"/>')
        if j.mimic is not None:
            lines.append(f'    <mimic joint="{j.mimic}" multiplier="-1.0" offset="0.0"/>')
        lines.append("  </joint>")
    # Named points as massless frames on fixed joints.
    for p in spec.points:
        lines.append(f'  <link name="{p.name}"/>')
        lines.append(f'  <joint name="{p.name}_fixed" type="fixed">')
        lines.append(f'    <parent link="{p.link}"/>')
        lines.append(f'    <child link="{p.name}"/>')
        lines.append(f'    <origin xyz="{_vec(p.pos)}" rpy="0 0 0"/>')
        lines.append("  </joint>")
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


@lru_cache(maxsize=1)
def urdf() -> str:
    """The URDF text of the simplified Digit V3 (fixed base at the pelvis, mimic tarsus joints)."""
    return _urdf(SPEC)


# --------------------------------------------------------------------------------------
# MJCF


def _mjcf_geom(c: CollisionSpec, indent: str) -> str:
    size = _vec(c.size)
    return (
        f'{indent}<geom name="{c.name}" type="{c.kind}" size="{size}" pos="{_vec(c.pos)}" '
        f'quat="{_vec(c.quat)}" class="robot"/>'
    )


def _mjcf_body(spec: RobotSpec, joint: JointSpec, indent: str, out: list[str], attachments: dict[str, list[str]]) -> None:
    b = spec.body(joint.child)
    # gravcomp + actuatorgravcomp: the WBC supplies gravity feed-forward through the actuators
    # (a real controller does), still bounded by their force limits.
    out.append(f'{indent}<body name="{b.name}" pos="{_vec(joint.pos)}" quat="{_vec(joint.quat)}" gravcomp="1">')
    inner = indent + "  "
    out.append(
        f'{inner}<joint name="{joint.name}" type="hinge" axis="0 0 {_f(joint.axis_sign)}" '
        f'range="{_f(joint.lower)} {_f(joint.upper)}" armature="{_f(joint.armature)}" '
        f'damping="{_f(joint.damping)}" frictionloss="{_f(joint.frictionloss)}" actuatorgravcomp="true"/>'
    )
    out.append(f'{inner}<inertial pos="{_vec(b.com)}" mass="{_f(b.mass)}" fullinertia="{_vec(b.inertia)}"/>')
    for c in spec.collisions:
        if c.link == b.name:
            out.append(_mjcf_geom(c, inner))
    for p in spec.points:
        if p.link == b.name:
            out.append(f'{inner}<site name="{p.name}" pos="{_vec(p.pos)}" size="0.01"/>')
    for extra in attachments.get(b.name, ()):
        out.append(inner + extra)
    for child in spec.children(b.name):
        _mjcf_body(spec, child, inner, out, attachments)
    out.append(f"{indent}</body>")


# Servo of the pelvis (the stand-in for a learned locomotion controller). Why these numbers:
# velocity loops of 600 N s/m and 150 N m s/rad on a 48 kg robot give a mechanical time
# constant under 0.1 s, so the commanded lag of the WBC (0.25 s) dominates; force limits of
# 400 N / 120 N m are what a walking humanoid can push with through its feet.
BASE_SERVO = {
    "xy_kv": 600.0,
    "xy_force": 400.0,
    "yaw_kv": 150.0,
    "yaw_torque": 120.0,
    "z_kp": 20000.0,
    "z_kv": 1500.0,
    "z_force": 1500.0,
}


def _mjcf(spec: RobotSpec, world: list[str] = (), attachments: dict[str, list[str]] | None = None) -> str:
    """MJCF text; ``world`` lines go into the worldbody, ``attachments[link]`` into that link's body."""
    attachments = attachments or {}
    s = BASE_SERVO
    out = [
        '<mujoco model="digit_v3_simplified">',
        '  <compiler angle="radian" autolimits="true"/>',
        '  <option timestep="0.002" integrator="implicitfast"/>',
        "  <default>",
        '    <default class="robot">',
        f'      <geom group="1" contype="{ROBOT_CONTYPE}" conaffinity="{ROBOT_CONAFFINITY}" '
        'condim="3" friction="0.8 0.02 0.001" rgba="0.35 0.4 0.5 1"/>',
        "    </default>",
        "  </default>",
        "  <worldbody>",
        f'    <body name="{BASE_LINK}" pos="0 0 0" gravcomp="1">',
        '      <joint name="base_x" type="slide" axis="1 0 0" damping="0" actuatorgravcomp="true"/>',
        '      <joint name="base_y" type="slide" axis="0 1 0" damping="0" actuatorgravcomp="true"/>',
        '      <joint name="base_z" type="slide" axis="0 0 1" damping="0" actuatorgravcomp="true"/>',
        '      <joint name="base_yaw" type="hinge" axis="0 0 1" damping="0" actuatorgravcomp="true"/>',
    ]
    torso = spec.body(BASE_LINK)
    out.append(f'      <inertial pos="{_vec(torso.com)}" mass="{_f(torso.mass)}" fullinertia="{_vec(torso.inertia)}"/>')
    for c in spec.collisions:
        if c.link == BASE_LINK:
            out.append(_mjcf_geom(c, "      "))
    for p in spec.points:
        if p.link == BASE_LINK:
            out.append(f'      <site name="{p.name}" pos="{_vec(p.pos)}" size="0.01"/>')
    for child in spec.children(BASE_LINK):
        _mjcf_body(spec, child, "      ", out, attachments)
    out.append("    </body>")
    out.extend("    " + line for line in world)
    out.append("  </worldbody>")
    out.append("  <equality>")
    for j in spec.joints:
        if j.mimic is not None:
            # tarsus = -knee (facts 7b); polycoef maps q2 to q1: q1 = 0 - 1 * q2.
            out.append(f'    <joint name="{j.name}_coupling" joint1="{j.name}" joint2="{j.mimic}" polycoef="0 -1 0 0 0"/>')
    out.append("  </equality>")
    out.append("  <actuator>")
    out.append(f'    <velocity name="base_x" joint="base_x" kv="{_f(s["xy_kv"])}" forcerange="{-s["xy_force"]} {s["xy_force"]}"/>')
    out.append(f'    <velocity name="base_y" joint="base_y" kv="{_f(s["xy_kv"])}" forcerange="{-s["xy_force"]} {s["xy_force"]}"/>')
    out.append(
        f'    <position name="base_z" joint="base_z" kp="{_f(s["z_kp"])}" kv="{_f(s["z_kv"])}" '
        f'forcerange="{-s["z_force"]} {s["z_force"]}"/>'
    )
    out.append(f'    <velocity name="base_yaw" joint="base_yaw" kv="{_f(s["yaw_kv"])}" forcerange="{-s["yaw_torque"]} {s["yaw_torque"]}"/>')
    for name in ACTUATED_JOINTS:
        j = spec.joint(name)
        out.append(
            f'    <position name="{j.name}" joint="{j.name}" kp="{_f(j.kp)}" kv="{_f(j.kd)}" '
            f'forcerange="{_f(-j.effort)} {_f(j.effort)}"/>'
        )
    out.append("  </actuator>")
    out.append("</mujoco>")
    return "\n".join(out) + "\n"


@lru_cache(maxsize=1)
def mjcf() -> str:
    """The MJCF text of the simplified Digit V3 alone (servoed pelvis, 20 PD actuators, no floor)."""
    return _mjcf(SPEC)


def scene_mjcf(world: list[str], attachments: dict[str, list[str]] | None = None) -> str:
    """The robot MJCF with extra worldbody elements (floor, obstacles) and link attachments
    (held objects). Used by the simulator; ``mjcf()`` is this with nothing added."""
    return _mjcf(SPEC, list(world), attachments)


# --------------------------------------------------------------------------------------
# Loaders


def _coal_shape(c: CollisionSpec):
    if c.kind == "box":
        return coal.Box(*(2.0 * np.asarray(c.size)))
    if c.kind == "sphere":
        return coal.Sphere(c.size[0])
    return coal.Capsule(c.size[0], 2.0 * c.size[1])


def geometry_model(model: pin.Model, spec: RobotSpec = SPEC) -> pin.GeometryModel:
    """A Coal geometry model with the spec's collision primitives, attached to ``model``'s frames."""
    geom = pin.GeometryModel()
    for c in spec.collisions:
        frame_id = model.getFrameId(c.link)
        frame = model.frames[frame_id]
        placement = frame.placement * pin.SE3(quat_to_matrix(c.quat), np.asarray(c.pos, dtype=float))
        obj = pin.GeometryObject(c.name, frame.parentJoint, frame_id, placement, _coal_shape(c))
        geom.addGeometryObject(obj)
    return geom


def load_pinocchio() -> tuple[pin.Model, pin.GeometryModel]:
    """The fixed-base Pinocchio model (nq = nv = 20, tarsus joints as mimics) and its Coal geometry."""
    model = pin.buildModelFromXML(urdf(), mimic=True)
    return model, geometry_model(model)


def load_mujoco() -> mujoco.MjModel:
    """The MuJoCo model of the robot alone: servoed pelvis joints, 20 PD actuators, no floor."""
    return mujoco.MjModel.from_xml_string(mjcf())
