"""What a simulator offers a control loop, and the control step every Digit simulator shares.

A control loop drives any :class:`Simulator` through this contract, and nothing else:

- ``config.control_dt`` [s]: the control period; ``time`` [s]: the simulated time.
- ``reset(base_pose, q, seed)``: start an episode at rest.
- ``observation() -> Observation``: what a deployable adapter may read (proprioception, the
  egocentric point cloud, held objects, query points).
- ``privileged(result) -> PrivilegedScene``: what a teacher may read besides: exact obstacles,
  the base state, and the collisions of ``result`` (the last ``StepResult``).
- ``step(wbc_command) -> StepResult``: the blind WBC acts on the command, then physics runs one
  control period; the result reports the contacts at its end.
- ``state() -> RobotState``: the robot as the blind WBC measures it; ``contacts()``: the contact
  report now (what ``step`` returned, for the step that has not been taken yet).
- ``set_held(held)``: attach or detach held objects mid-episode.

One control step = the WBC's action held over ``n_substeps`` physics substeps. A subclass
compiles its MuJoCo model and says how its robot is read (``state``, joint addresses, base
attitude, geom regions) and driven (``apply``, and ``_substep`` where its actuation is not
MuJoCo's own); this class does the rest the same way for every robot model: the episode, the
step loop, the contact report, the observation and the privileged scene.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from .held_objects import HeldObjects
from .kinematics import DigitKinematics
from .queries import query_points
from .scene import Scene
from .sensors import EgocentricSensors, SensorConfig
from .types import Contact, Observation, PrivilegedScene, WBCCommand
from .wbc import BlindWBC, RobotState, WBCAction

#: Body regions of the contact report, robot and held objects alike.
REGIONS = ("torso", "hips", "arms", "hands", "legs", "feet", "held_object")
#: Name of the floor geom in every simulator's model.
FLOOR = "floor"


def check_rates(control_dt: float, physics_dt: float) -> None:
    """Raise ValueError unless the control period is a whole number of physics steps."""
    if not (0 < physics_dt <= control_dt):
        raise ValueError("physics_dt: must be positive and at most control_dt")
    n = control_dt / physics_dt
    if abs(n - round(n)) > 1e-9:
        raise ValueError("control_dt: must be a whole multiple of physics_dt")


def perceive(sensors: EgocentricSensors | None, data: mujoco.MjData,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The egocentric cloud (N, 3) float32 and its mask, or empty arrays without sensors."""
    if sensors is None:
        return np.zeros((0, 3), np.float32), np.zeros(0, bool)
    cloud = sensors.sense(data, rng)
    return cloud.points, cloud.mask


@dataclass(frozen=True)
class SimConfig:
    """control_dt and physics_dt [s]; sensors: a ``SensorConfig`` or None for no perception."""

    control_dt: float = 0.02
    physics_dt: float = 0.002
    sensors: SensorConfig | None = None

    def __post_init__(self):
        check_rates(self.control_dt, self.physics_dt)


@dataclass(frozen=True)
class StepResult:
    """Contacts at the end of a control step: unintended ``collisions`` and intended foot-floor;
    ``fallen``: the robot fell (only a simulator that can fall, the legged one, sets it)."""

    collisions: tuple[Contact, ...]
    foot_contacts: tuple[Contact, ...]
    fallen: bool = False


class Simulator(ABC):
    """Digit in a ``Scene`` holding ``held``, driven by a blind ``wbc`` (see the module docstring).

    After ``_build``: ``model``, ``data``, ``n_substeps``, ``sensors``; ``joint_qpos`` and
    ``joint_qvel``, the addresses of the 20 joints of the simplified model (LLAPI order);
    ``geom_region`` (index into ``REGIONS``, -1 for the environment) and ``geom_names``.
    """

    #: The body the cameras of a ``SensorConfig`` mounted on "base" are on in this model.
    base_body: str = "base"

    def __init__(self, scene: Scene | None, held: HeldObjects, wbc: BlindWBC, config: SimConfig, seed: int):
        self.scene = scene or Scene()
        self.config = config
        self.wbc = wbc
        if abs(self.wbc.control_dt - config.control_dt) > 1e-12:
            raise ValueError("wbc: its control_dt differs from the simulator's")
        self.kin = DigitKinematics()
        self.rng = np.random.default_rng(seed)
        self._build(held)
        self.reset()

    # ---------------------------------------------------------------- what differs
    @abstractmethod
    def _compile(self, held: HeldObjects) -> mujoco.MjModel:
        """The robot's model in ``self.scene`` holding ``held``."""

    @abstractmethod
    def _index(self) -> None:
        """Look up the addresses the subclass reads and drives (``joint_qpos``, ``joint_qvel`` at least)."""

    @abstractmethod
    def _geom_regions(self) -> np.ndarray:
        """Index into ``REGIONS`` of each robot or held-object geom that can touch the environment;
        -1 for the environment's geoms and for robot geoms without contacts."""

    @abstractmethod
    def _check_joints(self, q: np.ndarray | None) -> np.ndarray | None:
        """The joints ``reset`` starts from, given its ``q`` (raise ValueError if it cannot)."""

    @abstractmethod
    def _place(self, base_pose: np.ndarray, q: np.ndarray | None) -> None:
        """Write the reset state (pelvis at (x, y, z, yaw), joints ``q``) into freshly reset ``data``."""

    @abstractmethod
    def state(self) -> RobotState:
        """The robot as the blind WBC measures it."""

    @abstractmethod
    def apply(self, action: WBCAction) -> None:
        """Take the WBC's action for the next control period."""

    @abstractmethod
    def _base_attitude(self) -> tuple[np.ndarray, np.ndarray]:
        """Base angular velocity (3,) [rad/s] and orientation quaternion (w, x, y, z), in the world."""

    # ---------------------------------------------------------------- model
    def _build(self, held: HeldObjects) -> None:
        self.held = held
        m = self._compile(held)
        m.opt.timestep = self.config.physics_dt
        self.model = m
        self.data = mujoco.MjData(m)
        self.n_substeps = int(round(self.config.control_dt / self.config.physics_dt))
        self._index()
        self.floor_id = m.geom(FLOOR).id if self.scene.floor else -1
        self.geom_names = [m.geom(i).name or f"{m.body(m.geom_bodyid[i]).name}#{i}" for i in range(m.ngeom)]
        self.geom_region = self._geom_regions()
        # the region of each geom by name (None: not the robot), as the contact loop reads it
        self._region_names = [REGIONS[r] if r >= 0 else None for r in self.geom_region.tolist()]
        self._floor_geoms = self._intended_floor_geoms()
        self.sensors = None
        if self.config.sensors is not None:
            sensors = self.config.sensors
            if sensors.base_body == "base":
                sensors = replace(sensors, base_body=self.base_body)
            self.sensors = EgocentricSensors(m, sensors)

    def _intended_floor_geoms(self) -> frozenset[int]:
        """Robot geoms whose floor contacts are intended (support), not collisions: the feet."""
        return frozenset(int(g) for g in np.flatnonzero(self.geom_region == REGIONS.index("feet")))

    def set_held(self, held: HeldObjects) -> None:
        """Attach or detach held objects without resetting the episode (recompiles the model)."""
        qpos, qvel, ctrl, t = self.data.qpos.copy(), self.data.qvel.copy(), self.data.ctrl.copy(), self.data.time
        self._build(held)
        self.data.qpos[:], self.data.qvel[:], self.data.ctrl[:] = qpos, qvel, ctrl
        self.data.time = t
        mujoco.mj_forward(self.model, self.data)

    # ---------------------------------------------------------------- episode
    def reset(self, base_pose=(0.0, 0.0, 1.0, 0.0), q: np.ndarray | None = None, seed: int | None = None) -> None:
        """Start at rest with the pelvis at (x, y, z, yaw) [m, rad] and joints ``q`` (20,) [rad]
        (the standing pose by default); ``seed`` restarts the sensing noise."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        base_pose = np.asarray(base_pose, dtype=float)
        if base_pose.shape != (4,) or not np.all(np.isfinite(base_pose)):
            raise ValueError(f"base_pose: expected 4 finite values (x, y, z, yaw), got {base_pose}")
        q = self._check_joints(q)
        mujoco.mj_resetData(self.model, self.data)
        self._place(base_pose, q)
        mujoco.mj_forward(self.model, self.data)
        self.wbc.reset(self.state())

    @property
    def time(self) -> float:
        return float(self.data.time)

    def step(self, command: WBCCommand) -> StepResult:
        """One control step: the WBC acts on ``command``, then physics runs to the next step."""
        self.apply(self.wbc.act(self.state(), command))
        self.advance()
        return self.contacts()

    def advance(self) -> None:
        """Run physics for one control period (``n_substeps`` substeps) under the applied action."""
        for _ in range(self.n_substeps):
            self._substep()

    def _substep(self) -> None:
        """One physics step of ``physics_dt``; a simulator with its own actuation model overrides it."""
        mujoco.mj_step(self.model, self.data)

    # ---------------------------------------------------------------- contacts
    def contacts(self) -> StepResult:
        """Every robot/held-object contact with the environment now, with its force [N].

        Robot self-contacts are not reported; floor contacts of the feet are intended.
        """
        d, m = self.data, self.model
        region_of = self._region_names
        collisions, feet = [], []
        force = np.zeros(6)
        for i in range(d.ncon):
            con = d.contact[i]
            g1, g2 = con.geom1, con.geom2
            if (region_of[g1] is None) == (region_of[g2] is None):
                continue  # robot-robot, or neither is the robot
            robot, other = (g1, g2) if region_of[g1] is not None else (g2, g1)
            mujoco.mj_contactForce(m, d, i, force)
            position = con.pos.copy()
            intended = other == self.floor_id and robot in self._floor_geoms
            c = Contact(self._contact_region(robot, position), self.geom_names[robot], self.geom_names[other],
                        float(np.linalg.norm(force[:3])), position, intended)
            (feet if intended else collisions).append(c)
        return self._step_result(tuple(collisions), tuple(feet))

    def _contact_region(self, robot_geom: int, position: np.ndarray) -> str:
        """The region a contact at ``position`` [m, world] on ``robot_geom`` counts for."""
        return self._region_names[robot_geom]

    def _step_result(self, collisions: tuple[Contact, ...], foot_contacts: tuple[Contact, ...]) -> StepResult:
        return StepResult(collisions, foot_contacts)

    # ---------------------------------------------------------------- what adapters see
    def joint_positions(self) -> np.ndarray:
        """The 20 joints of the simplified model (LLAPI order) [rad]."""
        return self.data.qpos[self.joint_qpos].copy()

    def observation(self) -> Observation:
        """The deployable observation: proprioception, point cloud, held objects, queries."""
        q = self.joint_positions()
        base_ang_vel, base_quat = self._base_attitude()
        queries, qmask = query_points(self.kin, q, self.held)
        points, mask = perceive(self.sensors, self.data, self.rng)
        return Observation(
            joint_pos=q, joint_vel=self.data.qvel[self.joint_qvel], base_ang_vel=base_ang_vel,
            base_quat=base_quat, points=points, points_mask=mask,
            held_objects=self.held.array(), queries=queries, query_mask=qmask,
        )

    def privileged(self, contacts: StepResult | None = None) -> PrivilegedScene:
        """Exact scene information for teachers; ``contacts`` the last step's (now by default)."""
        contacts = contacts or self.contacts()
        s = self.state()
        return PrivilegedScene(tuple(self.scene.obstacles), s.base_pose, self.held.array(), contacts.collisions,
                               s.base_vel)
