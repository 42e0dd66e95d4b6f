"""A kinematic gait generator for the servoed stand-in WBC.

The pelvis is carried by the servo, so the legs only need to look and sweep like walking:
each foot follows a periodic path relative to the pelvis (stance: sliding back at the base
velocity so it stays put on the floor; swing: forward with a lift), and a leg IK table maps
the foot position to hip pitch, knee and toe pitch. Lateral and turning steps are added with
hip roll and hip yaw. Stride length and cadence scale with the commanded speed; at zero
command the stride and lift are zero and the robot stands.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import pinocchio as pin
from scipy.interpolate import RegularGridInterpolator

from .kinematics import DigitKinematics, standing_configuration
from .spec import ACTUATED_JOINTS

_LEG = {n: i for i, n in enumerate(ACTUATED_JOINTS)}
# Foot-box centre above the floor when the sole is flat: the box half-height.
FOOT_CENTRE_HEIGHT = 0.0115
# Effective leg length from hip roll to foot, for the small-angle lateral step.
LEG_LENGTH = 0.95


@dataclass(frozen=True)
class GaitConfig:
    """Cadence [Hz] grows from ``base_cadence`` at rest to ``base_cadence + cadence_gain`` at 1 m/s;
    ``lift`` [m] is the swing height at and above ``lift_full_speed`` [m/s]."""

    base_cadence: float = 1.0
    cadence_gain: float = 0.6
    lift: float = 0.08
    lift_full_speed: float = 0.25
    max_stride: float = 0.28


_DX = np.linspace(-0.3, 0.3, 25)
_DZ = np.linspace(-1.05, -0.65, 21)


@lru_cache(maxsize=1)
def _sagittal_table() -> tuple[np.ndarray, np.ndarray]:
    """Left-leg (hip pitch, knee, toe pitch) over a grid of foot-centre offsets (dx, z) in the
    base frame, with the sole kept at its standing orientation; plus the standing foot position.

    Solved once by damped Newton steps on Pinocchio's foot Jacobian (x, z and pitch rows).
    """
    kin = DigitKinematics()
    q0 = standing_configuration()
    fid = kin.point_frame_ids["left_foot"]
    kin.update(q0)
    foot0 = kin.data.oMf[fid].copy()
    cols = [kin.pin_index[_LEG[n]] for n in ("left_hip_pitch", "left_knee", "left_toe_pitch")]
    table = np.zeros((len(_DX), len(_DZ), 3))
    q = q0.copy()
    idx = [_LEG["left_hip_pitch"], _LEG["left_knee"], _LEG["left_toe_pitch"]]
    lo = np.array([-1.0, -1.2, -0.76])
    hi = np.array([1.5, 0.87, 0.59])
    for i, dx in enumerate(_DX):
        q[idx] = q0[idx] if i == 0 else table[i - 1, 0]
        for j, z in enumerate(_DZ):
            target = foot0.translation.copy()
            target[0] += dx
            target[2] = z
            for _ in range(30):
                kin.update(q)
                m = kin.data.oMf[fid]
                err_p = target - m.translation
                err_r = pin.log3(m.rotation.T @ foot0.rotation)
                err = np.array([err_p[0], err_p[2], (m.rotation @ err_r)[1]])
                if np.max(np.abs(err)) < 1e-6:
                    break
                pin.computeJointJacobians(kin.model, kin.data, kin._q)
                jac = pin.getFrameJacobian(kin.model, kin.data, fid, pin.LOCAL_WORLD_ALIGNED)
                a = jac[[0, 2, 4]][:, cols]
                step = np.linalg.solve(a.T @ a + 1e-6 * np.eye(3), a.T @ err)
                q[idx] = np.clip(q[idx] + step, lo, hi)
            table[i, j] = q[idx]
    return table, foot0.translation.copy()


class GaitGenerator:
    """Leg joint targets (12, LLAPI leg order) from the base velocity and pelvis height."""

    def __init__(self, config: GaitConfig = GaitConfig()):
        self.config = config
        table, self.foot0 = _sagittal_table()
        self._interp = RegularGridInterpolator((_DX, _DZ), table, bounds_error=False, fill_value=None)
        self._standing = standing_configuration()[:12]
        self.phase = 0.0

    def reset(self) -> None:
        self.phase = 0.0

    def step(self, v: np.ndarray, omega: float, height: float, dt: float) -> np.ndarray:
        """Advance the phase by ``dt`` [s] and return the 12 leg targets [rad].

        v: base velocity (2,) in the base frame [m/s]; omega [rad/s]; height: pelvis height [m].
        """
        c = self.config
        speed = float(np.hypot(v[0], v[1]))
        cadence = c.base_cadence + c.cadence_gain * min(speed, 1.0)
        self.phase = (self.phase + cadence * dt) % 1.0
        stance_time = 0.5 / cadence
        stride = np.clip(np.asarray(v) * stance_time, -c.max_stride, c.max_stride)
        turn = omega * stance_time
        activity = min(1.0, max(speed, 0.3 * abs(omega)) / c.lift_full_speed)
        z_stance = -height + FOOT_CENTRE_HEIGHT
        out = self._standing.copy()
        for k, phase in enumerate((self.phase, (self.phase + 0.5) % 1.0)):
            if phase < 0.5:  # stance: slide from +stride/2 to -stride/2
                s = 0.5 - phase / 0.5
                lift = 0.0
            else:  # swing: smooth return to the front with a lift
                p = (phase - 0.5) / 0.5
                s = -0.5 + 0.5 * (1.0 - np.cos(np.pi * p))
                lift = c.lift * activity * np.sin(np.pi * p)
            dx, dy, dyaw = s * stride[0], s * stride[1], s * turn
            hip_pitch, knee, toe_pitch = self._interp([[dx, z_stance + lift]])[0]
            sign = 1.0 if k == 0 else -1.0  # mirror rule: right joints take the opposite sign
            base = 6 * k
            out[base + 2] = sign * hip_pitch
            out[base + 3] = sign * knee
            out[base + 4] = sign * toe_pitch
            # Small-angle lateral step with hip roll and turning step with hip yaw (the
            # same sign on both legs for the same world motion; see the mirror rule).
            out[base + 0] = self._standing[base + 0] - dy / LEG_LENGTH
            out[base + 1] = self._standing[base + 1] - dyaw
        return out


def leg_primitives(geometry) -> tuple[np.ndarray, dict[int, int]]:
    """(G,) mask of the primitives that move with a leg (those below a ``*_hip_roll`` joint of
    the geometry's model) and, per joint below a hip, that hip's joint index."""
    model = geometry.model
    hips = [j for j in range(1, model.njoints) if model.names[j].endswith("hip_roll")]
    leg_of = {}
    for j in range(1, model.njoints):
        a = j
        while a > 0 and a not in hips:
            a = model.parents[a]
        if a in hips:
            leg_of[j] = a
    return np.array([int(j) in leg_of for j in geometry.parent_joints]), leg_of


class GaitMotionBound:
    """How far the gait moves the legs relative to the pelvis within one control period: the
    :class:`recal.safety.base_filter.RelativeMotion` bound of the servo WBC's legs.

    From the gait's own profile (:meth:`GaitGenerator.step`), at the gait's speed
    ``|v|`` and turn rate ``|omega|`` (the measured base velocity, which the servo changes by
    at most ``accel dt`` and ``yaw_accel dt`` per period, added here):

    * the foot's offset along the stride is ``s stride``, ``stride = v / (2 cadence)``
      (clipped to ``max_stride``), and ``s`` runs back at ``-2 cadence`` in stance and forward
      at ``(pi / 2) sin(pi p) 2 cadence`` in swing: relative to the pelvis the foot moves at
      ``-v`` (planted) to ``(pi / 2) v``;
    * the hip yaw turns it by ``s omega / (2 cadence)``: at most ``(pi / 2) |omega| r``, r the
      horizontal distance of a leg point from its hip (standing, plus half the longest stride);
    * the lift ``lift * activity * sin(pi p)`` rises and falls at most ``2 pi lift activity
      cadence``.

    ``D_h = (pi / 2) (|v| + |omega| r) dt`` and ``D_v = 2 pi lift activity cadence dt`` bound
    the foot centre. The box's corners also pitch and the joint servo lags and overshoots: over
    the test walks (forward, backward, sideways, turning, 0.3 to 1.2 m/s) the simulated leg
    points moved at most 1.08 D_h and 0.93 D_v in one period (a backward walk's foot), so the
    bound is taken ``margin`` = 1.25 times (tests/digit/test_gait.py checks it).

    Args:
        geometry: the protected primitives (a leg primitive is one below a ``*_hip_roll``
            joint of its model).
        gait: the gait's configuration.
        accel, yaw_accel: the servo's acceleration limits [m/s^2], [rad/s^2].
        margin: factor on the profile's bound (see above).
    """

    def __init__(self, geometry, gait: GaitConfig = GaitConfig(), accel: float = 1.5, yaw_accel: float = 3.0,
                 margin: float = 1.25):
        model = geometry.model
        self.legs, leg_of = leg_primitives(geometry)
        # each leg point's horizontal distance from its hip yaw axis at the standing pose
        kin = DigitKinematics()
        q = kin.to_pinocchio(standing_configuration())
        data = model.createData()
        pin.forwardKinematics(model, data, q)
        V = geometry.poses_at(q, data)[2]
        self.turn_radius = np.zeros(geometry.size)
        for g in np.flatnonzero(self.legs):
            hip_yaw = next(j for j in range(1, model.njoints) if model.parents[j] == leg_of[int(geometry.parent_joints[g])])
            axis = data.oMi[hip_yaw].translation
            pts = V[g][geometry.vertex_mask[g]]
            self.turn_radius[g] = np.hypot(pts[:, 0] - axis[0], pts[:, 1] - axis[1]).max() + np.sqrt(2) * gait.max_stride / 2
        self.gait, self.accel, self.yaw_accel, self.margin = gait, float(accel), float(yaw_accel), float(margin)

    def displacement(self, current_velocity: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(D_h, D_v) [m] per primitive over the next ``dt`` [s] (class docstring)."""
        c = self.gait
        speed = float(np.hypot(current_velocity[0], current_velocity[1])) + self.accel * dt
        omega = abs(float(current_velocity[2])) + self.yaw_accel * dt
        cadence = c.base_cadence + c.cadence_gain * min(speed, 1.0)
        activity = min(1.0, max(speed, 0.3 * omega) / c.lift_full_speed)
        D_h = np.where(self.legs, self.margin * 0.5 * np.pi * (speed + omega * self.turn_radius) * dt, 0.0)
        D_v = np.where(self.legs, self.margin * 2.0 * np.pi * c.lift * activity * cadence * dt, 0.0)
        return D_h, D_v
