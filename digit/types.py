"""The interface types of one control step (DESIGN.md section 4).

All are frozen dataclasses validated on construction: a wrong shape or a non-finite value
raises ``ValueError`` naming the field. Frames: base frame (x forward, y left, z up), SI units.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

N_JOINTS = 20
N_ARM_JOINTS = 8
N_QUERIES = 37
#: Layout of one held-object row: position (3) and quaternion w x y z (4) of the box in its
#: hand frame, half-extents (3), active flag (1).
HELD_OBJECT_DIM = 11


def _array(name: str, value, shape: tuple[int, ...], dtype=np.float64, finite: bool = True) -> np.ndarray:
    arr = np.array(value, dtype=dtype, copy=True)
    if arr.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {arr.shape}")
    if finite and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinite values")
    arr.setflags(write=False)
    return arr


def _scalar(name: str, value) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a number, got {value!r}") from exc
    if not np.isfinite(x):
        raise ValueError(f"{name}: must be finite, got {x}")
    return x


@dataclass(frozen=True)
class Command:
    """Upstream command c_t: what a teleoperator, planner or skill asks for.

    v: planar base velocity (2,) [m/s]; omega: turn rate [rad/s]; eta: pelvis height [m];
    hand_right, hand_left: hand targets (3,) in the base frame [m]; frozen: keep the arms where
    they are (frozen-arm locomotion and carrying).
    """

    v: np.ndarray
    omega: float
    eta: float
    hand_right: np.ndarray
    hand_left: np.ndarray
    frozen: bool = False

    def __post_init__(self):
        object.__setattr__(self, "v", _array("v", self.v, (2,)))
        object.__setattr__(self, "omega", _scalar("omega", self.omega))
        object.__setattr__(self, "eta", _scalar("eta", self.eta))
        object.__setattr__(self, "hand_right", _array("hand_right", self.hand_right, (3,)))
        object.__setattr__(self, "hand_left", _array("hand_left", self.hand_left, (3,)))
        object.__setattr__(self, "frozen", bool(self.frozen))


@dataclass(frozen=True)
class WBCCommand:
    """What the blind WBC tracks: c^_t = (v, omega, eta, u).

    u: 8 arm joint targets [rad]: left shoulder roll, pitch, yaw, elbow, then the right arm.
    """

    v: np.ndarray
    omega: float
    eta: float
    u: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "v", _array("v", self.v, (2,)))
        object.__setattr__(self, "omega", _scalar("omega", self.omega))
        object.__setattr__(self, "eta", _scalar("eta", self.eta))
        object.__setattr__(self, "u", _array("u", self.u, (N_ARM_JOINTS,)))

    def as_vector(self) -> np.ndarray:
        """(v_x, v_y, omega, eta, u_1..u_8): the 12-d vector a policy head predicts."""
        return np.concatenate([self.v, [self.omega, self.eta], self.u])

    @classmethod
    def from_vector(cls, x) -> "WBCCommand":
        x = _array("x", x, (4 + N_ARM_JOINTS,))
        return cls(x[:2], x[2], x[3], x[4:])


@dataclass(frozen=True)
class Observation:
    """What a deployable student sees at time t.

    joint_pos, joint_vel: the 20 actuated joints (LLAPI order, ``ACTUATED_JOINTS``);
    base_ang_vel (3,) [rad/s] and base_quat (4,) w x y z in the world;
    points (N, 3) float32 in the base frame with ``points_mask`` (N,) bool (invalid rows are
    zeros); held_objects (3, 11): rows bimanual, left, right (layout ``HELD_OBJECT_DIM``);
    queries (37, 3) in the base frame with ``query_mask`` (37,) bool.
    """

    joint_pos: np.ndarray
    joint_vel: np.ndarray
    base_ang_vel: np.ndarray
    base_quat: np.ndarray
    points: np.ndarray
    points_mask: np.ndarray
    held_objects: np.ndarray
    queries: np.ndarray
    query_mask: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "joint_pos", _array("joint_pos", self.joint_pos, (N_JOINTS,)))
        object.__setattr__(self, "joint_vel", _array("joint_vel", self.joint_vel, (N_JOINTS,)))
        object.__setattr__(self, "base_ang_vel", _array("base_ang_vel", self.base_ang_vel, (3,)))
        object.__setattr__(self, "base_quat", _array("base_quat", self.base_quat, (4,)))
        self._set_cloud(self.points, self.points_mask)
        object.__setattr__(self, "held_objects", _array("held_objects", self.held_objects, (3, HELD_OBJECT_DIM)))
        object.__setattr__(self, "queries", _array("queries", self.queries, (N_QUERIES, 3)))
        object.__setattr__(self, "query_mask", _array("query_mask", self.query_mask, (N_QUERIES,), dtype=bool))

    def with_cloud(self, points: np.ndarray, points_mask: np.ndarray) -> "Observation":
        """This observation with its cloud replaced (validated as on construction, N may
        change); the other fields, read-only and validated already, are shared, not re-checked
        (a perception stage's per-step cost)."""
        out = object.__new__(type(self))
        for f in fields(self):
            object.__setattr__(out, f.name, getattr(self, f.name))
        out._set_cloud(points, points_mask)
        return out

    def _set_cloud(self, points, points_mask) -> None:
        """Validate and set ``points`` (N, 3) float32 and ``points_mask`` (N,) bool."""
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points: expected shape (N, 3), got {pts.shape}")
        object.__setattr__(self, "points", _array("points", pts, pts.shape, dtype=np.float32))
        object.__setattr__(self, "points_mask", _array("points_mask", points_mask, (pts.shape[0],), dtype=bool))

    def proprioception(self) -> np.ndarray:
        """s_t as one vector (47,): joint positions, velocities, base angular velocity, quaternion."""
        return np.concatenate([self.joint_pos, self.joint_vel, self.base_ang_vel, self.base_quat])


@dataclass(frozen=True)
class Obstacle:
    """A static obstacle primitive in the world frame.

    kind: "box" (size = half-extents), "cylinder" (radius, half-height; axis = local z),
    "sphere" (radius,), "capsule" (radius, half-length). rotation: (3, 3) world rotation.
    """

    name: str
    kind: str
    size: np.ndarray
    position: np.ndarray
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    _SIZES = {"box": 3, "cylinder": 2, "sphere": 1, "capsule": 2}

    def __post_init__(self):
        if self.kind not in self._SIZES:
            raise ValueError(f"kind: expected one of {sorted(self._SIZES)}, got {self.kind!r}")
        size = _array("size", self.size, (self._SIZES[self.kind],))
        if np.any(size <= 0):
            raise ValueError(f"size: must be positive, got {size}")
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "position", _array("position", self.position, (3,)))
        rot = _array("rotation", self.rotation, (3, 3))
        if not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6):
            raise ValueError("rotation: not a rotation matrix")
        object.__setattr__(self, "rotation", rot)


@dataclass(frozen=True)
class Contact:
    """One robot (or held object) to environment contact.

    region: torso, hips, arms, hands, legs, feet or held_object; force: contact force
    magnitude [N] (normal and friction); position in the world frame.
    """

    region: str
    robot_geom: str
    obstacle: str
    force: float
    position: np.ndarray
    intended: bool = False


@dataclass(frozen=True)
class PrivilegedScene:
    """What only a teacher may read: exact obstacles, the base pose, held objects, contacts.

    base_pose: (x, y, z, yaw) of the pelvis in the world; base_vel: its velocity (vx, vy, vz,
    yaw rate) in the world; obstacles in the world frame (``obstacles_in_base`` expresses them
    in the base frame).
    """

    obstacles: tuple[Obstacle, ...]
    base_pose: np.ndarray
    held_objects: np.ndarray
    contacts: tuple[Contact, ...] = ()
    base_vel: np.ndarray = field(default_factory=lambda: np.zeros(4))

    def __post_init__(self):
        object.__setattr__(self, "obstacles", tuple(self.obstacles))
        object.__setattr__(self, "base_pose", _array("base_pose", self.base_pose, (4,)))
        object.__setattr__(self, "base_vel", _array("base_vel", self.base_vel, (4,)))
        object.__setattr__(self, "held_objects", _array("held_objects", self.held_objects, (3, HELD_OBJECT_DIM)))
        object.__setattr__(self, "contacts", tuple(self.contacts))

    def base_velocity_in_base(self) -> np.ndarray:
        """(v_x, v_y, omega) of the pelvis in the base frame."""
        yaw = self.base_pose[3]
        c, s = np.cos(yaw), np.sin(yaw)
        vx, vy = self.base_vel[:2]
        return np.array([c * vx + s * vy, -s * vx + c * vy, self.base_vel[3]])

    def obstacles_in_base(self) -> tuple[Obstacle, ...]:
        """The obstacles expressed in the base frame."""
        x, y, z, yaw = self.base_pose
        c, s = np.cos(yaw), np.sin(yaw)
        r_wb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        origin = np.array([x, y, z])
        return tuple(
            Obstacle(o.name, o.kind, o.size, r_wb.T @ (o.position - origin), r_wb.T @ o.rotation)
            for o in self.obstacles
        )
