"""``LocomotionTeacher``: the analytic locomotion teacher on privileged obstacle geometry.

Each control step:

1. Arms (unless frozen): each hand target is pushed away from nearby obstacles (by
   ``push_gain * (push_distance - d)`` along the obstacle normal), then the end-effector
   filter turns the pushed targets into arm joint targets that keep every arm link, hand and
   held box clear of the obstacles (base held still, height fixed).
2. Base: the base-velocity filter changes the commanded (v_x, v_y, omega) as little as
   possible so that every protected primitive (the whole body, with the arms at their new
   targets, and held boxes enlarged by ``held_inflation``) keeps its barrier, with a margin
   for the WBC's velocity lag.

Frozen arms (frozen-arm locomotion, carrying) keep the arms where they are: only the base
is filtered.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from recal.digit import Command, Observation, PrivilegedScene, WBCCommand
from recal.digit.adapters import AdapterInfo, blocking_obstacle, check_plan_from
from recal.digit.filters import base_velocity_filter, end_effector_filter
from recal.digit.ik import HandIK
from recal.digit.kinematics import DigitKinematics, standing_configuration
from recal.safety import BaseFilterConfig, EndEffectorFilterConfig

from .privileged import PrivilegedCache, grown_clearance


@dataclass(frozen=True)
class LocomotionTeacherConfig:
    """base / arms: filter configs; push_distance [m] and push_gain for the hand targets;
    held_inflation [m]: growth of a held box's protected volume."""

    base: BaseFilterConfig = field(default_factory=lambda: BaseFilterConfig(
        dt=0.02, alpha=8.0, d_min=0.06, detection_range=0.6, v_max=(1.2, 0.5, 0.8),
        a_max=(3.0, 3.0, 6.0), weights=(1.0, 1.0, 2.0), tracking_lag=0.25, tracking_accel=1.5, safest_turn=0.0))
    arms: EndEffectorFilterConfig = field(default_factory=lambda: EndEffectorFilterConfig(
        dt=0.02, alpha=5.0, d_min=0.05, detection_range=0.4))
    push_distance: float = 0.30
    push_gain: float = 0.8
    base_push_distance: float = 0.20
    base_push_gain: float = 0.6
    base_push_max: float = 0.4
    base_turn_gain: float = 3.0
    base_turn_max: float = 0.6
    # the base filter moves the legs as the servo WBC's gait does (digit.gait.GaitMotionBound)
    leg_motion: bool = True
    held_inflation: float = 0.03
    resync: float = 0.35  # [rad]

    def for_wbc(self, wbc: str) -> LocomotionTeacherConfig:
        """The teacher for the WBC underneath: the servo stand-in's gait bound and braking
        limit describe that WBC only. The learned legged policy swings its feet faster (its
        legs moved 1.6 x the servo gait's bound horizontally and 2.8 x vertically in a period,
        measured) and brakes otherwise, so under ``"legged"`` the base filter keeps the rigid
        rows, the plain first-order lag margin and the unlimited safest command it was
        measured with."""
        if wbc == "legged":
            return replace(self, base=replace(self.base, tracking_accel=None, safest_turn=None), leg_motion=False)
        return self

    def with_margin(self, margin: float) -> LocomotionTeacherConfig:
        """The same teacher keeping ``margin`` [m] more clearance: every d_min, detection range
        and push distance grows by it (labels for a student whose imitation error would
        otherwise graze the teacher's margin)."""
        return replace(self, base=grown_clearance(self.base, margin), arms=grown_clearance(self.arms, margin),
                       push_distance=self.push_distance + margin,
                       base_push_distance=self.base_push_distance + margin)


class LocomotionTeacher:
    """The privileged locomotion teacher as a ``CommandAdapter``."""

    name = "teacher"

    def __init__(self, kin: DigitKinematics | None = None, frozen_arms: bool = False,
                 config: LocomotionTeacherConfig = LocomotionTeacherConfig()):
        self.kin = kin or DigitKinematics()
        self.config = config
        self.frozen_arms = frozen_arms
        self.ik = HandIK(self.kin)
        self.cache = PrivilegedCache()
        self.previous = np.zeros(3)
        self.arms = standing_configuration()[12:]
        self.hold: np.ndarray | None = None  # the arm targets frozen arms keep

    def _build(self, held: np.ndarray) -> None:
        self.base_filter = base_velocity_filter(self.kin, held, self.config.base,
                                                held_inflation=self.config.held_inflation, gait=self.config.leg_motion)
        self.base_geometry = self.base_filter.geometry
        self.arm_filter = end_effector_filter(self.kin, held, self.config.arms, use_height=False)
        self.cache.reset(held)

    def reset(self, observation: Observation) -> None:
        self._build(observation.held_objects)
        self.ik.reset(observation.joint_pos)
        self.previous = np.zeros(3)
        self.arms = observation.joint_pos[12:].copy()
        self.hold = None

    def sync(self, observation: Observation, executed: WBCCommand, privileged: PrivilegedScene | None = None,
             plan_from: str = "measured") -> None:
        """Plan the next label from the state another policy drove to (DAgger): the base rate
        limit restarts at the executed command, the arm plan at the measured joints
        (plan_from "measured") or at the executed arm targets ("executed"; see
        ``AnalyticReachTeacher.sync``). Frozen arms keep the targets they froze at either way."""
        del privileged
        self.arms = (executed.u if check_plan_from(plan_from) == "executed" else observation.joint_pos[12:]).copy()
        self.previous = np.array([*executed.v, executed.omega], dtype=float)

    def _pushed_targets(self, q_pin: np.ndarray, targets: np.ndarray, obstacles) -> np.ndarray:
        """Hand targets moved away from obstacles nearer than ``push_distance``."""
        c = self.config
        geo = self.arm_filter.geometry
        geo.update(q_pin, jacobians=False)
        from recal.safety import compute_distances

        pairs = compute_distances(geo, obstacles, None, c.push_distance,
                                  geometry_mask=np.isin(np.arange(geo.size), [geo.index("left_hand"), geo.index("right_hand")]))
        out = targets.copy()
        for k, name in enumerate(("left_hand", "right_hand")):
            sel = pairs.geometry == geo.index(name)
            for d, n in zip(pairs.distance[sel], pairs.normal[sel]):
                out[k] += c.push_gain * max(0.0, c.push_distance - d) * n
        return out

    def _base_push(self, q_pin: np.ndarray, obstacles) -> np.ndarray:
        """A base velocity (v_x, v_y [m/s], omega [rad/s]) away from obstacles nearer than
        ``base_push_distance``.

        Added to the nominal command before the barrier filter: a one-step CBF-QP stops in
        front of an obstacle it could slide around (the minimal change to a command pointing
        at it is to brake); this repulsive term turns such stalls into sliding. The filter
        still guarantees the barriers; the push only shapes the nominal command. The turn-rate
        part turns the body so that the near points move away (it squares the shoulders up
        in a doorway instead of wedging them).
        """
        c = self.config
        geo = self.base_geometry
        geo.update(q_pin, jacobians=False)
        from recal.safety import compute_distances

        pairs = compute_distances(geo, obstacles, None, c.base_push_distance)
        if not len(pairs):
            return np.zeros(3)
        push = np.zeros(2)
        turn = 0.0
        # The nearest pair to each obstacle: one push per obstacle, however many robot
        # primitives are near it.
        order = np.lexsort((pairs.distance, pairs.obstacle))
        first = np.r_[True, pairs.obstacle[order][1:] != pairs.obstacle[order][:-1]]
        for i in order[first]:
            weight = max(0.0, c.base_push_distance - pairs.distance[i]) / c.base_push_distance
            n = pairs.normal[i, :2]
            # Head-on, the normal alone only brakes: add the tangent that leads away from the
            # obstacle's centre, weighted by how frontal the contact is.
            tangent = np.array([-n[1], n[0]])
            offset = pairs.robot_point[i, :2] - obstacles.positions[pairs.obstacle[i], :2]
            if tangent @ offset < 0:
                tangent = -tangent
            push += weight * (n + abs(n[0]) * tangent)
            r = pairs.robot_point[i, :2]
            turn += weight * (n[1] * r[0] - n[0] * r[1])  # n . (z x r): how turning moves r along n
        push *= c.base_push_gain
        norm = float(np.linalg.norm(push))
        if norm > c.base_push_max:
            push *= c.base_push_max / norm
        turn = float(np.clip(c.base_turn_gain * turn, -c.base_turn_max, c.base_turn_max))
        return np.array([push[0], push[1], turn])

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None) -> tuple[WBCCommand, AdapterInfo]:
        if self.cache.check(privileged):
            self._build(privileged.held_objects)
        world = self.cache.world(privileged)
        obstacles = world.in_base(privileged.base_pose)
        info = self._new_info()
        q_next = self._arm_step(observation.joint_pos, command, obstacles, info)
        base = self._base_step(self.kin.to_pinocchio(q_next), command, obstacles, privileged, info)
        info.blocked_by = blocking_obstacle(command.v, info.base_result)
        self.previous = base.copy()
        return WBCCommand(base[:2], base[2], command.eta, self.arms), info

    def _new_info(self) -> AdapterInfo:
        """This teacher's report of a step (the predictive teacher's adds its plan)."""
        return AdapterInfo()

    def _arm_step(self, q: np.ndarray, command: Command, obstacles, info: AdapterInfo) -> np.ndarray:
        """New arm joint targets (kept in ``self.arms``); returns the joint vector with them."""
        if self.frozen_arms or command.frozen:
            if self.hold is None:  # frozen from this step on: hold the plan as it stands
                self.hold = self.arms.copy()
            self.arms = self.hold.copy()
        else:
            self.hold = None
            targets = self._pushed_targets(self.kin.to_pinocchio(q), np.stack([command.hand_left, command.hand_right]), obstacles)
            # Integrate the arm plan (see AnalyticReachTeacher); re-plan from the measured
            # arm if it lags far behind.
            plan = q.copy()
            if np.max(np.abs(self.arms - q[12:])) < self.config.resync:
                plan[12:] = self.arms
            arm = self.arm_filter.filter(self.kin.to_pinocchio(plan), None, targets, obstacles)
            self.arms = np.asarray(arm.arm_joint_targets, dtype=float).copy()
            info.arm_result = arm
        q_next = q.copy()
        q_next[12:] = self.arms
        return q_next

    def _base_step(self, q_pin: np.ndarray, command: Command, obstacles, privileged: PrivilegedScene,
                   info: AdapterInfo) -> np.ndarray:
        """The filtered (v_x, v_y, omega): the command plus the repulsive push, through the
        one-step barrier filter, with the arms at their new targets (``q_pin``)."""
        nominal = np.array([command.v[0], command.v[1], command.omega]) + self._base_push(q_pin, obstacles)
        base = self.base_filter.filter(q_pin, nominal, obstacles, previous_command=self.previous,
                                       current_velocity=privileged.base_velocity_in_base())
        info.base_result = base
        return base.command
