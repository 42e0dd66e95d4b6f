"""MuJoCo simulation of Digit in a scene: obstacles, the floor, held objects, contacts, sensing.

One control step (50 Hz) = the WBC's action held over ``physics_dt`` substeps (500 Hz).
Contacts are real MuJoCo contacts with real forces: a collision stalls or deflects the robot.
Foot-floor contacts are intended and reported apart from collisions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from .held_objects import HeldObjects
from .kinematics import DigitKinematics, joint_limits, standing_configuration
from .model import (
    BASE_JOINTS,
    GROUP_FLOOR,
    GROUP_HELD,
    GROUP_OBSTACLE,
    ROBOT_CONAFFINITY,
    ROBOT_CONTYPE,
    WORLD_CONAFFINITY,
    WORLD_CONTYPE,
    _vec,
    scene_mjcf,
)
from .queries import query_points
from .spec import ACTUATED_JOINTS, HAND_POINT, SPEC
from .types import Contact, Observation, Obstacle, PrivilegedScene, WBCCommand
from .wbc import BlindWBC, RobotState, ServoWBC, WBCAction
from .held_objects import matrix_to_quat

REGIONS = ("torso", "hips", "arms", "hands", "legs", "feet", "held_object")


def yaw_rotation(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass
class Scene:
    """Static obstacles (world frame) and whether there is a floor. Build it, then simulate it."""

    obstacles: list[Obstacle] = field(default_factory=list)
    floor: bool = True

    def add(self, obstacle: Obstacle) -> Obstacle:
        if any(o.name == obstacle.name for o in self.obstacles):
            raise ValueError(f"name: obstacle {obstacle.name!r} already in the scene")
        self.obstacles.append(obstacle)
        return obstacle

    def add_box(self, name: str, half_extents, position, yaw: float = 0.0) -> Obstacle:
        return self.add(Obstacle(name, "box", half_extents, position, yaw_rotation(yaw)))

    def add_cylinder(self, name: str, radius: float, half_height: float, position) -> Obstacle:
        return self.add(Obstacle(name, "cylinder", (radius, half_height), position))

    def add_wall(self, name: str, start, end, height: float, thickness: float = 0.1, bottom: float = 0.0) -> Obstacle:
        """A vertical wall between two floor points (x, y), from ``bottom`` up to ``bottom + height``."""
        start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        d = end - start
        length = float(np.linalg.norm(d))
        if length <= 0:
            raise ValueError("end: wall start and end coincide")
        centre = 0.5 * (start + end)
        return self.add_box(name, (0.5 * length, 0.5 * thickness, 0.5 * height),
                            (centre[0], centre[1], bottom + 0.5 * height), float(np.arctan2(d[1], d[0])))


def perceive(sensors, data: mujoco.MjData, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The egocentric cloud (N, 3) float32 and its mask, or empty arrays without sensors."""
    if sensors is None:
        return np.zeros((0, 3), np.float32), np.zeros(0, bool)
    cloud = sensors.sense(data, rng)
    return cloud.points, cloud.mask


def check_rates(control_dt: float, physics_dt: float) -> None:
    """Raise ValueError unless the control period is a whole number of physics steps."""
    if not (0 < physics_dt <= control_dt):
        raise ValueError("physics_dt: must be positive and at most control_dt")
    n = control_dt / physics_dt
    if abs(n - round(n)) > 1e-9:
        raise ValueError("control_dt: must be a whole multiple of physics_dt")


@dataclass(frozen=True)
class SimConfig:
    """control_dt and physics_dt [s]; sensors: a ``SensorConfig`` or None for no perception."""

    control_dt: float = 0.02
    physics_dt: float = 0.002
    sensors: object | None = None

    def __post_init__(self):
        check_rates(self.control_dt, self.physics_dt)


@dataclass(frozen=True)
class StepResult:
    """Contacts at the end of a control step: unintended ``collisions`` and intended foot-floor."""

    collisions: tuple[Contact, ...]
    foot_contacts: tuple[Contact, ...]


def _obstacle_geom(o: Obstacle) -> str:
    kind = {"box": "box", "cylinder": "cylinder", "sphere": "sphere", "capsule": "capsule"}[o.kind]
    return (
        f'<geom name="{o.name}" type="{kind}" size="{_vec(o.size)}" pos="{_vec(o.position)}" '
        f'quat="{_vec(matrix_to_quat(o.rotation))}" group="{GROUP_OBSTACLE}" contype="{WORLD_CONTYPE}" '
        f'conaffinity="{WORLD_CONAFFINITY}" rgba="0.7 0.5 0.3 1"/>'
    )


def _held_body(slot: str, box) -> tuple[str, str]:
    link = "right_forearm_link" if slot == "right" else "left_forearm_link"
    pos = np.asarray(HAND_POINT) + np.asarray(box.position)
    text = (
        f'<body name="held_{slot}" pos="{_vec(pos)}" quat="{_vec(box.quat)}" gravcomp="1">'
        f'<geom name="held_{slot}" type="box" size="{_vec(box.half_extents)}" mass="{box.mass!r}" '
        f'group="{GROUP_HELD}" contype="{ROBOT_CONTYPE}" conaffinity="{ROBOT_CONAFFINITY}" rgba="0.2 0.6 0.3 1"/>'
        "</body>"
    )
    return link, text


def build_model(scene: Scene, held: HeldObjects = HeldObjects()) -> mujoco.MjModel:
    """Compile the MuJoCo model of the robot in ``scene`` holding ``held``."""
    world = []
    if scene.floor:
        world.append(
            f'<geom name="floor" type="plane" size="0 0 0.05" group="{GROUP_FLOOR}" '
            f'contype="{WORLD_CONTYPE}" conaffinity="{WORLD_CONAFFINITY}" friction="0.8 0.02 0.001"/>'
        )
    world.extend(_obstacle_geom(o) for o in scene.obstacles)
    attachments: dict[str, list[str]] = {}
    for slot, box in held.boxes().items():
        link, text = _held_body(slot, box)
        attachments.setdefault(link, []).append(text)
    return mujoco.MjModel.from_xml_string(scene_mjcf(world, attachments))


class DigitSimulator:
    """Digit in a scene, driven by a ``BlindWBC`` (the ``ServoWBC`` by default)."""

    def __init__(self, scene: Scene | None = None, held: HeldObjects = HeldObjects(), wbc: BlindWBC | None = None,
                 config: SimConfig = SimConfig(), seed: int = 0):
        self.scene = scene or Scene()
        self.config = config
        self.wbc = wbc or ServoWBC()
        if abs(self.wbc.control_dt - config.control_dt) > 1e-12:
            raise ValueError("wbc: its control_dt differs from the simulator's")
        self.kin = DigitKinematics()
        self.rng = np.random.default_rng(seed)
        self._lower, self._upper = joint_limits()
        self._build(held)
        self.reset()

    # ---------------------------------------------------------------- model and indices
    def _build(self, held: HeldObjects) -> None:
        self.held = held
        m = build_model(self.scene, held)
        m.opt.timestep = self.config.physics_dt
        self.model = m
        self.data = mujoco.MjData(m)
        self.n_substeps = int(round(self.config.control_dt / self.config.physics_dt))
        jid = lambda n: m.joint(n).id
        self.base_qpos = np.array([m.jnt_qposadr[jid(n)] for n in BASE_JOINTS])
        self.base_qvel = np.array([m.jnt_dofadr[jid(n)] for n in BASE_JOINTS])
        self.joint_qpos = np.array([m.jnt_qposadr[jid(n)] for n in ACTUATED_JOINTS])
        self.joint_qvel = np.array([m.jnt_dofadr[jid(n)] for n in ACTUATED_JOINTS])
        self.tarsus_qpos = np.array([m.jnt_qposadr[jid(f"{s}_tarsus")] for s in ("left", "right")])
        self.knee_qpos = np.array([m.jnt_qposadr[jid(f"{s}_knee")] for s in ("left", "right")])
        self.base_act = np.array([m.actuator(n).id for n in BASE_JOINTS])
        self.joint_act = np.array([m.actuator(n).id for n in ACTUATED_JOINTS])
        # Contact classification by geom id.
        region_of = {c.name: c.region for c in SPEC.collisions}
        self.geom_region = np.full(m.ngeom, -1)
        self.geom_names = [m.geom(i).name for i in range(m.ngeom)]
        for i, name in enumerate(self.geom_names):
            if name in region_of:
                self.geom_region[i] = REGIONS.index(region_of[name])
            elif name.startswith("held_"):
                self.geom_region[i] = REGIONS.index("held_object")
        self.floor_id = m.geom("floor").id if self.scene.floor else -1
        self.sensors = None
        if self.config.sensors is not None:
            from .sensors import EgocentricSensors

            self.sensors = EgocentricSensors(m, self.config.sensors)

    def set_held(self, held: HeldObjects) -> None:
        """Attach or detach held objects without resetting the episode (recompiles the model)."""
        qpos, qvel, ctrl, t = self.data.qpos.copy(), self.data.qvel.copy(), self.data.ctrl.copy(), self.data.time
        self._build(held)
        self.data.qpos[:], self.data.qvel[:], self.data.ctrl[:] = qpos, qvel, ctrl
        self.data.time = t
        mujoco.mj_forward(self.model, self.data)

    # ---------------------------------------------------------------- episode
    def reset(self, base_pose=(0.0, 0.0, 1.0, 0.0), q: np.ndarray | None = None, seed: int | None = None) -> None:
        """Place the pelvis at (x, y, z, yaw) with joints ``q`` (standing pose by default), at rest."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        base_pose = np.asarray(base_pose, dtype=float)
        if base_pose.shape != (4,) or not np.all(np.isfinite(base_pose)):
            raise ValueError(f"base_pose: expected 4 finite values (x, y, z, yaw), got {base_pose}")
        q = standing_configuration() if q is None else np.asarray(q, dtype=float)
        if q.shape != (20,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q: expected 20 finite joint positions, got shape {q.shape}")
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self.base_qpos] = base_pose
        self.data.qpos[self.joint_qpos] = q
        self.data.qpos[self.tarsus_qpos] = -self.data.qpos[self.knee_qpos]
        self.data.ctrl[self.joint_act] = q
        self.data.ctrl[self.base_act] = (0.0, 0.0, base_pose[2], 0.0)
        mujoco.mj_forward(self.model, self.data)
        self.wbc.reset(self.state())

    @property
    def time(self) -> float:
        return float(self.data.time)

    def state(self) -> RobotState:
        d = self.data
        return RobotState(d.qpos[self.base_qpos].copy(), d.qvel[self.base_qvel].copy(),
                          d.qpos[self.joint_qpos].copy(), d.qvel[self.joint_qvel].copy())

    def apply(self, action: WBCAction) -> None:
        """Write a WBC action into the actuators (joint targets clipped to the joint limits)."""
        self.data.ctrl[self.joint_act] = np.clip(action.joint_targets, self._lower, self._upper)
        if action.base_servo is not None:
            self.data.ctrl[self.base_act] = action.base_servo

    def step(self, command: WBCCommand) -> StepResult:
        """One control step: the WBC acts on ``command``, then physics runs to the next step."""
        self.apply(self.wbc.act(self.state(), command))
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        return self.contacts()

    # ---------------------------------------------------------------- contacts
    def contacts(self) -> StepResult:
        """Every robot/held-object contact with the environment now, with its force [N]."""
        d, m = self.data, self.model
        collisions, feet = [], []
        force = np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            g1, g2 = con.geom1, con.geom2
            if self.geom_region[g1] >= 0:
                robot, other = g1, g2
            elif self.geom_region[g2] >= 0:
                robot, other = g2, g1
            else:
                continue
            mujoco.mj_contactForce(m, d, i, force)
            region = REGIONS[self.geom_region[robot]]
            intended = other == self.floor_id and region == "feet"
            c = Contact(region, self.geom_names[robot], self.geom_names[other], float(np.linalg.norm(force[:3])),
                        con.pos.copy(), intended)
            (feet if intended else collisions).append(c)
        return StepResult(tuple(collisions), tuple(feet))

    # ---------------------------------------------------------------- what adapters see
    def joint_positions(self) -> np.ndarray:
        return self.data.qpos[self.joint_qpos].copy()

    def observation(self) -> Observation:
        """The deployable observation: proprioception, point cloud, held objects, queries."""
        d = self.data
        yaw = float(d.qpos[self.base_qpos[3]])
        q = d.qpos[self.joint_qpos]
        queries, qmask = query_points(self.kin, q, self.held)
        points, mask = perceive(self.sensors, d, self.rng)
        return Observation(
            joint_pos=q, joint_vel=d.qvel[self.joint_qvel], base_ang_vel=(0.0, 0.0, d.qvel[self.base_qvel[3]]),
            base_quat=(np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)), points=points, points_mask=mask,
            held_objects=self.held.array(), queries=queries, query_mask=qmask,
        )

    def privileged(self, contacts: StepResult | None = None) -> PrivilegedScene:
        """Exact scene information for teachers."""
        contacts = contacts or self.contacts()
        return PrivilegedScene(tuple(self.scene.obstacles), self.data.qpos[self.base_qpos].copy(),
                               self.held.array(), contacts.collisions, self.data.qvel[self.base_qvel].copy())
