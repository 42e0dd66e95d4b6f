"""``ShieldedAdapter``: any adapter's command passed through a CBF-QP filter on the *perceived* cloud.

The runtime fallback of DESIGN.md section 1: a learned student proposes c^_t, and the analytic
base-velocity filter changes (v_x, v_y, omega) as little as possible so that every protected
Digit primitive (held boxes included) keeps its barrier against the egocentric point cloud.

What the shield reads, per step, and only this:

- ``observation.points`` / ``points_mask``: the perceived cloud P_t in the base frame, as
  :class:`recal.safety.PointCloudObstacles` (masked and non-finite rows are dropped). Never
  the privileged scene: the shield is deployable. (``privileged`` is passed on to the inner
  adapter unread, so a teacher can be shielded too; a student ignores it.)
- ``observation.joint_pos``: the robot configuration, with the arms placed at the inner
  adapter's targets u (where the arms are going, as the locomotion teacher does).
- ``observation.held_objects``: the held boxes, attached to the protected geometry
  (``protected_geometry(held)``); the geometry is rebuilt when they change.

The filters' ``feasible`` flags go into ``info.feasible`` (a :class:`ShieldInfo`): False means no base command
met every barrier row (the robot is already too close, or boxed in) and the command is the
safest one (brake, back off along the barrier gradients). This is the infeasibility signal
the paper lists as missing; a caller can hand control back to a human or a teacher on it.

Limits, honestly: the shield protects only against what the cameras see (the sensors' field of
view is forward; what is beside or behind the robot is not in the cloud). With
``ShieldConfig.memory`` the clouds of the last seconds are kept too (:class:`CloudMemory`),
carried along by odometry (the yaw change of ``observation.base_quat`` and the translation of
the executed-velocity estimate below), so an obstacle the robot walks past stays in the cloud
while it is beside the arms; remembered points are only as good as that odometry. With
``ShieldConfig.columns`` the cloud is also read with one prior, that what is seen stands on
the floor (:class:`FloorColumns`: points at leg height below what is seen up to 1.3 m), for
the faces the forward cameras never see. The observation carries no base linear velocity, so
the lag margin of the filter uses an estimate: the reference WBC's own tracking model
(first-order lag ``tau``, acceleration limits) run on the commands the shield sent since
``reset``. Swapped in while the robot is moving, the estimate starts at rest.

Arms (``ShieldConfig.arms``, off by default): the end-effector filter on the same cloud
moves the inner adapter's arm targets (as hand targets by forward kinematics) and its pelvis
height one safe differential-IK step at a time. It turns the student's joint targets into a
rate-limited IK plan, so it changes the arm command even in free space; the base filter alone
is minimal intervention (free space: the command passes unchanged). The height is the
filter's virtual height: every protected part moves with it (lowering the pelvis lowers a
held box onto a shelf board as surely as the arm does). The observation carries no pelvis
height, so the shield keeps an estimate: the reference WBC's height reference (it moves
toward the commanded height at most ``height_rate``) run on the heights the shield sent,
from ``ShieldConfig.start_height`` (the standing height, where episodes start) at ``reset``;
the filter's height step is that rate, so what it plans is what the WBC executes. Swapped in
at another height, the estimate is off by the difference.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from recal.digit.adapters import AdapterInfo, CommandAdapter, TracksExecutedCommand, blocking_obstacle
from recal.digit.cloud_memory import CloudMemory, CloudMemoryConfig
from recal.digit.collision import ALL_GEOMETRY
from recal.digit.filters import base_velocity_filter, end_effector_filter
from recal.digit.kinematics import DigitKinematics
from recal.digit.odometry import CommandOdometry
from recal.digit.spec import STANDING_HEIGHT
from recal.digit.types import Command, Observation, PrivilegedScene, WBCCommand
from recal.digit.wbc import ServoWBCConfig
from recal.safety import BaseFilterConfig, EndEffectorFilterConfig, PointCloudObstacles

_WBC = ServoWBCConfig()


@dataclass(frozen=True)
class FloorColumns:
    """The prior that what the cameras see stands on the floor: below every perceived point
    whose height above the floor is in ``source`` [m], points at the heights ``levels`` [m]
    are added, one column per ``cell`` [m] square of the floor plane.

    A crate's side face parallel to the walking direction is never in the forward cameras'
    view (they see its top and its front); walking past it, the feet met that face while the
    nearest perceived point, on its top edge, was 0.28 to 0.37 m away (Hard frozen-arm seeds
    31 and 42 of the shielded student). The columns put points where such a face is. They stop
    at the legs' heights, so what hangs in the air at arm height (bars, table tops) only keeps
    the feet out of its footprint, which the scenes' feasible tracks keep clear anyway."""

    source: tuple[float, float] = (0.3, 1.3)
    levels: tuple[float, ...] = (0.05, 0.15, 0.25)
    cell: float = 0.05

    def __post_init__(self):
        lo, hi = self.source
        if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 <= lo < hi):
            raise ValueError(f"source: expected 0 <= low < high, got {self.source}")
        if not (len(self.levels) > 0 and all(np.isfinite(z) and z >= 0.0 for z in self.levels)):
            raise ValueError(f"levels: expected non-negative finite heights, got {self.levels}")
        if not (np.isfinite(self.cell) and self.cell > 0.0):
            raise ValueError(f"cell: expected a positive finite size, got {self.cell}")

    def __call__(self, points: np.ndarray, floor_z: float) -> np.ndarray:
        """``points`` (N, 3) in the base frame, the floor at base-frame height ``floor_z``:
        the points and, after them, the columns' points."""
        above = points[:, 2] - floor_z
        source = points[(above > self.source[0]) & (above <= self.source[1]), :2]
        if len(source) == 0:
            return points
        cells = np.floor(source / self.cell).astype(np.int64)
        cells -= cells.min(axis=0)
        key = cells[:, 0] * (cells[:, 1].max() + 1) + cells[:, 1]  # one integer per floor cell
        _, first = np.unique(key, return_index=True)
        levels = np.asarray(self.levels, dtype=float) + floor_z
        columns = np.empty((len(first), len(levels), 3))
        columns[:, :, :2] = source[first, None, :]
        columns[:, :, 2] = levels
        return np.concatenate([points, columns.reshape(-1, 3)])


@dataclass(frozen=True)
class ShieldConfig:
    """base: the base filter's config. Defaults follow the locomotion teacher's (8 /s decay,
    6 cm clearance, 0.6 m range, a turn costs twice a velocity change) with two differences
    that make it a shield rather than a planner: no acceleration limits (in free space the
    command must pass unchanged; the lag margin, not the acceleration bound, is what keeps
    the barrier under a lagging WBC) and the velocity box of the reference WBC's envelope.
    arms: an end-effector filter config to also filter the arm targets and the height (None:
    base only); its height step and range are replaced by the reference WBC's height rate and
    range (the filter's height must be the executed one), and the base filter then uses the
    smaller of the two clearances: otherwise an arm the arm filter lets come closer than the
    base's clearance makes the base step infeasible, and the base's safest command backs the
    whole robot away from what the arm reaches into.
    memory: remember the clouds of the last seconds (:class:`CloudMemory`; None: the current
    cloud only): the obstacles the arms hit are beside the robot, seen only before it reached
    them. The shield keeps 12 s (a student keeps what its data had): a robot the shield slows
    in front of an obstacle may stand there for seconds, and a face below the cameras' view
    must stay remembered until the feet have passed it. Walking, the memory's radius drops
    points long before either horizon.
    wbc: the tracking model used to estimate the executed base velocity (lag margin).
    protected: the Digit primitives that get barrier rows (held boxes are always added).
    columns: the floor-column prior on the cloud (:class:`FloorColumns`; None: the cloud as
    perceived).
    held_inflation: growth of the held boxes' protected volume [m]. The box's far corners are
    the points farthest out along the arm (the arm servo's lag moves them most), and they meet
    the thin board edges a depth cloud samples worst, so the box grows by more than the reach
    teacher's 1 cm on exact geometry: a cloud point can lie centimetres from the edge it samples.
    The measurements behind these defaults: docs/experiments.md, "Evidence behind the defaults".
    """

    base: BaseFilterConfig = field(default_factory=lambda: BaseFilterConfig(
        dt=0.02, alpha=8.0, d_min=0.06, detection_range=0.6,
        v_max=(_WBC.max_forward, _WBC.max_lateral, _WBC.max_turn), a_max=None, weights=(1.0, 1.0, 2.0),
        tracking_lag=_WBC.tau, tracking_accel=_WBC.accel))
    arms: EndEffectorFilterConfig | None = None
    memory: CloudMemoryConfig | None = field(default_factory=lambda: CloudMemoryConfig(horizon=12.0))
    wbc: ServoWBCConfig = ServoWBCConfig()
    protected: tuple[str, ...] = ALL_GEOMETRY
    resync: float = 0.35  # [rad]: re-plan the arms from the measured joints when they lag more
    start_height: float = STANDING_HEIGHT  # [m]: the pelvis height estimate at reset
    held_inflation: float = 0.02  # [m]
    columns: FloorColumns | None = field(default_factory=FloorColumns)
    # the base filter moves the legs as the servo WBC's gait does (digit.gait.GaitMotionBound)
    leg_motion: bool = True

    def for_wbc(self, wbc: str) -> "ShieldConfig":
        """The shield for the WBC underneath (see ``LocomotionTeacherConfig.for_wbc``: under
        ``"legged"``, rigid rows and the plain first-order lag margin)."""
        if wbc == "legged":
            return replace(self, base=replace(self.base, tracking_accel=None), leg_motion=False)
        return self


@dataclass
class ShieldInfo(AdapterInfo):
    """The shield's report of a step: its filters' results (``base_result`` is None when no
    point was perceived and the command passed unchanged; ``arm_result`` with the arm filter),
    the inner adapter's command (``proposed``) and report (``inner``), the perceived rows it
    dropped as non-finite or masked (``n_ignored_points``), the points the base filter saw
    (``n_points``: current, remembered and floor columns) and the filters' time [ms]."""

    inner: AdapterInfo | None = None
    proposed: WBCCommand | None = None
    n_ignored_points: int = 0
    n_points: int = 0
    shield_ms: float = 0.0


class ShieldedAdapter:
    """``CommandAdapter`` = ``inner`` followed by the base filter (and optionally the arm
    filter) on the perceived point cloud. See the module docstring.

    info: a :class:`ShieldInfo`. An inner adapter that implements ``TracksExecutedCommand``
    (a student with cloud memory or a previous-command input) is told the filtered command.

    Cost: a few milliseconds per step at most (``recal bench shield``; the numbers in
    docs/experiments.md), well inside the 20 ms control period, with or without the arm filter.
    The arm filter stays opt-in because it is not minimal intervention (see the module
    docstring).
    """

    name = "shield"

    def __init__(self, inner: CommandAdapter, config: ShieldConfig = ShieldConfig(),
                 kin: DigitKinematics | None = None):
        if not isinstance(inner, CommandAdapter):
            raise TypeError(f"inner: {type(inner).__name__} does not satisfy the CommandAdapter protocol")
        self.inner, self.config = inner, config
        self.kin = kin or DigitKinematics()
        self._held_key: bytes | None = None
        # executed (v_x, v_y, omega) and WBC height reference, estimated from the commands sent
        self.odometry = CommandOdometry(config.wbc, config.base.dt, config.start_height)
        self.arm_plan: np.ndarray | None = None
        self.memory = CloudMemory(config.memory) if config.memory is not None else None

    @property
    def velocity(self) -> np.ndarray:
        """Estimated executed (v_x, v_y, omega) in the base frame."""
        return self.odometry.velocity

    @property
    def height(self) -> float:
        """Estimated WBC height reference [m]."""
        return self.odometry.height

    # ------------------------------------------------------------------ geometry
    def _build(self, held: np.ndarray) -> None:
        c = self.config
        base = c.base
        if c.arms is not None:  # one clearance for both filters (see ShieldConfig.arms)
            base = replace(base, d_min=min(base.d_min, c.arms.d_min))
        self.base_filter = base_velocity_filter(self.kin, held, base, c.protected, c.held_inflation, gait=c.leg_motion)
        self.arm_filter = None
        if c.arms is not None:
            w = c.wbc
            arms = replace(c.arms, height_velocity=w.height_rate, height_range=(w.min_height, w.max_height))
            self.arm_filter = end_effector_filter(self.kin, held, arms, use_height=True, protected=c.protected,
                                                  held_inflation=c.held_inflation)
        self._held_key = np.asarray(held, dtype=float).tobytes()

    def _ensure_geometry(self, held: np.ndarray) -> None:
        if np.asarray(held, dtype=float).tobytes() != self._held_key:
            self._build(held)

    # ------------------------------------------------------------------ adapter
    def reset(self, observation: Observation) -> None:
        self.inner.reset(observation)
        self._build(observation.held_objects)
        self.odometry.reset()
        self.arm_plan = None
        if self.memory is not None:
            self.memory.reset()

    def _remembered(self, cloud: PointCloudObstacles, base_quat: np.ndarray | None) -> PointCloudObstacles:
        """The current cloud plus the memory, moved by the odometry of the last step
        (``CommandOdometry.motion``)."""
        return PointCloudObstacles(self.memory.update(cloud.valid_points, self.odometry.motion(base_quat)),
                                   name=cloud.name)

    def _with_columns(self, cloud: PointCloudObstacles) -> PointCloudObstacles:
        """The cloud with the floor columns below it (the floor at minus the height estimate)."""
        return PointCloudObstacles(self.config.columns(cloud.valid_points, -self.height), name=cloud.name)

    def shield(self, command: WBCCommand, joint_pos: np.ndarray, points: np.ndarray, points_mask: np.ndarray | None,
               held_objects: np.ndarray, base_quat: np.ndarray | None = None) -> tuple[WBCCommand, ShieldInfo]:
        """Filter one ``WBCCommand`` against a cloud (N, 3) in the base frame (rows with
        ``points_mask`` False or non-finite values are ignored). ``base_quat`` (w, x, y, z):
        the IMU orientation, for the memory's odometry."""
        t0 = time.perf_counter()
        self._ensure_geometry(held_objects)
        cloud = PointCloudObstacles(np.asarray(points, dtype=float), points_mask)
        info = ShieldInfo(n_ignored_points=cloud.n_ignored)
        if self.memory is not None:
            cloud = self._remembered(cloud, base_quat)
        q = np.array(joint_pos, dtype=float)
        u, eta = command.u, command.eta
        w = self.config.wbc
        if self.arm_filter is not None:
            plan = q.copy()
            if self.arm_plan is not None and np.max(np.abs(self.arm_plan - q[12:])) < self.config.resync:
                plan[12:] = self.arm_plan
            target_q = q.copy()
            target_q[12:] = command.u
            targets = self.kin.hand_positions(target_q)
            arm = self.arm_filter.filter(self.kin.to_pinocchio(plan), float(np.clip(eta, w.min_height, w.max_height)),
                                         targets, cloud, current_height=self.height)
            u = np.asarray(arm.arm_joint_targets, dtype=float)
            eta = float(arm.height_target)
            self.arm_plan = u.copy()
            info.arm_result = arm
        q[12:] = u
        dz = self.odometry.planned_dz(eta)  # what the WBC's height does this step
        # The WBC clips to its envelope anyway; filtering the clipped command makes the
        # barrier rows hold for what is executed.
        nominal = self.odometry.clip(command.v, command.omega)
        if len(cloud) == 0:  # nothing perceived: nothing to filter (minimal intervention)
            base_cmd, base = command.v, None
            omega = command.omega
        else:
            # the base is filtered at the pose the arm filter planned: its arm targets and its
            # height (the world, fixed, moves by -dz in the base frame)
            # (the floor columns are for the base filter only: they stand at leg height, where
            # the arm filter moves nothing but the height, and there they only cost time)
            if self.config.columns is not None:
                cloud = self._with_columns(cloud)
            seen = cloud if dz == 0.0 else cloud.transformed(np.eye(3), (0.0, 0.0, -dz))
            base = self.base_filter.filter(self.kin.to_pinocchio(q), nominal, seen, current_velocity=self.velocity)
            base_cmd, omega = base.command[:2], float(base.command[2])
        self.odometry.executed(base_cmd, omega, eta)
        info.base_result = base
        info.blocked_by = blocking_obstacle(command.v, base)
        info.n_points = len(cloud)
        info.shield_ms = (time.perf_counter() - t0) * 1e3
        return WBCCommand(base_cmd, omega, eta, u), info

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None = None) -> tuple[WBCCommand, ShieldInfo]:
        proposed, inner_info = self.inner.adapt(observation, command, privileged)
        out, info = self.shield(proposed, observation.joint_pos, observation.points, observation.points_mask,
                                observation.held_objects, observation.base_quat)
        info.inner, info.proposed = inner_info, proposed
        if isinstance(self.inner, TracksExecutedCommand):  # e.g. a student's odometry: what the WBC got
            self.inner.executed(out)
        return out, info
