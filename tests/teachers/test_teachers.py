"""The analytic teachers avoid what the blind pipeline hits, and change nothing in free space."""

from dataclasses import replace

import numpy as np
import pytest

from recal.digit import Command, DigitKinematics, DigitSimulator, Scene
from recal.evaluations.commands import NOMINAL_LEFT, NOMINAL_RIGHT
from recal.evaluations.runner import run_episode
from recal.teachers.blind import Blind
from recal.teachers.locomotion import LocomotionTeacher, LocomotionTeacherConfig
from recal.teachers.predictive import PredictiveInfo, PredictiveLocomotionTeacher, PredictiveTeacherConfig
from recal.teachers.reach import AnalyticReachTeacher, ReachTeacherConfig


@pytest.fixture(scope="module")
def kin():
    return DigitKinematics()


def _walk(sim, adapter, command, steps):
    obs = sim.observation()
    adapter.reset(obs)
    result = sim.contacts()
    collided = False
    for _ in range(steps):
        wbc, _ = adapter.adapt(obs, command, sim.privileged(result))
        result = sim.step(wbc)
        obs = sim.observation()
        collided |= bool(result.collisions)
    return collided


def _wall_sim():
    scene = Scene()
    scene.add_wall("wall", (2.0, -1.5), (2.0, 1.5), height=2.0, thickness=0.2)
    return DigitSimulator(scene)


def test_locomotion_teacher_stops_before_a_wall_the_blind_pipeline_walks_into(kin):
    command = Command((0.8, 0.0), 0.0, 1.0, NOMINAL_RIGHT, NOMINAL_LEFT, frozen=True)
    assert _walk(_wall_sim(), Blind(kin), command, 200)
    sim = _wall_sim()
    assert not _walk(sim, LocomotionTeacher(kin, frozen_arms=True), command, 250)
    front = 0.106 + 0.0  # torso front in the base frame; the hands reach further
    assert sim.state().base_pose[0] + front < 1.9
    assert abs(sim.state().base_vel[0]) < 0.05  # it stopped, it did not bounce


UNTIMED = PredictiveTeacherConfig(planner=replace(PredictiveTeacherConfig().planner_config(), budget_ms=1e6))


@pytest.mark.parametrize("make", [lambda kin: LocomotionTeacher(kin, frozen_arms=True),
                                  lambda kin: PredictiveLocomotionTeacher(kin, frozen_arms=True, config=UNTIMED)],
                         ids=["one-step", "predictive"])
def test_locomotion_teachers_pass_the_command_through_in_free_space(kin, make):
    sim = DigitSimulator(Scene())
    teacher = make(kin)
    obs = sim.observation()
    teacher.reset(obs)
    command = Command((0.5, 0.1), 0.2, 1.0, NOMINAL_RIGHT, NOMINAL_LEFT, frozen=True)
    for _ in range(30):
        wbc, info = teacher.adapt(obs, command, sim.privileged())
        sim.step(wbc)
        obs = sim.observation()
    np.testing.assert_array_equal(wbc.v, command.v)
    assert wbc.omega == command.omega
    assert not (isinstance(info, PredictiveInfo) and info.predictive_result.fallback)


def test_locomotion_teacher_avoids_what_blind_hits_on_hard_scenes(kin):
    blind = [run_episode("frozen-arm", "hard", s, "blind", kin) for s in range(3)]
    teacher = [run_episode("frozen-arm", "hard", s, "teacher", kin) for s in range(3)]
    assert sum(r["cf"] for r in blind) < 3
    assert all(r["cf"] == 1 for r in teacher)


def test_reach_teacher_is_collision_free_where_blind_reaching_collides(kin):
    seeds = [s for s in range(12) if not run_episode("reach-held", "hard", s, "blind", kin)["cf"]][:2]
    assert seeds, "expected some hard reach-held scenes where blind reaching collides"
    for s in seeds:
        r = run_episode("reach-held", "hard", s, "teacher", kin)
        assert r["cf"] == 1
        assert r["dev"] is not None and r["dev"] < 0.2
        assert r["base_drift_m"] < 0.02  # the teacher commands no base motion (the servo base sways ~5 mm)


def test_a_teacher_with_a_label_margin_keeps_that_much_more_clearance(kin):
    command = Command((0.8, 0.0), 0.0, 1.0, NOMINAL_RIGHT, NOMINAL_LEFT, frozen=True)
    stops = []
    for margin in (0.0, 0.03):
        sim = _wall_sim()
        teacher = LocomotionTeacher(kin, frozen_arms=True, config=LocomotionTeacherConfig().with_margin(margin))
        assert not _walk(sim, teacher, command, 250)
        stops.append(sim.state().base_pose[0])
    assert 0.02 < stops[0] - stops[1] < 0.04          # stopped ~3 cm further from the wall
    grown = ReachTeacherConfig().with_margin(0.03).filter
    assert grown.d_min == pytest.approx(ReachTeacherConfig().filter.d_min + 0.03)
    with pytest.raises(ValueError, match="margin"):
        LocomotionTeacherConfig().with_margin(-0.01)
    with pytest.raises(ValueError, match="margin"):
        ReachTeacherConfig().with_margin(float("nan"))


def test_the_reach_teacher_with_a_label_margin_reaches_less_close_to_the_shelf(kin, monkeypatch):
    import recal.evaluations.runner as runner
    from recal.evaluations.methods import make_teacher

    clearance = {}
    for margin in (0.0, 0.03):
        monkeypatch.setattr(runner, "make_adapter", lambda method, task, kin, config, m=margin: make_teacher(task, kin, m))
        r = run_episode("reach-held", "hard", 0, "teacher", kin)
        assert r["cf"] == 1
        clearance[margin] = r["min_distance"]
    assert clearance[0.03] > clearance[0.0] + 0.02


@pytest.mark.parametrize("speed", [1.0, 1.2])
@pytest.mark.parametrize("make", [lambda kin: LocomotionTeacher(kin, frozen_arms=False),
                                  lambda kin: PredictiveLocomotionTeacher(kin, frozen_arms=False, config=UNTIMED)],
                         ids=["one-step", "predictive"])
def test_teachers_keep_their_clearance_approaching_a_wall_fast(kin, make, speed):
    """An operator walking into a wall at 1.0 and 1.2 m/s with swaying arms: no contact, and
    the legs (the swing foot runs ahead of the pelvis) and the torso keep the base filter's
    d_min on the simulator's own geometry at every control period (the servo brakes at
    1.5 m/s^2 at most: the lag margin covers it)."""
    import mujoco

    from recal.evaluations.tasks import arms_at_targets

    rng = np.random.default_rng(int(speed * 10))
    for episode in range(2):
        wall_x = 2.0 + rng.uniform(0.0, 0.3)
        scene = Scene()
        scene.add_wall("wall", (wall_x, -1.5), (wall_x, 1.5), height=2.0, thickness=0.2)
        sim = DigitSimulator(scene)
        sim.reset((0.0, rng.uniform(-0.2, 0.2), 1.0, rng.uniform(-0.1, 0.1)),
                  arms_at_targets(kin, NOMINAL_LEFT, NOMINAL_RIGHT))
        m, d = sim.model, sim.data
        names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i) or "" for i in range(m.ngeom)]
        walls = [i for i, n in enumerate(names) if n.startswith("wall")]
        body = [names.index(n) for n in ("torso", "pelvis") + tuple(f"{s}_{p}" for s in ("left", "right")
                                                                   for p in ("thigh", "shin", "tarsus", "foot"))]
        teacher = make(kin)
        d_min = teacher.config.base.d_min
        obs, result = sim.observation(), sim.contacts()
        teacher.reset(obs)
        phase, closest, fromto = rng.uniform(0.0, 1.0), np.inf, np.zeros(6)
        for k in range(250):
            sway = 0.1 * np.sin(2 * np.pi * (k * 0.02 + phase))
            command = Command((speed, 0.0), 0.0, 1.0, NOMINAL_RIGHT - [sway, 0.0, 0.0], NOMINAL_LEFT + [sway, 0.0, 0.0])
            wbc, _ = teacher.adapt(obs, command, sim.privileged(result))
            result = sim.step(wbc)
            obs = sim.observation()
            assert not result.collisions, (episode, k, result.collisions)
            closest = min(closest, min(mujoco.mj_geomDistance(m, d, g, w, 0.5, fromto) for g in body for w in walls))
        assert closest >= d_min - 2e-3, (episode, closest)
        assert sim.state().base_pose[0] > wall_x - 1.2  # it did walk up to the wall


def test_the_servo_gait_and_braking_limit_reach_only_the_servo_wbc_teachers(kin):
    """The gait bound and the deceleration limit describe the servo stand-in: under the legged
    WBC (whose feet outrun that bound) the teachers keep rigid rows and the first-order lag."""
    from recal.digit.types import HELD_OBJECT_DIM
    from recal.evaluations.methods import make_teacher
    from recal.teachers.shield import ShieldConfig

    for wbc, moving in (("servo", True), ("legged", False)):
        teacher = make_teacher("frozen-arm", kin, wbc=wbc)
        teacher._build(np.zeros((3, HELD_OBJECT_DIM)))  # nothing held (the teachers build at reset)
        assert (teacher.base_filter.relative_motion is not None) == moving
        assert (teacher.config.base.tracking_accel is not None) == moving
        shield = ShieldConfig().for_wbc(wbc)
        assert shield.leg_motion == moving and (shield.base.tracking_accel is not None) == moving
