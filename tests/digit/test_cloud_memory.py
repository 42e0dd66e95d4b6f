"""CloudMemory: remembered points move with the odometry, expire, and thin; the current cloud is
returned whole. A shield with memory keeps braking for a wall that has left the cameras' view."""

import numpy as np
import pytest

from recal.digit import Observation, WBCCommand, standing_configuration
from recal.digit.cloud_memory import CloudMemory, CloudMemoryConfig
from recal.teachers.shield import ShieldConfig, ShieldedAdapter
from recal.digit.types import HELD_OBJECT_DIM

Q0 = standing_configuration()


def test_remembered_points_move_with_the_odometry():
    memory = CloudMemory(CloudMemoryConfig(voxel=0.001))
    memory.update(np.array([[1.0, 0.0, 0.2]]), (0.0, 0.0, 0.0))
    # the base moved 0.1 m forward: the point is 0.9 m ahead
    out = memory.update(np.zeros((0, 3)), (0.1, 0.0, 0.0))
    np.testing.assert_allclose(out, [[0.9, 0.0, 0.2]], atol=1e-12)
    # then turned +90 deg (left) in place: the point is now on the right (negative y)
    out = memory.update(np.zeros((0, 3)), (0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(out, [[0.0, -0.9, 0.2]], atol=1e-12)
    # a translation is in the previous base frame: after the turn, +x is the old -y
    out = memory.update(np.zeros((0, 3)), (0.4, 0.0, 0.0))
    np.testing.assert_allclose(out, [[-0.4, -0.9, 0.2]], atol=1e-12)


def test_points_expire_after_the_horizon_and_beyond_the_radius():
    memory = CloudMemory(CloudMemoryConfig(horizon=0.1, dt=0.02, radius=1.0))
    memory.update(np.array([[0.5, 0.0, 0.0], [0.0, 0.95, 0.0]]), (0.0, 0.0, 0.0))
    for _ in range(5):  # 0.1 s: still there
        out = memory.update(np.zeros((0, 3)), (0.0, 0.0, 0.0))
    assert len(out) == 2
    out = memory.update(np.zeros((0, 3)), (0.0, 0.0, 0.0))  # 0.12 s: gone
    assert len(out) == 0
    memory.reset()
    memory.update(np.array([[0.0, 0.95, 0.0]]), (0.0, 0.0, 0.0))
    out = memory.update(np.zeros((0, 3)), (0.0, -0.1, 0.0))  # now 1.05 m to the side
    assert len(out) == 0


def test_the_current_cloud_is_returned_whole_and_the_memory_thinned():
    rng = np.random.default_rng(0)
    memory = CloudMemory(CloudMemoryConfig(voxel=0.1))
    current = rng.uniform(-0.05, 0.05, (50, 3)) + [0.5, 0.0, 0.0]  # all in about one cell
    out = memory.update(current, (0.0, 0.0, 0.0))
    np.testing.assert_array_equal(out, current)
    out = memory.update(np.zeros((0, 3)), (0.0, 0.0, 0.0))
    assert 1 <= len(out) <= 8  # at most one point per 0.1 m cell remains
    assert np.all(np.min(np.linalg.norm(out[:, None] - current[None], axis=2), axis=1) < 1e-12)


def test_bad_input_names_the_field():
    memory = CloudMemory()
    with pytest.raises(ValueError, match="points"):
        memory.update(np.zeros((4, 2)), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="motion"):
        memory.update(np.zeros((4, 3)), (np.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="voxel"):
        CloudMemoryConfig(voxel=0.0)


class Sideways:
    """An inner adapter that always proposes the same leftward command."""

    def reset(self, observation):
        pass

    def adapt(self, observation, command, privileged):
        return WBCCommand((0.0, 0.4), 0.0, 1.0, Q0[12:]), {}


def _observation(points):
    return Observation(Q0, np.zeros(20), np.zeros(3), (1.0, 0.0, 0.0, 0.0), points, np.ones(len(points), bool),
                       np.zeros((3, HELD_OBJECT_DIM)), np.zeros((37, 3)), np.zeros(37, bool))


@pytest.mark.parametrize("remember", [True, False])
def test_a_shield_with_memory_brakes_for_a_wall_out_of_view(remember):
    """A wall on the left seen once, then out of view: with memory the lateral command is
    stopped before it; without, the shield lets the robot drive into where it was."""
    y, zs = 0.75, np.arange(-0.9, 0.8, 0.05)
    xx, zz = np.meshgrid(np.arange(-0.5, 0.5, 0.05), zs)
    wall = np.stack([xx.ravel(), np.full(xx.size, y), zz.ravel()], axis=1).astype(np.float32)
    config = ShieldConfig(memory=CloudMemoryConfig(horizon=3.0) if remember else None)
    shield = ShieldedAdapter(Sideways(), config)
    shield.reset(_observation(wall))
    shield.adapt(_observation(wall), None, None)
    travelled = 0.0
    for _ in range(100):
        out, _ = shield.adapt(_observation(np.zeros((0, 3), np.float32)), None, None)
        travelled += shield.velocity[1] * 0.02
    if remember:
        assert out.v[1] < 0.05 and travelled < 0.5  # stopped short of the remembered wall
    else:
        assert out.v[1] == pytest.approx(0.4) and travelled > 0.6  # nothing seen: nothing filtered


def test_a_cloud_entirely_beyond_the_radius_leaves_an_empty_memory():
    memory = CloudMemory(CloudMemoryConfig(radius=1.0))
    far = np.array([[3.0, 0.0, 0.0], [0.0, -2.0, 0.5]])
    np.testing.assert_array_equal(memory.update(far, (0.0, 0.0, 0.0)), far)  # the current cloud: whole
    assert len(memory.update(np.zeros((0, 3)), (0.0, 0.0, 0.0))) == 0


def test_a_height_change_moves_the_remembered_points_the_other_way():
    memory = CloudMemory(CloudMemoryConfig())
    memory.update(np.array([[0.5, 0.0, 0.2]]), (0.0, 0.0, 0.0))
    out = memory.update(np.zeros((0, 3)), (0.0, 0.0, 0.0, -0.05))  # the pelvis went down 5 cm
    np.testing.assert_allclose(out, [[0.5, 0.0, 0.25]])
    with pytest.raises(ValueError, match="motion"):
        memory.update(np.zeros((0, 3)), (0.0, 0.0, 0.0, np.nan))


def test_packing_keeps_the_current_points_first_and_reserves_slots_for_the_memory():
    from recal.digit.cloud_memory import pack_cloud

    current = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    remembered = np.column_stack([np.zeros(6), np.arange(6.0), np.ones(6)])
    points, mask, kept = pack_cloud(current, remembered, 32, reserve=4)      # both fit: all of both
    assert mask.sum() == 16 and not points[~mask].any()
    np.testing.assert_array_equal(points[:10], current)
    np.testing.assert_array_equal(points[10:16], remembered)
    points, mask, kept = pack_cloud(current, remembered, 8, reserve=3)       # too many: 5 current + 3 remembered
    assert mask.all() and kept == 5
    assert (points[:5, 2] == 0).all() and (points[5:, 2] == 1).all()
    assert points[0, 0] == 0 and points[4, 0] == 9                     # thinned evenly, ends kept
    points, mask, kept = pack_cloud(current[:2], remembered, 8, reserve=3)   # a small current cloud leaves room
    assert mask.sum() == 8 and (points[2:, 2] == 1).all()
    points, mask, kept = pack_cloud(current, remembered[:0], 8, reserve=3)   # nothing remembered: current fills
    assert mask.all() and (points[:, 2] == 0).all()


def _sized_observation(points: np.ndarray, n: int = 16, yaw: float = 0.0) -> Observation:
    cloud = np.zeros((n, 3), dtype=np.float32)
    mask = np.zeros(n, dtype=bool)
    cloud[:len(points)], mask[:len(points)] = points, True
    quat = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    return Observation(Q0, np.zeros(20), np.zeros(3), quat, cloud, mask, np.zeros((3, HELD_OBJECT_DIM)),
                       np.zeros((37, 3)), np.zeros(37, dtype=bool))


def test_a_remembered_cloud_keeps_a_point_out_of_view_where_the_executed_commands_carried_it():
    from recal.digit.cloud_memory import RememberedCloud
    from recal.digit.odometry import CommandOdometry

    remembered = RememberedCloud(CloudMemoryConfig(voxel=0.001))
    reference = CommandOdometry()
    seen = remembered.observe(_sized_observation(np.array([[0.8, 0.3, 0.1]])))
    assert seen.points_mask.sum() == 1 and remembered.n_remembered == 0
    x = 0.8
    command = WBCCommand((0.4, 0.0), 0.0, 1.0, Q0[12:])
    for _ in range(25):                               # the point has left the (empty) current view
        remembered.executed(command)
        reference.executed(command.v, command.omega, command.eta)
        x -= reference.velocity[0] * 0.02
        seen = remembered.observe(_sized_observation(np.zeros((0, 3))))
    assert seen.points.shape == (16, 3) and seen.points_mask.sum() == 1 and remembered.n_remembered == 1
    np.testing.assert_allclose(seen.points[0], [x, 0.3, 0.1], atol=1e-6)
    assert x < 0.7                                    # it did move
    remembered.reset()
    assert remembered.observe(_sized_observation(np.zeros((0, 3)))).points_mask.sum() == 0


def test_one_point_per_cell_the_newest_ordered_by_cell():
    """The thinning the students were trained on: per voxel cell one point, a current one where
    the current cloud has one (its first), cells in (z, y, x) order, nothing beyond the radius or
    the horizon."""
    c = CloudMemoryConfig(voxel=0.05, radius=1.0, horizon=0.2)
    memory = CloudMemory(c)
    rng = np.random.default_rng(3)
    for step in range(40):
        current = rng.uniform([-1.2, -1.2, -0.5], [1.2, 1.2, 0.5], (300, 3))
        motion = (rng.normal(0.01, 0.01), rng.normal(0.0, 0.01), rng.normal(0.0, 0.05), rng.normal(0.0, 0.002))
        out = memory.update(current, motion)
        np.testing.assert_array_equal(out[: len(current)], current)
        cells = np.floor(memory.points / c.voxel).astype(np.int64)
        order = np.lexsort((cells[:, 0], cells[:, 1], cells[:, 2]))
        np.testing.assert_array_equal(order, np.arange(len(cells)))  # sorted by (z, y, x) cell
        assert len(np.unique(cells, axis=0)) == len(cells)  # one point per cell
        assert np.all(np.hypot(memory.points[:, 0], memory.points[:, 1]) <= c.radius)
        assert np.all(memory.age <= c.horizon + 1e-12)
        # every current point inside the radius is kept unless an earlier current point shares its cell
        inside = current[np.hypot(current[:, 0], current[:, 1]) <= c.radius]
        _, first = np.unique(np.floor(inside / c.voxel).astype(np.int64), axis=0, return_index=True)
        kept_now = memory.points[memory.age == 0.0]
        assert len(kept_now) == len(first)
        np.testing.assert_array_equal(np.sort(kept_now, axis=0), np.sort(inside[first], axis=0))
        # a remembered point survives only in a cell no current point took
        taken = {tuple(x) for x in np.floor(kept_now / c.voxel).astype(np.int64)}
        remembered = np.floor(memory.points[memory.age > 0.0] / c.voxel).astype(np.int64)
        assert not taken & {tuple(x) for x in remembered}
        if step > 5:
            assert len(remembered) > 0


def test_the_memory_radix_sort_is_numpys_stable_argsort():
    """The cell order (hence every packed cloud) is the stable sort's, for key ranges from
    one value to 62 bits (several radix passes)."""
    from recal.digit.cloud_memory import _stable_argsort

    rng = np.random.default_rng(0)
    for n, top in [(0, 1), (1, 5), (2, 1), (10, 3), (1000, 10), (6639, 400_000), (5000, 2**40), (3000, 2**62)]:
        key = rng.integers(0, top, n, dtype=np.int64)
        np.testing.assert_array_equal(_stable_argsort(key), np.argsort(key, kind="stable"))
