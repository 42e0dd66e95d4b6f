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
