"""Protected robot geometry: the convex primitives a safety filter keeps away from obstacles.

Every protected part is a convex primitive rigidly attached to one joint of a fixed-base
Pinocchio model. The model's root frame *is* the robot base frame (x forward, y left, z up);
all poses here and all obstacles elsewhere are expressed in it.

Each primitive is written as a Minkowski sum ``core (+) ball(radius)`` of a polytope core and
a ball, which is what the barrier rows use (see :mod:`recal.safety.barriers`):

============  ===================================  ======================
kind          core vertices (local frame)          radius
============  ===================================  ======================
``sphere``    the centre                           sphere radius
``capsule``   segment ends ``(0, 0, +-half_length)``  capsule radius
``box``       the 8 corners ``(+-hx, +-hy, +-hz)``      0
============  ===================================  ======================

Frames: a primitive's placement is its pose in its parent joint's frame. A capsule's local z
axis runs along the link, its segment from ``(0, 0, -half_length)`` to ``(0, 0, +half_length)``;
coal's ``Capsule(radius, length)`` takes the full length ``2 half_length``
(:func:`recal.safety.enclosing.capsule_between` places one between two points). Any robot
description (URDF, MJCF, a Pinocchio collision model with meshes and cylinders) is turned
into such primitives, each enclosing its source, by :meth:`ProtectedGeometry.from_urdf`,
:meth:`~ProtectedGeometry.from_mjcf` or :meth:`~ProtectedGeometry.from_collision_model`.

Held objects (a box carried in a hand, or one box carried with both hands) are extra boxes
attached rigidly to a frame with :meth:`ProtectedGeometry.attach_box`.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numba as nb
import numpy as np
import pinocchio as pin

from .chain_kernel import JointChain, joint_poses

SPHERE, CAPSULE, BOX = 0, 1, 2
KIND_NAMES = ("sphere", "capsule", "box")
MAX_VERTICES = 8

_BOX_SIGNS = np.array(
    [[sx, sy, sz] for sx in (-1.0, 1.0) for sy in (-1.0, 1.0) for sz in (-1.0, 1.0)]
)


@dataclass(frozen=True)
class PrimitiveSpec:
    """One protected primitive, fixed to a joint.

    ``size``: sphere ``(r,)``, capsule ``(r, half_length)``, box ``(hx, hy, hz)``, in [m].
    ``placement_joint``: pose of the primitive in its parent joint frame (4 x 4).
    """

    name: str
    kind: int
    size: tuple[float, ...]
    parent_joint: int
    placement_joint: np.ndarray
    held: bool = False
    link: str = ""  # the link (parent frame) it belongs to, where the geometry model says


def _spec_from_coal(name: str, shape, parent_joint: int, placement: pin.SE3, link: str = "") -> PrimitiveSpec:
    if isinstance(shape, coal.Capsule):
        kind, size = CAPSULE, (float(shape.radius), float(shape.halfLength))
    elif isinstance(shape, coal.Box):
        kind, size = BOX, tuple(float(v) for v in shape.halfSide)
    elif isinstance(shape, coal.Sphere):
        kind, size = SPHERE, (float(shape.radius),)
    else:
        raise ValueError(
            f"geometry '{name}': only coal.Capsule, coal.Box and coal.Sphere are supported for "
            f"protected robot parts, got {type(shape).__name__} (ProtectedGeometry.from_collision_model "
            "encloses meshes and cylinders in primitives)"
        )
    return PrimitiveSpec(name, kind, size, int(parent_joint), np.array(placement.homogeneous), link=link)


def _coal_shape(spec: PrimitiveSpec):
    if spec.kind == SPHERE:
        return coal.Sphere(spec.size[0])
    if spec.kind == CAPSULE:
        return coal.Capsule(spec.size[0], 2.0 * spec.size[1])
    return coal.Box(*(2.0 * np.asarray(spec.size)))


class ProtectedGeometry:
    """The protected primitives of a fixed-base Pinocchio model and their current poses.

    Args:
        model: Pinocchio model; its root frame is the robot base frame.
        geometry_model: collision geometry attached to ``model``'s joints.
        names: geometry object names to protect (default: every object). Only coal.Capsule,
            coal.Box and coal.Sphere are accepted (``ValueError`` otherwise).

    After :meth:`update` (``q``: configuration of ``model``), the arrays ``rotations``
    (G, 3, 3), ``positions`` (G, 3) hold each primitive's base-frame pose, ``vertices``
    (G, 8, 3) its core vertices in the base frame (padded; ``vertex_mask`` says which are real),
    and ``joint_jacobians`` the 6 x nv world-aligned Jacobians of the parent joints.
    """

    def __init__(
        self,
        model: pin.Model,
        geometry_model: pin.GeometryModel,
        names: list[str] | None = None,
    ) -> None:
        self.model = model
        self.data = model.createData()
        # the joint tree compiled (recal.safety.chain_kernel), or None: Pinocchio's placements are read
        self.chain = JointChain.from_model(model)
        objects = {g.name: g for g in geometry_model.geometryObjects}
        if names is None:
            names = [g.name for g in geometry_model.geometryObjects]
        specs = []
        for name in names:
            if name not in objects:
                raise ValueError(f"names: geometry '{name}' is not in the geometry model")
            g = objects[name]
            link = model.frames[g.parentFrame].name if 0 <= g.parentFrame < len(model.frames) else ""
            specs.append(_spec_from_coal(name, g.geometry, g.parentJoint, g.placement, link))
        self._robot_specs = specs
        self._held: list[PrimitiveSpec] = []
        self._q: np.ndarray | None = None
        self._J_world: np.ndarray | None = None  # the last update's Jacobian columns, if any
        self._rebuild()

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_collision_model(cls, model: pin.Model, geometry_model: pin.GeometryModel, overrides=None,
                             default=None) -> "ProtectedGeometry":
        """Protect any robot: every collision object of ``geometry_model`` (meshes,
        cylinders, primitives) enclosed in a sphere, capsule or box
        (:func:`recal.safety.enclosing.enclosing_geometry_model`; ``overrides`` per link
        name, a :class:`~recal.safety.enclosing.LinkOverride`: skip, kind, inflation, user
        primitives). A free-flyer root joint is locked at identity: the root link's frame is
        the base frame. ``fit_report`` lists each primitive with its volume overhead."""
        from .enclosing import enclosing_geometry_model, fixed_base

        model, geometry_model = fixed_base(model, geometry_model)
        primitives, report = enclosing_geometry_model(model, geometry_model, overrides, default)
        geometry = cls(model, primitives)
        geometry.geometry_model = primitives
        geometry.fit_report = report
        return geometry

    @classmethod
    def from_urdf(cls, path: str, package_dirs=(), overrides=None, default=None) -> "ProtectedGeometry":
        """:meth:`from_collision_model` of a URDF's collision geometry (``package_dirs``:
        where ``package://`` mesh paths resolve). Fixed base at the root link."""
        model = pin.buildModelFromUrdf(str(path))
        geometry_model = pin.buildGeomFromUrdf(model, str(path), pin.COLLISION, package_dirs=[str(d) for d in package_dirs])
        return cls.from_collision_model(model, geometry_model, overrides, default)

    @classmethod
    def from_mjcf(cls, path: str, overrides=None, default=None) -> "ProtectedGeometry":
        """:meth:`from_collision_model` of an MJCF's geoms (a free joint is locked: fixed
        base at the root body)."""
        model = pin.buildModelFromMJCF(str(path))
        geometry_model = pin.buildGeomFromMJCF(model, str(path), pin.COLLISION)
        return cls.from_collision_model(model, geometry_model, overrides, default)

    def attach_box(
        self,
        name: str,
        frame: str,
        half_extents,
        placement_frame: pin.SE3 | np.ndarray | None = None,
    ) -> None:
        """Attach a held box rigidly to ``frame`` (a Pinocchio frame name).

        ``half_extents`` (3,) in [m]; ``placement_frame`` is the box centre pose in that frame
        (``pin.SE3`` or 4 x 4; default identity). A bimanual box is attached to one frame.
        """
        half = np.asarray(half_extents, dtype=float).reshape(-1)
        if half.shape != (3,) or not np.all(np.isfinite(half)) or np.any(half <= 0):
            raise ValueError("half_extents: expected 3 positive finite values")
        if not self.model.existFrame(frame):
            raise ValueError(f"frame: '{frame}' is not a frame of the model")
        if name in self.names:
            raise ValueError(f"name: '{name}' is already protected")
        fid = self.model.getFrameId(frame)
        f = self.model.frames[fid]
        if placement_frame is None:
            box_in_frame = np.eye(4)
        elif isinstance(placement_frame, pin.SE3):
            box_in_frame = placement_frame.homogeneous
        else:
            box_in_frame = np.asarray(placement_frame, dtype=float)
            if box_in_frame.shape != (4, 4):
                raise ValueError("placement_frame: expected pin.SE3 or a 4 x 4 matrix")
        placement = f.placement.homogeneous @ box_in_frame
        self._held.append(PrimitiveSpec(name, BOX, tuple(half), int(f.parentJoint), placement, True))
        self._rebuild()

    def detach(self, name: str) -> None:
        """Remove a held box attached with :meth:`attach_box`."""
        kept = [s for s in self._held if s.name != name]
        if len(kept) == len(self._held):
            raise ValueError(f"name: no held box named '{name}'")
        self._held = kept
        self._rebuild()

    def _rebuild(self) -> None:
        # counts the changes of the primitive set (attach / detach): a key for users' caches
        self.revision = getattr(self, "revision", -1) + 1
        self.specs: list[PrimitiveSpec] = self._robot_specs + self._held
        specs = self.specs
        g = len(specs)
        self.names = [s.name for s in specs]
        self.kinds = np.array([s.kind for s in specs], dtype=np.int64)
        self.radii = np.array(
            [s.size[0] if s.kind in (SPHERE, CAPSULE) else 0.0 for s in specs], dtype=float
        )
        self.parent_joints = np.array([s.parent_joint for s in specs], dtype=np.int64)
        self.held = np.array([s.held for s in specs], dtype=bool)
        self.shapes = [_coal_shape(s) for s in specs]
        self._transforms = [coal.Transform3s() for _ in specs]
        # core vertices in the primitive's local frame, padded to 8
        local = np.zeros((g, MAX_VERTICES, 3))
        mask = np.zeros((g, MAX_VERTICES), dtype=bool)
        bound = np.zeros(g)
        for i, s in enumerate(specs):
            if s.kind == SPHERE:
                mask[i, 0] = True
                bound[i] = s.size[0]
            elif s.kind == CAPSULE:
                local[i, 0, 2], local[i, 1, 2] = -s.size[1], s.size[1]
                mask[i, :2] = True
                bound[i] = s.size[0] + s.size[1]
            else:
                local[i] = _BOX_SIGNS * np.asarray(s.size)
                mask[i] = True
                bound[i] = float(np.linalg.norm(s.size))
        half = np.zeros((g, 3))
        for i, s in enumerate(specs):
            if s.kind == CAPSULE:
                half[i, 2] = s.size[1]
            elif s.kind == BOX:
                half[i] = s.size
        self.local_half_extents = half  # clamp box of the core in the local frame
        self.local_vertices = local
        self.vertex_mask = mask
        self.bounding_radii = bound
        placements = np.array([s.placement_joint for s in specs]).reshape(g, 4, 4)
        self._place_R = np.ascontiguousarray(placements[:, :3, :3])
        self._place_t = np.ascontiguousarray(placements[:, :3, 3])
        self.joints_used = np.unique(self.parent_joints)
        self._joint_slot = {int(j): k for k, j in enumerate(self.joints_used)}
        self.geometry_joint_slot = np.array([self._joint_slot[int(j)] for j in self.parent_joints])
        self._joints_list = [int(j) for j in self.joints_used]
        self._subsets: dict = {}
        self._support, self._fast_jacobian, self._jcols = _jacobian_supports(self.model, self.data, self.joints_used)
        if self._q is not None:
            self.update(self._q)

    # ----------------------------------------------------------------- state
    @property
    def size(self) -> int:
        """Number of protected primitives G."""
        return len(self.specs)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) (3,) corners [m] of the base-frame box around every protected
        primitive as it stands after :meth:`update` (core vertices plus radii, held objects
        included): the body's depth, width and height."""
        V = self.vertices[self.vertex_mask]
        r = np.repeat(self.radii, self.vertex_mask.sum(axis=1))[:, None]
        return (V - r).min(axis=0), (V + r).max(axis=0)

    def update(self, q: np.ndarray, jacobians: bool = True, z_offset: float = 0.0) -> None:
        """Forward kinematics at ``q`` (nq,): base-frame poses of every primitive.

        With ``jacobians``, also the world-aligned 6 x nv Jacobians of the parent joints
        (``joint_jacobians`` (J, 6, nv), rows (v, omega) at the joint origin) and the joint
        origins ``joint_origins`` (J, 3), J = number of distinct parent joints. ``joint_poses``
        (njoints, 4, 4) holds every joint's base-frame pose (before ``z_offset``) where the
        compiled chain applies (:mod:`recal.safety.chain_kernel`), else None.
        ``z_offset`` [m] lifts every pose (a base-height change without a height joint).
        """
        q = np.ascontiguousarray(q, dtype=float)
        if q.shape != (self.model.nq,):
            raise ValueError(f"q: expected shape ({self.model.nq},), got {q.shape}")
        if not all_finite(q):
            raise ValueError("q: contains NaN or infinite values")
        self.update_checked(q, jacobians, z_offset)

    def update_checked(self, q: np.ndarray, jacobians: bool = True, z_offset: float = 0.0) -> None:
        """:meth:`update` for a ``q`` the caller has checked already: C-contiguous float64 (nq,),
        finite (a filter validates its inputs once per step)."""
        self._q = q.copy()
        model, data = self.model, self.data
        if jacobians and model.nv > 0:
            J = pin.computeJointJacobians(model, data, q)  # data.J (reading it back costs another conversion)
            self._J_world = _velocity_jacobian(J, model.nv, self._jcols)
        else:
            pin.forwardKinematics(model, data, q)
            self._J_world = None
        self._has_jacobians = bool(jacobians)
        self._joint_jacobians = None
        R, t, V = self._poses(q, data, z_offset)
        self.rotations, self.positions, self.vertices = R, t, V
        self._transforms_stale = True  # set on first use: clouds alone never need them

    def _joint_transforms(self, q: np.ndarray, data, joints, z_offset: float, data_at_q: bool = False,
                          poses: np.ndarray | None = None) -> np.ndarray:
        """(J, 4, 4) homogeneous base-frame poses of ``joints`` (index array) at ``q``, lifted
        by ``z_offset``: the compiled chain's (``poses``, every joint's, if already computed),
        else read from ``data`` after Pinocchio's forward kinematics (already done there with
        ``data_at_q``)."""
        if self.chain is not None:
            T = (self.chain.poses(q) if poses is None else poses)[joints]
        else:
            if not data_at_q:
                pin.forwardKinematics(self.model, data, q)
            oMi = data.oMi
            # one 4 x 4 conversion per joint (separate rotation / translation getters cost 3x)
            T = np.array([oMi[j].homogeneous for j in np.asarray(joints).tolist()]).reshape(-1, 4, 4)
        if z_offset:
            T[:, 2, 3] += z_offset
        return T

    def _placed(self, T: np.ndarray):
        return place_primitives(T, self.geometry_joint_slot, self._place_R, self._place_t, self.local_vertices)

    def _poses(self, q, data, z_offset: float):
        chain = self.chain
        if chain is not None:  # one compiled pass: every joint's pose (kept for frame points, unlifted) to the vertices
            g, nj = self.size, len(self.joints_used)
            # written by the kernel: numba boxes a returned array in ~0.3 us, 4x an np.empty
            out = (np.empty((len(chain.parent), 4, 4)), np.empty((nj, 3)), np.empty((g, 3, 3)), np.empty((g, 3)),
                   np.empty((g, MAX_VERTICES, 3)))
            chain_placed_primitives(q, chain.parent, chain.placement, chain.kind, chain.axis, chain.q_index,
                                    chain.scaling, chain.offset, self.joints_used, float(z_offset),
                                    self.geometry_joint_slot, self._place_R, self._place_t, self.local_vertices, out)
            self.joint_poses, self.joint_origins, R, t, V = out
            return R, t, V
        self.joint_poses = None
        T = self._joint_transforms(q, data, self.joints_used, z_offset, data_at_q=True)
        self.joint_origins = np.ascontiguousarray(T[:, :3, 3])
        return self._placed(T)

    def poses_at(self, q: np.ndarray, data, z_offset: float = 0.0):
        """(rotations (G,3,3), positions (G,3), core vertices (G,8,3)) at another
        configuration, leaving this object's state untouched (``data``, a ``model.createData()``
        of the caller, holds Pinocchio's forward kinematics where the compiled chain does not
        apply; its contents are unspecified afterwards)."""
        return self._placed(self._joint_transforms(q, data, self.joints_used, z_offset))

    def vertices_at(self, q: np.ndarray, data, z_offset: float = 0.0, primitives: np.ndarray | None = None) -> np.ndarray:
        """Core vertices (G, 8, 3) at another configuration (see :meth:`poses_at`). With
        ``primitives`` (sorted indices), only their vertices are computed (the same values);
        the other rows are left unset."""
        if primitives is None:
            return self.poses_at(q, data, z_offset)[2]
        key = primitives.tobytes()
        sub = self._subsets.get(key)
        if sub is None:  # the joints of the subset and each primitive's slot among them
            slots = self.geometry_joint_slot.take(primitives)
            used, local = np.unique(slots, return_inverse=True)
            sub = self._subsets[key] = (self.joints_used.take(used),
                                        np.ascontiguousarray(local.reshape(-1), dtype=np.int64),
                                        self._place_R.take(primitives, axis=0),
                                        self._place_t.take(primitives, axis=0),
                                        self.local_vertices.take(primitives, axis=0))
        joints, local, place_R, place_t, local_v = sub
        T = self._joint_transforms(q, data, joints, z_offset)
        V = np.empty((self.size, MAX_VERTICES, 3))
        V[primitives] = place_primitives(T, local, place_R, place_t, local_v)[2]
        return V

    def joint_support(self, joint: int) -> tuple[np.ndarray, bool]:
        """(velocity columns (nv,) bool that move ``joint``, whether the fast ``data.J`` path
        is exact for it)."""
        cache = self.__dict__.setdefault("_support_cache", {})
        if joint not in cache:
            if joint in self._joint_slot:
                k = self._joint_slot[joint]
                cache[joint] = (self._support[k], bool(self._fast_jacobian[k]))
            else:
                sup, ok, _ = _jacobian_supports(self.model, self.model.createData(), np.array([joint]))
                cache[joint] = (sup[0], bool(ok[0]))
        return cache[joint]

    def joint_frame_vertices(self, i: int) -> np.ndarray:
        """(8, 3) core vertices of primitive i in its parent joint's frame (padded like
        ``vertices``): the lever arms that bound how far a joint's rotation moves them."""
        return self._place_t[i] + self.local_vertices[i] @ self._place_R[i].T

    @property
    def jacobians_ready(self) -> bool:
        """Whether the last :meth:`update` computed Jacobians (``jacobians=True`` and nv > 0)."""
        return self._J_world is not None

    def world_jacobian(self) -> np.ndarray:
        """(6, nv) world-frame Jacobian columns of the last ``update(q, jacobians=True)``."""
        if self._J_world is None:
            raise AttributeError("world_jacobian: call update(q, jacobians=True) first")
        return self._J_world

    @property
    def joint_jacobians(self) -> np.ndarray:
        """(J, 6, nv) world-aligned Jacobians of the parent joints at their origins."""
        if not getattr(self, "_has_jacobians", False):
            raise AttributeError("joint_jacobians: call update(q, jacobians=True) first")
        if self._joint_jacobians is None:
            model, data = self.model, self.data
            jac = np.zeros((len(self.joints_used), 6, model.nv))
            for k, j in enumerate(self._joints_list):
                if j == 0 or model.nv == 0:
                    continue  # the root (base) frame does not move with q
                jac[k] = np.reshape(pin.getJointJacobian(model, data, j, pin.LOCAL_WORLD_ALIGNED), (6, -1))
            self._joint_jacobians = jac
        return self._joint_jacobians

    @property
    def transforms(self) -> list:
        """coal.Transform3s of each primitive at the last :meth:`update` (base frame)."""
        if getattr(self, "_transforms_stale", False):
            for tf, Rg, tg in zip(self._transforms, self.rotations, self.positions):
                tf.setRotation(Rg)
                tf.setTranslation(tg)
            self._transforms_stale = False
        return self._transforms

    def point_jacobians(self, geometry_index: np.ndarray, points: np.ndarray, columns=None) -> np.ndarray:
        """Linear Jacobians (P, 3, nv) of base-frame points rigidly attached to primitives.

        ``J_p = J_v - p x J_w`` with (J_v, J_w) the world-frame Jacobian columns of the parent
        joint's supporting joints (Pinocchio's ``data.J``, linear part at the base origin).
        ``columns`` (optional) selects velocity columns (the result is then (P, 3, len)).
        """
        slot = self.geometry_joint_slot[geometry_index]
        return self.joint_point_jacobians(slot, points, columns)

    def joint_point_jacobians(self, slot: np.ndarray, points: np.ndarray, columns=None) -> np.ndarray:
        """As :meth:`point_jacobians`, for points attached to joint slots (index into
        ``joints_used``)."""
        slot = np.asarray(slot)
        nv = self.model.nv
        cols = np.arange(nv) if columns is None else np.asarray(columns)
        if self._J_world is None or not getattr(self, "_has_jacobians", False):
            raise AttributeError("point_jacobians: call update(q, jacobians=True) first")
        Jw = self._J_world[:, cols]  # (6, c) world frame
        sup = self._support[slot][:, cols]  # (P, c)
        p = points
        wx, wy, wz = Jw[3], Jw[4], Jw[5]
        px, py, pz = p[:, 0:1], p[:, 1:2], p[:, 2:3]
        v = np.empty((len(p), 3, len(cols)))
        # J_v - p x J_w, component by component (np.cross costs ~20 us of axis juggling)
        v[:, 0] = Jw[0] - (py * wz - pz * wy)
        v[:, 1] = Jw[1] - (pz * wx - px * wz)
        v[:, 2] = Jw[2] - (px * wy - py * wx)
        v *= sup[:, None, :]
        slow = ~self._fast_jacobian[slot]
        if slow.any():  # joints whose Jacobian data.J does not give by masking (mimic joints)
            jac = self.joint_jacobians
            for i in slow.nonzero()[0].tolist():
                jj = jac[slot[i]][:, cols]
                r = p[i] - self.joint_origins[slot[i]]
                v[i] = jj[:3] - np.cross(r[:, None], jj[3:], axis=0)
        return v


def _jacobian_supports(model: pin.Model, data, joints_used):
    """Velocity columns moving each used joint, and whether masking ``data.J`` with them gives
    that joint's Jacobian exactly (checked once at a random configuration; chains through mimic
    joints take the slow per-joint path).

    Returns (support (J, nv) bool, fast (J,) bool, (ext_cols, v_cols, in_order)): ``data.J`` has
    one column per joint velocity (mimic joints included); its column ext_cols[i] is velocity
    v_cols[i]; in_order: v_cols is 0 .. nv - 1.
    """
    nv = model.nv
    support = np.zeros((len(joints_used), nv), dtype=bool)
    ok = np.ones(len(joints_used), dtype=bool)
    ext_cols, v_cols = [], []
    for a in range(1, model.njoints):
        jm = model.joints[a]
        if jm.nv > 0 and "Mimic" not in jm.shortname():
            ext_cols += list(range(jm.idx_vExtended, jm.idx_vExtended + jm.nv))
            v_cols += list(range(jm.idx_v, jm.idx_v + jm.nv))
    cols = (np.array(ext_cols, dtype=np.int64), np.array(v_cols, dtype=np.int64))
    cols += (bool(np.array_equal(cols[1], np.arange(nv))),)  # every velocity in order: a gather
    if nv == 0:
        return support, ok, cols
    for k, j in enumerate(joints_used):
        a = int(j)
        while a > 0:
            jm = model.joints[a]
            if "Mimic" in jm.shortname():
                ok[k] = False
            elif jm.nv > 0:
                support[k, jm.idx_v : jm.idx_v + jm.nv] = True
            a = model.parents[a]
    rng_q = pin.neutral(model)
    try:
        lo = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -1.0)
        hi = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, 1.0)
        rng_q = pin.randomConfiguration(model, np.maximum(lo, -3.0), np.minimum(hi, 3.0))
    except Exception:  # pragma: no cover - models without usable limits
        pass
    pin.computeJointJacobians(model, data, rng_q)
    J = _velocity_jacobian(data.J, nv, cols)
    for k, j in enumerate(joints_used):
        if int(j) == 0 or not ok[k]:
            continue
        ref = np.reshape(pin.getJointJacobian(model, data, int(j), pin.LOCAL_WORLD_ALIGNED), (6, -1))
        o = data.oMi[int(j)].translation
        Jm = J * support[k]
        lin = Jm[:3] - np.cross(o[:, None], Jm[3:], axis=0)
        ok[k] = np.allclose(lin, ref[:3], atol=1e-9) and np.allclose(Jm[3:], ref[3:], atol=1e-9)
    return support, ok, cols


def _velocity_jacobian(J_ext: np.ndarray, nv: int, cols) -> np.ndarray:
    """World-frame joint-space Jacobian (6, nv) from ``data.J`` (6, nv_extended), without the
    mimic joints' columns (only used for chains that contain none)."""
    J_ext = np.asarray(J_ext).reshape(6, -1)  # Pinocchio returns a 1-dof Jacobian as 1-D
    if J_ext.shape[1] == nv and len(cols[0]) == nv:
        return J_ext
    if cols[2]:  # every velocity has its column, in order (the mimic joints' are extra)
        return J_ext.take(cols[0], axis=1)
    out = np.zeros((6, nv))
    out[:, cols[1]] = J_ext[:, cols[0]]
    return out


@nb.njit(cache=True)
def all_finite(a):
    """Whether every entry of the contiguous float array ``a`` is finite."""
    for v in a.ravel():
        if not np.isfinite(v):
            return False
    return True


@nb.njit(cache=True)
def place_primitives(T, slot, place_R, place_t, local_vertices):
    """Rotations (G, 3, 3), positions (G, 3) and core vertices (G, 8, 3) of primitives placed
    by ``place_R, place_t`` in the joints ``T[slot]`` (homogeneous (J, 4, 4) base-frame
    poses): ``R = R_j R_p``, ``t = t_j + R_j t_p``, ``v = t + R v_local``."""
    g = slot.shape[0]
    R = np.empty((g, 3, 3))
    t = np.empty((g, 3))
    V = np.empty((g, local_vertices.shape[1], 3))
    for i in range(g):
        j = slot[i]
        for a in range(3):
            s = T[j, a, 3]
            for b in range(3):
                s += T[j, a, b] * place_t[i, b]
                R[i, a, b] = T[j, a, 0] * place_R[i, 0, b] + T[j, a, 1] * place_R[i, 1, b] + T[j, a, 2] * place_R[i, 2, b]
            t[i, a] = s
        for k in range(local_vertices.shape[1]):
            for a in range(3):
                V[i, k, a] = (t[i, a] + R[i, a, 0] * local_vertices[i, k, 0] + R[i, a, 1] * local_vertices[i, k, 1]
                              + R[i, a, 2] * local_vertices[i, k, 2])
    return R, t, V


@nb.njit(cache=True)
def chain_placed_primitives(q, parent, placement, kind, axis, q_index, scaling, offset, joints, z_offset, slot, place_R,
                            place_t, local_vertices, out):
    """:meth:`ProtectedGeometry.update`'s poses in one pass, written to ``out``: every joint's
    pose (:func:`recal.safety.chain_kernel.joint_poses`, unlifted), the origins of ``joints``
    lifted by ``z_offset`` (J, 3), and the primitives placed in them (rotations, positions,
    core vertices: :func:`place_primitives`)."""
    T_all = joint_poses(q, parent, placement, kind, axis, q_index, scaling, offset)
    T = np.empty((joints.shape[0], 4, 4))
    for k in range(joints.shape[0]):
        T[k] = T_all[joints[k]]
        if z_offset:
            T[k, 2, 3] += z_offset
    origins = np.empty((joints.shape[0], 3))
    for k in range(joints.shape[0]):
        for a in range(3):
            origins[k, a] = T[k, a, 3]
    R, t, V = place_primitives(T, slot, place_R, place_t, local_vertices)
    out[0][:], out[1][:], out[2][:], out[3][:], out[4][:] = T_all, origins, R, t, V
