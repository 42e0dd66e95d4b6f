"""Egocentric depth perception: two D455-like depth cameras simulated by MuJoCo ray casting.

Each camera is a pinhole grid of ``width x height`` rays spanning the Intel RealSense D455
depth field of view (87 x 58 degrees). A call of :meth:`EgocentricSensors.sense` casts every
ray with ``mujoco.mj_multiRay`` (no rendering, no GPU, no display) and turns the hits into the
point cloud P_t of the observation: ``n_points`` points in the base frame (x forward, y left,
z up), float32, with a validity mask.

What the cameras see, and why:

- Only geoms in the obstacle group(s) (group 0 in the simulator) are cast against. The robot
  (group 1), the floor (group 2) and held objects (group 3) are excluded by ``mj_multiRay``'s
  geomgroup filter, so rays pass *through* them: an arm in front of the chest camera does not
  hide the obstacle behind it. A real robot would mask its own body out of the depth image
  the same way, and the student must see the obstacle, not the arm that is about to hit it.
- Hits whose world height is below ``floor_height`` are dropped too: obstacles standing on the
  floor would otherwise put their bottom edge into the cloud as floor-like points.
- A hit counts only within ``[min_range, max_range]`` (the sensor's working range). A
  surface closer than ``min_range`` reads as a hole, as on a real sensor; the ray does not
  go on past it.
  MuJoCo's ``cutoff`` argument only prunes geoms by bounding volume; hits beyond it still come
  back, so the range is checked explicitly.
- Geoms with ``rgba`` alpha 0 are invisible to MuJoCo ray casting, hence to these cameras.

Noise model (defaults off): each range r along its ray gets Gaussian noise of standard deviation
``sigma(r) = noise_std + noise_std_per_m2 * r**2`` (stereo depth error grows quadratically
with distance; the D455 datasheet's "< 2 % at 4 m" is about ``noise_std_per_m2 = 0.005``), and
each hit is dropped with probability ``dropout`` (missing stereo matches). All randomness comes
from the ``numpy.random.Generator`` passed to :meth:`~EgocentricSensors.sense`.

The sensors read ``data``'s current kinematics (``xpos``, ``xmat``, ``geom_xpos``,
``geom_xmat``). After ``mj_step`` these describe the state before the step; call
``mujoco.mj_kinematics`` first when that lag matters.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import NamedTuple

import mujoco
import numpy as np

__all__ = [
    "CHEST_CAMERA",
    "LEGACY_MOUNTS",
    "PELVIS_CAMERA",
    "CameraMount",
    "EgocentricSensors",
    "PointCloud",
    "SensorConfig",
]

#: MuJoCo has 6 geom groups (``mjNGROUP``); the geomgroup filter of ``mj_multiRay`` has one
#: flag per group.
_N_GEOM_GROUPS = 6


def _finite(value: float) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


@dataclass(frozen=True)
class CameraMount:
    """Where a depth camera sits on the pelvis ("base") body.

    The camera looks along the base x axis, tilted toward the floor by ``pitch_down``: its
    optical axis in the base frame is ``(cos(pitch_down), 0, -sin(pitch_down))``.

    Attributes:
        name: label of the camera (for messages and plots).
        position: optical centre in the base frame [m].
        pitch_down: downward tilt of the optical axis [rad]; 0 looks straight ahead.
    """

    name: str
    position: tuple[float, float, float]
    pitch_down: float

    def __post_init__(self) -> None:
        try:
            position = tuple(float(x) for x in self.position)
        except (TypeError, ValueError):
            raise ValueError(f"CameraMount.position must be 3 numbers, got {self.position!r}") from None
        if len(position) != 3 or not all(math.isfinite(x) for x in position):
            raise ValueError(f"CameraMount.position must be 3 finite numbers [m], got {self.position!r}")
        object.__setattr__(self, "position", position)
        if not _finite(self.pitch_down) or abs(self.pitch_down) > math.pi / 2:
            raise ValueError(f"CameraMount.pitch_down must be finite and in [-pi/2, pi/2] rad, got {self.pitch_down!r}")

    def rotation(self) -> np.ndarray:
        """Rotation from the camera frame (x optical axis, y left, z up) to the base frame.

        ``R_y(pitch_down)``: a positive rotation about the base y axis turns x toward -z.
        """
        c, s = math.cos(self.pitch_down), math.sin(self.pitch_down)
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# Default mounts. The pelvis ("base") origin stands about 1.0 m above the floor (Digit V3), so
# the chest camera's optical centre is at about 1.45 m and the pelvis camera's at 1.05 m; each
# sees +-29 deg vertically (58 deg field of view). The pelvis camera, 45 deg down, sees the floor
# from 0.42 m ahead and the legs' swept volume. The chest camera was first tilted 20 deg down,
# the most that keeps 1.8 m in view 2 m ahead; between its lower edge (49 deg down) and the
# pelvis camera's upper one (16 deg down) that left a band of base heights unseen at a piece of
# furniture's front 0.36 to 0.46 m ahead (at 0.38 m: -0.02 to +0.13 m), where the reach targets
# and shelf boards are: the shield on the blind command reached 0.86 / 0.74 / 0.64 of the
# Easy / Medium / Hard reaches with it, 1.00 / 0.92 / 0.96 with the chest camera at 30 deg, and
# Hard locomotion 0.80 / 0.90 / 1.00 against 0.94 / 0.96 / 1.00 (50 episodes per cell). At
# 30 deg the chest camera's upper edge is 1 deg down: 2 m ahead it sees up to 1.4 m, and
# nothing in the scenes but shelves standing on the floor is higher than 1.25 m. What is left
# out: above the chest camera's horizon (overhead, as the paper's limitations note). The cameras
# sit just in front of the torso shell (whose front face is at x = 0.106 m); the rays pass
# through the robot's own geoms anyway.
CHEST_CAMERA = CameraMount("chest", (0.10, 0.0, 0.45), math.radians(30.0))
PELVIS_CAMERA = CameraMount("pelvis", (0.12, 0.0, 0.05), math.radians(45.0))
#: the first rig, chest camera 20 deg down: what every manifest and checkpoint whose ``sensors``
#: name no mounts (or that have no ``sensors``) was recorded with
LEGACY_MOUNTS = (replace(CHEST_CAMERA, pitch_down=math.radians(20.0)), PELVIS_CAMERA)


@dataclass(frozen=True)
class SensorConfig:
    """Configuration of the egocentric depth sensors (every camera shares the intrinsics).

    Attributes:
        mounts: the cameras, each a :class:`CameraMount` on the base body.
        width: rays per image row, per camera.
        height: rays per image column, per camera.
        fov_horizontal: full horizontal field of view [rad] (D455 depth: 87 deg).
        fov_vertical: full vertical field of view [rad] (D455 depth: 58 deg).
        n_points: N, the fixed number of points of the output cloud.
        min_range: shortest valid range along a ray [m].
        max_range: longest valid range along a ray [m].
        floor_height: hits with world z below this are dropped [m].
        noise_std: constant part of the range noise standard deviation [m].
        noise_std_per_m2: quadratic part: sigma(r) = noise_std + noise_std_per_m2 * r**2 [1/m].
        dropout: probability that a hit is dropped, per ray, in [0, 1).
        obstacle_groups: geom groups the cameras see (0: static obstacles).
        base_body: name of the body the cameras are mounted on.
    """

    mounts: tuple[CameraMount, ...] = (CHEST_CAMERA, PELVIS_CAMERA)
    width: int = 48
    height: int = 32
    fov_horizontal: float = math.radians(87.0)
    fov_vertical: float = math.radians(58.0)
    n_points: int = 1024
    min_range: float = 0.1
    max_range: float = 6.0
    floor_height: float = 0.01
    noise_std: float = 0.0
    noise_std_per_m2: float = 0.0
    dropout: float = 0.0
    obstacle_groups: tuple[int, ...] = (0,)
    base_body: str = "base"

    def __post_init__(self) -> None:
        def fail(name: str, rule: str) -> None:
            raise ValueError(f"SensorConfig.{name} {rule}, got {getattr(self, name)!r}")

        mounts = tuple(self.mounts) if isinstance(self.mounts, (tuple, list)) else None
        if not mounts or not all(isinstance(m, CameraMount) for m in mounts):
            fail("mounts", "must be a non-empty tuple of CameraMount")
        object.__setattr__(self, "mounts", mounts)
        for name in ("width", "height", "n_points"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < 1:
                fail(name, "must be an integer >= 1")
        for name in ("fov_horizontal", "fov_vertical"):
            value = getattr(self, name)
            if not _finite(value) or not 0.0 < value < math.pi:
                fail(name, "must be in (0, pi) rad")
        if not _finite(self.min_range) or self.min_range < 0.0:
            fail("min_range", "must be finite and >= 0 m")
        if not _finite(self.max_range) or self.max_range <= self.min_range:
            fail("max_range", f"must be finite and > min_range ({self.min_range!r} m)")
        if not _finite(self.floor_height):
            fail("floor_height", "must be finite [m]")
        for name in ("noise_std", "noise_std_per_m2"):
            value = getattr(self, name)
            if not _finite(value) or value < 0.0:
                fail(name, "must be finite and >= 0")
        if not _finite(self.dropout) or not 0.0 <= self.dropout < 1.0:
            fail("dropout", "must be in [0, 1)")
        groups = tuple(self.obstacle_groups) if isinstance(self.obstacle_groups, (tuple, list)) else ()
        if not groups or not all(
            isinstance(g, (int, np.integer)) and not isinstance(g, bool) and 0 <= g < _N_GEOM_GROUPS for g in groups
        ):
            fail("obstacle_groups", f"must be a non-empty tuple of geom groups in 0..{_N_GEOM_GROUPS - 1}")
        object.__setattr__(self, "obstacle_groups", groups)
        if not isinstance(self.base_body, str) or not self.base_body:
            fail("base_body", "must be a non-empty body name")

    @property
    def rays_per_camera(self) -> int:
        return self.width * self.height

    def to_dict(self) -> dict:
        """Plain JSON data (a data manifest's and a checkpoint's ``sensors``); the mounts as
        ``[name, [x, y, z], pitch_down]``."""
        out = {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items() if k != "mounts"}
        out["mounts"] = [[m.name, list(m.position), m.pitch_down] for m in self.mounts]
        return out

    @classmethod
    def from_dict(cls, data: dict | None) -> "SensorConfig":
        """The inverse of :meth:`to_dict`. None, or a dict without ``mounts`` (manifests and
        checkpoints recorded before the mounts were written down), means :data:`LEGACY_MOUNTS`,
        the rig all such data used."""
        data = dict(data or {})
        mounts = data.pop("mounts", None)
        fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items() if k in cls.__dataclass_fields__}
        fields["mounts"] = (LEGACY_MOUNTS if mounts is None else
                            tuple(CameraMount(str(n), tuple(pos), float(pitch)) for n, pos, pitch in mounts))
        return cls(**fields)

    @classmethod
    def legacy(cls) -> "SensorConfig":
        """The sensors of data and checkpoints that name none (:data:`LEGACY_MOUNTS`)."""
        return cls(mounts=LEGACY_MOUNTS)

    def with_chest_pitch(self, degrees: float | None) -> "SensorConfig":
        """The same sensors with the ``chest`` camera tilted ``degrees`` down (None: these
        sensors unchanged; ValueError naming ``chest_pitch`` when there is no chest camera or
        the tilt is out of range)."""
        if degrees is None:
            return self
        if not _finite(degrees) or not 0.0 <= degrees <= 90.0:
            raise ValueError(f"chest_pitch: expected a tilt in [0, 90] degrees down, got {degrees!r}")
        if not any(m.name == "chest" for m in self.mounts):
            raise ValueError("chest_pitch: these sensors have no camera named 'chest'")
        mounts = tuple(replace(m, pitch_down=math.radians(degrees)) if m.name == "chest" else m for m in self.mounts)
        return replace(self, mounts=mounts)

    @property
    def chest_pitch(self) -> float | None:
        """The chest camera's tilt [deg down], None without one."""
        return next((math.degrees(m.pitch_down) for m in self.mounts if m.name == "chest"), None)

    def has_chest_pitch(self, degrees: float | None) -> bool:
        """Whether the chest camera is tilted ``degrees`` down (None: any rig matches)."""
        return degrees is None or (self.chest_pitch is not None and abs(self.chest_pitch - degrees) <= 1e-6)


class PointCloud(NamedTuple):
    """The egocentric cloud P_t.

    Attributes:
        points: (N, 3) float32, base frame [m]; rows where ``mask`` is False are zeros.
        mask: (N,) bool, True for a real point. Valid rows come first.
        n_valid: valid hits this call, before subsampling to N (it may exceed N);
            ``mask.sum() == min(n_valid, N)``.
    """

    points: np.ndarray
    mask: np.ndarray
    n_valid: int


def pixel_directions(width: int, height: int, fov_horizontal: float, fov_vertical: float) -> np.ndarray:
    """Unit ray directions of a pinhole depth camera, in the camera frame (x optical axis, y left, z up).

    Pixel centres are spaced evenly on the image plane (as on a real sensor, not evenly in
    angle): column i sits at ``u_i = tan(fov_h / 2) * ((2 i + 1) / width - 1)`` to the right,
    row j at ``v_j = tan(fov_v / 2) * ((2 j + 1) / height - 1)`` downward, and the ray is
    ``normalize(1, -u_i, -v_j)``. Returns (height * width, 3) float64, row-major (rows of the image).
    """
    u = math.tan(fov_horizontal / 2.0) * ((2.0 * np.arange(width) + 1.0) / width - 1.0)
    v = math.tan(fov_vertical / 2.0) * ((2.0 * np.arange(height) + 1.0) / height - 1.0)
    vv, uu = np.meshgrid(v, u, indexing="ij")
    dirs = np.stack([np.ones_like(uu), -uu, -vv], axis=-1).reshape(-1, 3)
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


class EgocentricSensors:
    """Depth cameras on the robot's base body, turning a MuJoCo state into a :class:`PointCloud`.

    Ray directions are fixed in the base frame and computed once. Per call they are rotated to
    the world by the base's ``xmat`` (one matmul), cast with one ``mj_multiRay`` per camera
    (it takes a single ray origin), and the hits ``p_base = o_cam + r * d_base`` are formed
    directly in the base frame, so no world-to-base transform is needed. The work buffers
    are reused between calls, so share one instance between threads only with a lock.
    """

    def __init__(self, model: mujoco.MjModel, config: SensorConfig | None = None) -> None:
        config = SensorConfig() if config is None else config
        if not isinstance(config, SensorConfig):
            raise TypeError(f"config must be a SensorConfig, got {type(config).__name__}")
        base_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, config.base_body)
        if base_id < 0:
            raise ValueError(f"SensorConfig.base_body: the model has no body named {config.base_body!r}")
        self.model = model
        self.config = config
        self._base_id = base_id

        dirs_camera = pixel_directions(config.width, config.height, config.fov_horizontal, config.fov_vertical)
        n_cam = dirs_camera.shape[0]
        self._dirs_base = np.concatenate([dirs_camera @ m.rotation().T for m in config.mounts])
        self._origins_base = np.repeat(np.array([m.position for m in config.mounts]), n_cam, axis=0)
        self._mount_positions = np.array([m.position for m in config.mounts])
        self._slices = [slice(i * n_cam, (i + 1) * n_cam) for i in range(len(config.mounts))]

        self._geomgroup = np.zeros(_N_GEOM_GROUPS, dtype=np.uint8)
        self._geomgroup[list(config.obstacle_groups)] = 1
        # Work buffers written in place by mj_multiRay (it needs contiguous float64 / int32).
        n_rays = self.n_rays
        self._dirs_world = np.empty((n_rays, 3))
        self._dist = np.empty(n_rays)
        self._geomid = np.empty(n_rays, dtype=np.int32)

    @property
    def n_rays(self) -> int:
        """Rays cast per call, all cameras together."""
        return self._dirs_base.shape[0]

    @property
    def ray_directions_base(self) -> np.ndarray:
        """(n_rays, 3) unit ray directions in the base frame, camera after camera (a copy)."""
        return self._dirs_base.copy()

    @property
    def ray_origins_base(self) -> np.ndarray:
        """(n_rays, 3) ray origins in the base frame, i.e. each ray's camera position (a copy)."""
        return self._origins_base.copy()

    def sense(self, data: mujoco.MjData, rng: np.random.Generator) -> PointCloud:
        """Cast all rays in ``data``'s current kinematics and return the cloud in the base frame.

        Args:
            data: MuJoCo data of ``model`` with kinematics computed (``mj_kinematics``,
                ``mj_forward`` or a step).
            rng: source of the depth noise, the dropout and the subsampling to N points.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError(f"rng must be a numpy.random.Generator, got {type(rng).__name__}")
        cfg = self.config
        base_pos = data.xpos[self._base_id]
        base_rot = data.xmat[self._base_id].reshape(3, 3)
        if not (np.isfinite(base_pos).all() and np.isfinite(base_rot).all()):
            raise ValueError(f"data.xpos / data.xmat of body {cfg.base_body!r} must be finite (run mj_kinematics?)")

        rot_t = np.ascontiguousarray(base_rot.T)  # a contiguous operand keeps matmul on its fast path
        np.matmul(self._dirs_base, rot_t, out=self._dirs_world)
        origins_world = base_pos + self._mount_positions @ rot_t
        for origin, rays in zip(origins_world, self._slices):
            # flg_static=1: obstacles live on the world body; bodyexclude=-1: the robot is
            # already excluded by group. A miss reads -1.
            mujoco.mj_multiRay(
                self.model,
                data,
                origin,
                self._dirs_world[rays].reshape(-1),
                self._geomgroup,
                1,
                -1,
                self._geomid[rays],
                self._dist[rays],
                None,
                rays.stop - rays.start,
                cfg.max_range,
            )

        hit = np.flatnonzero(self._dist >= 0.0)
        if cfg.dropout > 0.0:
            hit = hit[rng.random(hit.size) >= cfg.dropout]
        ranges = self._dist[hit]
        if cfg.noise_std > 0.0 or cfg.noise_std_per_m2 > 0.0:
            sigma = cfg.noise_std + cfg.noise_std_per_m2 * ranges * ranges
            ranges = ranges + sigma * rng.standard_normal(hit.size)
        in_range = (ranges >= cfg.min_range) & (ranges <= cfg.max_range)
        hit, ranges = hit[in_range], ranges[in_range]

        # np.take gathers rows about 3x faster than fancy indexing at this size.
        points = np.take(self._origins_base, hit, axis=0) + ranges[:, None] * np.take(self._dirs_base, hit, axis=0)
        # World height of a base-frame point: z_world = base_z + row 2 of xmat . p_base.
        above_floor = points @ base_rot[2] + base_pos[2] >= cfg.floor_height
        points = points[above_floor]

        n_valid = points.shape[0]
        n_out = cfg.n_points
        if n_valid > n_out:
            points = np.take(points, rng.choice(n_valid, size=n_out, replace=False), axis=0)
        n_kept = points.shape[0]
        cloud = np.zeros((n_out, 3), dtype=np.float32)
        cloud[:n_kept] = points
        mask = np.zeros(n_out, dtype=bool)
        mask[:n_kept] = True
        return PointCloud(cloud, mask, int(n_valid))
