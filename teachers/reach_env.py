"""The RL reach teacher's interface and environment (paper: privileged teachers, stationary reaching).

One control step of a reach episode, in training as in ``recal eval``::

    upstream Command c_t --blind HandIK--> blind WBCCommand (v = 0, omega = 0, eta, u)
    privileged observation o_t --recurrent policy--> action a_t in R^9
    residual r_t = lam r_{t-1} + (1 - lam) a_t                              (a first-order low-pass)
    c^_t = (0, 0, eta + height_scale r_0, u + arm_scale r_1..8), clipped    (``ResidualReach.act``)

The low-pass is for exploration: the policy can sample actions with a wide std (a generous PPO
trust region in action space) while the joint targets see smooth, temporally correlated
residuals (about a third of the std, correlated over ``dt / (1 - lam)`` = 0.1 s), the kind of
excursion that lifts a hand over a shelf board; white noise of the same size on the joint
targets would mostly jitter the arm into the boards.
    DigitSimulator.step(c^_t) -> contacts, new state -> reward r_t and o_{t+1}

``ResidualReach`` owns that map (observation in, residual command out) for one episode, so the
environment and the deployed ``RLReachTeacher`` build the observation with the same code.
``ReachEnv`` steps N such episodes on N simulators in one process and returns torch tensors
(the rsl-rl ``VecEnv`` protocol, auto-reset as in gymnasium's vector envs: the observation
returned with ``done`` is the first of the next episode, and ``extras["time_outs"]`` marks
episodes that ended by time rather than by contact).

Observation (``OBS_LAYOUT``, all in the base frame, SI units): arm joints and velocities, pelvis
height, the blind IK's arm command, hand and elbow positions, the upstream hand targets, their
error and velocity, the active-arm state (an arm whose target left its start) and held-object
extents, upper-body contact flags of the last step, the current residual, proximity per arm part
(distance and direction to the nearest furniture surface), proximity rays from the hands,
forearms and held boxes, and the furniture geometry as box parameters (the 4 boxes nearest each
hand target: centre relative to the target, half-extents).

Reward per step (``RewardConfig``): target tracking ``w_track exp(-d / track_scale) - w_dist d``
(d: mean hand-to-target distance), a clearance penalty below ``clearance_margin``, contact
penalties (at the first contact and per step in contact; the episode ends after
``max_contact_steps`` such steps), and smoothness penalties on the residual's rate, its second
difference (jerk) and its size.

Episodes come from an ``episodes(task, level, seed, kin)`` callable (``evaluations.tasks.
make_episode`` in ``recal train``), since ``teachers`` may not import ``evaluations``.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pinocchio as pin
import torch

from recal.digit import Command, DigitKinematics, DigitSimulator, HandIK, WBCCommand, joint_limits
from recal.digit.model import quat_to_matrix
from recal.digit.queries import hand_poses
from recal.digit.wbc import ServoWBCConfig

SIDES = ("left", "right")
#: Arm primitives of the Pinocchio collision set and how many points sample each (capsule axis).
ARM_PARTS = {"upper_arm": 3, "elbow_housing": 3, "forearm": 5, "hand": 1}
#: Proximity groups per arm: the upper arm with the elbow, the forearm, the hand, the held box.
GROUPS = ("upper", "forearm", "hand", "held")
CONTACT_REGIONS = ("torso", "hips", "arms", "hands", "held_object")
_DIRS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1],
                  [1, 0, 1], [1, 0, -1], [1, 1, 0], [1, -1, 0]], dtype=float)
#: Ray directions in the base frame: the six axes and four forward diagonals.
RAY_DIRECTIONS = _DIRS / np.linalg.norm(_DIRS, axis=1, keepdims=True)
RAY_ORIGINS = ("hand", "forearm", "held")  # per arm
N_NEAR_BOXES = 4
ACTION_DIM = 9  # height residual, left arm (4), right arm (4)

OBS_LAYOUT: tuple[tuple[str, int], ...] = (
    ("arm_q", 8), ("arm_qd", 8), ("height", 1), ("blind_u", 8),
    ("hands", 6), ("elbows", 6), ("targets", 6), ("target_error", 6), ("target_velocity", 6),
    ("active_arms", 2), ("held_extents", 6), ("held_active", 2), ("contacts", len(CONTACT_REGIONS)),
    ("residual", ACTION_DIM),
    ("proximity", 2 * len(GROUPS) * 4),
    ("rays", 2 * len(RAY_ORIGINS) * len(RAY_DIRECTIONS)),
    ("boxes", 2 * N_NEAR_BOXES * 6),
)
OBS_DIM = sum(n for _, n in OBS_LAYOUT)


@dataclass(frozen=True)
class ResidualConfig:
    """The action map and observation ranges. arm_scale [rad] and height_scale [m] per unit of
    residual; actions clipped to +-action_clip; smoothing: the residual's low-pass coefficient
    lam; proximity_range and ray_range [m] clip distances; active_threshold [m]: a target this
    far from its start makes its arm active. The height residual spans +-0.2 m at the clip: the
    analytic teacher lowers the pelvis by up to 0.16 m on Hard held-box reaches (p90 of its
    largest drop 0.154 m over 16 episodes), and with its height clipped to the blind height
    +-0.1 m it stays collision-free in only 11 of those 16 (16 of 16 at +-0.2 m)."""

    arm_scale: float = 0.3
    height_scale: float = 0.1
    action_clip: float = 2.0
    smoothing: float = 0.8
    proximity_range: float = 0.3
    ray_range: float = 0.4
    active_threshold: float = 0.01
    control_dt: float = 0.02


@dataclass
class BoxSet:
    """Obstacles as oriented boxes in the base frame: centres (B, 3), half-extents (B, 3), rotations
    (B, 3, 3). Cylinders, spheres and capsules enter as their bounding boxes (reach furniture is
    all boxes)."""

    centre: np.ndarray
    half: np.ndarray
    rot: np.ndarray

    @staticmethod
    def world(obstacles) -> "BoxSet":
        half = []
        for o in obstacles:
            s = o.size
            half.append({"box": s, "cylinder": (s[0], s[0], s[1]), "sphere": (s[0],) * 3,
                         "capsule": (s[0], s[0], s[1] + s[0])}[o.kind])
        if not half:
            return BoxSet(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3)))
        return BoxSet(np.array([o.position for o in obstacles]), np.array(half, dtype=float),
                      np.array([o.rotation for o in obstacles]))

    def in_base(self, base_pose: np.ndarray) -> "BoxSet":
        x, y, z, yaw = base_pose
        c, s = np.cos(yaw), np.sin(yaw)
        r_bw = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        return BoxSet((self.centre - (x, y, z)) @ r_bw.T, self.half, r_bw @ self.rot)

    def distance(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (B, P) [m] from ``points`` (P, 3) to each box (negative inside) and the
        vector (B, P, 3) from each point to the box's nearest surface point (zero inside)."""
        local = np.einsum("bji,bpj->bpi", self.rot, points[None] - self.centre[:, None])
        q = np.abs(local) - self.half[:, None]
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        nearest = np.clip(local, -self.half[:, None], self.half[:, None]) - local
        return outside + inside, np.einsum("bij,bpj->bpi", self.rot, nearest)

    def rays(self, origins: np.ndarray, directions: np.ndarray, max_range: float) -> np.ndarray:
        """Distance (P, R) [m] along each direction (R, 3) from each origin (P, 3) to the first box
        surface, ``max_range`` if none is nearer (0 from inside a box): the slab test."""
        if len(self.centre) == 0:
            return np.full((len(origins), len(directions)), max_range)
        o = np.einsum("bji,bpj->bpi", self.rot, origins[None] - self.centre[:, None])[:, :, None]  # (B, P, 1, 3)
        d = np.einsum("bji,rj->bri", self.rot, directions)[:, None]  # (B, 1, R, 3)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
            t1 = (-self.half[:, None, None] - o) * inv
            t2 = (self.half[:, None, None] - o) * inv
        t_near = np.minimum(t1, t2).max(axis=-1)
        t_far = np.maximum(t1, t2).min(axis=-1)
        hit = t_far >= np.maximum(t_near, 0.0)
        t = np.where(hit, np.maximum(t_near, 0.0), max_range)
        return np.minimum(t.min(axis=0), max_range)


class ArmGeometry:
    """Sample points (with radii) of both arms and held boxes in the base frame, by forward kinematics.

    Points are ordered by (arm, group) so each proximity group is one slice: for each arm the
    upper arm and elbow, the forearm, the hand; then the held boxes' surface points."""

    def __init__(self, kin: DigitKinematics):
        self.kin = kin
        self.gdata = kin.geometry.createData()
        self.parts = []  # (geometry index, offsets along the capsule axis (n,))
        radius = []
        for side in SIDES:
            for part, n in ARM_PARTS.items():
                k = kin.geometry.getGeometryId(f"{side}_{part}")
                shape = kin.geometry.geometryObjects[k].geometry
                half = float(getattr(shape, "halfLength", 0.0))
                self.parts.append((k, np.linspace(-half, half, n) if n > 1 else np.zeros(1)))
                radius += [float(shape.radius)] * n
        self.arm_radius = np.array(radius)
        n_upper, n_fore = ARM_PARTS["upper_arm"] + ARM_PARTS["elbow_housing"], ARM_PARTS["forearm"]
        per_arm = n_upper + n_fore + ARM_PARTS["hand"]
        self.arm_slices = [[slice(a * per_arm, a * per_arm + n_upper), slice(a * per_arm + n_upper, a * per_arm + n_upper + n_fore),
                            slice(a * per_arm + n_upper + n_fore, (a + 1) * per_arm)] for a in range(2)]
        self.forearm_part = [2, 6]  # index in ``parts`` of each arm's forearm
        g = np.linspace(-1.0, 1.0, 3)
        grid = np.array([[x, y, z] for x in g for y in g for z in g])
        self.surface = grid[np.abs(grid).max(axis=1) == 1.0]  # 26 points on a unit cube's surface
        self.elbow_ids = [kin.point_frame_ids[f"{sd}_elbow"] for sd in SIDES]

    def points(self, q: np.ndarray, held: np.ndarray) -> dict:
        """hands, elbows, forearm midpoints, held-box centres (2, 3); the sample ``points`` (P, 3)
        with ``radius`` (P,) and ``slices``: per arm, the point slice of each of ``GROUPS`` (None
        for no held box)."""
        kin = self.kin
        kin.update(q)
        pin.updateGeometryPlacements(kin.model, kin.data, kin.geometry, self.gdata)
        pts = []
        for k, offsets in self.parts:
            m = self.gdata.oMg[k]
            pts.append(m.translation + offsets[:, None] * m.rotation[:, 2])
        forearm_mid = np.array([self.gdata.oMg[self.parts[j][0]].translation for j in self.forearm_part])
        poses = hand_poses(kin)
        hands = np.array([poses["left_hand"][1], poses["right_hand"][1]])
        held_centre = hands.copy()
        held_active = held[1:3, 10] > 0.5
        slices = [list(s) + [None] for s in self.arm_slices]
        n = len(self.arm_radius)
        for s, name in enumerate(("left_hand", "right_hand")):
            if held_active[s]:
                row = held[1 + s]
                r_h, p_h = poses[name]
                held_centre[s] = p_h + r_h @ row[0:3]
                pts.append(held_centre[s] + (self.surface * row[7:10]) @ (r_h @ quat_to_matrix(row[3:7])).T)
                slices[s][3] = slice(n, n + len(self.surface))
                n += len(self.surface)
        radius = np.concatenate([self.arm_radius, np.zeros(n - len(self.arm_radius))])
        elbows = np.array([kin.data.oMf[f].translation for f in self.elbow_ids])
        return {"hands": hands, "elbows": elbows, "forearm_mid": forearm_mid, "held_centre": held_centre,
                "held_active": held_active, "points": np.concatenate(pts), "radius": radius, "slices": slices}


class ResidualReach:
    """The RL reach teacher's interface for one episode: the privileged observation in, the
    residual on the blind IK command out. Stateful (IK warm start, latched active arms, previous
    targets and actions): ``reset`` at the start of every episode."""

    def __init__(self, kin: DigitKinematics | None = None, config: ResidualConfig = ResidualConfig()):
        self.kin = kin or DigitKinematics()
        self.config = config
        self.ik = HandIK(self.kin)
        self.geometry = ArmGeometry(self.kin)
        lo, hi = joint_limits()
        self.arm_lower, self.arm_upper = lo[12:], hi[12:]
        wbc = ServoWBCConfig()
        self.height_range = (wbc.min_height, wbc.max_height)
        self._world_key = None

    def reset(self, q: np.ndarray) -> None:
        self.ik.reset(q)
        self.start_targets = None
        self.active = np.zeros(2, bool)
        self.previous_targets = None
        self.residuals = np.zeros((2, ACTION_DIM))  # r_{t-1}, r_{t-2}
        self.blind: WBCCommand | None = None
        self.last: dict = {}
        self._world_key = None

    def _boxes(self, obstacles, base_pose: np.ndarray) -> BoxSet:
        # Converted once per scene; the cache holds the obstacles, so their ids stay unique.
        key = tuple(id(o) for o in obstacles)
        if key != self._world_key:
            self._world, self._world_key, self._world_source = BoxSet.world(obstacles), key, tuple(obstacles)
        return self._world.in_base(base_pose)

    def observe(self, q: np.ndarray, qd: np.ndarray, base_pose: np.ndarray, held: np.ndarray, obstacles,
                contact_regions, command: Command) -> np.ndarray:
        """The observation (``OBS_DIM``,) float32 for ``command`` in the state (q, qd (20,), base
        pose (x, y, z, yaw), held (3, 11), world obstacles, regions in contact). Also computes the
        blind IK command for ``act`` and keeps the geometry in ``last`` (for the reward)."""
        c = self.config
        if held[0, 10] > 0.5:
            raise ValueError("held: the RL reach teacher models one box per hand, not a bimanual box")
        targets = np.stack([command.hand_left, command.hand_right])
        if self.start_targets is None:
            self.start_targets = targets.copy()
            self.previous_targets = targets.copy()
        self.active |= np.linalg.norm(targets - self.start_targets, axis=1) > c.active_threshold
        self.blind = self.ik(command)
        geo = self.geometry.points(np.asarray(q, dtype=float), held)
        boxes = self._boxes(obstacles, np.asarray(base_pose, dtype=float))
        # Proximity: per arm and group, the nearest surface (distance minus the part's radius).
        proximity = np.zeros((2, len(GROUPS), 4))
        proximity[:, :, 0] = c.proximity_range
        min_clearance = c.proximity_range
        if len(boxes.centre):
            dist, vec = boxes.distance(geo["points"])
            nearest = np.argmin(dist, axis=0)
            idx = np.arange(len(nearest))
            d = dist[nearest, idx] - geo["radius"]
            v = vec[nearest, idx]
            min_clearance = float(min(c.proximity_range, d.min()))
            for s, slices in enumerate(geo["slices"]):
                for g, sl in enumerate(slices):
                    if sl is not None:
                        j = sl.start + int(np.argmin(d[sl]))
                        n = float(np.sqrt(v[j] @ v[j]))
                        proximity[s, g, 0] = min(d[j], c.proximity_range)
                        if n > 1e-9:
                            proximity[s, g, 1:] = v[j] / n
        origins = np.concatenate([geo["hands"], geo["forearm_mid"], geo["held_centre"]])  # (6, 3)
        rays = boxes.rays(origins, RAY_DIRECTIONS, c.ray_range)
        # Furniture parameters: the boxes nearest each hand target.
        near = np.zeros((2, N_NEAR_BOXES, 6))
        if len(boxes.centre):
            dt, _ = boxes.distance(targets)
            for s in range(2):
                order = np.argsort(dt[:, s])[:N_NEAR_BOXES]
                near[s, : len(order), :3] = boxes.centre[order] - targets[s]
                near[s, : len(order), 3:] = boxes.half[order]
        velocity = (targets - self.previous_targets) / c.control_dt
        self.previous_targets = targets.copy()
        contacts = np.array([r in contact_regions for r in CONTACT_REGIONS], dtype=float)
        arm_q = np.asarray(q)[12:]
        obs = np.concatenate([
            arm_q, 0.1 * np.asarray(qd)[12:], [base_pose[2] - 1.0], self.blind.u,
            geo["hands"].ravel(), geo["elbows"].ravel(), targets.ravel(), (targets - geo["hands"]).ravel(),
            velocity.ravel(), self.active.astype(float), held[1:3, 7:10].ravel(), geo["held_active"].astype(float),
            contacts, self.residuals[0], proximity.ravel(), rays.ravel(), near.ravel(),
        ]).astype(np.float32)
        self.last = {"hands": geo["hands"], "targets": targets, "min_clearance": min_clearance}
        return obs

    def act(self, action) -> WBCCommand:
        """c^_t: the blind IK command of the last ``observe`` plus the residual, the low-passed
        ``action`` (9,)."""
        c = self.config
        a = np.clip(np.asarray(action, dtype=float).reshape(ACTION_DIM), -c.action_clip, c.action_clip)
        r = c.smoothing * self.residuals[0] + (1.0 - c.smoothing) * a
        self.residuals = np.stack([r, self.residuals[0]])
        eta = float(np.clip(self.blind.eta + c.height_scale * r[0], *self.height_range))
        u = np.clip(self.blind.u + c.arm_scale * r[1:], self.arm_lower, self.arm_upper)
        return WBCCommand(self.blind.v, self.blind.omega, eta, u)


@dataclass(frozen=True)
class RewardConfig:
    """Reward weights per control step. track_scale [m]; clearance_margin [m]: below it the
    clearance penalty grows as ``w_clearance (1 - c / margin) ** clearance_power`` to
    ``w_clearance`` at contact (c: the smallest arm or held-box clearance); ``contact_first`` is
    paid at an episode's first contact, ``contact_step`` for every step in contact.

    The weights make a contact cost more than tracking a few centimetres off the upstream path
    for a whole reach (the path is a straight line, which drags a held box over a board's front
    edge): 2 cm off for 50 steps costs about 12, a first contact 40. The quadratic clearance
    penalty is small at the 3 to 4 cm a held box keeps inside a Hard compartment and steep in
    the last centimetre before a contact."""

    w_track: float = 1.0
    track_scale: float = 0.08
    w_dist: float = 1.0
    w_clearance: float = 2.0
    clearance_margin: float = 0.05
    clearance_power: float = 2.0
    contact_first: float = 40.0
    contact_step: float = 5.0
    w_rate: float = 0.1
    w_jerk: float = 0.03
    w_action: float = 0.02


def reward_terms(config: RewardConfig, hands: np.ndarray, targets: np.ndarray, min_clearance: float,
                 collided: bool, first_contact: bool, residuals: np.ndarray,
                 residual_before_last: np.ndarray) -> dict[str, float]:
    """The reward terms of one step: hands and targets (2, 3) after the step, the smallest
    robot/held-box to furniture clearance [m], whether a contact happened (the episode's first
    one), and the residuals ``residuals`` = (r_t, r_{t-1}) with ``residual_before_last`` = r_{t-2}."""
    c = config
    d = float(np.mean(np.linalg.norm(hands - targets, axis=1)))
    a, a1 = residuals
    return {
        "track": c.w_track * float(np.exp(-d / c.track_scale)),
        "dist": -c.w_dist * d,
        "clearance": -c.w_clearance * float(np.clip(1.0 - min_clearance / c.clearance_margin, 0.0, 1.0)) ** c.clearance_power,
        "contact": -c.contact_step * float(collided) - c.contact_first * float(first_contact),
        "rate": -c.w_rate * float(np.sum((a - a1) ** 2)),
        "jerk": -c.w_jerk * float(np.sum((a - 2 * a1 + residual_before_last) ** 2)),
        "action": -c.w_action * float(np.sum(a**2)),
    }


@dataclass(frozen=True)
class ReachEnvConfig:
    """tasks and levels sampled with ``task_weights`` and ``level_weights``; episode seeds are
    ``seed_offset`` + a draw (disjoint from ``recal eval`` and ``recal collect`` seeds). An episode ends after
    ``max_contact_steps`` steps in contact: not at the first, so the policy sees the contact
    flags it observes at deployment (and learns to back off), yet failed episodes stay short."""

    tasks: tuple[str, ...] = ("reach", "reach-held")
    task_weights: tuple[float, ...] = (0.5, 0.5)
    levels: tuple[str, ...] = ("easy", "medium", "hard")
    level_weights: tuple[float, ...] = (0.25, 0.25, 0.5)
    seed_offset: int = 20_000_000
    max_contact_steps: int = 5
    max_duration: float = 5.0  # [s], longer than any reach episode
    residual: ResidualConfig = field(default_factory=ResidualConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)


class _Slot:
    """One sub-environment: an episode on its own simulator."""

    def __init__(self, kin: DigitKinematics, residual: ResidualConfig):
        self.io = ResidualReach(kin, residual)
        self.sim = None


class ReachEnv:
    """N reach episodes on N ``DigitSimulator`` instances, stepped in a loop (see module docstring).

    ``episodes(task, level, seed, kin)`` returns an episode with ``scene``, ``held``,
    ``start_pose``, ``start_q``, ``duration`` [s] and ``command(t, base_pose) -> Command``.
    ``episode_log``: a jsonl file each finished episode's record (task, level, seed, cf, dist,
    return and its terms) is appended to, to follow training by task and level.
    """

    def __init__(self, episodes: Callable, num_envs: int = 16, config: ReachEnvConfig = ReachEnvConfig(),
                 seed: int = 0, device: str = "cpu", episode_log: str | Path | None = None):
        if num_envs < 1:
            raise ValueError(f"num_envs: must be positive, got {num_envs}")
        if len(config.level_weights) != len(config.levels):
            raise ValueError("level_weights: one weight per level")
        if len(config.task_weights) != len(config.tasks):
            raise ValueError("task_weights: one weight per task")
        self.episodes = episodes
        self.num_envs = num_envs
        self.num_actions = ACTION_DIM
        self.num_obs = OBS_DIM
        self.config = config
        self.cfg = asdict(config)
        self.device = device
        self.control_dt = config.residual.control_dt
        self.max_episode_length = int(round(config.max_duration / self.control_dt))
        self.kin = DigitKinematics()
        self.slots = [_Slot(self.kin, config.residual) for _ in range(num_envs)]
        self.finished: deque = deque(maxlen=400)  # records of the last finished episodes
        self.episode_log = episode_log  # a jsonl that every finished episode's record is appended to
        self.reset(seed)

    # ------------------------------------------------------------------ episodes
    def _start(self, i: int) -> None:
        s = self.slots[i]
        rng = s.rng
        p = np.asarray(self.config.task_weights, dtype=float)
        task = self.config.tasks[int(rng.choice(len(p), p=p / p.sum()))]
        p = np.asarray(self.config.level_weights, dtype=float)
        level = self.config.levels[int(rng.choice(len(p), p=p / p.sum()))]
        seed = self.config.seed_offset + int(rng.integers(10_000_000))
        ep = self.episodes(task, level, seed, self.kin)
        s.episode, s.task, s.level, s.seed = ep, task, level, seed
        s.sim = DigitSimulator(ep.scene, ep.held, seed=seed)
        s.sim.reset(ep.start_pose, ep.start_q)
        s.held = ep.held.array()
        s.obstacles = tuple(ep.scene.obstacles)
        s.steps = min(self.max_episode_length, int(round(ep.duration / self.control_dt)))
        s.k = 0
        s.collided = False
        s.contact_steps = 0
        s.terms: dict[str, float] = {}
        s.dist_sum = 0.0
        s.io.reset(s.sim.joint_positions())
        s.command = ep.command(0.0, s.sim.state().base_pose)
        s.obs = self._observe(s, ())

    def _observe(self, s: _Slot, regions) -> np.ndarray:
        st = s.sim.state()
        return s.io.observe(st.q, st.qd, st.base_pose, s.held, s.obstacles, regions, s.command)

    def reset(self, seed: int | None = None) -> tuple[Any, dict]:
        """Start a new episode in every slot; ``seed`` makes the whole sequence of episodes
        reproducible (slot i draws its episodes from ``default_rng([seed, i])``)."""
        self.seed = self.seed if seed is None else int(seed)
        for i, s in enumerate(self.slots):
            s.rng = np.random.default_rng([self.seed, i])
            self._start(i)
        self.episode_length_buf = torch.zeros(self.num_envs, dtype=torch.long)
        return self.get_observations(), {"episodes": [(s.task, s.level, s.seed) for s in self.slots]}

    def get_observations(self):
        from tensordict import TensorDict

        obs = torch.from_numpy(np.stack([s.obs for s in self.slots]))
        return TensorDict({"policy": obs.to(self.device)}, batch_size=[self.num_envs], device=self.device)

    # ------------------------------------------------------------------ stepping
    def step(self, actions: torch.Tensor):
        """Apply ``actions`` (N, 9); returns (observations, rewards (N,), dones (N,), extras)."""
        actions = actions.detach().cpu().numpy().astype(float)
        if actions.shape != (self.num_envs, ACTION_DIM):
            raise ValueError(f"actions: expected shape ({self.num_envs}, {ACTION_DIM}), got {actions.shape}")
        if not np.all(np.isfinite(actions)):
            raise ValueError("actions: contains NaN or infinite values")
        rewards = np.zeros(self.num_envs, np.float32)
        dones = np.zeros(self.num_envs, bool)
        time_outs = np.zeros(self.num_envs, bool)
        ended = []
        for i, s in enumerate(self.slots):
            before_last = s.io.residuals[1].copy()
            command = s.io.act(actions[i])
            result = s.sim.step(command)
            regions = {c.region for c in result.collisions}
            collided = bool(result.collisions)
            first = collided and not s.collided
            s.collided |= collided
            s.contact_steps += int(collided)
            s.k += 1
            targets = np.stack([s.command.hand_left, s.command.hand_right])
            s.command = s.episode.command(s.k * self.control_dt, s.sim.state().base_pose)
            s.obs = self._observe(s, regions)
            terms = reward_terms(self.config.reward, s.io.last["hands"], targets, s.io.last["min_clearance"],
                                 collided, first, s.io.residuals, before_last)
            rewards[i] = sum(terms.values())
            for k, v in terms.items():
                s.terms[k] = s.terms.get(k, 0.0) + v
            s.dist_sum += float(np.mean(np.linalg.norm(s.io.last["hands"] - targets, axis=1)))
            terminated = s.contact_steps >= self.config.max_contact_steps
            if terminated or s.k >= s.steps:
                dones[i] = True
                time_outs[i] = not terminated
                ended.append({"task": s.task, "level": s.level, "seed": s.seed, "cf": not s.collided,
                              "steps": s.k, "dist": s.dist_sum / s.k, "return": sum(s.terms.values()),
                              **{f"r_{k}": v for k, v in s.terms.items()}})
                self._start(i)
        self.finished.extend(ended)
        self.episode_length_buf = torch.tensor([s.k for s in self.slots], dtype=torch.long)
        extras: dict[str, Any] = {"time_outs": torch.from_numpy(time_outs).to(self.device)}
        if ended:
            log = {"/reach/cf": float(np.mean([e["cf"] for e in ended])),
                   "/reach/dist": float(np.mean([e["dist"] for e in ended]))}
            for key in ended[0]:
                if key.startswith("r_"):
                    log[f"/reward/{key[2:]}"] = float(np.mean([e[key] for e in ended]))
            for level in self.config.levels:
                cf = [e["cf"] for e in ended if e["level"] == level]
                if cf:
                    log[f"/cf/{level}"] = float(np.mean(cf))
            extras["log"] = log
            if self.episode_log is not None:
                with open(self.episode_log, "a") as fh:
                    fh.writelines(json.dumps(e) + "\n" for e in ended)
        return (self.get_observations(), torch.from_numpy(rewards).to(self.device),
                torch.from_numpy(dones).to(self.device), extras)

    def summary(self) -> dict:
        """CF rate, mean hand-to-target distance and return over the last finished episodes, by
        level and by task and level (``"reach-held/hard"``)."""
        out = {"episodes": len(self.finished)}
        groups = [("all", list(self.finished))] + [
            (lv, [e for e in self.finished if e["level"] == lv]) for lv in self.config.levels] + [
            (f"{task}/{lv}", [e for e in self.finished if e["task"] == task and e["level"] == lv])
            for task in self.config.tasks for lv in self.config.levels]
        for name, rows in groups:
            if rows:
                out[name] = {"n": len(rows), "cf": float(np.mean([e["cf"] for e in rows])),
                             "dist": float(np.mean([e["dist"] for e in rows])),
                             "return": float(np.mean([e["return"] for e in rows]))}
        return out
