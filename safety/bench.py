"""Benchmark of the safety filters (``recal bench safety --json`` prints :func:`run_benchmark`).

Measured on whatever machine runs it (single-threaded numpy is assumed; set
``OMP_NUM_THREADS=1`` for the one-core figures). Fields:

* ``base_filter_ms_p50/p99``: base filter, humanoid collision set with a held box, a fresh
  4096-point cloud in range every call (front wall, side wall, table top);
* ``ee_filter_ms_p50/p99``: end-effector filter, both arms and the height, same cloud;
* ``*_distance_ms_p50`` / ``*_qp_ms_p50``: the distance and QP parts of those calls;
* ``ee_filter_primitives_ms_p50`` vs ``mink_ms_p50``: one identical 3-link arm problem with
  three primitive obstacles (our filter; mink 1.3.0 ``solve_ik`` with a FrameTask, a
  PostureTask, configuration and velocity limits and its CollisionAvoidanceLimit, DAQP);
* ``g1_arm_ms_p50`` vs ``g1_arm_mink_ms_p50`` (and their ratio ``g1_arm_over_mink``): the
  Unitree G1's left arm (7 joints, its URDF's collision meshes enclosed in primitives; the same
  primitives handed to MuJoCo) reaching through a board and around a ball, ours against mink
  1.3.0 as above; ``g1_arm_min_margin_m`` / ``g1_arm_mink_min_margin_m``: smallest Coal
  distance above d_min over the run (negative: the margin was lost). None without
  ``example-robot-data``;
* ``dense_1e5_*`` / ``dense_1e6_*``: the base filter with a cloud of 1e5 / 1e6 points, fresh
  per call, reused (a map), and reduced once to 1 cm voxel balls (see :func:`dense_cloud_costs`);
* ``batched_base``: :class:`~recal.safety.batched_base_filter.BatchedBaseFilter` throughput
  (filtered commands per second) at N = 1, 16, 256, 4096 robots, each with its own arm
  configuration, command, previous command and 4096-point cloud, on 1 and 2 compiled threads,
  against N sequential ``BaseVelocityFilter.filter`` calls (one thread) in the same run;
  ``batch_speedup_256``: batched over sequential throughput at N = 256 on one thread;
  ``batched_base_512_points`` and ``batch_speedup_256_512_points``: the same with 512 points
  per robot (a subsampled cloud, as policies in training see), where per-call overhead weighs more;
* ``batched_qp_backends``: the QPs of one batched call at N = 256 (robots whose nominal does
  not pass), solved by each backend: ``dense`` (:func:`~recal.safety.dense_qp.dense_qp`, one
  robot after another in a compiled loop: the batch's default), ``daqp`` (one Python call per
  robot) and ``osqp`` (one stacked block-diagonal QP, set up per call as its sparsity changes):
  ``ms`` per batch (median), ``max_violation`` [m] of a row or bound, ``max_command_difference``
  against the exact dense answers, ``iterations``, ``used`` (robots whose answer passed the 1e-6
  check);
* ``batched_arm``: :class:`~recal.safety.batched_ee_filter.BatchedEndEffectorFilter`
  throughput (steps per second) at N = 1, 16, 256, 4096 robots, each its own arm configuration,
  hand targets and 4096-point cloud, on 1 and 2 compiled threads, against N sequential
  ``EndEffectorFilter.filter`` calls with their defaults (DAQP, thin band first);
  ``batch_arm_speedup_256`` as ``batch_speedup_256``. No mink column: mink avoids MuJoCo geoms,
  not point clouds;
* ``braking_min_margin_m`` / ``mink_braking_min_margin_m``: a sphere commanded at 1 m/s toward
  a wall at dt = 20 ms; smallest distance above d_min reached (negative: crossed).

mink and MuJoCo are benchmark-only dependencies, imported lazily; without mink the mink
fields are None.
"""

from __future__ import annotations

import time

import coal
import numba as nb
import numpy as np
import pinocchio as pin

from .base_filter import BaseFilterConfig, BaseVelocityFilter
from .batched_base_filter import BatchedBaseFilter
from .dense_qp import dense_qp
from .ee_filter import EndEffectorFilter, EndEffectorFilterConfig
from .geometry import KIND_NAMES, ProtectedGeometry
from .obstacles import PointCloudObstacles, PrimitiveObstacles
from .toy_models import neutral_arms, planar_arm, single_primitive, toy_humanoid, toy_humanoid_arm_joints

BRAKING_DT = 0.02
D_MIN = 0.05


def _percentiles(values) -> tuple[float, float]:
    a = np.asarray(values, float)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def bench_cloud(rng: np.random.Generator, n: int = 4096, geometry: ProtectedGeometry | None = None,
                clearance: float = 0.1) -> np.ndarray:
    """4096 points around a standing humanoid: front wall, side wall, table top (base frame).

    With ``geometry`` (updated at the benchmark pose), the surfaces are placed ``clearance``
    [m] beyond the robot's extent (front of its parts, its left side, under its hands and held
    box), so every primitive near them is in range but none penetrates; otherwise at fixed
    places for a full-size humanoid.
    """
    front_x, side_y, table_z, table_x0 = 0.62, 0.5, -0.12, 0.25
    if geometry is not None:
        V = geometry.vertices[geometry.vertex_mask]
        r = np.repeat(geometry.radii, geometry.vertex_mask.sum(axis=1))
        upper = geometry.extent()[1]
        front_x, side_y = float(upper[0]) + clearance, float(upper[1]) + clearance
        arm = V[:, 0] > np.percentile(V[:, 0], 60)  # the forward-most parts: hands, forearms, box
        table_z = float(np.min(V[arm, 2] - r[arm])) - clearance
        below = V[:, 2] - r < table_z  # legs: keep the table clear of them
        table_x0 = float(np.max(V[below, 0] + r[below])) + clearance if np.any(below) else 0.0
    k1, k2 = n // 2, n // 4
    k3 = n - k1 - k2
    front = np.column_stack([np.full(k1, front_x), rng.uniform(-0.7, 0.7, k1), rng.uniform(-0.9, 0.9, k1)])
    side = np.column_stack([rng.uniform(-0.4, front_x, k2), np.full(k2, side_y), rng.uniform(-0.9, 0.9, k2)])
    table = np.column_stack([rng.uniform(table_x0, front_x, k3), rng.uniform(-0.5, side_y, k3), np.full(k3, table_z)])
    pts = np.vstack([front, side, table])
    return pts + rng.normal(0.0, 0.003, pts.shape)  # depth noise


def _attach_bimanual_box(geo: ProtectedGeometry, model: pin.Model, q: np.ndarray, frame: str) -> None:
    data = model.createData()
    pin.framesForwardKinematics(model, data, q)
    left = data.oMf[model.getFrameId("left_hand")].translation
    right = data.oMf[model.getFrameId("right_hand")].translation
    box_world = pin.SE3(np.eye(3), 0.5 * (left + right) + np.array([0.05, 0.0, 0.0]))
    placement = data.oMf[model.getFrameId(frame)].inverse() * box_world
    half_y = max(0.5 * abs(left[1] - right[1]) - 0.06, 0.05)
    geo.attach_box("held_box", frame, (0.12, half_y, 0.1), placement)


def _time_calls(fn, n: int) -> dict:
    total, dist, qp = [], [], []
    for k in range(n):
        t0 = time.perf_counter()
        res = fn(k)
        total.append((time.perf_counter() - t0) * 1e3)
        dist.append(res.distance_ms)
        qp.append(res.qp_ms)
    p50, p99 = _percentiles(total)
    return {"p50": p50, "p99": p99, "distance_p50": _percentiles(dist)[0], "qp_p50": _percentiles(qp)[0],
            "rows_last": res.n_rows}


def braking_min_margin(dt: float = BRAKING_DT, seconds: float = 2.5) -> float:
    """Our base filter: sphere (r 0.1) at 1 m/s toward a wall 1 m ahead; min(d - d_min) [m]."""
    model, gmodel = single_primitive("sphere", (0.1,))
    flt = BaseVelocityFilter(ProtectedGeometry(model, gmodel), BaseFilterConfig(dt=dt, d_min=D_MIN, a_max=None))
    x, face, worst = 0.0, 1.0, np.inf
    for _ in range(int(round(seconds / dt))):
        wall = PrimitiveObstacles([coal.Box(0.2, 4.0, 4.0)], [np.array([face - x + 0.1, 0.0, 0.0])])
        x += flt.filter(np.zeros(0), [1.0, 0.0, 0.0], wall).command[0] * dt
        worst = min(worst, face - x - 0.1 - D_MIN)
    return float(worst)


# ---------------------------------------------------------------------------- mink side
_ARM_OBSTACLES = (
    ("box", (0.45, 0.30, 0.5), (0.05, 0.10, 0.20)),
    ("sphere", (0.30, -0.38, 0.5), (0.08,)),
    ("box", (0.70, -0.05, 0.5), (0.03, 0.25, 0.20)),
)
# collision-free start (9.6 cm from the nearest obstacle): both filters start from a safe state
_ARM_START = np.array([-1.25, -0.5, 1.25])
_ARM_TARGETS = np.array([[0.55, 0.45, 0.5], [0.62, -0.2, 0.5], [0.2, -0.6, 0.5], [0.5, 0.1, 0.5]])


def _arm_mjcf() -> str:
    link = 0.25
    geoms = "".join(
        f'<geom name="obs{k}" type="{kind}" pos="{p[0]} {p[1]} {p[2]}" size="{" ".join(map(str, s))}"/>'
        for k, (kind, p, s) in enumerate(_ARM_OBSTACLES)
    )
    # the arm hangs under a fixed body: mink drops pairs of direct children of the world body
    return f"""<mujoco><compiler angle="radian"/><option timestep="0.002"/><worldbody>{geoms}
<body name="mount"><geom name="mount" type="sphere" size="0.01" contype="0" conaffinity="0"/>
<body name="l1" pos="0 0 0.5"><joint name="joint1" type="hinge" axis="0 0 1" range="-2.5 2.5" limited="true"/>
<geom name="link1" type="capsule" fromto="0 0 0 {link} 0 0" size="0.04"/>
<body name="l2" pos="{link} 0 0"><joint name="joint2" type="hinge" axis="0 0 1" range="-2.5 2.5" limited="true"/>
<geom name="link2" type="capsule" fromto="0 0 0 {link} 0 0" size="0.04"/>
<body name="l3" pos="{link} 0 0"><joint name="joint3" type="hinge" axis="0 0 1" range="-2.5 2.5" limited="true"/>
<geom name="link3" type="capsule" fromto="0 0 0 {link} 0 0" size="0.04"/>
<geom name="hand" type="sphere" pos="{link} 0 0" size="0.052"/><site name="hand" pos="{link} 0 0"/>
</body></body></body></body></worldbody></mujoco>"""


def _arm_obstacles() -> PrimitiveObstacles:
    shapes, places = [], []
    for kind, p, s in _ARM_OBSTACLES:
        shapes.append(coal.Box(*(2 * np.asarray(s))) if kind == "box" else coal.Sphere(s[0]))
        places.append(np.asarray(p, float))
    return PrimitiveObstacles(shapes, places, [f"obs{k}" for k in range(len(shapes))])


def arm_problem_ours(steps: int, dt: float = 0.02, d_min: float = 0.02, detection: float = 0.3) -> list[float]:
    model, gmodel = planar_arm(3, link_length=0.25, radius=0.04)
    geo = ProtectedGeometry(model, gmodel)
    cfg = EndEffectorFilterConfig(dt=dt, d_min=d_min, detection_range=detection, posture_weight=1e-3)
    flt = EndEffectorFilter(geo, ["joint1", "joint2", "joint3"], ["hand"], use_height=False, config=cfg)
    obstacles = _arm_obstacles()
    q = _ARM_START.copy()
    times = []
    for k in range(steps):
        t0 = time.perf_counter()
        res = flt.filter(q, None, _ARM_TARGETS[(k // 50) % len(_ARM_TARGETS)][None, :], obstacles)
        times.append((time.perf_counter() - t0) * 1e3)
        q = res.arm_joint_targets
    return times


def arm_problem_mink(steps: int, dt: float = 0.02, d_min: float = 0.02, detection: float = 0.3) -> list[float]:
    import mink
    import mujoco

    model = mujoco.MjModel.from_xml_string(_arm_mjcf())
    cfg = mink.Configuration(model, _ARM_START.copy())
    hand = mink.FrameTask("hand", "site", position_cost=1.0, orientation_cost=0.0)
    posture = mink.PostureTask(model, cost=1e-3)
    posture.set_target_from_configuration(cfg)
    limits = [
        mink.ConfigurationLimit(model),
        mink.VelocityLimit(model, {"joint1": 2.0, "joint2": 2.0, "joint3": 2.0}),
        mink.CollisionAvoidanceLimit(
            model,
            [(["link1", "link2", "link3", "hand"], ["obs0", "obs1", "obs2"])],
            minimum_distance_from_collisions=d_min,
            collision_detection_distance=detection,
        ),
    ]
    times = []
    for k in range(steps):
        target = _ARM_TARGETS[(k // 50) % len(_ARM_TARGETS)]
        t0 = time.perf_counter()
        hand.set_target(mink.SE3.from_translation(target))
        vel = mink.solve_ik(cfg, [hand, posture], dt, "daqp", damping=1e-4, limits=limits)
        times.append((time.perf_counter() - t0) * 1e3)
        cfg.integrate_inplace(vel, dt)
    return times


def mink_braking_min_margin(dt: float = BRAKING_DT, seconds: float = 2.5) -> float:
    """mink 1.3.0: a sphere on a slide joint, FrameTask asking for 1 m/s, CollisionAvoidanceLimit."""
    import mink
    import mujoco

    xml = f"""<mujoco><compiler angle="radian"/><worldbody>
<geom name="wall" type="box" pos="1.1 0 0" size="0.1 2 2"/>
<body name="mount"><geom name="mount" type="sphere" size="0.01" contype="0" conaffinity="0"/>
<body name="ball"><joint name="x" type="slide" axis="1 0 0"/><geom name="ball" type="sphere" size="0.1"/>
<site name="ball" pos="0 0 0"/></body></body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    cfg = mink.Configuration(model, np.zeros(1))
    task = mink.FrameTask("ball", "site", position_cost=1.0, orientation_cost=0.0)
    limit = mink.CollisionAvoidanceLimit(
        model, [(["ball"], ["wall"])], minimum_distance_from_collisions=D_MIN, collision_detection_distance=0.5
    )
    worst = np.inf
    for _ in range(int(round(seconds / dt))):
        x = float(cfg.q[0])
        task.set_target(mink.SE3.from_translation(np.array([x + 1.0 * dt, 0.0, 0.0])))
        vel = mink.solve_ik(cfg, [task], dt, "daqp", damping=1e-12, limits=[limit])
        cfg.integrate_inplace(vel, dt)
        worst = min(worst, 1.0 - float(cfg.q[0]) - 0.1 - D_MIN)
    return float(worst)


# ---------------------------------------------------------------------------- the G1 arm
# the G1's left arm (7 joints, every other joint held) reaches through a board and around a ball:
# targets 0.3 m beyond the board, beside the ball, back in front of the chest (pelvis frame)
_G1_ARM_TARGETS = np.array([[0.62, 0.22, 0.12], [0.45, 0.42, 0.05], [0.30, 0.30, 0.25], [0.55, 0.05, 0.0]])
_G1_OBSTACLES = (("box", (0.40, 0.22, 0.10), (0.01, 0.20, 0.20)), ("sphere", (0.32, 0.45, 0.05), (0.06,)))
_G1_VELOCITY_SCALE = 0.1  # of the URDF's 22 to 37 rad/s: about Digit's arm speeds


def g1_arm_problem():
    """The G1 side-by-side's set-up: (geometry of the left arm's primitives, joint names, hand
    frame, start configuration, obstacles). The shoulder-pitch link is left out of both
    filters' pairs: mink drops pairs between a body whose parent is welded to the world and
    the world's geoms, so keeping it in ours would make the problems differ."""
    from .robots import G1_ARM_JOINTS, G1_HANDS, g1_arms_forward, g1_geometry

    full = g1_geometry()
    joints = list(G1_ARM_JOINTS[:7])
    model = full.model
    arm_ids = {model.getJointId(n) for n in joints[1:]}
    names = [s.name for s in full._robot_specs if s.parent_joint in arm_ids]
    geometry = ProtectedGeometry(model, full.geometry_model, names)
    shapes = [coal.Box(*(2 * np.asarray(s))) if k == "box" else coal.Sphere(s[0]) for k, _, s in _G1_OBSTACLES]
    obstacles = PrimitiveObstacles(shapes, [np.asarray(p, float) for _, p, _ in _G1_OBSTACLES],
                                   [f"obs{k}" for k in range(len(shapes))])
    return geometry, joints, G1_HANDS[0], g1_arms_forward(model), obstacles


def _g1_arm_mjcf(geometry: ProtectedGeometry, joints: list[str], hand: str, q: np.ndarray) -> str:
    """The same arm for MuJoCo: the shoulder mounted where Pinocchio puts it at ``q``, one
    hinge body per arm joint at Pinocchio's joint placements, the same primitives as geoms."""
    model = geometry.model
    data = model.createData()
    pin.forwardKinematics(model, data, q)

    def num(values) -> str:
        return " ".join(f"{float(v):.17g}" for v in values)

    def pose(M: pin.SE3) -> str:
        x, y, z, w = pin.Quaternion(M.rotation).coeffs()
        return f'pos="{num(M.translation)}" quat="{num((w, x, y, z))}"'

    def geoms(joint: int) -> str:
        out = []
        for spec in geometry._robot_specs:
            if spec.name not in geometry.names or spec.parent_joint != joint:
                continue
            kind = KIND_NAMES[spec.kind]
            out.append(f'<geom name="{spec.name}" type="{kind}" size="{num(spec.size)}" '
                       f'{pose(pin.SE3(spec.placement_joint))}/>')
        return "".join(out)

    ids = [model.getJointId(n) for n in joints]
    axes = {"JointModelRX": "1 0 0", "JointModelRY": "0 1 0", "JointModelRZ": "0 0 1"}
    hand_frame = model.frames[model.getFrameId(hand)]
    body = f'<site name="hand" {pose(hand_frame.placement)}/>'
    for j in reversed(ids):
        jm, i = model.joints[j], model.joints[j].idx_q
        lo, hi = model.lowerPositionLimit[i], model.upperPositionLimit[i]
        body = (f'<body name="{model.names[j]}" {pose(model.jointPlacements[j])}>'
                '<inertial pos="0 0 0" mass="0.5" diaginertia="1e-3 1e-3 1e-3"/>'
                f'<joint name="{model.names[j]}" type="hinge" axis="{axes[jm.shortname()]}" range="{num((lo, hi))}" '
                f'limited="true"/>{geoms(j)}{body}</body>')
    mount = data.oMi[model.parents[ids[0]]]
    obstacles = "".join(f'<geom name="obs{k}" type="{kind}" pos="{p[0]} {p[1]} {p[2]}" size="{" ".join(map(str, s))}"/>'
                        for k, (kind, p, s) in enumerate(_G1_OBSTACLES))
    return (f'<mujoco><compiler angle="radian"/><worldbody>{obstacles}<body name="mount" {pose(mount)}>'
            f'<geom name="mount" type="sphere" size="0.01" contype="0" conaffinity="0"/>{body}</body>'
            '</worldbody></mujoco>')


def _clearance(geometry: ProtectedGeometry, q: np.ndarray, obstacles: PrimitiveObstacles) -> float:
    """The smallest Coal distance between the protected primitives at ``q`` and the obstacles [m]."""
    from .distances import primitive_distances

    geometry.update(q, jacobians=False)
    return float(np.min(primitive_distances(geometry, obstacles, 10.0).distance))


class _G1ArmRun:
    """One filter driving the G1 arm problem step by step: ``step(k)`` times one call [ms] and
    applies it; ``worst`` is the smallest Coal distance above d_min so far [m]."""

    def __init__(self, d_min: float) -> None:
        self.geometry, self.joints, self.hand, self.q, self.obstacles = g1_arm_problem()
        model = self.geometry.model
        self.arm_q = [model.joints[model.getJointId(n)].idx_q for n in self.joints]
        self.d_min, self.worst, self.times = d_min, np.inf, []

    def step(self, k: int) -> None:
        target = _G1_ARM_TARGETS[(k // 50) % len(_G1_ARM_TARGETS)]
        t0 = time.perf_counter()
        arm = self.solve(target)
        self.times.append((time.perf_counter() - t0) * 1e3)
        self.q = self.q.copy()
        self.q[self.arm_q] = arm
        self.worst = min(self.worst, _clearance(self.geometry, self.q, self.obstacles) - self.d_min)


class G1ArmOurs(_G1ArmRun):
    """Our end-effector filter on the G1 arm problem."""

    def __init__(self, dt: float = 0.02, d_min: float = 0.02, detection: float = 0.3) -> None:
        super().__init__(d_min)
        cfg = EndEffectorFilterConfig(dt=dt, d_min=d_min, detection_range=detection, posture_weight=1e-3,
                                      joint_velocity_scale=_G1_VELOCITY_SCALE)
        self.filter = EndEffectorFilter(self.geometry, self.joints, [self.hand], use_height=False, config=cfg,
                                        posture=self.q[self.arm_q])

    def solve(self, target: np.ndarray) -> np.ndarray:
        return self.filter.filter(self.q, None, target[None, :], self.obstacles).arm_joint_targets


class G1ArmMink(_G1ArmRun):
    """mink 1.3.0 on the same G1 arm, primitives and obstacles (FrameTask, PostureTask,
    configuration, velocity and collision limits, DAQP); its margin is measured with Coal on
    our primitives at mink's configurations."""

    def __init__(self, dt: float = 0.02, d_min: float = 0.02, detection: float = 0.3) -> None:
        import mink
        import mujoco

        super().__init__(d_min)
        model, self.dt, self.mink = self.geometry.model, dt, mink
        mj = mujoco.MjModel.from_xml_string(_g1_arm_mjcf(self.geometry, self.joints, self.hand, self.q))
        self.cfg = mink.Configuration(mj, self.q[self.arm_q].copy())
        self.task = mink.FrameTask("hand", "site", position_cost=1.0, orientation_cost=0.0)
        self.posture = mink.PostureTask(mj, cost=1e-3)
        self.posture.set_target_from_configuration(self.cfg)
        speed = {n: float(model.velocityLimit[model.joints[model.getJointId(n)].idx_v]) * _G1_VELOCITY_SCALE
                 for n in self.joints}
        obstacles = [f"obs{k}" for k in range(len(_G1_OBSTACLES))]
        self.limits = [mink.ConfigurationLimit(mj), mink.VelocityLimit(mj, speed),
                       mink.CollisionAvoidanceLimit(mj, [(list(self.geometry.names), obstacles)],
                                                    minimum_distance_from_collisions=d_min,
                                                    collision_detection_distance=detection)]

    def solve(self, target: np.ndarray) -> np.ndarray:
        self.task.set_target(self.mink.SE3.from_translation(target))
        vel = self.mink.solve_ik(self.cfg, [self.task, self.posture], self.dt, "daqp", damping=1e-4, limits=self.limits)
        self.cfg.integrate_inplace(vel, self.dt)
        return self.cfg.q


# ---------------------------------------------------------------------------- dense clouds
def dense_cloud_costs(sizes: tuple[int, ...] = (100_000, 1_000_000), iterations: int = 12, voxel: float = 0.01,
                      seed: int = 0) -> dict:
    """The base filter on the toy humanoid with a cloud of n points (the benchmark's walls and
    table sampled n times: every point near the robot, the worst case):
    ``dense_<n>_ms_p50`` a fresh cloud every call, its construction included (a sensor
    stream); ``dense_<n>_reused_ms_p50`` one cloud object for every call (a map: its cells are
    sorted once); ``dense_<n>_voxel_ms_p50`` that map reduced once to ``voxel`` [m] balls
    (rigorous, ``PointCloudObstacles.voxel_reduced``), ``dense_<n>_voxel_points`` its size and
    ``dense_<n>_reduce_ms`` the reduction's own cost."""
    rng = np.random.default_rng(seed)
    model, gmodel = toy_humanoid(height_joint=True)
    geo = ProtectedGeometry(model, gmodel)
    q = neutral_arms(model)
    geo.update(q, jacobians=False)
    flt = BaseVelocityFilter(geo, BaseFilterConfig())
    out = {}

    def p50(cloud_for_call) -> float:
        times = []
        for k in range(iterations):
            t0 = time.perf_counter()
            flt.filter(q, [0.8, 0.2 * np.sin(k), 0.5 * np.cos(k)], cloud_for_call())
            times.append((time.perf_counter() - t0) * 1e3)
        return _percentiles(times[2:])[0]

    for n in sizes:
        points = bench_cloud(rng, n, geometry=geo)
        tag = f"dense_{n:.0e}".replace("+0", "").replace("+", "")
        out[f"{tag}_ms_p50"] = p50(lambda: PointCloudObstacles(points))
        cloud = PointCloudObstacles(points)
        out[f"{tag}_reused_ms_p50"] = p50(lambda: cloud)
        t0 = time.perf_counter()
        reduced = PointCloudObstacles(points).voxel_reduced(voxel)
        out[f"{tag}_reduce_ms"] = (time.perf_counter() - t0) * 1e3
        out[f"{tag}_voxel_points"] = len(reduced)
        out[f"{tag}_voxel_ms_p50"] = p50(lambda: reduced)
    return out


# ---------------------------------------------------------------------------- entry point
def run_benchmark(
    robot: tuple[pin.Model, pin.GeometryModel] | None = None,
    *,
    arm_joint_names: list[str] | None = None,
    hand_frames: tuple[str, str] = ("left_hand", "right_hand"),
    height_joint: str | None = "base_height",
    held_box_frame: str | None = "left_hand",
    q: np.ndarray | None = None,
    iterations: int = 400,
    seed: int = 0,
) -> dict:
    """Time the filters; returns a JSON-ready dict (see module docstring for the fields).

    ``robot``: (model, geometry model) of the collision set (default: the toy humanoid of
    :mod:`recal.safety.toy_models`); with a robot, pass its ``arm_joint_names``, hand frames,
    height joint (or None) and a configuration ``q``.
    """
    rng = np.random.default_rng(seed)
    if robot is None:
        model, gmodel = toy_humanoid(height_joint=True)
        arm_joint_names = toy_humanoid_arm_joints()
        robot_name = "toy_humanoid"
        q = neutral_arms(model) if q is None else q
    else:
        model, gmodel = robot
        if arm_joint_names is None:
            raise ValueError("arm_joint_names: required with a robot")
        robot_name = model.name or "robot"
        q = pin.neutral(model) if q is None else np.asarray(q, float)
    geo = ProtectedGeometry(model, gmodel)
    if held_box_frame is not None:
        _attach_bimanual_box(geo, model, q, held_box_frame)
    geo.update(q, jacobians=False)
    clouds = [PointCloudObstacles(bench_cloud(rng, geometry=geo)) for _ in range(8)]
    out: dict = {"robot": robot_name, "n_geometries": geo.size, "n_points": 4096, "iterations": iterations}

    base = BaseVelocityFilter(geo, BaseFilterConfig(dt=0.02, detection_range=0.5))
    prev = np.zeros(3)

    def base_call(k):
        nonlocal prev
        cloud = PointCloudObstacles(clouds[k % len(clouds)].valid_points)  # fresh: no cached cells
        res = base.filter(q, [0.8, 0.2 * np.sin(k), 0.5 * np.cos(k)], cloud, prev)
        prev = res.command
        return res

    b = _time_calls(base_call, iterations)
    out.update(base_filter_ms_p50=b["p50"], base_filter_ms_p99=b["p99"],
               base_filter_distance_ms_p50=b["distance_p50"], base_filter_qp_ms_p50=b["qp_p50"],
               base_filter_rows=b["rows_last"])

    ee = EndEffectorFilter(geo, arm_joint_names, list(hand_frames), height_joint,
                           EndEffectorFilterConfig(dt=0.02, detection_range=0.4))
    targets = np.array([[0.7, 0.25, 0.1], [0.7, -0.25, 0.1]])

    def ee_call(k):
        cloud = PointCloudObstacles(clouds[k % len(clouds)].valid_points)
        return ee.filter(q, None, targets + 0.05 * np.sin(k), cloud)

    e = _time_calls(ee_call, iterations)
    out.update(ee_filter_ms_p50=e["p50"], ee_filter_ms_p99=e["p99"],
               ee_filter_distance_ms_p50=e["distance_p50"], ee_filter_qp_ms_p50=e["qp_p50"],
               ee_filter_rows=e["rows_last"])

    ours = arm_problem_ours(iterations)
    out["ee_filter_primitives_ms_p50"] = _percentiles(ours[10:])[0]
    out["braking_min_margin_m"] = braking_min_margin()
    try:
        theirs = arm_problem_mink(iterations)
        out["mink_ms_p50"] = _percentiles(theirs[10:])[0]
        out["mink_braking_min_margin_m"] = mink_braking_min_margin()
    except ImportError:
        out["mink_ms_p50"] = None
        out["mink_braking_min_margin_m"] = None
    out.update(_g1_side_by_side(iterations))
    out.update(dense_cloud_costs())
    for points, key in ((None, ""), (512, "_512_points")):
        table = batched_throughput(geo, q, [c.valid_points for c in clouds], points=points, seed=seed)
        out["batched_base" + key] = table
        out["batch_speedup_256" + key] = table["1"]["256"]["speedup"]
    out["batched_qp_backends"] = batched_qp_backends(geo, q, [c.valid_points for c in clouds], seed=seed)
    arm = batched_arm_throughput(geo, q, [c.valid_points for c in clouds], list(arm_joint_names), list(hand_frames),
                                 height_joint, seed=seed)
    out["batched_arm"] = arm
    out["batch_arm_speedup_256"] = arm["1"]["256"]["speedup"]
    return out


@nb.njit(cache=True)
def _dense_all(weights, nominal, G, h, start, lb, ub):
    """dense_qp over problems k with rows ``start[k]:start[k + 1]`` of G, h."""
    k = nominal.shape[0]
    out = np.empty((k, 3))
    for i in range(k):
        a, b = start[i], start[i + 1]
        x, status = dense_qp(weights, -weights * nominal[i], G[a:b], h[a:b], lb[i], ub[i])
        out[i] = x
        if status != 1:
            out[i] = np.nan
    return out


def batched_qp_backends(geometry: ProtectedGeometry, q: np.ndarray, clouds: list[np.ndarray], n: int = 256,
                        seed: int = 0, repeats: int = 5) -> dict:
    """The QPs of one batched base-filter call solved by each backend (see the module
    docstring, ``batched_qp_backends``)."""
    from .batched_base_filter import _robot_rows, solve_stacked
    from .qp import solve_qp

    rng = np.random.default_rng(seed)
    cfg = BaseFilterConfig(dt=0.02, detection_range=0.5)
    flt = BatchedBaseFilter(geometry, cfg)
    moving = _one_dof_coordinates(geometry.model)
    weights = np.asarray(cfg.weights, float)
    problems, nominals = [], []
    tables, config = flt._tables(), flt._config_tuple()
    (dt, gamma, d_min, rng_, vmax, a_step, has_accel, _w, lag, decel, cell, cluster, cap, phi, phi_lin, v_b,
     w_max) = config
    for k in range(n):
        qk = q.copy()
        qk += rng.uniform(-0.2, 0.2, len(qk)) * moving
        u_nom = rng.uniform(-1.0, 1.0, 3) * [1.0, 0.5, 1.0]
        u_prev = np.clip(u_nom + rng.normal(scale=0.02, size=3), -0.5, 0.5)
        pts = clouds[k % len(clouds)]
        # no previous command: the velocity box only, so every QP is feasible (the bench cloud is
        # 10 cm clear of the robot) and each backend answers the same problems
        rows = _robot_rows(qk, u_nom, u_prev, False, u_prev, pts, len(pts), np.ones(1, dtype=bool), False,
                           np.ones(geometry.size, dtype=bool), *tables, dt, gamma, d_min, rng_, vmax, a_step, has_accel,
                           lag, decel, cell, cluster, cap, phi, phi_lin, v_b, w_max)
        if not rows[9]:
            problems.append((rows[0], rows[1], rows[5], rows[6]))
            nominals.append(u_nom)
    nominal = np.array(nominals).reshape(-1, 3)
    G = np.ascontiguousarray(np.vstack([p[0] for p in problems])) if problems else np.zeros((0, 3))
    h = np.concatenate([p[1] for p in problems]) if problems else np.zeros(0)
    start = np.concatenate([[0], np.cumsum([len(p[1]) for p in problems])]).astype(np.int64)
    lbs = np.array([p[2] for p in problems]).reshape(-1, 3)
    ubs = np.array([p[3] for p in problems]).reshape(-1, 3)

    def timed(fn):
        walls = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            answer = fn()
            walls.append((time.perf_counter() - t0) * 1e3)
        return answer, float(np.median(walls))

    solved, dense_ms = timed(lambda: _dense_all(weights, nominal, G, h, start, lbs, ubs))
    exact = [u if np.isfinite(u).all() else None for u in solved]
    daqp, daqp_ms = timed(lambda: [solve_qp(np.diag(weights), -weights * u, p[0], p[1], p[2], p[3]).x
                                   for p, u in zip(problems, nominal)])
    stacked, osqp_ms = timed(lambda: solve_stacked(problems, weights, nominal))

    def summary(answers, ms, iterations=None) -> dict:
        worst, diff, used = 0.0, 0.0, 0
        for (Gk, hk, lb, ub), u, ref in zip(problems, answers, exact):
            if u is None or ref is None:
                continue
            used += 1
            worst = max(worst, float(np.max(Gk @ u - hk, initial=0.0)), float(np.max(lb - u)), float(np.max(u - ub)))
            diff = max(diff, float(np.abs(u - ref).max()))
        return {"ms": ms, "max_violation": worst, "max_command_difference": diff, "iterations": iterations,
                "used": used}

    return {"robots": n, "qps": len(problems), "rows": int(len(h)),
            "dense": summary(exact, dense_ms), "daqp": summary(daqp, daqp_ms),
            "osqp": summary(stacked.commands, osqp_ms, stacked.iterations)}


def _one_dof_coordinates(model: pin.Model) -> np.ndarray:
    """(nq,) bool: the coordinates of the model's own 1-dof joints (not mimics), which the
    batched benchmarks move by up to 0.2 rad (or m) per robot."""
    out = np.zeros(model.nq, dtype=bool)
    for j in range(1, model.njoints):
        joint = model.joints[j]
        if joint.nq == 1 and "Mimic" not in joint.shortname():
            out[joint.idx_q] = True
    return out


def batched_throughput(geometry: ProtectedGeometry, q: np.ndarray, clouds: list[np.ndarray],
                       sizes: tuple[int, ...] = (1, 16, 256, 4096), threads: tuple[int, ...] = (1, 2),
                       points: int | None = None, seed: int = 0, budget_s: float = 1.0) -> dict:
    """Commands per second of the batched base filter against sequential single calls.

    Robot k: the arm joints of ``q`` moved by up to 0.2 rad, a command and a previous command
    drawn at random, cloud ``clouds[k % len(clouds)]`` (its first ``points`` rows with
    ``points``). Each figure is the median of repeats filling about ``budget_s`` [s] (at least
    3). Returns ``{threads: {N: {"batched_per_s", "sequential_per_s", "speedup"}}}`` (string
    keys, for JSON); sequential is always one thread."""
    rng = np.random.default_rng(seed)
    cfg = BaseFilterConfig(dt=0.02, detection_range=0.5)
    single, batched = BaseVelocityFilter(geometry, cfg), BatchedBaseFilter(geometry, cfg)
    n_max = max(sizes)
    qs = np.tile(q, (n_max, 1))
    qs += rng.uniform(-0.2, 0.2, qs.shape) * _one_dof_coordinates(geometry.model)
    nominal = rng.uniform(-1.0, 1.0, (n_max, 3)) * [1.0, 0.5, 1.0]
    previous = np.clip(nominal + rng.normal(scale=0.02, size=nominal.shape), -0.5, 0.5)
    cloud = np.stack([clouds[k % len(clouds)][:points] for k in range(n_max)])

    def repeat(fn) -> float:
        return _median_wall(fn, budget_s)

    batched.filter(qs[:2], nominal[:2], cloud[:2], previous_command=previous[:2], threads=max(threads))  # compile
    out: dict = {}
    sequential = {}
    for n in sizes:
        def one_by_one(n=n):
            for k in range(n):
                single.filter(qs[k], nominal[k], PointCloudObstacles(cloud[k]), previous[k])
        sequential[n] = n / repeat(one_by_one)
    for t in threads:
        out[str(t)] = {}
        for n in sizes:
            rate = n / repeat(lambda: batched.filter(qs[:n], nominal[:n], cloud[:n], previous_command=previous[:n],
                                                     threads=t))
            out[str(t)][str(n)] = {"batched_per_s": rate, "sequential_per_s": sequential[n],
                                   "speedup": rate / sequential[n]}
    return out


def _median_wall(fn, budget_s: float) -> float:
    """Median wall time [s] of repeated ``fn()`` calls filling about ``budget_s`` (at least 3)."""
    walls, start = [], time.perf_counter()
    while len(walls) < 3 or time.perf_counter() - start < budget_s:
        t0 = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t0)
    return float(np.median(walls))


def batched_arm_throughput(geometry: ProtectedGeometry, q: np.ndarray, clouds: list[np.ndarray],
                           arm_joint_names: list[str], hand_frames: list[str], height_joint: str | None,
                           sizes: tuple[int, ...] = (1, 16, 256, 4096), threads: tuple[int, ...] = (1, 2),
                           seed: int = 0, budget_s: float = 1.0) -> dict:
    """Steps per second of the batched end-effector filter against sequential single calls
    (``EndEffectorFilter`` with its defaults: DAQP and the thin band first, as a user runs it).

    Robot k: the arm joints of ``q`` moved by up to 0.2 rad, both hand targets 0.1 m from
    where the hands are (a full-speed step), cloud ``clouds[k % len(clouds)]``, no previous
    step. Same layout as :func:`batched_throughput`."""
    from .batched_ee_filter import BatchedEndEffectorFilter

    rng = np.random.default_rng(seed)
    cfg = EndEffectorFilterConfig(dt=0.02, detection_range=0.4)
    single = EndEffectorFilter(geometry, arm_joint_names, list(hand_frames), height_joint, cfg)
    batched = BatchedEndEffectorFilter(geometry, arm_joint_names, list(hand_frames), height_joint, cfg)
    n_max = max(sizes)
    qs = np.tile(q, (n_max, 1))
    qs[:, single.arm_q] += rng.uniform(-0.2, 0.2, (n_max, len(single.arm_q)))
    targets = np.stack([single._hand_positions(qk) for qk in qs]) + rng.normal(scale=0.1 / np.sqrt(3),
                                                                                size=(n_max, len(hand_frames), 3))
    cloud = np.stack([clouds[k % len(clouds)] for k in range(n_max)])
    batched.filter(qs[:2], targets[:2], cloud[:2], threads=max(threads))  # compile
    sequential = {}
    for n in sizes:
        def one_by_one(n=n):
            for k in range(n):
                single._last_step = single._last_moved = None  # each robot's first step
                single.filter(qs[k], None, targets[k], PointCloudObstacles(cloud[k]))
        sequential[n] = n / _median_wall(one_by_one, budget_s)
    out: dict = {}
    for t in threads:
        out[str(t)] = {}
        for n in sizes:
            rate = n / _median_wall(lambda: batched.filter(qs[:n], targets[:n], cloud[:n], threads=t), budget_s)
            out[str(t)][str(n)] = {"batched_per_s": rate, "sequential_per_s": sequential[n],
                                   "speedup": rate / sequential[n]}
    return out


def _g1_side_by_side(iterations: int) -> dict:
    """The G1 arm fields (None where example-robot-data or mink is not installed). The two
    run in lockstep, one call of each per step, so a change of the machine's load between
    them cannot bias the ratio."""
    out = dict.fromkeys(("g1_arm_ms_p50", "g1_arm_min_margin_m", "g1_arm_mink_ms_p50", "g1_arm_mink_min_margin_m",
                         "g1_arm_over_mink"))
    try:
        runs = [G1ArmOurs()]
    except ModuleNotFoundError:
        return out
    try:
        runs.append(G1ArmMink())
    except ImportError:
        pass
    for k in range(iterations):
        for run in runs:
            run.step(k)
    out["g1_arm_ms_p50"], out["g1_arm_min_margin_m"] = _percentiles(runs[0].times[10:])[0], float(runs[0].worst)
    if len(runs) == 2:
        out["g1_arm_mink_ms_p50"], out["g1_arm_mink_min_margin_m"] = _percentiles(runs[1].times[10:])[0], float(runs[1].worst)
        out["g1_arm_over_mink"] = out["g1_arm_ms_p50"] / out["g1_arm_mink_ms_p50"]
    return out


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(run_benchmark()))
