"""``CloudMemory``: the egocentric clouds of the last seconds, carried into the current base frame.

The cameras look forward; an obstacle the robot walks past leaves their view while it is still
beside the arms. The memory keeps the perceived points for ``horizon`` seconds, moves them with
the robot's odometry into the current base frame, and returns the current cloud (every point,
untouched) plus the remembered points within ``radius`` of the base, thinned to the newest
point per ``voxel`` cell so the cloud stays a few thousand points.

Odometry is the caller's: the motion ``(dx, dy, dyaw)`` of the base over the last step, in
the previous base frame, optionally with the pelvis height change ``dz`` (a robot that
crouches sees the world rise by as much). An odometry error moves the remembered points by as much, and the
thinning drops points up to ``voxel * sqrt(3)`` from a kept one: remembered points are a best
effort (hence the short horizon), the current cloud is exact.

``RememberedCloud`` is the same memory as a perception stage for a student: it carries its own
odometry (:class:`CommandOdometry`, from the commands the WBC received and the IMU yaw) and
packs the current and remembered points into the observation's fixed N slots, so a network
trained on fixed-size clouds sees both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from .odometry import CommandOdometry
from .spec import STANDING_HEIGHT
from .types import Observation, WBCCommand
from .wbc import ServoWBCConfig


@dataclass(frozen=True)
class CloudMemoryConfig:
    """horizon [s]: how long a point is remembered; dt [s]: the update period; voxel [m]: the
    thinning cell; radius [m]: horizontal distance from the base beyond which remembered points
    are dropped (the filters' detection ranges are 0.4 to 0.6 m).

    The horizon is seconds, not a step or two: a bar at pelvis height closer than ~0.4 m in
    front is in the band between the two cameras' fields of view, and a robot the filter slows
    in front of it must not forget it while it waits (the replays that set 6 s:
    docs/experiments.md)."""

    horizon: float = 6.0
    dt: float = 0.02
    voxel: float = 0.03
    radius: float = 1.2
    reserve: int = 256  # slots kept for remembered points in a fixed-size cloud (``pack_cloud``)

    def __post_init__(self):
        for name in ("horizon", "dt", "voxel", "radius"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0.0):
                raise ValueError(f"{name}: expected a positive finite value, got {value}")
        if not (isinstance(self.reserve, (int, np.integer)) and self.reserve >= 0):
            raise ValueError(f"reserve: expected a non-negative integer, got {self.reserve!r}")


class CloudMemory:
    """Remembered points (M, 3) in the current base frame with their ages (M,) [s]."""

    def __init__(self, config: CloudMemoryConfig = CloudMemoryConfig()):
        self.config = config
        self.reset()

    def reset(self) -> None:
        self.points = np.zeros((0, 3))
        self.age = np.zeros(0)

    def update(self, points: np.ndarray, motion) -> np.ndarray:
        """Move the memory by ``motion`` = (dx, dy, dyaw) or (dx, dy, dyaw, dz) (the base's
        displacement over the last step, previous base frame; dz the height change), add
        ``points`` (N, 3) (finite, current base frame) and return the cloud to filter against:
        ``points`` followed by the remembered points."""
        points = np.asarray(points, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
        motion = np.asarray(motion, dtype=float).reshape(-1)
        if motion.shape not in ((3,), (4,)) or not np.isfinite(motion).all():
            raise ValueError(f"motion: expected finite (dx, dy, dyaw) or (dx, dy, dyaw, dz), got {motion}")
        dx, dy, dyaw = motion[:3]
        dz = motion[3] if len(motion) == 4 else 0.0
        c = self.config
        self.points, self.age, remembered = _remember(points, self.points, self.age, float(dx), float(dy),
                                                      float(np.cos(dyaw)), float(np.sin(dyaw)), float(dz), c.dt,
                                                      c.horizon, c.radius, c.voxel)
        return np.concatenate([points, remembered]) if len(remembered) else points


@nb.njit(cache=True)
def _remember(points, old, old_age, dx, dy, cos, sin, dz, dt, horizon, radius, voxel):
    """One memory step (:meth:`CloudMemory.update`) as one compiled pass: the remembered points
    moved by the motion (rotation by -dyaw about z of the point less (dx, dy), z less dz), aged
    by dt, those older than ``horizon`` or farther than ``radius`` dropped; then the new points
    first, every point beyond ``radius`` dropped, and one point per ``voxel`` cell kept (the
    first in that order, so a current point where there is one), ordered by cell (z, then y,
    then x cell index): what ``np.unique(key, return_index=True)`` gave, bit for bit. Returns
    (points, ages, the remembered ones among the points: age > 0)."""
    n, m = points.shape[0], old.shape[0]
    stacked = np.empty((n + m, 3))
    ages = np.empty(n + m)
    r2 = radius * radius
    k = 0
    for i in range(n):
        if points[i, 0] ** 2 + points[i, 1] ** 2 <= r2:
            stacked[k, 0], stacked[k, 1], stacked[k, 2] = points[i, 0], points[i, 1], points[i, 2]
            ages[k] = 0.0
            k += 1
    for i in range(m):
        age = old_age[i] + dt
        x, y = old[i, 0] - dx, old[i, 1] - dy
        px, py = cos * x + sin * y, -sin * x + cos * y
        if age <= horizon and px ** 2 + py ** 2 <= r2:
            stacked[k, 0], stacked[k, 1], stacked[k, 2] = px, py, old[i, 2] - dz
            ages[k] = age
            k += 1
    if k == 0:
        return stacked[:0], ages[:0], stacked[:0]
    cells = np.empty((k, 3), dtype=np.int64)
    for i in range(k):
        for a in range(3):
            cells[i, a] = np.int64(np.floor(stacked[i, a] / voxel))
    lo = cells[0].copy()
    hi = cells[0].copy()
    for i in range(1, k):
        for a in range(3):
            lo[a] = min(lo[a], cells[i, a])
            hi[a] = max(hi[a], cells[i, a])
    sx, sy = hi[0] - lo[0] + 1, hi[1] - lo[1] + 1
    key = np.empty(k, dtype=np.int64)
    for i in range(k):
        key[i] = (cells[i, 0] - lo[0]) + sx * ((cells[i, 1] - lo[1]) + sy * (cells[i, 2] - lo[2]))
    order = _stable_argsort(key)  # stable: each cell's first point leads its run
    out = np.empty((k, 3))
    out_age = np.empty(k)
    j, prev = 0, -1
    for i in order:
        if j == 0 or key[i] != prev:
            out[j, 0], out[j, 1], out[j, 2] = stacked[i, 0], stacked[i, 1], stacked[i, 2]
            out_age[j] = ages[i]
            prev = key[i]
            j += 1
    n_old = 0
    for i in range(j):
        if out_age[i] > 0.0:
            n_old += 1
    remembered = np.empty((n_old, 3))
    r = 0
    for i in range(j):
        if out_age[i] > 0.0:
            remembered[r, 0], remembered[r, 1], remembered[r, 2] = out[i, 0], out[i, 1], out[i, 2]
            r += 1
    return out[:j].copy(), out_age[:j].copy(), remembered


@nb.njit(cache=True)
def _stable_argsort(key):
    """``np.argsort(key, kind="stable")`` for non-negative int64 keys: an LSD radix sort, 11
    bits a pass (a few passes for the memory's cell keys, where the merge sort cost 4 x)."""
    n = key.shape[0]
    order = np.arange(n)
    if n < 2:
        return order
    top = 0
    for i in range(n):
        top = max(top, key[i])
    buffer = np.empty(n, dtype=np.int64)
    count = np.empty(2049, dtype=np.int64)
    shift = 0
    while shift < 63 and (top >> shift) > 0:
        count[:] = 0
        for i in range(n):
            count[((key[order[i]] >> shift) & 2047) + 1] += 1
        for b in range(1, 2049):
            count[b] += count[b - 1]
        for i in range(n):
            digit = (key[order[i]] >> shift) & 2047
            buffer[count[digit]] = order[i]
            count[digit] += 1
        order, buffer = buffer, order
        shift += 11
    return order


def _evenly(points: np.ndarray, k: int) -> np.ndarray:
    """``k`` of ``points`` at evenly spaced indices (all of them when k >= len)."""
    if k >= len(points):
        return points
    return points[np.linspace(0, len(points) - 1, k).round().astype(np.int64)] if k > 0 else points[:0]


def pack_cloud(current: np.ndarray, remembered: np.ndarray, n: int, reserve: int) -> tuple[np.ndarray, np.ndarray, int]:
    """``(points (n, 3) float32, mask (n,), k)``: the k current points kept first, then remembered ones.

    When both do not fit, the remembered points keep ``min(reserve, n)`` slots (more if the
    current cloud leaves them free) and each part is thinned at evenly spaced indices; unused
    slots are zeros with mask False."""
    free_for_memory = min(len(remembered), max(n - len(current), min(reserve, n)))
    parts = [_evenly(current, n - free_for_memory), _evenly(remembered, free_for_memory)]
    kept = np.concatenate(parts) if len(parts[1]) else parts[0]
    points = np.zeros((n, 3), dtype=np.float32)
    mask = np.zeros(n, dtype=bool)
    points[:len(kept)] = kept
    mask[:len(kept)] = True
    return points, mask, len(parts[0])


class RememberedCloud:
    """A perception stage: each ``observe`` returns the observation with its cloud replaced
    by the current points plus the remembered ones (``pack_cloud``, same N); ``executed``
    tells it the command the WBC received this step (its odometry; call it once per step,
    after ``observe``). ``n_current`` / ``n_remembered``: what the last packed cloud holds."""

    def __init__(self, config: CloudMemoryConfig = CloudMemoryConfig(), wbc: ServoWBCConfig = ServoWBCConfig(),
                 start_height: float = STANDING_HEIGHT):
        self.config = config
        self.memory = CloudMemory(config)
        self.odometry = CommandOdometry(wbc, config.dt, start_height)
        self.n_current = self.n_remembered = 0

    def reset(self) -> None:
        self.memory.reset()
        self.odometry.reset()
        self.n_current = self.n_remembered = 0

    def observe(self, observation: Observation) -> Observation:
        pts = observation.points
        current = pts[observation.points_mask].astype(float)  # an Observation's points are finite
        merged = self.memory.update(current, self.odometry.motion(observation.base_quat))
        packed, mask, self.n_current = pack_cloud(current, merged[len(current):], len(pts), self.config.reserve)
        self.n_remembered = int(mask.sum()) - self.n_current
        return observation.with_cloud(packed, mask)

    def executed(self, command: WBCCommand) -> None:
        self.odometry.executed(command.v, command.omega, command.eta)
