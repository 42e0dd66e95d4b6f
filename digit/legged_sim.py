"""The legged simulation mode: the full closed-chain Digit V3 walking under ``LeggedWBC``.

``LeggedSimulator`` loads the third-party MJCF from the asset folder (``recal.digit.legged``;
the fast model by default, the one the policy was trained on) and is a ``Simulator``
(:mod:`recal.digit.sim_base`) like ``DigitSimulator``: obstacles from a ``Scene``, held boxes,
the contact report by body region, egocentric sensing and the observation / privileged views.
Unlike the servoed stand-in the robot walks for real and can fall; falls are detected and
reported.

Changes made to the XML when it is loaded, and why:

- Robot collision geoms get this project's contact bits (``ROBOT_CONTYPE/CONAFFINITY``), so
  they touch obstacles and held objects touch obstacles, never the robot itself. The XML's
  explicit ``<pair>`` contacts (feet and toe rods with the floor, feet with each other, arms
  with the torso) are kept. Self-collision by bitmask (``digit-v3.xml``) is dropped.
- The floor touches the robot as the XML says: only through its pairs in the fast model
  (whose geoms otherwise have contype 0, as in training), by bitmask in the mesh model.
- Robot geoms go to group 1 and the floor to group 2, so the depth cameras (group 0) see only
  obstacles. Visual meshes are kept, without contacts.
- Joint damping on the motor joints is set to ``KD`` (the policy's D term).

One control step (50 Hz) = the WBC's set-points held for 40 substeps of 0.5 ms, each running
the actuation model of :mod:`recal.digit.legged` (P term / gear, 3 ms delay, speed-dependent
torque limit).

Model mismatch: the filters plan on the simplified 20-joint Pinocchio model. :meth:`state`
maps the full state onto it (hip, knee and arm motor angles; toe pitch and roll from the
passive toe joints; the shin spring and the closed-chain tarsus are what the simplified model
cannot represent), and :func:`query_mismatch` measures the resulting query-point error.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import mujoco
import numpy as np

from .held_objects import HeldObjects, matrix_to_quat
from .legged import (
    ACTUATION_DELAY_SUBSTEPS,
    KD,
    KP,
    MOTOR_JOINTS,
    PHYSICS_DT,
    RESET_QPOS,
    LeggedState,
    LeggedWBC,
    model_path,
    quat_yaw,
)
from .model import (
    GROUP_FLOOR,
    GROUP_HELD,
    GROUP_OBSTACLE,
    GROUP_ROBOT,
    ROBOT_CONAFFINITY,
    ROBOT_CONTYPE,
    WORLD_CONAFFINITY,
    WORLD_CONTYPE,
    quat_to_matrix,
)
from .queries import BODY_KEYPOINTS, OBJECT_QUERY_SLICES, QUERY_NAMES, query_points
from .scene import Scene
from .sim_base import FLOOR, REGIONS, SimConfig, Simulator, StepResult
from .spec import ACTUATED_JOINTS, HAND_POINT, SPEC
from .types import Contact, Obstacle
from .wbc import BlindWBC, WBCAction

BASE_BODY = "torso/base"

#: Full-model joint of each of the 20 LLAPI joints of the simplified model.
_SIMPLIFIED_TO_FULL = {
    "hip_roll": "leg/hip-roll", "hip_yaw": "leg/hip-yaw", "hip_pitch": "leg/hip-pitch", "knee": "leg/knee",
    "toe_pitch": "leg/toe-pitch", "toe_roll": "leg/toe-roll", "shoulder_roll": "arm/shoulder-roll",
    "shoulder_pitch": "arm/shoulder-pitch", "shoulder_yaw": "arm/shoulder-yaw", "elbow": "arm/elbow",
}
#: Full-model body carrying each simplified link's frame (same frame, by construction of the spec).
_LINK_TO_BODY = {
    "shoulder_pitch_link": "arm/shoulder-pitch", "forearm_link": "arm/elbow", "shin_link": "leg/knee",
    "foot_link": "leg/toe-roll",
}
#: Body regions of the full model's bodies (suffix after "left-leg/" etc.); the torso body is
#: split at z = 0.15 m in the base frame into "torso" above and "hips" below, as the
#: simplified model splits its torso and pelvis boxes. Spheres on the elbow body are "hands".
_BODY_REGION = {
    "hip-roll": "hips", "hip-yaw": "hips", "hip-pitch": "hips", "achilles-rod": "hips",
    "knee": "legs", "shin": "legs", "tarsus": "legs", "heel-spring": "legs", "toe-a": "legs", "toe-b": "legs",
    "toe-a-rod": "legs", "toe-b-rod": "legs", "toe-pitch": "feet", "toe-roll": "feet",
    "shoulder-roll": "arms", "shoulder-pitch": "arms", "shoulder-yaw": "arms", "elbow": "arms",
}
TORSO_HIPS_SPLIT = 0.15  # [m], base-frame height of the torso/pelvis split of spec.py
#: Documented bound on the query-point mismatch between the two models while walking [m].
#: Torso, arm and knee points coincide (same frames, rigid links); the feet differ by the shin
#: spring deflection and the closed-chain tarsus (simplified: tarsus = -knee): measured at
#: most 3.3 cm (mean over keypoints 1.4 mm) walking at 0.5 m/s and turning at 0.5 rad/s.
MISMATCH_BOUND = 0.05


def full_joint_name(llapi_name: str) -> str:
    side, _, joint = llapi_name.partition("_")
    return f"{side}-{_SIMPLIFIED_TO_FULL[joint]}"


def full_body_of_link(link: str) -> str:
    if link == "base":
        return BASE_BODY
    side, _, rest = link.partition("_")
    return f"{side}-{_LINK_TO_BODY[rest]}"


@dataclass(frozen=True)
class LeggedSimConfig(SimConfig):
    """``SimConfig`` at the policy's physics_dt [s], with sensors' ``base_body`` "base" mapped to
    the full model's "torso/base"; fast: the fast MJCF (trained on) or the mesh one;
    fall_height [m] and fall_tilt [rad]: a fall is the base below that height or its z axis
    tilted beyond that angle (walking stays above 0.97 m and within 1.4 deg); held_gravcomp:
    held boxes weightless (as in ``DigitSimulator``) or with their weight."""

    physics_dt: float = PHYSICS_DT
    fast: bool = True
    fall_height: float = 0.7
    fall_tilt: float = 0.6
    held_gravcomp: bool = True


def _obstacle_geom(body, o: Obstacle) -> None:
    kind = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER,
            "sphere": mujoco.mjtGeom.mjGEOM_SPHERE, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE}[o.kind]
    size = np.zeros(3)
    size[: len(o.size)] = o.size
    body.add_geom(name=o.name, type=kind, size=size, pos=o.position, quat=matrix_to_quat(o.rotation),
                  group=GROUP_OBSTACLE, contype=WORLD_CONTYPE, conaffinity=WORLD_CONAFFINITY,
                  rgba=[0.7, 0.5, 0.3, 1.0])


def build_legged_model(path, scene: Scene, held: HeldObjects = HeldObjects(), gravcomp: bool = True) -> mujoco.MjModel:
    """Compile the full Digit of ``path`` in ``scene`` holding ``held`` (see module docstring)."""
    if not scene.floor:
        raise ValueError("scene.floor: the legged simulator needs a floor (the robot walks on it)")
    spec = mujoco.MjSpec.from_file(str(path))
    floor = spec.geom(FLOOR)
    robot = [g for g in spec.geoms if g.name != FLOOR]
    floor_by_bits = any((g.contype & floor.conaffinity) or (floor.contype & g.conaffinity) for g in robot)
    for g in robot:
        g.group = GROUP_ROBOT
        if g.type == mujoco.mjtGeom.mjGEOM_MESH:
            g.contype, g.conaffinity = 0, 0
        else:
            g.contype, g.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
    floor.group = GROUP_FLOOR
    floor.contype, floor.conaffinity = (WORLD_CONTYPE, WORLD_CONAFFINITY) if floor_by_bits else (0, 0)
    for o in scene.obstacles:
        _obstacle_geom(spec.worldbody, o)
    for slot, box in held.boxes().items():
        side = "right" if slot == "right" else "left"
        b = spec.body(f"{side}-arm/elbow").add_body(
            name=f"held_{slot}", pos=np.asarray(HAND_POINT) + np.asarray(box.position), quat=box.quat,
            gravcomp=1.0 if gravcomp else 0.0)
        b.add_geom(name=f"held_{slot}", type=mujoco.mjtGeom.mjGEOM_BOX, size=box.half_extents, mass=box.mass,
                   group=GROUP_HELD, contype=ROBOT_CONTYPE, conaffinity=ROBOT_CONAFFINITY,
                   rgba=[0.2, 0.6, 0.3, 1.0])
    return spec.compile()


class LeggedSimulator(Simulator):
    """The full Digit in a scene, driven by a ``LeggedWBC`` (built from ``assets`` by default).

    ``reset`` places the robot in the XML's loop-closed standing configuration at (x, y, yaw),
    at rest: the z of ``base_pose`` is ignored (that configuration fixes the base at 1.0 m) and
    ``q`` is not supported (the closed-chain legs have no free choice of joint angles).
    ``step`` and ``contacts`` return a ``StepResult``: intended contacts are the feet's and
    the XML's toe-rod pairs' with the floor, and torso contacts below ``TORSO_HIPS_SPLIT``
    count as "hips".
    """

    base_body = BASE_BODY

    def __init__(self, scene: Scene | None = None, held: HeldObjects = HeldObjects(), wbc: BlindWBC | None = None,
                 config: LeggedSimConfig = LeggedSimConfig(), seed: int = 0, assets: str | os.PathLike | None = None):
        self.path = model_path(assets if assets is not None else getattr(wbc, "assets", None), config.fast)
        super().__init__(scene, held, wbc if wbc is not None else LeggedWBC(self.path.parent), config, seed)

    # ---------------------------------------------------------------- model and indices
    def _compile(self, held: HeldObjects) -> mujoco.MjModel:
        return build_legged_model(self.path, self.scene, held, self.config.held_gravcomp)

    def _index(self) -> None:
        m = self.model
        joints = [m.joint(n) for n in MOTOR_JOINTS]
        self.motor_qpos = np.array([int(j.qposadr[0]) for j in joints])
        self.motor_qvel = np.array([int(j.dofadr[0]) for j in joints])
        self.motor_act = np.array([m.actuator(n).id for n in MOTOR_JOINTS])
        self.gear = m.actuator_gear[self.motor_act, 0].copy()
        self.c_max = m.actuator_ctrlrange[self.motor_act, 1].copy()
        no_load = m.actuator_user[self.motor_act, 0] * 2.0 * np.pi / 60.0  # motor-side [rad/s]
        self.w_max = 2.0 * self.c_max / no_load
        m.dof_damping[self.motor_qvel] = KD
        full = [m.joint(full_joint_name(n)) for n in ACTUATED_JOINTS]
        self.joint_qpos = np.array([int(j.qposadr[0]) for j in full])
        self.joint_qvel = np.array([int(j.dofadr[0]) for j in full])
        self.base_id = m.body(BASE_BODY).id
        self._query_bodies = []
        for p in SPEC.points:
            if p.name in BODY_KEYPOINTS:
                self._query_bodies.append((BODY_KEYPOINTS.index(p.name), m.body(full_body_of_link(p.link)).id,
                                           np.asarray(p.pos)))
        self._hand_bodies = {"left_hand": m.body("left-arm/elbow").id, "right_hand": m.body("right-arm/elbow").id}

    def _floor_pair_geoms(self) -> set[int]:
        """Geoms of the XML's explicit ``<pair>`` contacts with the floor (feet and toe rods)."""
        m = self.model
        return {int(g) for a, b in zip(m.pair_geom1, m.pair_geom2) for g in (a, b)
                if self.floor_id in (a, b) and g != self.floor_id}

    def _geom_regions(self) -> np.ndarray:
        """Regions by body (``_BODY_REGION``); only geoms with contact bits or a floor pair."""
        m = self.model
        pair_floor = self._floor_pair_geoms()
        regions = np.full(m.ngeom, -1)
        for i in range(m.ngeom):
            body = m.body(m.geom_bodyid[i]).name
            if body.startswith("held_"):
                region = "held_object"
            elif body == BASE_BODY:
                region = "torso"
            elif "/" in body:
                part = body.split("/", 1)[1]
                region = _BODY_REGION.get(part)
                if part == "elbow" and m.geom_type[i] == mujoco.mjtGeom.mjGEOM_SPHERE:
                    region = "hands"
            else:
                region = None
            if region is not None and m.geom_contype[i] | m.geom_conaffinity[i] | (i in pair_floor):
                regions[i] = REGIONS.index(region)
        return regions

    def _intended_floor_geoms(self) -> frozenset[int]:
        """The feet, and the toe rods the XML pairs with the floor."""
        return super()._intended_floor_geoms() | self._floor_pair_geoms()

    # ---------------------------------------------------------------- episode
    def _check_joints(self, q: np.ndarray | None) -> None:
        if q is not None:
            raise ValueError("q: the legged simulator starts from the XML's loop-closed standing configuration")

    def _place(self, base_pose: np.ndarray, q: np.ndarray | None) -> None:
        self.data.qpos[:] = RESET_QPOS
        self.data.qpos[:2] = base_pose[:2]
        yaw = base_pose[3]
        self.data.qpos[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        self.targets = RESET_QPOS[self.motor_qpos].copy()
        self._delay = np.zeros((ACTUATION_DELAY_SUBSTEPS, len(MOTOR_JOINTS)))
        self._delay_head = 0

    def base_rotation(self) -> np.ndarray:
        return self.data.xmat[self.base_id].reshape(3, 3).copy()

    def state(self) -> LeggedState:
        d = self.data
        quat = d.qpos[3:7]
        yaw = quat_yaw(quat)
        w_world = quat_to_matrix(quat) @ d.qvel[3:6]
        base_pose = np.array([d.qpos[0], d.qpos[1], d.qpos[2], yaw])
        base_vel = np.array([d.qvel[0], d.qvel[1], d.qvel[2], w_world[2]])
        return LeggedState(base_pose, base_vel, d.qpos[self.joint_qpos].copy(), d.qvel[self.joint_qvel].copy(),
                           qpos=d.qpos.copy(), qvel=d.qvel.copy())

    def apply(self, action: WBCAction) -> None:
        """Take the WBC's 20 PD set-points (motor order) for the next control period."""
        targets = np.asarray(action.joint_targets, dtype=float)
        if targets.shape != (len(MOTOR_JOINTS),) or not np.all(np.isfinite(targets)):
            raise ValueError(f"joint_targets: expected 20 finite set-points in motor order, got {targets.shape}")
        self.targets = targets

    def _substep(self) -> None:
        d = self.data
        # P term at the motor: u = KP (target - q) / gear; the D term is joint damping.
        u = KP * (self.targets - d.qpos[self.motor_qpos]) / self.gear
        delayed = self._delay[self._delay_head].copy()
        self._delay[self._delay_head] = u
        self._delay_head = (self._delay_head + 1) % ACTUATION_DELAY_SUBSTEPS
        speed = np.abs(self.gear * d.qvel[self.motor_qvel])
        limit = np.clip(2.0 * self.c_max - self.w_max * speed, 0.0, self.c_max)
        d.ctrl[self.motor_act] = np.clip(delayed, -limit, limit)
        mujoco.mj_step(self.model, d)

    def _base_attitude(self) -> tuple[np.ndarray, np.ndarray]:
        """The floating base's: angular velocity rotated from the base to the world frame."""
        quat = self.data.qpos[3:7]
        return quat_to_matrix(quat) @ self.data.qvel[3:6], quat

    # ---------------------------------------------------------------- falls and contacts
    def tilt(self) -> float:
        """Angle [rad] between the base z axis and the world z axis."""
        return float(np.arccos(np.clip(self.data.xmat[self.base_id][8], -1.0, 1.0)))

    def fallen(self) -> bool:
        return bool(self.data.qpos[2] < self.config.fall_height or self.tilt() > self.config.fall_tilt)

    def _contact_region(self, robot_geom: int, position: np.ndarray) -> str:
        """The torso body's contacts below ``TORSO_HIPS_SPLIT`` (base frame) count as "hips"."""
        region = super()._contact_region(robot_geom, position)
        if region == "torso":
            height = (self.base_rotation().T @ (position - self.data.xpos[self.base_id]))[2]  # base frame [m]
            if height < TORSO_HIPS_SPLIT:
                return "hips"
        return region

    def _step_result(self, collisions: tuple[Contact, ...], foot_contacts: tuple[Contact, ...]) -> StepResult:
        return StepResult(collisions, foot_contacts, self.fallen())

    # ---------------------------------------------------------------- model mismatch
    def full_query_points(self) -> tuple[np.ndarray, np.ndarray]:
        """The 37 query points (base frame) on the full model now, and their mask."""
        d = self.data
        rot = self.base_rotation()
        origin = d.xpos[self.base_id]
        to_base = lambda p_world: (p_world - origin) @ rot
        points = np.zeros((len(QUERY_NAMES), 3))
        mask = np.zeros(len(QUERY_NAMES), dtype=bool)
        for k, body, offset in self._query_bodies:
            points[k] = to_base(d.xpos[body] + d.xmat[body].reshape(3, 3) @ offset)
            mask[k] = True
        for slot, box in self.held.boxes().items():
            body = self._hand_bodies[HeldObjects.hand_of(slot)]
            r = d.xmat[body].reshape(3, 3)
            hand = d.xpos[body] + r @ np.asarray(HAND_POINT)
            points[OBJECT_QUERY_SLICES[slot]] = to_base(hand + box.corners_in_hand() @ r.T)
            mask[OBJECT_QUERY_SLICES[slot]] = True
        return points, mask



def query_mismatch(sim: LeggedSimulator) -> np.ndarray:
    """Per-query distance [m] (37,) between the simplified model's query points at the mapped
    joint state and the full model's at its true state, both in the base frame (0 where masked)."""
    full, mask = sim.full_query_points()
    simple, simple_mask = query_points(sim.kin, sim.joint_positions(), sim.held)
    err = np.linalg.norm(full - simple, axis=1)
    return np.where(mask & simple_mask, err, 0.0)
