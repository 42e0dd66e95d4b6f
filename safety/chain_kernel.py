"""Compiled (numba) forward kinematics of a fixed-base tree of 1-dof joints.

Pinocchio's ``forwardKinematics`` itself takes about a microsecond on Digit, but reading its
15 joint placements back into numpy costs some 20 us (one bound call per joint). The filters
need those poses twice per step (the state and the candidate), so :class:`JointChain` keeps
the tree as flat tables and evaluates every joint pose in one compiled pass:

    T_j = T_parent(j) . M_j . exp(axis_j * (s_j q[i_j] + o_j))

with ``M_j`` the joint placement, a rotation (revolute) or translation (prismatic) along the
unit ``axis_j``, and ``(i_j, s_j, o_j)`` the configuration index, scaling and offset (1, 0
except for mimic joints). :meth:`JointChain.from_model` supports revolute and prismatic joints
(aligned, unaligned, mimic) and checks the tables against Pinocchio at random configurations;
it returns None for any other model, whose callers keep Pinocchio's path.
"""

from __future__ import annotations

import numba as nb
import numpy as np
import pinocchio as pin

ROOT, REVOLUTE, PRISMATIC = 0, 1, 2
_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}


@nb.njit(cache=True)
def joint_poses(q, parent, placement, kind, axis, q_index, scaling, offset):
    """(J, 4, 4) base-frame poses of every joint (parents precede children, as in Pinocchio)."""
    n = parent.shape[0]
    T = np.zeros((n, 4, 4))
    L = np.empty((3, 4))  # local motion M_j . exp(axis * theta), top three rows
    for j in range(n):
        for a in range(3):
            for b in range(4):
                L[a, b] = placement[j, a, b]
        if kind[j] != ROOT:
            theta = scaling[j] * q[q_index[j]] + offset[j]
            ax, ay, az = axis[j, 0], axis[j, 1], axis[j, 2]
            if kind[j] == REVOLUTE:
                c, s = np.cos(theta), np.sin(theta)
                v = 1.0 - c
                e00, e01, e02 = c + ax * ax * v, ax * ay * v - az * s, ax * az * v + ay * s
                e10, e11, e12 = ay * ax * v + az * s, c + ay * ay * v, ay * az * v - ax * s
                e20, e21, e22 = az * ax * v - ay * s, az * ay * v + ax * s, c + az * az * v
                for a in range(3):
                    m0, m1, m2 = placement[j, a, 0], placement[j, a, 1], placement[j, a, 2]
                    L[a, 0] = m0 * e00 + m1 * e10 + m2 * e20
                    L[a, 1] = m0 * e01 + m1 * e11 + m2 * e21
                    L[a, 2] = m0 * e02 + m1 * e12 + m2 * e22
            else:
                for a in range(3):
                    L[a, 3] += theta * (placement[j, a, 0] * ax + placement[j, a, 1] * ay + placement[j, a, 2] * az)
        T[j, 3, 3] = 1.0
        if j == 0:
            for a in range(3):
                for b in range(4):
                    T[0, a, b] = L[a, b]
        else:
            p = parent[j]
            for a in range(3):
                p0, p1, p2 = T[p, a, 0], T[p, a, 1], T[p, a, 2]
                for b in range(4):
                    T[j, a, b] = p0 * L[0, b] + p1 * L[1, b] + p2 * L[2, b]
                T[j, a, 3] += T[p, a, 3]
    return T


@nb.njit(cache=True)
def frame_points(joint_poses, joints, local_points):
    """(H, 3) base-frame positions of points fixed in joint frames: ``local_points`` (H, 3) in
    ``joint_poses[joints]``."""
    out = np.empty((joints.shape[0], 3))
    for k in range(joints.shape[0]):
        T = joint_poses[joints[k]]
        for a in range(3):
            out[k, a] = T[a, 3] + T[a, 0] * local_points[k, 0] + T[a, 1] * local_points[k, 1] + T[a, 2] * local_points[k, 2]
    return out


class JointChain:
    """The joint tree of a Pinocchio model as tables for :func:`joint_poses`."""

    def __init__(self, parent, placement, kind, axis, q_index, scaling, offset) -> None:
        self.parent = np.ascontiguousarray(parent, dtype=np.int64)
        self.placement = np.ascontiguousarray(placement, dtype=float)
        self.kind = np.ascontiguousarray(kind, dtype=np.int64)
        self.axis = np.ascontiguousarray(axis, dtype=float)
        self.q_index = np.ascontiguousarray(q_index, dtype=np.int64)
        self.scaling = np.ascontiguousarray(scaling, dtype=float)
        self.offset = np.ascontiguousarray(offset, dtype=float)

    def poses(self, q: np.ndarray) -> np.ndarray:
        """(njoints, 4, 4) base-frame joint poses at ``q`` (nq,)."""
        return joint_poses(q, self.parent, self.placement, self.kind, self.axis, self.q_index, self.scaling,
                           self.offset)

    def points(self, q: np.ndarray, joints: np.ndarray, local_points: np.ndarray) -> np.ndarray:
        """(H, 3) base-frame positions at ``q`` of points fixed in joint frames (``joints`` (H,)
        int64, ``local_points`` (H, 3))."""
        return frame_points(self.poses(q), joints, local_points)

    @classmethod
    def from_model(cls, model: pin.Model, checks: int = 3, tol: float = 1e-9) -> "JointChain | None":
        """The tables of ``model``, or None when a joint is not a supported 1-dof joint or
        the tables disagree with Pinocchio (by more than ``tol``) at ``checks`` random
        configurations."""
        n = model.njoints
        parent = np.zeros(n, dtype=np.int64)
        placement = np.zeros((n, 4, 4))
        kind = np.zeros(n, dtype=np.int64)
        axis = np.zeros((n, 3))
        q_index = np.zeros(n, dtype=np.int64)
        scaling = np.ones(n)
        offset = np.zeros(n)
        placement[0] = np.eye(4)
        data = model.createData()
        for j in range(1, n):
            jm = model.joints[j]
            parent[j] = model.parents[j]
            placement[j] = model.jointPlacements[j].homogeneous
            q_index[j] = jm.idx_q
            name = jm.shortname()
            mimic = "Mimic" in name
            if mimic:
                inner = jm.extract()
                scaling[j], offset[j] = float(inner.scaling), float(inner.offset)
                found = _probe_mimic(model, data, j, scaling[j], offset[j])
                if found is None:
                    return None
                kind[j], axis[j] = found
                continue
            if jm.nq != 1 or jm.nv != 1:
                return None
            tail = name.replace("JointModel", "")
            if tail in ("RX", "RY", "RZ"):
                kind[j], axis[j] = REVOLUTE, _AXES[tail[1]]
            elif tail in ("PX", "PY", "PZ"):
                kind[j], axis[j] = PRISMATIC, _AXES[tail[1]]
            elif tail == "RevoluteUnaligned":
                kind[j], axis[j] = REVOLUTE, jm.extract().axis
            elif tail == "PrismaticUnaligned":
                kind[j], axis[j] = PRISMATIC, jm.extract().axis
            else:
                return None
        chain = cls(parent, placement, kind, axis, q_index, scaling, offset)
        # A chain already checked for a model with the same joints (types, tables, limits) is
        # reused: the check is most of the build (~1.2 of 1.5 ms on Digit), and a shield
        # rebuilds its geometry whenever the held objects change.
        key = "".join(model.joints[j].shortname() for j in range(n)).encode() + b"".join(
            np.ascontiguousarray(a).tobytes() for a in (parent, placement, kind, axis, q_index, scaling, offset,
                                                        model.lowerPositionLimit, model.upperPositionLimit))
        key += f"{checks},{tol!r}".encode()
        if key in _CHECKED:
            return _CHECKED[key]
        rng = np.random.default_rng(0)
        lo = np.where(np.isfinite(model.lowerPositionLimit), model.lowerPositionLimit, -1.0)
        hi = np.where(np.isfinite(model.upperPositionLimit), model.upperPositionLimit, 1.0)
        for _ in range(checks):
            q = rng.uniform(np.maximum(lo, -3.0), np.minimum(hi, 3.0)) if model.nq else np.zeros(0)
            pin.forwardKinematics(model, data, q)
            T = chain.poses(q)
            for j in range(n):
                if not np.allclose(T[j], data.oMi[j].homogeneous, atol=tol, rtol=0.0):
                    return None
        if len(_CHECKED) >= 32:
            _CHECKED.pop(next(iter(_CHECKED)))
        _CHECKED[key] = chain
        return chain


#: Chains that passed ``JointChain.from_model``'s check, by the model's joint tables (oldest dropped first).
_CHECKED: dict[bytes, JointChain] = {}


def _probe_mimic(model: pin.Model, data, j: int, scaling: float, offset: float):
    """(kind, unit axis) of mimic joint ``j``'s inner joint, read from its local motion at two
    values of the mimicked coordinate (checked with the other tables afterwards)."""
    jm = model.joints[j]
    q = pin.neutral(model)
    M = model.jointPlacements[j]
    motions = []
    for value in (0.0, 0.5):
        q[jm.idx_q] = value
        pin.forwardKinematics(model, data, q)
        motions.append(M.inverse() * data.liMi[j])
    rel = motions[0].inverse() * motions[1]  # exp(axis * scaling * 0.5)
    twist = pin.log6(rel).vector  # (v, w)
    step = scaling * 0.5
    if abs(step) < 1e-12:
        return None
    w, v = twist[3:] / step, twist[:3] / step
    if np.linalg.norm(w) > 1e-9:
        return REVOLUTE, w / np.linalg.norm(w)
    if np.linalg.norm(v) > 1e-9:
        return PRISMATIC, v / np.linalg.norm(v)
    return None
