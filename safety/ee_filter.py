"""End-effector safety filter: one differential-IK QP step with barrier rows.

Decision x = (dq, dz): arm joint displacements [rad] over one control period and a base-height
displacement [m] (optional). Cost (least squares, all in the base frame):

    sum_h w_hand |p_h + J_h x - e_h|^2 + w_posture |q_arm + dq - q_posture|^2
        + w_height (z + dz - z_nom)^2 + damping |x|^2

subject to joint position limits (q_min - q <= dq <= q_max - q), velocity limits
(|dq| <= v_max dt, |dz| <= v_z dt) and one barrier row per protected vertex vs obstacle
(see :mod:`recal.safety.barriers`; x is a displacement, so the rows carry no 1/dt).

The rows are first order in dq (forward kinematics bends). A short exact check closes that
gap: the candidate configuration is evaluated with exact distances on every pair in rows, and
the step is halved until every pair meets ``h_next >= (1 - gamma) h`` (dq = 0 always does from
h >= 0), so the discrete barrier condition holds for the exact kinematics.

Height: with ``height_joint`` (a prismatic-z joint of the model), dz is that joint's
displacement and moves exactly its descendants; without it, dz lifts every protected part by
dz relative to the obstacles (the obstacles, fixed in the world, move by -dz in the base frame).
Legs are not protected by this filter (by default only arm links, hands and held boxes are).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from .barriers import barrier_rows, discrete_gamma
from .base_filter import _active_pairs, _as_obstacle_lists, safest_command
from .distances import CLOUD, PairDistances, compute_distances, point_primitive_distances, primitive_distances
from .geometry import ProtectedGeometry
from .qp import solve_qp
from .result import EndEffectorResult


@dataclass(frozen=True)
class EndEffectorFilterConfig:
    """Parameters of :class:`EndEffectorFilter` (SI units)."""

    dt: float = 0.02  # control period [s]
    alpha: float = 5.0  # barrier decay rate [1/s]
    d_min: float = 0.03  # clearance [m]
    detection_range: float = 0.4  # [m]
    hand_weight: float = 1.0  # [1/m^2]
    posture_weight: float = 1e-3  # [1/rad^2]
    height_weight: float = 1.0  # [1/m^2]
    damping: float = 1e-4  # Levenberg-Marquardt term on x
    joint_velocity_scale: float = 1.0  # fraction of the model's velocity limits used
    height_velocity: float = 0.3  # |dz/dt| limit [m/s]
    height_range: tuple[float, float] = (-np.inf, np.inf)  # for a virtual height [m]
    backtracking_steps: int = 4  # halvings of the step before giving up (dq = 0)
    cluster_size: float | None = 0.03
    max_points_per_geometry: int | None = 32
    solver: str = "daqp"

    @property
    def gamma(self) -> float:
        return discrete_gamma(self.alpha, self.dt)


class EndEffectorFilter:
    """Differential-IK filter of hand targets with barrier rows.

    Args:
        geometry: protected primitives of the robot (held boxes included).
        arm_joint_names: the joints the filter moves (order of ``arm_joint_targets``).
        hand_frame_names: frames tracked by the hand targets.
        height_joint: name of a prismatic-z joint for the base height, or None for a virtual
            height (every protected part moves with dz); set ``use_height=False`` for none.
        config: :class:`EndEffectorFilterConfig`.
        protected_names: primitives with barrier rows (default: those moved by the arm joints,
            plus held boxes).
        posture: arm posture to regularise toward (default: the model's neutral).
    """

    def __init__(
        self,
        geometry: ProtectedGeometry,
        arm_joint_names: list[str],
        hand_frame_names: list[str],
        height_joint: str | None = None,
        config: EndEffectorFilterConfig | None = None,
        protected_names: list[str] | None = None,
        posture: np.ndarray | None = None,
        use_height: bool = True,
    ) -> None:
        self.geometry = geometry
        self.config = config or EndEffectorFilterConfig()
        model = geometry.model
        self.model = model
        for name in arm_joint_names:
            if not model.existJointName(name):
                raise ValueError(f"arm_joint_names: '{name}' is not a joint of the model")
            if model.joints[model.getJointId(name)].nv != 1:
                raise ValueError(f"arm_joint_names: '{name}' is not a 1-dof joint")
        for name in hand_frame_names:
            if not model.existFrame(name):
                raise ValueError(f"hand_frame_names: '{name}' is not a frame of the model")
        self.arm_joint_names = list(arm_joint_names)
        self.hand_frame_names = list(hand_frame_names)
        self.arm_joint_ids = [model.getJointId(n) for n in arm_joint_names]
        self.arm_q = np.array([model.joints[j].idx_q for j in self.arm_joint_ids])
        self.arm_v = np.array([model.joints[j].idx_v for j in self.arm_joint_ids])
        self.hand_frames = [model.getFrameId(n) for n in hand_frame_names]
        self.height_q = self.height_v = None
        if height_joint is not None:
            if not model.existJointName(height_joint):
                raise ValueError(f"height_joint: '{height_joint}' is not a joint of the model")
            j = model.joints[model.getJointId(height_joint)]
            self.height_q, self.height_v = j.idx_q, j.idx_v
        self.use_height = bool(use_height)
        self.n_arm = len(self.arm_v)
        self.nx = self.n_arm + (1 if self.use_height else 0)
        self.posture = (
            pin.neutral(model)[self.arm_q] if posture is None else np.asarray(posture, float).reshape(-1)
        )
        if self.posture.shape != (self.n_arm,):
            raise ValueError(f"posture: expected shape ({self.n_arm},), got {self.posture.shape}")
        self._protected_names = protected_names
        self.data = model.createData()

    def _protected_mask(self) -> np.ndarray:
        g = self.geometry
        if self._protected_names is not None:
            mask = np.zeros(g.size, dtype=bool)
            for n in self._protected_names:
                mask[g.index(n)] = True
            return mask | g.held
        # moved by an arm joint: the joint or one of its ancestors is an arm joint
        parents = self.model.parents
        moved = set()
        for j in range(self.model.njoints):
            k = j
            while k > 0:
                if k in self.arm_joint_ids:
                    moved.add(j)
                    break
                k = parents[k]
        return np.array([int(pj) in moved for pj in g.parent_joints]) | g.held

    # ------------------------------------------------------------------ maths
    def point_map(self):
        """A(p) = [J_p[:, arm], height column] for the current geometry state."""
        geo = self.geometry
        arm_v, hv, use_h = self.arm_v, self.height_v, self.use_height

        def point_map(g: np.ndarray, p: np.ndarray) -> np.ndarray:
            if len(p) == 1 and not hasattr(geo, "joint_jacobians"):
                return np.zeros((1, 3, self.nx))
            J = geo.point_jacobians(g, p)
            A = np.zeros((len(p), 3, self.nx))
            A[:, :, : self.n_arm] = J[:, :, arm_v]
            if use_h:
                if hv is not None:
                    A[:, :, self.n_arm] = J[:, :, hv]
                else:
                    A[:, 2, self.n_arm] = 1.0
            return A

        return point_map

    def _bounds(self, q: np.ndarray, z: float):
        c, m = self.config, self.model
        qa = q[self.arm_q]
        vstep = m.velocityLimit[self.arm_v] * c.joint_velocity_scale * c.dt
        lb = np.maximum(-vstep, m.lowerPositionLimit[self.arm_q] - qa)
        ub = np.minimum(vstep, m.upperPositionLimit[self.arm_q] - qa)
        if self.use_height:
            zstep = c.height_velocity * c.dt
            if self.height_q is not None:
                zlo = m.lowerPositionLimit[self.height_q] - z
                zhi = m.upperPositionLimit[self.height_q] - z
            else:
                zlo, zhi = c.height_range[0] - z, c.height_range[1] - z
            lb = np.append(lb, max(-zstep, zlo))
            ub = np.append(ub, min(zstep, zhi))
        # outside a limit: allow moving back in, never further out
        lb = np.minimum(lb, np.maximum(ub, -np.abs(lb)))
        lb = np.minimum(lb, ub)
        return lb, ub

    def _cost(self, q, z, hand_targets, z_nom):
        c = self.config
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        H = c.damping * np.eye(self.nx)
        g = np.zeros(self.nx)
        for f, target in zip(self.hand_frames, hand_targets):
            J = pin.getFrameJacobian(m, d, f, pin.LOCAL_WORLD_ALIGNED)[:3]
            Jx = np.zeros((3, self.nx))
            Jx[:, : self.n_arm] = J[:, self.arm_v]
            if self.use_height and self.height_v is not None:
                Jx[:, self.n_arm] = J[:, self.height_v]
            e = d.oMf[f].translation - target
            H += c.hand_weight * Jx.T @ Jx
            g += c.hand_weight * Jx.T @ e
        qa = q[self.arm_q]
        H[: self.n_arm, : self.n_arm] += c.posture_weight * np.eye(self.n_arm)
        g[: self.n_arm] += c.posture_weight * (qa - self.posture)
        if self.use_height:
            H[self.n_arm, self.n_arm] += c.height_weight
            g[self.n_arm] += c.height_weight * (z - z_nom)
        return H, g

    def _hand_positions(self, q, dz_virtual):
        pin.framesForwardKinematics(self.model, self.data, q)
        out = np.array([self.data.oMf[f].translation for f in self.hand_frames]).reshape(-1, 3)
        return out

    # ------------------------------------------------------------------ main
    def filter(
        self,
        q: np.ndarray,
        height: float | None,
        hand_targets,
        obstacles=None,
        current_height: float = 0.0,
    ) -> EndEffectorResult:
        """One filter step.

        Args:
            q: configuration (nq,) of the geometry's model.
            height: commanded base height [m] (None: hold the current one). With a height
                joint it is that joint's target position; otherwise a height in the same units
                as ``current_height``.
            hand_targets: (H, 3) base-frame hand targets [m], one per hand frame.
            obstacles: PrimitiveObstacles and/or PointCloudObstacles in the base frame.
            current_height: current virtual height [m] (ignored with a height joint).
        """
        t0 = time.perf_counter()
        c = self.config
        q = np.asarray(q, dtype=float)
        if q.shape != (self.model.nq,):
            raise ValueError(f"q: expected shape ({self.model.nq},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q: contains NaN or infinite values")
        targets = np.asarray(hand_targets, dtype=float)
        if targets.shape != (len(self.hand_frames), 3):
            raise ValueError(
                f"hand_targets: expected shape ({len(self.hand_frames)}, 3), got {targets.shape}"
            )
        if not np.all(np.isfinite(targets)):
            raise ValueError("hand_targets: contains NaN or infinite values")
        z = float(q[self.height_q]) if self.height_q is not None else float(current_height)
        if height is not None and not np.isfinite(height):
            raise ValueError("height: must be finite")
        z_nom = z if height is None else float(height)
        prims, cloud = _as_obstacle_lists(obstacles)
        mask = self._protected_mask()

        geo = self.geometry
        geo.update(q, jacobians=True)
        pairs = compute_distances(
            geo, prims, cloud, c.detection_range, c.cluster_size, c.max_points_per_geometry, mask
        )
        t_dist = time.perf_counter()
        lb, ub = self._bounds(q, z)
        smax = float(np.sum(np.maximum(np.abs(lb), np.abs(ub)))) * 1.5  # lever arms < 1.5 m
        rows = barrier_rows(geo, pairs, self.point_map(), c.gamma, c.d_min, 0.0, None, smax)
        H, g = self._cost(q, z, targets, z_nom)

        sol = solve_qp(H, g, rows.G, rows.h, lb, ub, c.solver)
        qp_ms = sol.solve_ms
        feasible, slack = sol.success, 0.0
        if sol.success:
            x = sol.x
        else:
            x, slack, ms = safest_command(rows, np.eye(self.nx), lb, ub, c.solver)
            qp_ms += ms
        x = np.where(np.isfinite(x), x, 0.0)
        t_check = time.perf_counter()
        if len(pairs):
            x = self._exact_step(q, x, pairs, prims, cloud, mask)
        check_ms = (time.perf_counter() - t_check) * 1e3
        q_next = q.copy()
        q_next[self.arm_q] += x[: self.n_arm]
        dz = x[self.n_arm] if self.use_height else 0.0
        if self.height_q is not None:
            q_next[self.height_q] += dz
        hands = self._hand_positions(q_next, dz)
        geo.update(q, jacobians=True)  # leave the geometry at the input configuration
        return EndEffectorResult(
            command=x,
            feasible=bool(feasible),
            active_pairs=_active_pairs(geo, pairs, rows, x, prims, cloud, slack),
            min_barrier=float(np.min(pairs.distance) - c.d_min) if len(pairs) else float("inf"),
            slack=float(slack),
            n_ignored_points=pairs.n_ignored_points,
            distance_ms=(t_dist - t0) * 1e3 + check_ms,
            qp_ms=qp_ms,
            total_ms=(time.perf_counter() - t0) * 1e3,
            n_rows=len(rows.h),
            arm_joint_targets=q_next[self.arm_q],
            height_target=(z + dz) if self.use_height else None,
            hand_positions=hands,
        )

    def _pair_distances_at(self, q_next, dz_virtual, pairs: PairDistances, prims, cloud) -> np.ndarray:
        """Exact distances of the same (primitive, obstacle / point) pairs at a candidate."""
        geo = self.geometry
        geo.update(q_next, jacobians=False, z_offset=dz_virtual)
        d = np.empty(len(pairs))
        is_pt = pairs.obstacle == CLOUD
        if np.any(is_pt):
            d[is_pt] = point_primitive_distances(geo, pairs.geometry[is_pt], pairs.obstacle_point[is_pt])[0]
        import coal

        req = coal.DistanceRequest()
        for k in np.flatnonzero(~is_pt).tolist():
            gi, oi = int(pairs.geometry[k]), int(pairs.obstacle[k])
            d[k] = coal.distance(geo.shapes[gi], geo.transforms[gi], prims.shapes[oi], prims.transforms[oi], req, coal.DistanceResult())
        return d

    def _exact_step(self, q, x, pairs, prims, cloud, mask) -> np.ndarray:
        c = self.config
        h = pairs.distance - c.d_min
        need = (1.0 - c.gamma) * h
        for _ in range(c.backtracking_steps + 1):
            if not np.any(x):
                return x
            q_next = q.copy()
            q_next[self.arm_q] += x[: self.n_arm]
            dz = x[self.n_arm] if self.use_height else 0.0
            if self.height_q is not None:
                q_next[self.height_q] += dz
                dz_virtual = 0.0
            else:
                dz_virtual = dz
            h_next = self._pair_distances_at(q_next, dz_virtual, pairs, prims, cloud) - c.d_min
            # pairs already violating may only improve
            ok = (h_next >= need - 1e-9) | (h_next >= h)
            if np.all(ok):
                return x
            x = 0.5 * x
        return np.zeros_like(x)
