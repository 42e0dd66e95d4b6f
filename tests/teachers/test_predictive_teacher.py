"""The predictive locomotion teacher in the simulator: through a doorway narrower than Digit's
shoulders by turning (where the one-step teacher stalls), around a wide wall, the command
unchanged in free space, and the one-step teacher's step exactly when it falls back."""

from dataclasses import replace

import numpy as np
import pytest

from recal.digit import Command, DigitKinematics, DigitSimulator, Scene
from recal.digit.collision import protected_geometry
from recal.evaluations.commands import NOMINAL_LEFT, NOMINAL_RIGHT, PathFollower
from recal.evaluations.tasks import arms_at_targets
from recal.evaluations.methods import make_adapter
from recal.teachers import (AnalyticReachTeacher, LocomotionTeacher, PredictiveLocomotionTeacher,
                            PredictiveTeacherConfig)

#: the default teacher with no time budget: these tests check where it goes, not how fast (a
#: late plan falls back to the one-step step, so on a loaded machine the path would depend on
#: timing); the budget is tested below and by ``recal bench safety``
UNTIMED = PredictiveTeacherConfig(planner=replace(PredictiveTeacherConfig().planner_config(), budget_ms=1e6))
#: with passages through openings only a turned body fits (PredictiveFilterConfig.passages)
PASSAGES = PredictiveTeacherConfig(planner=replace(UNTIMED.planner, passages=True))
DOOR_X = 2.0  # [m] the doorway's plane (the robot starts at the origin, facing +x)
GOAL = np.array([4.0, 0.0])
#: frozen hands at the widest spread of the frozen-arm task (elbows out: 0.82 m across)
LEFT, RIGHT = NOMINAL_LEFT + (0.0, 0.05, 0.0), NOMINAL_RIGHT + (0.0, -0.05, 0.0)


@pytest.fixture(scope="module")
def kin():
    return DigitKinematics()


def _extent(kin):
    """(width across the arms, depth front to back) [m] of Digit's protected primitives with
    the hands at LEFT, RIGHT."""
    geo = protected_geometry(None)
    geo.update(kin.to_pinocchio(arms_at_targets(kin, LEFT, RIGHT)), jacobians=False)
    V = geo.vertices[geo.vertex_mask]
    r = np.repeat(geo.radii, geo.vertex_mask.sum(axis=1))
    return float(np.max(V[:, 1] + r) - np.min(V[:, 1] - r)), float(np.max(V[:, 0] + r) - np.min(V[:, 0] - r))


def _doorway(gap: float, tilt: float = 0.0) -> Scene:
    """A 2 m high wall across the path at DOOR_X, 12 cm thick, 2 m to each side of an opening
    of ``gap`` [m]: far too long to walk around within the horizon; ``tilt`` [rad]: the wall
    turned about the opening's centre (its normal that far from the path)."""
    scene = Scene()
    along = np.array([-np.sin(tilt), np.cos(tilt)])
    for side, name in ((1.0, "left"), (-1.0, "right")):
        x, y = np.array([DOOR_X, 0.0]) + side * (gap / 2 + 1.0) * along
        scene.add_box(f"jamb_{name}", (0.06, 1.0, 1.0), (x, y, 1.0), yaw=tilt)
    return scene


def _wall(width: float) -> Scene:
    scene = Scene()
    scene.add_box("wall", (0.1, width / 2, 1.0), (2.2, 0.0, 1.0))
    return scene


def _walk(scene: Scene, adapter, steps: int = 1000):
    """Frozen arms, a path follower at 0.5 m/s straight to GOAL. Returns (final pose (x, y, z,
    yaw), any collision, largest |yaw| within 0.3 m of the doorway plane)."""
    sim = DigitSimulator(scene)
    sim.reset((0.0, 0.0, 1.0, 0.0), arms_at_targets(adapter.kin, LEFT, RIGHT))
    follower = PathFollower(np.array([[0.0, 0.0], GOAL]), speed=0.5)
    obs = sim.observation()
    adapter.reset(obs)
    result = sim.contacts()
    collided, turned = False, 0.0
    for _ in range(steps):
        v, omega = follower(sim.state().base_pose)
        command = Command(v, omega, 1.0, RIGHT, LEFT, frozen=True)
        wbc, _ = adapter.adapt(obs, command, sim.privileged(result))
        result = sim.step(wbc)
        obs = sim.observation()
        collided |= bool(result.collisions)
        pose = sim.state().base_pose
        if abs(pose[0] - DOOR_X) < 0.3:
            turned = max(turned, abs(pose[3]))
        if follower.done:
            break
    return sim.state().base_pose, collided, turned


def test_predictive_teacher_turns_through_a_doorway_narrower_than_the_shoulders(kin):
    width, depth = _extent(kin)
    d_min = LocomotionTeacher(kin).config.base.d_min
    gap = 0.78
    assert depth + 2 * d_min < gap < width  # 0.75 < 0.78 < 0.82: only a turned body fits
    pose, collided, _ = _walk(_doorway(gap), LocomotionTeacher(kin, frozen_arms=True), steps=700)
    assert not collided and pose[0] < DOOR_X - 0.15  # the one-step teacher stalls in front
    pose, collided, turned = _walk(_doorway(gap), PredictiveLocomotionTeacher(kin, frozen_arms=True, config=UNTIMED))
    assert not collided
    assert np.linalg.norm(pose[:2] - GOAL) < 0.15  # through, to the goal
    assert turned > 1.2  # sideways in the opening


@pytest.mark.parametrize("tilt_deg", [15.0, -15.0])
def test_predictive_teacher_crosses_a_tilted_doorway_square_to_its_wall(kin, tilt_deg):
    """A wall 15 degrees off square to the path with an opening that fits the body turned
    square to the wall, not turned square to the motion: the route turns the body and its
    motion to the wall's frame (with passages)."""
    width, depth = _extent(kin)
    d_min = LocomotionTeacher(kin).config.base.d_min
    tilt = np.deg2rad(tilt_deg)
    gap = depth + 2 * d_min + 0.05
    assert gap < depth * np.cos(tilt) + width * abs(np.sin(tilt)) + 2 * d_min  # turned square to the motion: no room
    pose, collided, turned = _walk(_doorway(gap, tilt), PredictiveLocomotionTeacher(kin, frozen_arms=True, config=PASSAGES),
                                   steps=1500)
    assert not collided
    assert np.linalg.norm(pose[:2] - GOAL) < 0.15  # through, to the goal
    assert turned > 1.2


def test_predictive_teacher_goes_around_a_wide_wall(kin):
    width, _ = _extent(kin)
    scene = _wall(2.0 * width)
    pose, collided, _ = _walk(scene, PredictiveLocomotionTeacher(kin, frozen_arms=True, config=UNTIMED))
    assert not collided
    assert np.linalg.norm(pose[:2] - GOAL) < 0.15


def test_predictive_teacher_falls_back_to_the_one_step_teacher(kin):
    """With no time budget every plan is late: the output is the one-step teacher's, step by step."""
    late = PredictiveTeacherConfig(planner=replace(UNTIMED.planner, budget_ms=0.0))
    scene = _wall(1.0)
    sim = DigitSimulator(scene)
    predictive, one_step = PredictiveLocomotionTeacher(kin, config=late), LocomotionTeacher(kin)
    obs = sim.observation()
    predictive.reset(obs)
    one_step.reset(obs)
    result = sim.contacts()
    for k in range(150):
        command = Command((0.6, 0.0), 0.1, 1.0, NOMINAL_RIGHT + (0.0, 0.0, 0.05 * np.sin(k / 10)), NOMINAL_LEFT)
        a, info = predictive.adapt(obs, command, sim.privileged(result))
        b, _ = one_step.adapt(obs, command, sim.privileged(result))
        assert info.predictive_result.fallback and info.predictive_result.reason.startswith("late:")
        np.testing.assert_allclose(a.v, b.v, atol=1e-12)
        assert abs(a.omega - b.omega) < 1e-12
        np.testing.assert_allclose(a.u, b.u, atol=1e-12)
        result = sim.step(b)
        obs = sim.observation()


def test_teacher_mpc_method_is_the_predictive_teacher_on_locomotion_and_the_reach_teacher_on_reach(kin):
    assert isinstance(make_adapter("teacher-mpc", "frozen-arm", kin), PredictiveLocomotionTeacher)
    assert make_adapter("teacher-mpc", "carrying", kin).frozen_arms
    assert not make_adapter("teacher-mpc", "adaptive-arm", kin).frozen_arms
    assert isinstance(make_adapter("teacher-mpc", "reach", kin), AnalyticReachTeacher)


def test_teacher_mpc_labels_distillation_data(tmp_path):
    """``recal collect``'s label source can be the predictive teacher (one Easy episode)."""
    from recal.evaluations.collect import run_collect

    manifest = run_collect("frozen-arm", "easy", 1, seed=5, workers=1, out=tmp_path, progress=False,
                           loco_teacher="teacher-mpc")
    assert manifest["failed"] == [] and manifest["counts"]["episodes"] == 1
    assert manifest["episodes"][0]["teacher"] == "PredictiveLocomotionTeacher"


#: validation-split gap scenes (recal eval --levels gap --seed 1): frozen arms, two openings the
#: body fits turned sideways (walls 11 and 9 degrees off square) and one it does not
GAPS = [("frozen-arm", 10001, True), ("frozen-arm", 10020, True), ("frozen-arm", 10000, False)]


@pytest.mark.parametrize("task, seed, passable", GAPS)
def test_predictive_teacher_passes_the_gaps_a_sideways_body_fits_and_stops_at_the_others(task, seed, passable, kin):
    """With passages, on the gap family's own episodes (the operator's path and patience)."""
    from recal.evaluations.runner import make_simulator, play
    from recal.evaluations.tasks import make_episode

    episode = make_episode(task, "gap", seed, kin)
    assert episode.passable is passable
    sim = make_simulator(episode, "teacher-mpc", seed)
    collided = False
    for step in play(episode, sim, PredictiveLocomotionTeacher(kin, frozen_arms=True, config=PASSAGES)):
        collided |= bool(step.result.collisions)
    assert not collided
    assert (episode.progress() >= 0.95) is passable  # through, or stopped in front without contact
