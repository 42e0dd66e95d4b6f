"""The legged simulation mode: the full closed-chain Digit V3 walking under ``LeggedWBC``.

``LeggedSimulator`` loads the third-party MJCF from the asset folder (``recal.digit.legged``;
the fast model by default, the one the policy was trained on) and offers the scene API of
``DigitSimulator``: obstacles from a ``Scene``, held boxes, the contact report by body region,
egocentric sensing and the observation / privileged views. Unlike the servoed stand-in the
robot walks for real and can fall; falls are detected and reported.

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
import time
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from .held_objects import HeldObjects, matrix_to_quat
from .kinematics import DigitKinematics
from .legged import (
    ACTUATION_DELAY_SUBSTEPS,
    KD,
    KP,
    MOTOR_JOINTS,
    PHYSICS_DT,
    RESET_QPOS,
    STANDING_ARMS,
    LeggedState,
    LeggedWBC,
    model_path,
    quat_yaw,
    standing_command,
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
from .simulator import REGIONS, Scene, StepResult, check_rates, perceive
from .spec import ACTUATED_JOINTS, HAND_POINT, SPEC
from .types import Contact, Observation, Obstacle, PrivilegedScene, WBCCommand
from .wbc import BlindWBC, WBCAction

BASE_BODY = "torso/base"
FLOOR = "floor"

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
class LeggedSimConfig:
    """control_dt, physics_dt [s]; sensors: a ``SensorConfig`` or None (its ``base_body``
    "base" is mapped to the full model's "torso/base"); fast: the fast MJCF (trained on) or
    the mesh one; fall_height [m] and fall_tilt [rad]: a fall is the base below that height
    or its z axis tilted beyond that angle (walking stays above 0.97 m and within 1.4 deg);
    held_gravcomp: held boxes weightless (as in ``DigitSimulator``) or with their weight."""

    control_dt: float = 0.02
    physics_dt: float = PHYSICS_DT
    sensors: object | None = None
    fast: bool = True
    fall_height: float = 0.7
    fall_tilt: float = 0.6
    held_gravcomp: bool = True

    def __post_init__(self):
        check_rates(self.control_dt, self.physics_dt)


@dataclass(frozen=True)
class LeggedStepResult(StepResult):
    """A ``StepResult`` plus ``fallen``: the fall condition holds at the end of the step."""

    fallen: bool = False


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


class LeggedSimulator:
    """The full Digit in a scene, driven by a ``LeggedWBC`` (built from ``assets`` by default)."""

    def __init__(self, scene: Scene | None = None, held: HeldObjects = HeldObjects(), wbc: BlindWBC | None = None,
                 config: LeggedSimConfig = LeggedSimConfig(), seed: int = 0, assets: str | os.PathLike | None = None):
        self.scene = scene or Scene()
        self.config = config
        self.path = model_path(assets if assets is not None else getattr(wbc, "assets", None), config.fast)
        self.wbc = wbc if wbc is not None else LeggedWBC(self.path.parent)
        if abs(self.wbc.control_dt - config.control_dt) > 1e-12:
            raise ValueError("wbc: its control_dt differs from the simulator's")
        self.kin = DigitKinematics()
        self.rng = np.random.default_rng(seed)
        self._build(held)
        self.reset()

    # ---------------------------------------------------------------- model and indices
    def _build(self, held: HeldObjects) -> None:
        self.held = held
        m = build_legged_model(self.path, self.scene, held, self.config.held_gravcomp)
        m.opt.timestep = self.config.physics_dt
        self.model = m
        self.data = mujoco.MjData(m)
        self.n_substeps = int(round(self.config.control_dt / self.config.physics_dt))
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
        self.llapi_qpos = np.array([int(j.qposadr[0]) for j in full])
        self.llapi_qvel = np.array([int(j.dofadr[0]) for j in full])
        self.base_id = m.body(BASE_BODY).id
        self.floor_id = m.geom(FLOOR).id
        self._classify_geoms()
        self._query_bodies = []
        for p in SPEC.points:
            if p.name in BODY_KEYPOINTS:
                self._query_bodies.append((BODY_KEYPOINTS.index(p.name), m.body(full_body_of_link(p.link)).id,
                                           np.asarray(p.pos)))
        self._hand_bodies = {"left_hand": m.body("left-arm/elbow").id, "right_hand": m.body("right-arm/elbow").id}
        self.sensors = None
        if self.config.sensors is not None:
            from .sensors import EgocentricSensors

            cfg = self.config.sensors
            if cfg.base_body == "base":
                cfg = replace(cfg, base_body=BASE_BODY)
            self.sensors = EgocentricSensors(m, cfg)

    def _classify_geoms(self) -> None:
        m = self.model
        self.geom_region = np.full(m.ngeom, -1)
        self.geom_names = []
        pair_floor = {int(g) for a, b in zip(m.pair_geom1, m.pair_geom2) for g in (a, b)
                      if self.floor_id in (a, b) and g != self.floor_id}
        self.floor_pair_geoms = pair_floor
        for i in range(m.ngeom):
            body = m.body(m.geom_bodyid[i]).name
            self.geom_names.append(m.geom(i).name or f"{body}#{i}")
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
                self.geom_region[i] = REGIONS.index(region)

    def set_held(self, held: HeldObjects) -> None:
        """Attach or detach held objects without resetting the episode (recompiles the model)."""
        qpos, qvel, t, act = self.data.qpos.copy(), self.data.qvel.copy(), self.data.time, self.data.ctrl.copy()
        self._build(held)
        self.data.qpos[:], self.data.qvel[:], self.data.ctrl[:] = qpos, qvel, act
        self.data.time = t
        mujoco.mj_forward(self.model, self.data)

    # ---------------------------------------------------------------- episode
    def reset(self, base_pose=(0.0, 0.0, 1.0, 0.0), q: np.ndarray | None = None, seed: int | None = None) -> None:
        """Place the robot in the XML's loop-closed standing configuration at (x, y, yaw), at rest.

        ``base_pose`` is (x, y, z, yaw) as for ``DigitSimulator``; z is ignored (the standing
        configuration fixes the base at 1.0 m). ``q`` is not supported: the closed-chain legs
        have no free choice of joint angles.
        """
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        if q is not None:
            raise ValueError("q: the legged simulator starts from the XML's loop-closed standing configuration")
        base_pose = np.asarray(base_pose, dtype=float)
        if base_pose.shape != (4,) or not np.all(np.isfinite(base_pose)):
            raise ValueError(f"base_pose: expected 4 finite values (x, y, z, yaw), got {base_pose}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = RESET_QPOS
        self.data.qpos[:2] = base_pose[:2]
        yaw = base_pose[3]
        self.data.qpos[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        mujoco.mj_forward(self.model, self.data)
        self.targets = RESET_QPOS[self.motor_qpos].copy()
        self._delay = np.zeros((ACTUATION_DELAY_SUBSTEPS, len(MOTOR_JOINTS)))
        self._delay_head = 0
        self.wbc.reset(self.state())

    @property
    def time(self) -> float:
        return float(self.data.time)

    def base_rotation(self) -> np.ndarray:
        return self.data.xmat[self.base_id].reshape(3, 3).copy()

    def state(self) -> LeggedState:
        d = self.data
        quat = d.qpos[3:7]
        yaw = quat_yaw(quat)
        w_world = quat_to_matrix(quat) @ d.qvel[3:6]
        base_pose = np.array([d.qpos[0], d.qpos[1], d.qpos[2], yaw])
        base_vel = np.array([d.qvel[0], d.qvel[1], d.qvel[2], w_world[2]])
        return LeggedState(base_pose, base_vel, d.qpos[self.llapi_qpos].copy(), d.qvel[self.llapi_qvel].copy(),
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

    def step(self, command: WBCCommand) -> LeggedStepResult:
        """One control step: the WBC acts on ``command``, then physics runs to the next step."""
        self.apply(self.wbc.act(self.state(), command))
        for _ in range(self.n_substeps):
            self._substep()
        return self.contacts()

    # ---------------------------------------------------------------- falls and contacts
    def tilt(self) -> float:
        """Angle [rad] between the base z axis and the world z axis."""
        return float(np.arccos(np.clip(self.data.xmat[self.base_id][8], -1.0, 1.0)))

    def fallen(self) -> bool:
        return bool(self.data.qpos[2] < self.config.fall_height or self.tilt() > self.config.fall_tilt)

    def contacts(self) -> LeggedStepResult:
        """Robot/held-object contacts with the environment now [N], and the fall flag.

        Foot-floor contacts (and the XML's toe-rod-floor pairs) are intended; robot self-contacts
        are not reported.
        """
        d, m = self.data, self.model
        collisions, feet = [], []
        force = np.zeros(6)
        rot = None
        for i in range(d.ncon):
            con = d.contact[i]
            g1, g2 = con.geom1, con.geom2
            r1, r2 = self.geom_region[g1] >= 0, self.geom_region[g2] >= 0
            if r1 == r2:
                continue  # robot-robot, or neither is the robot
            robot, other = (g1, g2) if r1 else (g2, g1)
            mujoco.mj_contactForce(m, d, i, force)
            region = REGIONS[self.geom_region[robot]]
            if region == "torso":
                rot = self.base_rotation() if rot is None else rot
                if (rot.T @ (con.pos - d.xpos[self.base_id]))[2] < TORSO_HIPS_SPLIT:
                    region = "hips"
            intended = other == self.floor_id and (region == "feet" or robot in self.floor_pair_geoms)
            c = Contact(region, self.geom_names[robot], self.geom_names[other], float(np.linalg.norm(force[:3])),
                        con.pos.copy(), intended)
            (feet if intended else collisions).append(c)
        return LeggedStepResult(tuple(collisions), tuple(feet), self.fallen())

    # ---------------------------------------------------------------- what adapters see
    def joint_positions(self) -> np.ndarray:
        """The 20 joints of the simplified model (LLAPI order) mapped from the full state."""
        return self.data.qpos[self.llapi_qpos].copy()

    def observation(self) -> Observation:
        """The deployable observation, with proprioception mapped to the simplified model."""
        d = self.data
        q = self.joint_positions()
        queries, qmask = query_points(self.kin, q, self.held)
        points, mask = perceive(self.sensors, d, self.rng)
        return Observation(
            joint_pos=q, joint_vel=d.qvel[self.llapi_qvel], base_ang_vel=quat_to_matrix(d.qpos[3:7]) @ d.qvel[3:6],
            base_quat=d.qpos[3:7], points=points, points_mask=mask,
            held_objects=self.held.array(), queries=queries, query_mask=qmask,
        )

    def privileged(self, contacts: StepResult | None = None) -> PrivilegedScene:
        """Exact scene information for teachers."""
        contacts = contacts or self.contacts()
        s = self.state()
        return PrivilegedScene(tuple(self.scene.obstacles), s.base_pose, self.held.array(), contacts.collisions,
                               s.base_vel)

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


# ---------------------------------------------------------------------- measurements

#: Arm poses (``WBCCommand.u`` order: left roll, pitch, yaw, elbow, then right) for tracking runs.
ARM_POSES: dict[str, np.ndarray] = {
    "standing": STANDING_ARMS.copy(),
    # forearms folded up to the chest: hands at about (0.24, +-0.22, 0.25) m in the base frame
    "tucked": np.array([-0.10, 0.90, 0.0, -1.00, 0.10, -0.90, 0.0, 1.00]),
    # forearms forward at pelvis height, hands (0.37, +-0.13, -0.19) m: a carried box's pose
    "box_carry": np.array([0.20, 0.30, 0.0, 0.90, -0.20, -0.30, 0.0, -0.90]),
    # arms stretched forward at chest height, hands (0.57, +-0.23, 0.21) m
    "far_reach": np.array([-0.10, 0.0, 0.0, 0.30, 0.10, 0.0, 0.0, -0.30]),
    # arms raised overhead, hands (0.43, +-0.10, 0.83) m
    "high_reach": np.array([-0.10, -1.00, 0.0, 0.20, 0.10, 1.00, 0.0, -0.20]),
}


def measure_tracking(v=(0.5, 0.0), omega: float = 0.0, arm_pose: str | np.ndarray = "standing", duration: float = 30.0,
                     warmup: float = 3.0, assets=None, sim: LeggedSimulator | None = None, seed: int = 0) -> dict:
    """Walk in free space under a constant command and measure the tracking.

    Means over ``[warmup, duration]`` [s]: ``forward`` and ``lateral`` speed in the base frame
    [m/s], ``turn_rate`` [rad/s]; over the whole run: ``fell``, ``fall_time`` [s] (or None),
    ``min_height`` [m], ``max_tilt`` [rad], ``unintended_contacts`` (control steps with any),
    and the query-point mismatch ``mismatch_max`` / ``mismatch_mean`` [m] (over steps and
    body keypoints).
    """
    sim = sim or LeggedSimulator(assets=assets, seed=seed)
    sim.reset(seed=seed)
    arms = ARM_POSES[arm_pose] if isinstance(arm_pose, str) else np.asarray(arm_pose, dtype=float)
    command = standing_command(v, omega, arms)
    n = int(round(duration / sim.config.control_dt))
    n0 = int(round(warmup / sim.config.control_dt))
    vel, turn, heights, tilts, mism = [], [], [], [], []
    fall_time, unintended = None, 0
    for k in range(n):
        res = sim.step(command)
        s = sim.state()
        c, sn = np.cos(s.base_pose[3]), np.sin(s.base_pose[3])
        if k >= n0:
            vel.append((c * s.base_vel[0] + sn * s.base_vel[1], -sn * s.base_vel[0] + c * s.base_vel[1]))
            turn.append(s.base_vel[3])
        heights.append(s.base_pose[2])
        tilts.append(sim.tilt())
        unintended += bool(res.collisions)
        if k % 5 == 0:
            mism.append(query_mismatch(sim)[: len(BODY_KEYPOINTS)])
        if res.fallen and fall_time is None:
            fall_time = sim.time
            break
    vel = np.array(vel) if vel else np.zeros((1, 2))
    mism = np.array(mism)
    return {
        "forward": float(vel[:, 0].mean()), "lateral": float(vel[:, 1].mean()),
        "turn_rate": float(np.mean(turn)) if turn else 0.0,
        "fell": fall_time is not None, "fall_time": fall_time,
        "min_height": float(np.min(heights)), "max_tilt": float(np.max(tilts)),
        "unintended_contacts": int(unintended),
        "mismatch_max": float(mism.max()), "mismatch_mean": float(mism.mean()),
    }


def bench_legged(n_steps: int = 250, assets=None, seed: int = 0) -> dict:
    """Time the legged control step (WBC inference + 40 physics substeps with the actuation model).

    Walks at 0.5 m/s in free space. Returns ``control_steps_per_s``, ``step_ms`` (mean),
    ``policy_ms`` and ``physics_ms`` (mean per control step) and ``real_time_factor``.
    """
    if not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    sim = LeggedSimulator(assets=assets, seed=seed)
    command = standing_command((0.5, 0.0))
    for _ in range(10):
        sim.step(command)
    t_policy = t_physics = 0.0
    for _ in range(n_steps):
        t0 = time.perf_counter()
        action = sim.wbc.act(sim.state(), command)
        t1 = time.perf_counter()
        sim.apply(action)
        for _ in range(sim.n_substeps):
            sim._substep()
        sim.contacts()
        t2 = time.perf_counter()
        t_policy += t1 - t0
        t_physics += t2 - t1
    step = (t_policy + t_physics) / n_steps
    return {
        "control_steps_per_s": 1.0 / step, "step_ms": 1e3 * step, "policy_ms": 1e3 * t_policy / n_steps,
        "physics_ms": 1e3 * t_physics / n_steps, "real_time_factor": sim.config.control_dt / step,
    }
