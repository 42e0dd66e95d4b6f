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

Held objects (a box carried in a hand, or one box carried with both hands) are extra boxes
attached rigidly to a frame with :meth:`ProtectedGeometry.attach_box`.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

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


def _spec_from_coal(name: str, shape, parent_joint: int, placement: pin.SE3) -> PrimitiveSpec:
    if isinstance(shape, coal.Capsule):
        kind, size = CAPSULE, (float(shape.radius), float(shape.halfLength))
    elif isinstance(shape, coal.Box):
        kind, size = BOX, tuple(float(v) for v in shape.halfSide)
    elif isinstance(shape, coal.Sphere):
        kind, size = SPHERE, (float(shape.radius),)
    else:
        raise ValueError(
            f"geometry '{name}': only coal.Capsule, coal.Box and coal.Sphere are supported for "
            f"protected robot parts, got {type(shape).__name__}"
        )
    return PrimitiveSpec(name, kind, size, int(parent_joint), np.array(placement.homogeneous))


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
        objects = {g.name: g for g in geometry_model.geometryObjects}
        if names is None:
            names = [g.name for g in geometry_model.geometryObjects]
        specs = []
        for name in names:
            if name not in objects:
                raise ValueError(f"names: geometry '{name}' is not in the geometry model")
            g = objects[name]
            specs.append(_spec_from_coal(name, g.geometry, g.parentJoint, g.placement))
        self._robot_specs = specs
        self._held: list[PrimitiveSpec] = []
        self._q: np.ndarray | None = None
        self._rebuild()

    # ----------------------------------------------------------------- construction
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
        self._half_extents32_by_axis = np.ascontiguousarray(half.T.reshape(-1, 1)).astype(np.float32)
        self.local_vertices = local
        self.vertex_mask = mask
        self.bounding_radii = bound
        placements = np.array([s.placement_joint for s in specs]).reshape(g, 4, 4)
        self._place_R = placements[:, :3, :3]
        self._place_t = placements[:, :3, 3]
        self.joints_used = np.unique(self.parent_joints)
        self._joint_slot = {int(j): k for k, j in enumerate(self.joints_used)}
        self.geometry_joint_slot = np.array([self._joint_slot[int(j)] for j in self.parent_joints])
        if self._q is not None:
            self.update(self._q)

    # ----------------------------------------------------------------- state
    @property
    def size(self) -> int:
        """Number of protected primitives G."""
        return len(self.specs)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def update(self, q: np.ndarray, jacobians: bool = True, z_offset: float = 0.0) -> None:
        """Forward kinematics at ``q`` (nq,): base-frame poses of every primitive.

        With ``jacobians``, also the world-aligned 6 x nv Jacobians of the parent joints
        (``joint_jacobians`` (J, 6, nv), rows (v, omega) at the joint origin) and the joint
        origins ``joint_origins`` (J, 3), J = number of distinct parent joints.
        ``z_offset`` [m] lifts every pose (a base-height change without a height joint).
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.model.nq,):
            raise ValueError(f"q: expected shape ({self.model.nq},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise ValueError("q: contains NaN or infinite values")
        self._q = q.copy()
        model, data = self.model, self.data
        if jacobians and model.nv > 0:
            pin.computeJointJacobians(model, data, q)
        else:
            pin.forwardKinematics(model, data, q)
        joint_R = np.empty((len(self.joints_used), 3, 3))
        joint_t = np.empty((len(self.joints_used), 3))
        for k, j in enumerate(self.joints_used):
            m = data.oMi[int(j)]
            joint_R[k] = m.rotation
            joint_t[k] = m.translation
        joint_t[:, 2] += z_offset
        self.joint_origins = joint_t
        if jacobians:
            jac = np.zeros((len(self.joints_used), 6, model.nv))
            for k, j in enumerate(self.joints_used):
                if j == 0 or model.nv == 0:
                    continue  # the root (base) frame does not move with q
                jac[k] = pin.getJointJacobian(model, data, int(j), pin.LOCAL_WORLD_ALIGNED)
            self.joint_jacobians = jac
        slot = self.geometry_joint_slot
        jr, jt = joint_R[slot], joint_t[slot]
        self.rotations = jr @ self._place_R
        self.positions = jt + np.einsum("gij,gj->gi", jr, self._place_t)
        self.vertices = self.positions[:, None, :] + np.einsum(
            "gij,gkj->gki", self.rotations, self.local_vertices
        )
        for tf, R, t in zip(self._transforms, self.rotations, self.positions):
            tf.setRotation(R)
            tf.setTranslation(t)

    @property
    def transforms(self) -> list:
        """coal.Transform3s of each primitive at the last :meth:`update` (base frame)."""
        return self._transforms

    def point_jacobians(self, geometry_index: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Linear Jacobians (P, 3, nv) of base-frame points rigidly attached to primitives.

        ``J_p = J_v - [p - o_j]_x J_w`` with (J_v, J_w) the parent joint's world-aligned
        Jacobian at its origin o_j.
        """
        slot = self.geometry_joint_slot[geometry_index]
        jac = self.joint_jacobians[slot]
        r = points - self.joint_origins[slot]
        jv, jw = jac[:, :3, :], jac[:, 3:, :]
        # [r]_x J_w, row by row: (r x w_col)
        cross = np.cross(r[:, :, None], jw, axis=1)
        return jv - cross
