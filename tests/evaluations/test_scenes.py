"""Procedural scenes: seeded, feasible, and harder with the level."""

import numpy as np
import pytest

from recal.evaluations.locomotion_scenes import (
    FEASIBILITY_MARGIN,
    FOOTPRINTS,
    _feasible_offsets,
    _planar_distance,
    generate_locomotion_scene,
    resample,
)
from recal.evaluations.reach_scenes import generate_reach_scene


def _clearances(scene):
    points, _, _ = resample(scene.path, 0.05)
    return np.array([_planar_distance(points, o).min() for o in scene.obstacles])


def test_same_seed_gives_the_same_locomotion_scene():
    a = generate_locomotion_scene("medium", 7, "carrying")
    b = generate_locomotion_scene("medium", 7, "carrying")
    assert [o.name for o in a.obstacles] == [o.name for o in b.obstacles]
    for oa, ob in zip(a.obstacles, b.obstacles):
        np.testing.assert_array_equal(oa.position, ob.position)
    np.testing.assert_array_equal(a.path, b.path)
    c = generate_locomotion_scene("medium", 8, "carrying")
    assert not np.array_equal(a.path, c.path)


@pytest.mark.parametrize("task", ["adaptive-arm", "frozen-arm", "carrying"])
def test_every_locomotion_scene_has_a_collision_free_track_for_the_whole_footprint(task):
    for seed in range(10):
        scene = generate_locomotion_scene("hard", seed, task)
        points, tangents, _ = resample(scene.path, 0.1)
        normals = np.stack([-tangents[:, 1], tangents[:, 0]], axis=1)
        track = points + scene.offsets[:, None] * normals
        for cx, cy, r in FOOTPRINTS[task].circles:
            centres = track + cx * tangents + cy * normals
            for o in scene.obstacles:
                assert _planar_distance(centres, o).min() >= r + FEASIBILITY_MARGIN - 1e-9
        assert scene.offsets[0] == pytest.approx(0.0, abs=1e-9) and scene.offsets[-1] == pytest.approx(0.0, abs=1e-9)
        assert np.max(np.abs(np.diff(scene.offsets))) <= 0.04 + 1e-9


def test_feasibility_check_rejects_a_blocked_path():
    from recal.digit import Obstacle

    path = np.array([[0.0, 0.0], [4.0, 0.0]])
    points, tangents, _ = resample(path, 0.1)
    wall = Obstacle("wall", "box", (0.1, 3.0, 1.0), (2.0, 0.0, 1.0))
    assert _feasible_offsets(points, tangents, [wall], FOOTPRINTS["frozen-arm"]) is None
    gap = [Obstacle("left", "box", (0.1, 1.0, 1.0), (2.0, 1.6, 1.0)), Obstacle("right", "box", (0.1, 1.0, 1.0), (2.0, -1.6, 1.0))]
    assert _feasible_offsets(points, tangents, gap, FOOTPRINTS["frozen-arm"]) is not None


def test_clearance_from_the_path_shrinks_with_the_level():
    medians = {}
    for level in ("easy", "medium", "hard"):
        c = np.concatenate([_clearances(generate_locomotion_scene(level, s)) for s in range(15)])
        medians[level] = np.median(c)
    assert medians["easy"] > medians["medium"] > medians["hard"]


def test_reach_gap_shrinks_with_the_level_and_goals_are_inside_the_furniture():
    gaps = {}
    for level in ("easy", "medium", "hard"):
        scenes = [generate_reach_scene(level, s, held_object=True) for s in range(8)]
        gaps[level] = np.mean([s.gap for s in scenes])
        for s in scenes:
            assert any(s.reaching)
            boards = [o for o in s.scene.obstacles if o.name.startswith("board")]
            front = min(o.position[0] - o.size[0] for o in boards)
            for k in np.flatnonzero(s.reaching):
                assert s.goals[k, 0] > front  # the goal is past the front edge
            assert len(s.held.boxes()) == 2
    assert gaps["easy"] > gaps["medium"] > gaps["hard"]
