"""Interface types validate on construction and name the offending field."""

import numpy as np
import pytest

from recal.digit import Command, HeldBox, Obstacle, WBCCommand
from recal.digit.simulator import Scene, SimConfig


def test_command_rejects_wrong_shape_naming_the_field():
    with pytest.raises(ValueError, match="hand_left"):
        Command((0, 0), 0.0, 1.0, (0, 0, 0), (0, 0))


def test_command_rejects_nan_naming_the_field():
    with pytest.raises(ValueError, match="v"):
        Command((np.nan, 0), 0.0, 1.0, (0, 0, 0), (0, 0, 0))
    with pytest.raises(ValueError, match="omega"):
        Command((0, 0), np.inf, 1.0, (0, 0, 0), (0, 0, 0))


def test_wbc_command_round_trips_through_its_vector():
    c = WBCCommand((0.1, -0.2), 0.3, 0.95, np.arange(8) / 10)
    back = WBCCommand.from_vector(c.as_vector())
    np.testing.assert_array_equal(back.as_vector(), c.as_vector())
    with pytest.raises(ValueError, match="u"):
        WBCCommand((0, 0), 0.0, 1.0, np.zeros(7))


def test_obstacle_and_held_box_validate():
    with pytest.raises(ValueError, match="size"):
        Obstacle("o", "box", (0.1, -0.1, 0.1), (0, 0, 0))
    with pytest.raises(ValueError, match="kind"):
        Obstacle("o", "cone", (0.1,), (0, 0, 0))
    with pytest.raises(ValueError, match="half_extents"):
        HeldBox((0.1, 0.1))


def test_scene_rejects_duplicate_names_and_bad_config():
    s = Scene()
    s.add_box("a", (0.1, 0.1, 0.1), (1, 0, 0.1))
    with pytest.raises(ValueError, match="name"):
        s.add_box("a", (0.1, 0.1, 0.1), (2, 0, 0.1))
    with pytest.raises(ValueError, match="control_dt"):
        SimConfig(control_dt=0.021, physics_dt=0.002)


def test_privileged_scene_expresses_obstacles_in_the_base_frame():
    from recal.digit import PrivilegedScene

    o = Obstacle("o", "box", (0.1, 0.1, 0.1), (1.0, 1.0, 0.5))
    scene = PrivilegedScene((o,), (1.0, 0.0, 1.0, np.pi / 2), np.zeros((3, 11)))
    (b,) = scene.obstacles_in_base()
    np.testing.assert_allclose(b.position, (1.0, 0.0, -0.5), atol=1e-12)


def test_with_cloud_replaces_the_cloud_as_construction_would():
    from dataclasses import replace

    from recal.learning.synthetic import synthetic_observation

    obs = synthetic_observation(64, np.random.default_rng(0))
    pts = np.random.default_rng(1).normal(size=(80, 3))
    mask = np.arange(80) % 3 > 0
    new = obs.with_cloud(pts, mask)
    ref = replace(obs, points=pts, points_mask=mask)
    assert type(new) is type(obs)
    assert new.points.dtype == np.float32 and new.points.shape == (80, 3)
    np.testing.assert_array_equal(new.points, ref.points)
    np.testing.assert_array_equal(new.points_mask, ref.points_mask)
    assert not new.points.flags.writeable and not new.points_mask.flags.writeable
    assert new.joint_pos is obs.joint_pos  # validated fields shared, not copied
    pts[0] = 9.0
    assert new.points[0, 0] != 9.0     # the new cloud is a copy
    with pytest.raises(ValueError, match="points:"):
        obs.with_cloud(np.zeros((5, 2)), np.ones(5, bool))
    with pytest.raises(ValueError, match="points: contains NaN"):
        obs.with_cloud(np.full((5, 3), np.nan), np.ones(5, bool))
    with pytest.raises(ValueError, match="points_mask:"):
        obs.with_cloud(np.zeros((5, 3)), np.ones(4, bool))
