"""End-effector safety filter: one differential-IK QP step with barrier rows.

Decision x = (dq, dz): arm joint displacements [rad] over one control period and a base-height
displacement [m] (optional). Cost (least squares, all in the base frame):

    sum_h w_hand |p_h + J_h x - e_h|^2 + w_posture |q_arm + dq - q_posture|^2
        + w_height (z + dz - z_nom)^2 + damping |x|^2

subject to joint position limits (q_min - q <= dq <= q_max - q), velocity limits
(|dq| <= v_max dt, |dz| <= v_z dt) and one barrier row per protected vertex vs obstacle
(see :mod:`recal.safety.barriers`; x is a displacement, so the rows carry no 1/dt). Each
comes from its own source (:mod:`recal.safety.rows`): :class:`ArmBarrierRows`,
:class:`JointPositionLimits`, :class:`JointVelocityLimits`, plus any the user adds.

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

import math
import time
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from .barriers import BarrierRows, PointMap, barrier_rows, binding_pairs, discrete_gamma, reference_barrier
from . import cloud_kernel, row_kernel
from .distances import CLOUD, PairDistances, certified_distance, compute_distances
from .geometry import MAX_VERTICES, ProtectedGeometry, all_finite
from .obstacles import split_obstacles
from .qp import safest_command, solve_qp, solve_qp_lazy
from .result import EndEffectorResult
from .row_kernel import joint_vertex_maps
from .rows import Bounds, Constraint, collected_rows, intersected_bounds, split_sources, stacked
from .self_collision import SelfCollisionPairs, SelfCollisionRows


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


_NO_STEP = np.zeros(0)  # no last step for the compiled step terms
_ZERO = np.zeros(1)  # vertex_rows: one offset / margin 0 for every pair


class ArmStep(NamedTuple):
    """What the end-effector filter's row and bound sources read at one step (base frame, SI).
    The bounds are asked for before the distances (they size the band of points kept), so
    ``pairs`` and the vertex maps are None there."""

    q: np.ndarray  # configuration of the geometry's model (nq,); the geometry is updated at it
    height: float  # current base height z [m] (the height joint's, or the virtual one)
    pairs: PairDistances | None = None  # the pairs in range this step
    # (valid during the step: the filter rewrites these arrays at the next one)
    vertex_maps: np.ndarray | None = None  # A(v) of every core vertex (G, 8, 3, nx), see barriers
    max_displacement: np.ndarray | float = np.inf  # (G, 8) [m]: the most a vertex moves over any step


class ArmBarrierRows:
    """The barrier rows of the step x = (dq, dz): per protected core vertex v and pair in range,

        -n^T A(v) x <= sigma + h - tau - (1 - gamma) H,   A(v) = [J_v[:, arm], height column],

    (see :mod:`recal.safety.barriers`; x is a displacement, so no 1/dt), first order in dq: the
    filter closes the gap with the remainder bound and the exact check (module docstring).

    Args:
        geometry: the protected primitives (updated by the filter with Jacobians).
        config: :class:`EndEffectorFilterConfig` (its gamma and d_min).
        point_map: A(p) of any point (used where the step has no vertex maps).
    """

    def __init__(self, geometry: ProtectedGeometry, config: EndEffectorFilterConfig, point_map: PointMap) -> None:
        self.geometry, self.config, self.point_map = geometry, config, point_map
        self._no_remainder = np.zeros((geometry.size, MAX_VERTICES))  # E = 0: the filter checks the remainder itself
        self._gamma = float(config.gamma)  # the config is frozen

    def compute_qp_inequalities(self, step: ArmStep) -> BarrierRows:
        c, A, pairs, geo = self.config, step.vertex_maps, step.pairs, self.geometry
        if A is None or not len(pairs):
            return barrier_rows(geo, pairs, None if A is not None else self.point_map, c.gamma, c.d_min, 0.0, None,
                                step.max_displacement, vertex_maps=A)
        # barrier_rows' compiled pass, called directly: its argument checks cost more than the rows here
        return BarrierRows(*row_kernel.vertex_rows(
            geo.vertices, geo.vertex_mask, pairs.geometry, pairs.obstacle, pairs.distance, pairs.normal,
            pairs.core_point, _ZERO if pairs.offset is None else pairs.offset, _ZERO, float(c.d_min), self._gamma,
            self._no_remainder, step.max_displacement, A, 0.0))


class JointVelocityLimits:
    """``|x_i| <= v_max,i dt``: each arm joint moves at most its velocity limit [rad/s] (scaled
    by ``joint_velocity_scale``) over the period dt [s], the height at most ``height_velocity``
    [m/s]; ``step`` (nx,) holds those per-step bounds [rad, m]."""

    def __init__(self, step: np.ndarray) -> None:
        self.bounds = Bounds(-step, step, "joint velocity limits")

    def compute_qp_bounds(self, step: ArmStep) -> Bounds:
        return self.bounds


class JointPositionLimits:
    """``q_min - q <= dq <= q_max - q`` for the arm joints (and the height, last, against its
    joint's limits or ``height_range``) [rad, m]."""

    def __init__(self, arm_q: np.ndarray, lower: np.ndarray, upper: np.ndarray, use_height: bool) -> None:
        self.arm_q, self.lower, self.upper, self.use_height = arm_q, lower, upper, use_height

    def compute_qp_bounds(self, step: ArmStep) -> Bounds:
        pos = step.q.take(self.arm_q)
        if self.use_height:
            pos = np.append(pos, step.height)
        return Bounds(self.lower - pos, self.upper - pos, "joint position limits")


class HandConstants(NamedTuple):
    """Per hand frame (frame id, whether ``data.J`` is exact for it, its supporting decision
    columns as 0/1), and for the compiled path (every hand exact) the arrays (parent joints,
    positions in them, supports), else None."""

    per_hand: tuple
    compiled: tuple | None


@dataclass(frozen=True)
class FilterConstants:
    """What :class:`EndEffectorFilter` derives from its model, primitive set and config, built
    in one place (:meth:`EndEffectorFilter.constants`). Rebuilt when the primitive set changes
    (``geometry.revision``: a held box attached or detached) or the config object is replaced;
    read-only otherwise (the arrays are shared by every step)."""

    revision: int  # the geometry's revision they were built for
    config: EndEffectorFilterConfig  # the config they were built for
    protected: np.ndarray  # (G,) bool: primitives with barrier rows
    protected_index: np.ndarray  # their indices
    moves: np.ndarray  # (G, n_arm) 1.0 where the arm joint moves the primitive
    lever: np.ndarray  # (G,) R [m] of the remainder bound R/2 (sum |dq|)^2
    column_support: np.ndarray | None  # (G, columns) 0/1 for the compiled vertex maps; None: per joint
    no_cap: np.ndarray  # (nx,) +inf: the remainder bound without a cap
    velocity_limits: JointVelocityLimits
    position_limits: JointPositionLimits
    barrier: ArmBarrierRows
    hessian: np.ndarray  # (nx, nx) the cost's constant part: damping, posture and height weights
    hands: HandConstants
    # the step terms' arrays (lb, ub, umax, A, smax, band, H, g, e_rows: see _step_terms), rewritten
    # every step: no result field points into them
    scratch: tuple
    self_rows: SelfCollisionRows | None = None  # the self-collision barriers, if the filter has them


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
        sources: extra row / bound sources (:mod:`recal.safety.rows`), read with an
            :class:`ArmStep`: their rows join the barrier rows (exact in x), their bounds the
            joint limits.
        self_collision: :class:`~recal.safety.self_collision.SelfCollisionPairs`: barrier
            rows keeping the arm-moved primitives (and held boxes) ``d_min`` from the rest of
            the robot, checked at the step's exact kinematics like the obstacle rows (None:
            no self-collision rows).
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
        sources=(),
        self_collision: SelfCollisionPairs | None = None,
    ) -> None:
        self.geometry = geometry
        self.self_collision = self_collision
        self._extra_rows, self._extra_bounds = split_sources(sources)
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
        self._constants: FilterConstants | None = None

    # ------------------------------------------------------------------ constants
    def constants(self) -> FilterConstants:
        """The filter's :class:`FilterConstants` for the current primitive set and config
        (built here, and again after ``geometry.revision`` or ``config`` changes)."""
        k, geo, c = self._constants, self.geometry, self.config
        if k is None or k.revision != geo.revision or k.config is not c:
            k = self._constants = self._build_constants()
        return k

    def _build_constants(self) -> FilterConstants:
        model, g, c = self.model, self.geometry, self.config
        if self._protected_names is not None:
            protected = np.zeros(g.size, dtype=bool)
            for n in self._protected_names:
                protected[g.index(n)] = True
            protected |= g.held
        else:
            protected = np.array([int(pj) in self._moved_joints for pj in g.parent_joints], dtype=bool) | g.held
        index = protected.nonzero()[0]
        # per primitive: the arm columns that move it and its lever R [m]: the chain length from
        # the first arm joint (walking rootward from its joint) to its farthest core vertex
        arm_set = {int(j): k for k, j in enumerate(self.arm_joint_ids)}
        moves = np.zeros((g.size, self.n_arm), dtype=bool)
        lever = np.zeros(g.size)
        for i in range(g.size):
            chain, j = [], int(g.parent_joints[i])
            while j > 0:
                chain.append(j)
                j = model.parents[j]
            local = g.joint_frame_vertices(i)
            length = float(np.max(np.linalg.norm(local[g.vertex_mask[i]], axis=1)))
            best = 0.0
            for j in chain:  # walking rootward: segment lengths accumulate
                if j in arm_set:
                    moves[i, arm_set[j]] = True
                    best = length
                length += float(np.linalg.norm(model.jointPlacements[j].translation))
            lever[i] = best
        # the compiled vertex maps need every protected primitive's Jacobian exact by masking
        # data.J (not so on a chain with mimic joints: then the per-joint path)
        per_primitive = [g.joint_support(int(j)) for j in g.parent_joints]
        fast = all(per_primitive[i][1] for i in index.tolist())
        support = (np.ascontiguousarray(np.array([sup for sup, _ in per_primitive])[:, self._columns], dtype=float)
                   if fast else None)
        # per-step velocity bounds (the height's last) and position limits: the arm joints' and,
        # for the height, the joint's or ``height_range``
        vstep = model.velocityLimit[self.arm_v] * c.joint_velocity_scale * c.dt
        q_lo, q_hi = model.lowerPositionLimit[self.arm_q], model.upperPositionLimit[self.arm_q]
        if self.use_height:
            vstep = np.append(vstep, c.height_velocity * c.dt)
            if self.height_q is not None:
                z_lo, z_hi = model.lowerPositionLimit[self.height_q], model.upperPositionLimit[self.height_q]
            else:
                z_lo, z_hi = c.height_range
            q_lo, q_hi = np.append(q_lo, z_lo), np.append(q_hi, z_hi)
        # the constant part of the Hessian: damping, posture and height weights
        H0 = c.damping * np.eye(self.nx)
        n = self.n_arm
        H0[np.arange(n), np.arange(n)] += c.posture_weight
        if self.use_height:
            H0[n, n] += c.height_weight
        return FilterConstants(
            revision=g.revision, config=c, protected=protected, protected_index=index,
            moves=moves.astype(float), lever=lever, column_support=support, no_cap=np.full(self.nx, np.inf),
            velocity_limits=JointVelocityLimits(vstep),
            position_limits=JointPositionLimits(self.arm_q, q_lo, q_hi, self.use_height),
            barrier=ArmBarrierRows(g, c, self.point_map()),
            hessian=H0, hands=self._hand_constants(),
            scratch=(np.empty(self.nx), np.empty(self.nx), np.empty(self.nx), np.empty((g.size, MAX_VERTICES, 3, self.nx)),
                     np.empty((g.size, MAX_VERTICES)), np.empty(g.size), np.empty((self.nx, self.nx)), np.empty(self.nx),
                     np.empty(g.size)),
            self_rows=None if self.self_collision is None else SelfCollisionRows(
                g, self.self_collision, protected & (moves.any(axis=1) | g.held), c.gamma, c.detection_range,
                self.point_map()),
        )

    def _hand_constants(self) -> HandConstants:
        m, geo, cols = self.model, self.geometry, self._columns
        per_hand = []
        for f in self.hand_frames:
            sup, fast = geo.joint_support(int(m.frames[f].parentJoint))
            per_hand.append((f, fast, sup[cols].astype(float)))
        compiled = None
        if all(fast for _, fast, _ in per_hand):
            compiled = (np.array([m.frames[f].parentJoint for f in self.hand_frames], dtype=np.int64),
                        np.array([m.frames[f].placement.translation for f in self.hand_frames]).reshape(-1, 3),
                        np.ascontiguousarray([sup for _, _, sup in per_hand]))
        return HandConstants(tuple(per_hand), compiled)

    # ------------------------------------------------------------------ maths
    def _step_terms(self, k: FilterConstants, step: ArmStep, targets, z_nom, with_maps: bool, grow: bool):
        """(lb, ub, umax) of the step box (:meth:`_bounds`); the vertex maps A, their motion
        bounds smax and the band ``max smax + 1e-6`` per primitive with ``with_maps`` (else
        None, inf, None); the cost (H, g) (:meth:`_cost`); with ``grow``, the remainder bound
        of the grown last step capped by umax per primitive (else None). One compiled pass
        (:func:`row_kernel.arm_step_terms`) where the vertex maps and hands are compiled."""
        c, geo = self.config, self.geometry
        if k.column_support is None or k.hands.compiled is None or geo.joint_poses is None:
            lb, ub, umax = self._bounds(k, step)
            A, smax, band = None, np.inf, None
            if with_maps:
                A, smax = self._vertex_maps(k, umax, self._remainder(umax))
                band = smax.max(axis=1) + 1e-6
            H, g = self._cost(k, step.q, step.height, targets, z_nom)
            e_rows = self._remainder(self._last_step, c.remainder_growth, 1e-3, umax) if grow else None
            return lb, ub, umax, A, smax, band, H, g, e_rows
        v = k.velocity_limits.compute_qp_bounds(step)
        lo, hi = intersected_bounds(v.lower, v.upper, self._extra_bounds, step)
        p = k.position_limits
        joints, local, support = k.hands.compiled
        out = k.scratch
        row_kernel.arm_step_terms(
            out, lo, hi, p.lower, p.upper, step.q, self.arm_q, float(step.height), self.use_height, k.moves, k.lever,
            k.no_cap, with_maps, geo.vertices, k.protected_index, k.column_support, geo.world_jacobian(),
            self._columns, self.use_height and self.height_v is None, geo.joint_poses, joints, local, support,
            targets, float(c.hand_weight), k.hessian, self.posture, float(c.posture_weight),
            float(c.height_weight * (step.height - z_nom) if self.use_height else 0.0),
            self._last_step if grow else _NO_STEP, float(c.remainder_growth) if grow else 0.0, 1e-3)
        lb, ub, umax, A, smax, band, H, g, e_rows = out
        if not with_maps:
            A, smax, band = None, np.inf, None
        return lb, ub, umax, A, smax, band, H, g, e_rows if grow else None

    def point_map(self):
        """A(p) = [J_p[:, arm], height column] for the current geometry state."""
        geo = self.geometry
        arm_v, hv, use_h = self.arm_v, self.height_v, self.use_height

        def point_map(g: np.ndarray, p: np.ndarray) -> np.ndarray:
            if len(p) == 1 and not geo.jacobians_ready:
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

    def _vertex_maps(self, k: FilterConstants, umax: np.ndarray, e_max: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A of every core vertex of the protected primitives: (G, 8, 3, nx), zero elsewhere, and
        smax (G, 8): ``sum_i |A_i(v)| umax_i + E_max``, the most the vertex moves over any step
        in the box ``|x| <= umax`` (E_max alone for the other primitives)."""
        geo, idx = self.geometry, k.protected_index
        if k.column_support is not None:  # one compiled pass (row_kernel)
            return joint_vertex_maps(geo.vertices, idx, k.column_support,
                                     np.ascontiguousarray(geo.world_jacobian()[:, self._columns]), self.nx,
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

    def _bounds(self, k: FilterConstants, step: ArmStep):
        """(lb, ub, umax = max(|lb|, |ub|)) of the step x: the velocity limits (with the extra
        sources' bounds) and the position limits intersected; outside a position limit, moving
        back in is allowed and moving further out is not (:func:`row_kernel.step_box`)."""
        v = k.velocity_limits.compute_qp_bounds(step)
        lo, hi = intersected_bounds(v.lower, v.upper, self._extra_bounds, step)
        p = k.position_limits.compute_qp_bounds(step)
        return row_kernel.step_box(lo, hi, p.lower, p.upper)

    def _remainder(self, x: np.ndarray, growth: float = 1.0, pad: float = 0.0, cap: np.ndarray | None = None) -> np.ndarray:
        """E per primitive [m]: ``R/2 (sum of s_i over the arm joints moving it)^2`` with
        ``s_i = min(growth |x_i| + pad, cap_i)`` (by default the step x's magnitudes)."""
        k = self._constants
        if cap is None:
            cap = k.no_cap
        return row_kernel.remainder_bounds(k.moves, k.lever, x, float(growth), float(pad), cap)

    def _hand_jacobians(self, hands: HandConstants):
        """(positions (H, 3), Jacobians (H, 3, nx)) of the hand frames at the geometry's state."""
        m, geo = self.model, self.geometry
        d = geo.data
        cols = self._columns
        per_hand, compiled = hands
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

    def _cost(self, k: FilterConstants, q, z, hand_targets, z_nom):
        c = self.config
        pos, Jx = self._hand_jacobians(k.hands)
        height_gradient = c.height_weight * (z - z_nom) if self.use_height else 0.0
        return row_kernel.tracking_cost(np.ascontiguousarray(Jx), pos, hand_targets, float(c.hand_weight),
                                        k.hessian, q.take(self.arm_q) - self.posture,
                                        float(c.posture_weight), float(height_gradient))

    def _hand_positions(self, q, dz_virtual=0.0):
        m, d = self.model, self.data
        chain = self.geometry.chain
        compiled = self.constants().hands.compiled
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
        if not math.isfinite(z):  # only current_height can be: q was checked above
            raise ValueError(f"current_height: must be finite, got {current_height}")
        if height is not None and not np.isfinite(height):
            raise ValueError("height: must be finite")
        z_nom = z if height is None else float(height)
        prims, cloud = split_obstacles(obstacles)
        k = self.constants()

        geo = self.geometry
        geo.update_checked(q, jacobians=True)
        idx = k.protected_index
        has_cloud = cloud is not None and len(cloud) > 0
        have_obstacles = (prims is not None and len(prims) > 0) or has_cloud
        # the rows are tightened by the remainder bound of the grown last step (e_rows, per primitive)
        grow = (have_obstacles and c.remainder_growth is not None and self._remainder_bound_valid
                and self._last_step is not None and self._last_step.shape == (self.nx,))
        lb, ub, umax, A, smax, band, H, g, e_rows = self._step_terms(
            k, ArmStep(q, z), targets, z_nom, have_obstacles or k.self_rows is not None, grow)
        thin = band
        if (band is not None and c.lazy_band is not None and has_cloud
                and self._remainder_bound_valid and self._last_moved is not None
                and self._last_moved.shape == band.shape):
            thin = np.minimum(band, 1.5 * self._last_moved + c.lazy_band)
            if np.all(thin.take(idx) > 0.5 * band.take(idx)):
                thin = band  # hardly thinner: not worth a second solve when it fails
        step = ArmStep(q, z, None, A, smax)
        self_rows = None if k.self_rows is None else k.self_rows.compute_qp_inequalities(step)
        pairs, rows, qp_rows, solved, x, feasible, slack, qp_ms, t_dist = self._solve(k, step, H, g, lb, ub, prims, cloud,
                                                                                      thin, e_rows, self_rows)
        moved = self._moved(x, A) if A is not None and has_cloud else None  # only the lazy band reads it
        if thin is not band and not self._band_covers(moved, thin, pairs):
            pairs, rows, qp_rows, solved, x, feasible, slack, ms, t_dist = self._solve(k, step, H, g, lb, ub, prims,
                                                                                       cloud, band, e_rows, self_rows)
            moved = self._moved(x, A)
            qp_ms += ms
        self._last_moved = moved
        t_check = time.perf_counter()
        if len(pairs) and not self._linear_step_is_exact(x, rows, pairs):
            x = self._exact_step(q, x, pairs, prims, rows)
        if self_rows is not None:
            x = self._self_safe_step(q, x, pairs, prims, rows, k.self_rows)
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
            min_barrier=min(min(pairs.distance.tolist()) - c.d_min if len(pairs) else float("inf"),
                            k.self_rows.min_barrier() if self_rows is not None else float("inf")),
            slack=float(slack),
            n_ignored_points=pairs.n_ignored_points,
            distance_ms=(t_dist - t0) * 1e3 + check_ms,
            qp_ms=qp_ms,
            total_ms=(time.perf_counter() - t0) * 1e3,
            n_rows=len(qp_rows.h),
            rows=rows,
            arm_joint_targets=q_next[self.arm_q],
            height_target=(z + dz) if self.use_height else None,
            reach_hands=partial(self._hand_positions, q_next),
        )

    def _solve(self, k: FilterConstants, step: ArmStep, H, g, lb, ub, prims, cloud, band, e_rows=None, self_rows=None):
        """Distances with ``band``, the rows and the QP: (pairs, barrier rows, every QP row
        (the barrier rows, then the extra sources', then the self-collision rows), the barrier
        rows as solved (tightened by ``e_rows`` per primitive), x, feasible, slack, qp_ms, the
        time the distances were done)."""
        c, geo = self.config, self.geometry
        pairs = compute_distances(
            geo, prims, cloud, c.detection_range, c.cluster_size, c.max_points_per_geometry, k.protected, band
        )
        t_dist = time.perf_counter()
        step = ArmStep(step.q, step.height, pairs, step.vertex_maps, step.max_displacement)
        rows = k.barrier.compute_qp_inequalities(step)
        extra = collected_rows(self._extra_rows, step, self.nx)
        if self_rows is not None:
            extra = self_rows if extra is None else Constraint(np.vstack([extra.G, self_rows.G]),
                                                               np.concatenate([extra.h, self_rows.h]), "extra")
        qp_rows = stacked(rows, extra)
        h = rows.h
        if e_rows is not None and len(h):
            # tightened by at most the row's own right side: x = 0 stays feasible from h >= 0
            h = row_kernel.tightened(h, e_rows, rows.pair, pairs.geometry)
        G, b = (rows.G, h) if extra is None else (qp_rows.G, np.concatenate([h, extra.h]))
        # H >= damping I: with damping > 0 the minimiser is unique, and solving with the rows it
        # needs gives the full solution
        if c.damping > 0.0:
            # first guess: the rows the previous step's solution violates or meets within 5 mm
            # (rows about to bind; 1.43 -> 1.17 solves per call in the benchmark)
            sol = solve_qp_lazy(H, g, G, b, lb, ub, c.solver, x_guess=self._last_step, guess_margin=0.005)
        else:
            sol = solve_qp(H, g, G, b, lb, ub, c.solver)
        qp_ms = sol.solve_ms
        feasible, slack = sol.success, 0.0
        # the rows the returned x was solved against (the safest command uses the untightened ones)
        solved = BarrierRows(rows.G, h, rows.pair, rows.point, rows.vertex) if sol.success and h is not rows.h else rows
        if sol.success:
            x = sol.x  # finite (solve_qp checks)
        else:
            x, slack, ms = safest_command(qp_rows, np.eye(self.nx), lb, ub, c.solver)
            qp_ms += ms
            if not all_finite(x):
                x = np.where(np.isfinite(x), x, 0.0)
        return pairs, rows, qp_rows, solved, x, feasible, slack, qp_ms, t_dist

    def _self_safe_step(self, q, x, pairs, prims, rows, self_rows: SelfCollisionRows) -> np.ndarray:
        """Halve the step until the self pairs meet their condition at its exact kinematics
        (:meth:`SelfCollisionRows.step_is_safe`); a halved step is checked against the
        obstacles again (:meth:`_exact_step`)."""
        for _ in range(self.config.backtracking_steps + 1):
            if not x.any():
                return x
            q_next = q.copy()
            q_next[self.arm_q] += x[: self.n_arm]
            dz = x[self.n_arm] if self.use_height else 0.0
            if self.height_q is not None:
                q_next[self.height_q] += dz
                dz = 0.0
            R, t, _ = self.geometry.poses_at(q_next, self.data, dz)
            if self_rows.step_is_safe(R, t):
                return x
            x = 0.5 * x
            if len(pairs):
                x = self._exact_step(q, x, pairs, prims, rows)
        return np.zeros_like(x)

    def _moved(self, x: np.ndarray, A: np.ndarray) -> np.ndarray:
        """Per primitive, the most any core vertex moves over the step x: ``|A(v) x| + E(x)``
        (exact, with the remainder bound)."""
        return row_kernel.vertex_motion(A, self._constants.protected_index, x) + self._remainder(x)

    def _band_covers(self, moved: np.ndarray, band: np.ndarray, pairs: PairDistances) -> bool:
        """Whether the cloud points beyond ``band`` (per primitive) cannot bind at a step that
        moves each primitive's vertices by at most ``moved``: such a point has ``h_x - (1 -
        gamma) H >= band`` when no pair penetrates the margin (H >= 0). Then the step solves the
        problem with every point too (their rows, a superset, hold at it), and the exact check
        needs no other vertex (halving the step only shortens the motion)."""
        if len(pairs) and pairs.distance.min() < self.config.d_min:
            return False
        idx = self._constants.protected_index
        return bool((moved.take(idx) < band.take(idx)).all())

    def _linear_step_is_exact(self, x: np.ndarray, rows, pairs: PairDistances) -> bool:
        """True when every row holds with slack >= the remainder bound E of the step."""
        if not self._remainder_bound_valid:
            return False
        if rows.inactive:
            return True  # every row was dropped with E_max included
        k, c = self._constants, np.ascontiguousarray
        return row_kernel.rows_hold_with_remainder(c(rows.G), c(rows.h), c(x), c(rows.pair), c(pairs.geometry), k.moves,
                                                   k.lever)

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
                V = self.geometry.vertices_at(q_next, self.data, dz_virtual, self._constants.protected_index)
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
                d = certified_distance(self.geometry, gi, prims.shapes[oi], prims.transforms[oi], None, R[gi], t[gi])[0]
                ok[k] = d - c.d_min >= floor[k]
            if ok.all():
                return x
            x = 0.5 * x
        return np.zeros_like(x)
