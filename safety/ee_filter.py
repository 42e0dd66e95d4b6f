"""End-effector safety filter: one differential-IK QP step with barrier rows.

Decision x = (dq, dz): arm joint displacements [rad] over one control period and a base-height
displacement [m] (optional). Cost (least squares, all in the base frame):

    sum_h w_hand |p_h + J_h x - e_h|^2 + w_posture |q_arm + dq - q_posture|^2
        + w_height (z + dz - z_nom)^2 + damping |x|^2

subject to joint position limits (q_min - q <= dq <= q_max - q), velocity limits
(|dq| <= v_max dt, |dz| <= v_z dt) and one barrier row per protected vertex vs obstacle
(see :mod:`recal.safety.barriers`; x is a displacement, so the rows carry no 1/dt).

The rows are first order in dq (forward kinematics bends). Two checks close that gap, so the
discrete barrier condition holds for the exact kinematics:

* a bound on the remainder: for revolute arm joints a core vertex p moves by
  ``J_p dq + e`` with ``|e| <= R/2 (sum_i |dq_i|)^2`` (each second derivative
  ``d^2 p / dq_i dq_j`` is a double cross product with unit axes, at most the lever arm R, the
  chain length from the first arm joint to p); the virtual height or a prismatic height joint
  upstream of the arm adds nothing. If every row holds with that much slack (and the rows
  dropped as unbinding were dropped with it included), the step is exact as it is. To make
  that the common case where rows bind, the rows are solved already tightened by the bound
  for a step a little larger than the previous one (``remainder_growth``; never below 0 for
  a row whose right side is >= 0): a step no larger needs no other check. Where that bound
  exceeds the rows' slack (Digit's arms at full speed: a few cm) the check below still runs;
* otherwise the supporting-plane bound of every pair is evaluated at the candidate's exact
  forward kinematics (Coal for primitive pairs that fail it), and the step is halved until
  every pair meets ``h_next >= (1 - gamma) H`` (dq = 0 always does from h >= 0).

Height: with ``height_joint`` (a prismatic-z joint of the model), dz is that joint's
displacement and moves exactly its descendants; without it, dz lifts every protected part by
dz relative to the obstacles (the obstacles, fixed in the world, move by -dz in the base frame).
Legs are not protected by this filter (by default only arm links, hands and held boxes are).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial

import coal
import numpy as np
import pinocchio as pin

from .barriers import barrier_rows, discrete_gamma, reference_barrier
from .barriers import binding_pairs
from .obstacles import split_obstacles
from .qp import safest_command
from . import cloud_kernel, row_kernel
from .distances import CLOUD, PairDistances, compute_distances
from .geometry import ProtectedGeometry, all_finite
from .qp import solve_qp, solve_qp_lazy
from .result import EndEffectorResult
from .row_kernel import joint_vertex_maps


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
    # point-cloud reduction (rigorous, see distances): a row set per (primitive, cell of this
    # side [m]) cluster. The hands may move ~0.2 m per step at Digit's joint speed limits, so
    # thousands of points are relevant; clusters cut the rows about 6x. None: one per point
    cluster_size: float | None = 0.1
    max_points_per_geometry: int | None = None
    # exact row generation: first only the cloud points within 1.5 x the last step's largest
    # vertex motion + this margin [m] of each primitive's nearest point; if the step moves some
    # vertex farther, again with the full band (the motion bound over the whole velocity box).
    # None: the full band at once
    lazy_band: float | None = 0.02
    # the rows are tightened by the remainder bound of a step this many times the previous
    # one's |dq| (plus 1e-3 rad): a step within it is exact without the forward-kinematics
    # check; None: untightened rows (the check runs whenever a row binds)
    remainder_growth: float | None = 1.25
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
        cloud_kernel.warm_up()  # the kernels compile (or load) here, not in the first control step
        row_kernel.warm_up()
        self._last_moved: np.ndarray | None = None  # per primitive, the last step's vertex motion [m]
        self._last_step: np.ndarray | None = None  # the last step x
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
        # joints moved by an arm joint (the joint or one of its ancestors is an arm joint)
        self._moved_joints = set()
        for j in range(model.njoints):
            k = j
            while k > 0:
                if k in self.arm_joint_ids:
                    self._moved_joints.add(j)
                    break
                k = model.parents[k]
        # decision columns in the velocity space: arm joints, then the height joint if any
        self._columns = np.array(list(self.arm_v) + ([self.height_v] if (self.use_height and self.height_v is not None) else []),
                                 dtype=np.int64)
        # the remainder bound R/2 (sum |dq|)^2 needs revolute arm joints and a height that is
        # a pure translation upstream of them (virtual, or a prismatic joint no arm joint moves)
        revolute = all("Prismatic" not in model.joints[j].shortname() and not model.joints[j].shortname().startswith("JointModelP")
                       for j in self.arm_joint_ids)
        height_ok = True
        if self.height_q is not None and self.use_height:
            hj = model.getJointId(height_joint)
            name = model.joints[hj].shortname()
            height_ok = (name.startswith("JointModelP") or "Prismatic" in name) and hj not in self._moved_joints
        self._remainder_bound_valid = revolute and height_ok
        self._mask_key, self._mask = None, None

    def _protected_mask(self) -> np.ndarray:
        g = self.geometry
        key = g.revision
        if self._mask_key == key:
            return self._mask
        if self._protected_names is not None:
            mask = np.zeros(g.size, dtype=bool)
            for n in self._protected_names:
                mask[g.index(n)] = True
            mask |= g.held
        else:
            mask = np.array([int(pj) in self._moved_joints for pj in g.parent_joints], dtype=bool) | g.held
        self._mask_key, self._mask, self._mask_index = key, mask, mask.nonzero()[0]
        self._geometry_constants(mask)
        return mask

    def _geometry_constants(self, mask: np.ndarray) -> None:
        """Per primitive: arm columns that move it (G, n_arm) and its lever bound R [m]."""
        model, g = self.model, self.geometry
        arm_set = {int(j): k for k, j in enumerate(self.arm_joint_ids)}
        moves = np.zeros((g.size, self.n_arm), dtype=bool)
        lever = np.zeros(g.size)
        for i in range(g.size):
            # chain from the primitive's joint to the root; lever = length from the first arm joint
            chain, j = [], int(g.parent_joints[i])
            while j > 0:
                chain.append(j)
                j = model.parents[j]
            local = g._place_t[i] + g.local_vertices[i] @ g._place_R[i].T
            length = float(np.max(np.linalg.norm(local[g.vertex_mask[i]], axis=1)))
            best = 0.0
            for j in chain:  # walking rootward: segment lengths accumulate
                if j in arm_set:
                    moves[i, arm_set[j]] = True
                    best = length
                length += float(np.linalg.norm(model.jointPlacements[j].translation))
            lever[i] = best
        self._moves, self._lever = moves.astype(float), lever
        self._no_cap = np.full(self.nx, np.inf)

    # ------------------------------------------------------------------ maths
    def point_map(self):
        """A(p) = [J_p[:, arm], height column] for the current geometry state."""
        geo = self.geometry
        arm_v, hv, use_h = self.arm_v, self.height_v, self.use_height

        def point_map(g: np.ndarray, p: np.ndarray) -> np.ndarray:
            if len(p) == 1 and getattr(geo, "_J_world", None) is None:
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

    def _vertex_maps(self, idx: np.ndarray, umax: np.ndarray, e_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A of every core vertex of the primitives ``idx``: (G, 8, 3, nx), zero elsewhere, and
        smax (G, 8): ``sum_i |A_i(v)| umax_i + E_max``, the most the vertex moves over any step
        in the box ``|x| <= umax`` (E_max alone for the other primitives)."""
        geo = self.geometry
        support = self._column_support()
        if support is not None:  # one compiled pass (row_kernel)
            return joint_vertex_maps(geo.vertices, idx, support, np.ascontiguousarray(geo.world_jacobian()[:, self._columns]), self.nx,
                                     self.use_height and self.height_v is None, umax, e_max)
        A = np.zeros((geo.size, 8, 3, self.nx))
        if len(idx):
            pts = geo.vertices[idx].reshape(-1, 3)
            cols = self._columns
            J = geo.point_jacobians(idx.repeat(8), pts, cols)  # (8k, 3, len(cols))
            A[idx, :, :, : J.shape[2]] = J.reshape(len(idx), 8, 3, J.shape[2])
            if self.use_height and self.height_v is None:
                A[idx, :, 2, self.n_arm] = 1.0
        # |A(v) x| + E <= sum_i |A_i(v)| umax_i + E_max for every x in the box
        smax = np.sqrt(np.einsum("gkij,gkij->gkj", A, A)) @ umax + e_max[:, None]
        return A, smax

    def _column_support(self) -> np.ndarray | None:
        """(G, len(columns)) 0/1: the decision columns that move each primitive, for the
        compiled vertex maps; None when a protected primitive hangs on a chain whose Jacobian
        ``data.J`` does not give by masking (mimic joints: the per-joint path). Cached per
        geometry set."""
        geo = self.geometry
        key = geo.revision
        cache = getattr(self, "_support_cache", None)
        if cache is None or cache[0] != key:
            per_primitive = [geo.joint_support(int(j)) for j in geo.parent_joints]
            fast = all(per_primitive[i][1] for i in self._mask_index.tolist())
            support = (np.ascontiguousarray(np.array([sup for sup, _ in per_primitive])[:, self._columns], dtype=float)
                       if fast else None)
            cache = self._support_cache = (key, support)
        return cache[1]

    def _bound_constants(self):
        """(per-step velocity bounds (nx,) with the height's last, lower and upper position
        limits (nx,): the arm joints' and, for the height, the joint's or ``height_range``)
        for the current config (cached)."""
        c, m = self.config, self.model
        cache = getattr(self, "_bound_cache", None)
        if cache is None or cache[0] is not c:
            vstep = m.velocityLimit[self.arm_v] * c.joint_velocity_scale * c.dt
            q_lo, q_hi = m.lowerPositionLimit[self.arm_q], m.upperPositionLimit[self.arm_q]
            if self.use_height:
                vstep = np.append(vstep, c.height_velocity * c.dt)
                if self.height_q is not None:
                    z_lo, z_hi = m.lowerPositionLimit[self.height_q], m.upperPositionLimit[self.height_q]
                else:
                    z_lo, z_hi = c.height_range
                q_lo, q_hi = np.append(q_lo, z_lo), np.append(q_hi, z_hi)
            cache = (c, (vstep, q_lo, q_hi))
            self._bound_cache = cache
        return cache[1]

    def _bounds(self, q: np.ndarray, z: float):
        """(lb, ub, umax) of the step x at (q, z) (see :func:`row_kernel.step_bounds`)."""
        vstep, q_lo, q_hi = self._bound_constants()
        pos = q.take(self.arm_q)
        if self.use_height:
            pos = np.append(pos, z)
        return row_kernel.step_bounds(pos, vstep, q_lo, q_hi)

    def _remainder(self, x: np.ndarray, growth: float = 1.0, pad: float = 0.0, cap: np.ndarray | None = None) -> np.ndarray:
        """E per primitive [m]: ``R/2 (sum of s_i over the arm joints moving it)^2`` with
        ``s_i = min(growth |x_i| + pad, cap_i)`` (by default the step x's magnitudes)."""
        if cap is None:
            cap = self._no_cap
        return row_kernel.remainder_bounds(self._moves, self._lever, x, float(growth), float(pad), cap)

    def _hand_constants(self):
        """Per hand frame: (frame id, whether data.J is exact for it, its supporting decision
        columns (len(columns),) as 0/1) (cached), and for the compiled path (every hand exact)
        the arrays (parent joints, positions in them, supports) or None."""
        if getattr(self, "_hand_cache", None) is None:
            m, geo, cols = self.model, self.geometry, self._columns
            out = []
            for f in self.hand_frames:
                sup, fast = geo.joint_support(int(m.frames[f].parentJoint))
                out.append((f, fast, sup[cols].astype(float)))
            compiled = None
            if all(fast for _, fast, _ in out):
                compiled = (np.array([m.frames[f].parentJoint for f in self.hand_frames], dtype=np.int64),
                            np.array([m.frames[f].placement.translation for f in self.hand_frames]).reshape(-1, 3),
                            np.ascontiguousarray([sup for _, _, sup in out]))
            self._hand_cache = (out, compiled)
        return self._hand_cache

    def _hand_jacobians(self):
        """(positions (H, 3), Jacobians (H, 3, nx)) of the hand frames at the geometry's state."""
        m, geo = self.model, self.geometry
        d = geo.data
        cols = self._columns
        per_hand, compiled = self._hand_constants()
        if compiled is not None and geo.joint_poses is not None:  # one compiled pass
            joints, local, support = compiled
            return row_kernel.frame_point_maps(geo.joint_poses, joints, local, support,
                                               np.ascontiguousarray(geo.world_jacobian()[:, cols]), self.nx)
        Jc = geo.world_jacobian()[:, cols]
        nh = len(self.hand_frames)
        pos = np.empty((nh, 3))
        Jx = np.zeros((nh, 3, self.nx))
        for k, (f, fast, sup) in enumerate(per_hand):
            pos[k] = pin.updateFramePlacement(m, d, f).translation
            if fast:
                J = Jc * sup
                px, py, pz = pos[k]
                lin = Jx[k, :, : len(cols)]
                np.subtract(J[0], py * J[5] - pz * J[4], out=lin[0])
                np.subtract(J[1], pz * J[3] - px * J[5], out=lin[1])
                np.subtract(J[2], px * J[4] - py * J[3], out=lin[2])
            else:
                Jx[k, :, : len(cols)] = np.reshape(pin.getFrameJacobian(m, d, f, pin.LOCAL_WORLD_ALIGNED), (6, -1))[:3, cols]
        return pos, Jx

    def _cost_constant(self) -> np.ndarray:
        """The constant part of the Hessian: damping, posture and height weights (cached)."""
        c = self.config
        cache = getattr(self, "_cost_cache", None)
        if cache is None or cache[0] is not c:
            H0 = c.damping * np.eye(self.nx)
            n = self.n_arm
            H0[np.arange(n), np.arange(n)] += c.posture_weight
            if self.use_height:
                H0[n, n] += c.height_weight
            cache = self._cost_cache = (c, H0)
        return cache[1]

    def _cost(self, q, z, hand_targets, z_nom):
        c = self.config
        pos, Jx = self._hand_jacobians()
        height_gradient = c.height_weight * (z - z_nom) if self.use_height else 0.0
        return row_kernel.tracking_cost(np.ascontiguousarray(Jx), pos, hand_targets, float(c.hand_weight),
                                        self._cost_constant(), q.take(self.arm_q) - self.posture,
                                        float(c.posture_weight), float(height_gradient))

    def _hand_positions(self, q, dz_virtual=0.0):
        m, d = self.model, self.data
        chain = self.geometry.chain
        compiled = self._hand_constants()[1]
        if chain is not None and compiled is not None:
            out = chain.points(q, compiled[0], compiled[1])
        else:
            pin.forwardKinematics(m, d, q)
            out = np.array([pin.updateFramePlacement(m, d, f).translation for f in self.hand_frames]).reshape(-1, 3)
        if dz_virtual:
            out[:, 2] += dz_virtual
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
        q = np.ascontiguousarray(q, dtype=float)
        if q.shape != (self.model.nq,):
            raise ValueError(f"q: expected shape ({self.model.nq},), got {q.shape}")
        if not all_finite(q):
            raise ValueError("q: contains NaN or infinite values")
        targets = np.ascontiguousarray(hand_targets, dtype=float)
        if targets.shape != (len(self.hand_frames), 3):
            raise ValueError(
                f"hand_targets: expected shape ({len(self.hand_frames)}, 3), got {targets.shape}"
            )
        if not all_finite(targets):
            raise ValueError("hand_targets: contains NaN or infinite values")
        z = float(q[self.height_q]) if self.height_q is not None else float(current_height)
        if height is not None and not np.isfinite(height):
            raise ValueError("height: must be finite")
        z_nom = z if height is None else float(height)
        prims, cloud = split_obstacles(obstacles)
        mask = self._protected_mask()

        geo = self.geometry
        geo.update(q, jacobians=True)
        lb, ub, umax = self._bounds(q, z)
        idx = self._mask_index
        has_cloud = cloud is not None and len(cloud) > 0
        have_obstacles = (prims is not None and len(prims) > 0) or has_cloud
        e_max = self._remainder(umax)
        if have_obstacles:
            A, smax = self._vertex_maps(idx, umax, e_max)
            band = smax.max(axis=1) + 1e-6
        else:
            A, smax, band = None, np.inf, None
        H, g = self._cost(q, z, targets, z_nom)
        e_rows = None  # per primitive, the remainder bound the rows are tightened by
        if (have_obstacles and c.remainder_growth is not None and self._remainder_bound_valid
                and self._last_step is not None and self._last_step.shape == umax.shape):
            e_rows = self._remainder(self._last_step, c.remainder_growth, 1e-3, umax)
        thin = band
        if (band is not None and c.lazy_band is not None and has_cloud
                and self._remainder_bound_valid and self._last_moved is not None
                and self._last_moved.shape == band.shape):
            thin = np.minimum(band, 1.5 * self._last_moved + c.lazy_band)
            if np.all(thin.take(idx) > 0.5 * band.take(idx)):
                thin = band  # hardly thinner: not worth a second solve when it fails
        pairs, rows, solved, x, feasible, slack, qp_ms, t_dist = self._solve(H, g, lb, ub, prims, cloud, mask, thin,
                                                                             smax, A, e_rows)
        moved = self._moved(x, A) if A is not None and has_cloud else None  # only the lazy band reads it
        if thin is not band and not self._band_covers(moved, thin, pairs):
            pairs, rows, solved, x, feasible, slack, ms, t_dist = self._solve(H, g, lb, ub, prims, cloud, mask, band,
                                                                              smax, A, e_rows)
            moved = self._moved(x, A)
            qp_ms += ms
        self._last_moved = moved
        t_check = time.perf_counter()
        if len(pairs) and not self._linear_step_is_exact(x, rows, pairs):
            x = self._exact_step(q, x, pairs, prims, rows)
        self._last_step = x
        check_ms = (time.perf_counter() - t_check) * 1e3
        q_next = q.copy()
        q_next[self.arm_q] += x[: self.n_arm]
        dz = x[self.n_arm] if self.use_height else 0.0
        if self.height_q is not None:
            q_next[self.height_q] += dz
        return EndEffectorResult(
            command=x,
            feasible=bool(feasible),
            name_active_pairs=partial(binding_pairs, tuple(geo.names), pairs, solved, x.copy(), prims, cloud, slack),
            min_barrier=float(pairs.distance.min() - c.d_min) if len(pairs) else float("inf"),
            slack=float(slack),
            n_ignored_points=pairs.n_ignored_points,
            distance_ms=(t_dist - t0) * 1e3 + check_ms,
            qp_ms=qp_ms,
            total_ms=(time.perf_counter() - t0) * 1e3,
            n_rows=len(rows.h),
            rows=rows,
            arm_joint_targets=q_next[self.arm_q],
            height_target=(z + dz) if self.use_height else None,
            reach_hands=partial(self._hand_positions, q_next),
        )

    def _solve(self, H, g, lb, ub, prims, cloud, mask, band, smax, A, e_rows=None):
        """Distances with ``band``, barrier rows and the QP: (pairs, rows, the rows as solved
        (tightened by ``e_rows`` per primitive), x, feasible, slack, qp_ms, the time the distances
        were done)."""
        c, geo = self.config, self.geometry
        pairs = compute_distances(
            geo, prims, cloud, c.detection_range, c.cluster_size, c.max_points_per_geometry, mask, band
        )
        t_dist = time.perf_counter()
        rows = barrier_rows(geo, pairs, None if A is not None else self.point_map(), c.gamma, c.d_min, 0.0, None,
                            smax, vertex_maps=A)
        h = rows.h
        if e_rows is not None and len(h):
            # tightened by at most the row's own right side: x = 0 stays feasible from h >= 0
            h = row_kernel.tightened(h, e_rows, rows.pair, pairs.geometry)
        # H >= damping I: with damping > 0 the minimiser is unique, and solving with the rows it
        # needs gives the full solution
        if c.damping > 0.0:
            # first guess: the rows the previous step's solution violates or meets within 5 mm
            # (rows about to bind; 1.43 -> 1.17 solves per call in the benchmark)
            sol = solve_qp_lazy(H, g, rows.G, h, lb, ub, c.solver, x_guess=self._last_step, guess_margin=0.005)
        else:
            sol = solve_qp(H, g, rows.G, h, lb, ub, c.solver)
        qp_ms = sol.solve_ms
        feasible, slack = sol.success, 0.0
        # the rows the returned x was solved against (the safest command uses the untightened ones)
        solved = rows._replace(h=h) if sol.success and h is not rows.h else rows
        if sol.success:
            x = sol.x
        else:
            x, slack, ms = safest_command(rows, np.eye(self.nx), lb, ub, c.solver)
            qp_ms += ms
        if not all_finite(x):
            x = np.where(np.isfinite(x), x, 0.0)
        return pairs, rows, solved, x, feasible, slack, qp_ms, t_dist

    def _moved(self, x: np.ndarray, A: np.ndarray) -> np.ndarray:
        """Per primitive, the most any core vertex moves over the step x: ``|A(v) x| + E(x)``
        (exact, with the remainder bound)."""
        return row_kernel.vertex_motion(A, self._mask_index, x) + self._remainder(x)

    def _band_covers(self, moved: np.ndarray, band: np.ndarray, pairs: PairDistances) -> bool:
        """Whether the cloud points beyond ``band`` (per primitive) cannot bind at a step that
        moves each primitive's vertices by at most ``moved``: such a point has ``h_x - (1 -
        gamma) H >= band`` when no pair penetrates the margin (H >= 0). Then the step solves the
        problem with every point too (their rows, a superset, hold at it), and the exact check
        needs no other vertex (halving the step only shortens the motion)."""
        if len(pairs) and pairs.distance.min() < self.config.d_min:
            return False
        idx = self._mask_index
        return bool((moved.take(idx) < band.take(idx)).all())

    def _linear_step_is_exact(self, x: np.ndarray, rows, pairs: PairDistances) -> bool:
        """True when every row holds with slack >= the remainder bound E of the step."""
        if not self._remainder_bound_valid:
            return False
        if rows.inactive:
            return True  # every row was dropped with E_max included
        c = np.ascontiguousarray
        return bool(row_kernel.rows_hold_with_slack(c(rows.G), c(rows.h), c(x), c(rows.pair), c(pairs.geometry),
                                                    self._remainder(x)))

    def _lower_bounds_at(self, q_next, dz_virtual, pairs: PairDistances, prims) -> np.ndarray:
        """Lower bound on the exact h_next + d_min of every pair (supporting planes at the exact
        forward kinematics; Coal's exact distance where that is larger for a primitive pair)."""
        geo = self.geometry
        R, t, V = geo.poses_at(q_next, self.data, dz_virtual)
        g = pairs.geometry
        Vg = V[g]
        plane = np.einsum("pkj,pj->pk", Vg - pairs.core_point[:, None, :], pairs.normal)
        plane = np.where(geo.vertex_mask[g], plane, np.inf).min(axis=1)
        return pairs.distance - pairs.offsets + plane, R, t

    def _exact_step(self, q, x, pairs, prims, rows=None) -> np.ndarray:
        """Halve the step until every pair meets ``h_next >= (1 - gamma) H`` at the exact
        forward kinematics (or does not decrease: ``h_next >= h - tau``).

        With ``rows`` (and a valid remainder bound) only the row vertices are evaluated: a
        vertex whose row was dropped has ``sigma + h - tau - (1 - gamma) H >= smax``, the bound
        on its exact displacement for any step in the box, so its supporting plane already
        meets the condition.
        """
        c = self.config
        if not x.any():
            return x
        h = pairs.distance - c.d_min
        tau = pairs.offsets
        need = (1.0 - c.gamma) * reference_barrier(pairs, h)
        floor = np.minimum(need - 1e-12, h - tau)  # h_next >= floor: the pair is fine
        is_prim = None
        use_rows = rows is not None and rows.vertex is not None and self._remainder_bound_valid
        if use_rows:
            base = pairs.distance - tau - c.d_min - floor
            normal, core = np.ascontiguousarray(pairs.normal), np.ascontiguousarray(pairs.core_point)
        for _ in range(c.backtracking_steps + 1):
            if not x.any():
                return x
            q_next = q.copy()
            q_next[self.arm_q] += x[: self.n_arm]
            dz = x[self.n_arm] if self.use_height else 0.0
            if self.height_q is not None:
                q_next[self.height_q] += dz
                dz_virtual = 0.0
            else:
                dz_virtual = dz
            if use_rows:
                R = t = None  # only the protected primitives' vertices: the row vertices are theirs
                V = self.geometry.vertices_at(q_next, self.data, dz_virtual, self._mask_index)
                ok = row_kernel.pairs_meeting_planes(V.reshape(-1, 3), rows.vertex, rows.pair, normal, core, base)
                if ok.all():
                    return x
            else:
                lower, R, t = self._lower_bounds_at(q_next, dz_virtual, pairs, prims)
                ok = lower - c.d_min >= floor
            if is_prim is None:
                is_prim = (pairs.obstacle != CLOUD).nonzero()[0]
            failed = is_prim[~ok[is_prim]].tolist()
            if failed and R is None:
                R, t, _ = self.geometry.poses_at(q_next, self.data, dz_virtual)
            for k in failed:  # the plane bound failed: exact distance
                gi, oi = int(pairs.geometry[k]), int(pairs.obstacle[k])
                tf = coal.Transform3s(R[gi], t[gi])
                d = coal.distance(self.geometry.shapes[gi], tf, prims.shapes[oi], prims.transforms[oi],
                                  coal.DistanceRequest(), coal.DistanceResult())
                ok[k] = d - c.d_min >= floor[k]
            if ok.all():
                return x
            x = 0.5 * x
        return np.zeros_like(x)
