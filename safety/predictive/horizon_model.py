"""The horizon's motion model and cost residuals (CasADi), and distances along a plan.

Motion model, in the frame of the base at the start of the horizon. The executed velocity w
follows the command with a first-order lag tau (exact for piecewise-constant commands; tau = 0
for exact kinematics), and the pose integrates it with the midpoint heading:

    w_{k+1} = u_k + (w_k - u_k) e,          e = exp(-dt / tau),
    wbar_k  = u_k + (w_k - u_k) tau (1 - e) / dt        (mean over the step),
    theta_{k+1} = theta_k + dt wbar_k,omega,
    p_{k+1} = p_k + dt R(theta_k + dt wbar_k,omega / 2) wbar_k,v.

Reference: the command held over the horizon, its translation fixed in the start frame (the
way the operator wants to go) while the body turns at the commanded rate. Problem (least
squares, solved by SQP: Gauss-Newton cost, linearised barriers):

    minimise   sum_k |W (pose_{k+1} - ref_{k+1})|^2 + |W_v (u_k - u_ref)|^2 + |W_a (u_k - u_{k-1})|^2
    subject to |u_k| <= v_max,
               |u_0 - u_prev| <= a_max control_dt,   |u_k - u_{k-1}| <= a_max dt,
               d_ij(pose_k) >= d_min - (d_min - d_ij(pose_0))^+ (1 - gamma)^k   (k = 1..N)

for every (protected primitive i, obstacle j) within ``detection_range`` at node k. The pose
error is weighted along and across the reference motion (and in yaw); the velocity error is
taken in the start frame (turning the body while moving the same way costs only the yaw
term). The relaxation lets a pair that starts inside the margin recover geometrically
(gamma = 1 - exp(-alpha dt)); from a safe start it is plain ``d >= d_min`` at every node.

Each SQP iteration linearises the distances with Coal at the poses of the iterate: a pair with
unit normal n (obstacle to robot) and robot witness p at node pose (t_k, theta_k) gives

    d(pose_k + dpose) ~ d + [n_x, n_y, n . (z x (p - t_k))] dpose,   dpose = J_k dU,

with J_k the rollout Jacobian (:class:`HorizonModel`, CasADi, symbolic). The yaw column is
the point's lever arm: it is what lets the plan turn a body that is wider than deep through a
gap.
"""

from __future__ import annotations

from typing import NamedTuple

import coal
import numpy as np

from ..geometry import ProtectedGeometry
from ..obstacles import ObstacleBounds
from .config import PredictiveFilterConfig


class HorizonPairs(NamedTuple):
    """Pairs in range at the poses of a planned trajectory (start frame)."""

    node: np.ndarray  # (P,) index into the poses
    geometry: np.ndarray  # (P,) protected primitive
    obstacle: np.ndarray  # (P,) obstacle (index into the bounds' obstacles)
    distance: np.ndarray  # (P,) signed distance [m]
    gradient: np.ndarray  # (P, 3) d distance / d (x, y, yaw) of the node pose

    @property
    def size(self) -> int:
        return len(self.distance)

    def take(self, index: np.ndarray) -> "HorizonPairs":
        return HorizonPairs(*(a[index] for a in self))



_REQUEST = coal.DistanceRequest()


def _yaw_rotations(theta: np.ndarray) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    R = np.zeros((len(theta), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _candidates(geometry: ProtectedGeometry, bounds: ObstacleBounds, poses: np.ndarray, limit: float,
                per_obstacle: int | None = None):
    """(node, primitive, obstacle, lower bound, node rotations, primitive centres) of the
    triples whose lower bound is within ``limit``; with ``per_obstacle``, at most that many
    primitives (the smallest bounds) per node and obstacle."""
    Rk = _yaw_rotations(poses[:, 2])
    centres = np.einsum("kij,gj->kgi", Rk, geometry.positions)
    centres[:, :, :2] += poses[:, None, :2]
    lb = bounds.lower_bounds(centres) - geometry.bounding_radii[None, :, None]  # (K, G, O)
    if per_obstacle is not None and per_obstacle < lb.shape[1]:
        # keep the per_obstacle smallest bounds along the primitive axis
        kth = np.partition(lb, per_obstacle - 1, axis=1)[:, per_obstacle - 1:per_obstacle, :]
        lb = np.where(lb <= kth, lb, np.inf)
    k, g, o = np.nonzero(lb <= limit)
    return k, g, o, lb[k, g, o], Rk, centres


def horizon_distances(geometry: ProtectedGeometry, bounds: ObstacleBounds, poses: np.ndarray,
                      detection_range: float, per_obstacle: int | None = None) -> HorizonPairs:
    """Coal distances of the primitives (at the geometry's last ``update``, base frame) to the
    obstacles (start frame) with the base at each pose (x, y, yaw) (K, 3) [m, rad], for the
    pairs within ``detection_range`` (at most ``per_obstacle`` primitives per obstacle and pose)."""
    k, g, o, _, Rk, centres = _candidates(geometry, bounds, poses, detection_range, per_obstacle)
    z = np.zeros(0, dtype=np.int64)
    if len(k) == 0:
        return HorizonPairs(z, z, z, np.zeros(0), np.zeros((0, 3)))
    rot = Rk[k] @ geometry.rotations[g]
    pos = centres[k, g]
    shapes, oshapes, otfs = geometry.shapes, bounds.shapes, bounds.transforms
    res = coal.DistanceResult()
    keep, dist, points, normals = [], [], [], []
    for i, (gi, oi) in enumerate(zip(g.tolist(), o.tolist())):
        res.clear()
        d = coal.distance(shapes[gi], coal.Transform3s(rot[i], pos[i]), oshapes[oi], otfs[oi], _REQUEST, res)
        if d > detection_range:
            continue
        keep.append(i)
        dist.append(d)
        # copies: the getters may return views of the result, which the next pair reuses
        points.append(res.getNearestPoint1().copy())
        normals.append(res.normal.copy())
    if not keep:
        return HorizonPairs(z, z, z, np.zeros(0), np.zeros((0, 3)))
    keep = np.array(keep)
    d = np.array(dist)
    p1 = np.array(points)
    n = -np.array(normals)  # obstacle -> robot (Coal's normal points from the robot part)
    norm = np.linalg.norm(n, axis=1)
    for j in np.flatnonzero(norm < 0.5).tolist():  # degenerate normal: from the witnesses
        i = int(keep[j])
        res.clear()
        coal.distance(shapes[g[i]], coal.Transform3s(rot[i], pos[i]), oshapes[o[i]], otfs[o[i]], _REQUEST, res)
        diff = p1[j] - np.asarray(res.getNearestPoint2())
        dn = float(np.linalg.norm(diff))
        n[j] = diff / dn * np.sign(d[j]) if dn > 1e-12 else (1.0, 0.0, 0.0)
        norm[j] = 1.0
    n /= norm[:, None]
    node = k[keep]
    r = p1[:, :2] - poses[node, :2]
    grad = np.column_stack([n[:, 0], n[:, 1], n[:, 1] * r[:, 0] - n[:, 0] * r[:, 1]])  # n . (z x r)
    return HorizonPairs(node, g[keep], o[keep], d, grad)


def first_clear(geometry: ProtectedGeometry, bounds: ObstacleBounds, poses: np.ndarray, clearance) -> int | None:
    """The first candidate c whose poses ``poses[c]`` (C, S, 3) all keep every primitive at
    least ``clearance`` [m] (scalar or (C,)) from every obstacle (None if none does). One
    vectorised cull for all candidates; each candidate tries its likeliest pairs first and
    stops at the first one that is too close."""
    limits = np.broadcast_to(np.asarray(clearance, float), (poses.shape[0],))
    return next((c for c, least in _least_distances(geometry, bounds, poses, limits, True) if least >= limits[c]),
                None)


def clear_mask(geometry: ProtectedGeometry, bounds: ObstacleBounds, poses: np.ndarray, clearance) -> np.ndarray:
    """(C,) whether each candidate's poses ``poses[c]`` (C, S, 3) all keep ``clearance``
    (as :func:`first_clear`, every candidate checked)."""
    limits = np.broadcast_to(np.asarray(clearance, float), (poses.shape[0],))
    return np.array([least >= limits[c] for c, least in _least_distances(geometry, bounds, poses, limits, True)],
                    dtype=bool)


def worst_clearance(geometry: ProtectedGeometry, bounds: ObstacleBounds, poses: np.ndarray, cap: float) -> np.ndarray:
    """(C,) the least distance [m] of any primitive to any obstacle over each candidate's
    poses ``poses[c]`` (C, S, 3), at most ``cap``."""
    limits = np.full(poses.shape[0], float(cap))
    return np.array([least for _, least in _least_distances(geometry, bounds, poses, limits, False)])


def _least_distances(geometry, bounds, poses, limits: np.ndarray, stop_below: bool):
    """Yields (c, the least distance of candidate c's pairs, at most ``limits[c]``), candidate
    by candidate (a caller may stop early). Pairs are tried nearest bound first and stop once
    no later one can be closer, or, with ``stop_below``, at the first closer than the limit."""
    C, S = poses.shape[:2]
    k, g, o, lb, Rk, centres = _candidates(geometry, bounds, poses.reshape(-1, 3), float(limits.max(initial=0.0)))
    cand = k // S
    order = np.lexsort((lb, cand))
    starts = np.searchsorted(cand[order], np.arange(C + 1))
    shapes, oshapes, otfs = geometry.shapes, bounds.shapes, bounds.transforms
    res = coal.DistanceResult()
    for c in range(C):
        least = float(limits[c])
        for i in order[starts[c]:starts[c + 1]].tolist():
            if lb[i] >= least:
                break  # sorted: no later pair can be closer
            res.clear()
            tf = coal.Transform3s(Rk[k[i]] @ geometry.rotations[g[i]], centres[k[i], g[i]])
            least = min(least, coal.distance(shapes[g[i]], tf, oshapes[o[i]], otfs[o[i]], _REQUEST, res))
            if stop_below and least < limits[c]:
                break
        yield c, least


class HorizonModel:
    """The rollout and the cost residuals of a plan, as CasADi functions with Jacobians.

    ``linearise(U, ref, tangents, v_ref, w0, u_prev)`` -> (poses (N, 3), d poses / dU (3N, 3N),
    residuals r (9N,), dr/dU (9N, 3N)); ``rollout(U, w0)`` -> poses (N, 3). U (3N,) stacks
    the commands u_0 .. u_{N-1}; ref (N, 3) the reference poses of nodes 1..N, tangents (N, 2)
    the unit reference motion, v_ref (N, 3) the reference velocity (start frame) and turn rate.
    """

    def __init__(self, config: PredictiveFilterConfig) -> None:
        import casadi as ca

        c = config
        N, dt, tau = c.horizon, c.step, c.tracking_lag
        e = float(np.exp(-dt / tau)) if tau > 0 else 0.0
        beta = float(tau * (1.0 - e) / dt) if tau > 0 else 0.0
        U = ca.SX.sym("U", 3 * N)
        ref = ca.SX.sym("ref", 3 * N)
        tan = ca.SX.sym("tan", 2 * N)
        vref = ca.SX.sym("vref", 3 * N)
        w0 = ca.SX.sym("w0", 3)  # executed velocity now (body frame)
        u_prev = ca.SX.sym("u_prev", 3)
        x = y = th = 0.0
        w = w0
        poses, res = [], []
        for k in range(N):
            u = U[3 * k:3 * k + 3]
            wbar = u + (w - u) * beta
            w = u + (w - u) * e
            mid = th + 0.5 * dt * wbar[2]
            cm, sm = ca.cos(mid), ca.sin(mid)
            x = x + dt * (cm * wbar[0] - sm * wbar[1])
            y = y + dt * (sm * wbar[0] + cm * wbar[1])
            th = th + dt * wbar[2]
            poses += [x, y, th]
            ex, ey = x - ref[3 * k], y - ref[3 * k + 1]
            tx, ty = tan[2 * k], tan[2 * k + 1]
            f = c.terminal if k == N - 1 else 1.0
            res += [f * c.w_along * (tx * ex + ty * ey), f * c.w_lateral * (-ty * ex + tx * ey),
                    f * c.w_yaw * (th - ref[3 * k + 2])]
            res += [c.w_velocity * (cm * u[0] - sm * u[1] - vref[3 * k]),
                    c.w_velocity * (sm * u[0] + cm * u[1] - vref[3 * k + 1]),
                    c.w_turn * (u[2] - vref[3 * k + 2])]
            du = u - (u_prev if k == 0 else U[3 * k - 3:3 * k])
            res += [c.w_smooth[i] * du[i] for i in range(3)]
        P, r = ca.vertcat(*poses), ca.vertcat(*res)
        self._linearise = ca.Function("horizon_linearise", [U, ref, tan, vref, w0, u_prev],
                                      [P, ca.jacobian(P, U), r, ca.jacobian(r, U)])
        self._rollout = ca.Function("horizon_rollout", [U, w0], [P])

    def linearise(self, U, ref, tangents, v_ref, w0, u_prev):
        out = self._linearise(U, ref.reshape(-1), tangents.reshape(-1), v_ref.reshape(-1), w0, u_prev)
        P, JP, r, Jr = (o.full() for o in out)
        return P.reshape(-1, 3), JP, r.reshape(-1), Jr

    def rollout(self, U, w0) -> np.ndarray:
        return self._rollout(U, w0).full().reshape(-1, 3)
