"""The servoed stand-in: the simplified Digit in a scene, its pelvis carried by servoed joints.

One control step (50 Hz) = the WBC's action held over ``physics_dt`` substeps (500 Hz).
Contacts are real MuJoCo contacts with real forces: a collision stalls or deflects the robot.
Foot-floor contacts are intended and reported apart from collisions.
The robot's geoms do not collide with each other in MuJoCo (contact bits), so an arm driven
into the torso or hips passes through: such an overlap is found geometrically
(``mj_geomDistance``) and reported as a collision of the arm's region with the torso geom as
its obstacle (force 0: no physical contact is modelled).
"""

from __future__ import annotations

import mujoco
import numpy as np

from .held_objects import HeldObjects, matrix_to_quat
from .kinematics import joint_limits, standing_configuration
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
from .scene import Scene
from .sim_base import REGIONS, SimConfig, Simulator
from .spec import ACTUATED_JOINTS, HAND_POINT, SPEC
from .types import Contact, Obstacle
from .wbc import BlindWBC, RobotState, ServoWBC, WBCAction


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


class DigitSimulator(Simulator):
    """Digit in a scene, driven by a ``BlindWBC`` (the ``ServoWBC`` by default)."""

    def __init__(self, scene: Scene | None = None, held: HeldObjects = HeldObjects(), wbc: BlindWBC | None = None,
                 config: SimConfig = SimConfig(), seed: int = 0):
        self._lower, self._upper = joint_limits()
        super().__init__(scene, held, wbc or ServoWBC(), config, seed)

    # ---------------------------------------------------------------- model and indices
    def _compile(self, held: HeldObjects) -> mujoco.MjModel:
        return build_model(self.scene, held)

    def _index(self) -> None:
        m = self.model
        jid = lambda n: m.joint(n).id
        self.base_qpos = np.array([m.jnt_qposadr[jid(n)] for n in BASE_JOINTS])
        self.base_qvel = np.array([m.jnt_dofadr[jid(n)] for n in BASE_JOINTS])
        self.joint_qpos = np.array([m.jnt_qposadr[jid(n)] for n in ACTUATED_JOINTS])
        self.joint_qvel = np.array([m.jnt_dofadr[jid(n)] for n in ACTUATED_JOINTS])
        self.tarsus_qpos = np.array([m.jnt_qposadr[jid(f"{s}_tarsus")] for s in ("left", "right")])
        self.knee_qpos = np.array([m.jnt_qposadr[jid(f"{s}_knee")] for s in ("left", "right")])
        self.base_act = np.array([m.actuator(n).id for n in BASE_JOINTS])
        self.joint_act = np.array([m.actuator(n).id for n in ACTUATED_JOINTS])

    def _arm_torso_pairs(self) -> np.ndarray:
        """(P, 2) geom ids: every arm / hand geom against every torso / hips geom, but the
        geoms of one body or of a body and its parent, and pairs within 5 mm of each other at
        the standing pose (the upper arms rest against the torso by design)."""
        m, regions = self.model, self.geom_region
        standing = mujoco.MjData(m)
        standing.qpos[self.joint_qpos] = standing_configuration()
        standing.qpos[self.tarsus_qpos] = -standing.qpos[self.knee_qpos]
        mujoco.mj_kinematics(m, standing)
        arm = [g for g in range(m.ngeom) if regions[g] >= 0 and REGIONS[regions[g]] in ("arms", "hands")]
        body = [g for g in range(m.ngeom) if regions[g] >= 0 and REGIONS[regions[g]] in ("torso", "hips")]
        pairs = []
        for a in arm:
            for b in body:
                ba, bb = m.geom_bodyid[a], m.geom_bodyid[b]
                if ba == bb or m.body_parentid[ba] == bb or m.body_parentid[bb] == ba:
                    continue
                if mujoco.mj_geomDistance(m, standing, a, b, 0.01, None) < 0.005:
                    continue
                pairs.append((a, b))
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)

    def contacts(self):
        """:meth:`Simulator.contacts`, plus arm-torso overlaps as collisions (module docstring)."""
        result = super().contacts()
        pairs = getattr(self, "_self_pairs", None)
        if pairs is None or getattr(self, "_self_pairs_model", None) is not self.model:
            pairs = self._self_pairs = self._arm_torso_pairs()
            self._self_pairs_model = self.model
        if not len(pairs):
            return result
        m, d = self.model, self.data
        # bounding spheres first: mj_geomDistance only for the pairs that can overlap
        gap = np.linalg.norm(d.geom_xpos[pairs[:, 0]] - d.geom_xpos[pairs[:, 1]], axis=1)
        near = np.flatnonzero(gap < m.geom_rbound[pairs[:, 0]] + m.geom_rbound[pairs[:, 1]])
        if not len(near):
            return result
        found = []
        fromto = np.zeros(6)
        for a, b in pairs[near].tolist():
            if mujoco.mj_geomDistance(m, d, a, b, 0.01, fromto) < 0.0:
                position = 0.5 * (fromto[:3] + fromto[3:])
                found.append(Contact(self._contact_region(a, position), self.geom_names[a], self.geom_names[b], 0.0,
                                     position))
        if not found:
            return result
        return self._step_result(result.collisions + tuple(found), result.foot_contacts)

    def _geom_regions(self) -> np.ndarray:
        """The spec's collision geoms by their region; held boxes as "held_object"."""
        region_of = {c.name: c.region for c in SPEC.collisions}
        regions = np.full(self.model.ngeom, -1)
        for i, name in enumerate(self.geom_names):
            if name in region_of:
                regions[i] = REGIONS.index(region_of[name])
            elif name.startswith("held_"):
                regions[i] = REGIONS.index("held_object")
        return regions

    # ---------------------------------------------------------------- episode
    def _check_joints(self, q: np.ndarray | None) -> np.ndarray:
        q = standing_configuration() if q is None else np.asarray(q, dtype=float)
        if q.shape != (20,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q: expected 20 finite joint positions, got shape {q.shape}")
        return q

    def _place(self, base_pose: np.ndarray, q: np.ndarray) -> None:
        self.data.qpos[self.base_qpos] = base_pose
        self.data.qpos[self.joint_qpos] = q
        self.data.qpos[self.tarsus_qpos] = -self.data.qpos[self.knee_qpos]
        self.data.ctrl[self.joint_act] = q
        self.data.ctrl[self.base_act] = (0.0, 0.0, base_pose[2], 0.0)

    def state(self) -> RobotState:
        d = self.data
        return RobotState(d.qpos[self.base_qpos].copy(), d.qvel[self.base_qvel].copy(),
                          d.qpos[self.joint_qpos].copy(), d.qvel[self.joint_qvel].copy())

    def apply(self, action: WBCAction) -> None:
        """Write a WBC action into the actuators (joint targets clipped to the joint limits)."""
        self.data.ctrl[self.joint_act] = np.clip(action.joint_targets, self._lower, self._upper)
        if action.base_servo is not None:
            self.data.ctrl[self.base_act] = action.base_servo

    def advance(self) -> None:
        # The actuators are MuJoCo's own position servos, so the substeps are plain: one call runs
        # them all (bitwise the same as one call per substep, without the Python round trips).
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)

    def _base_attitude(self) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """The servoed pelvis only turns about z: yaw rate and yaw quaternion."""
        yaw = float(self.data.qpos[self.base_qpos[3]])
        return (0.0, 0.0, self.data.qvel[self.base_qvel[3]]), (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
