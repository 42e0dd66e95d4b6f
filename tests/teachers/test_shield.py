"""ShieldedAdapter: a command into a perceived wall is slowed before it; no cloud, no change."""

from dataclasses import replace

import numpy as np
import pytest

from recal.digit import Observation, WBCCommand, standing_configuration
from recal.digit.adapters import AdapterInfo
from recal.digit.types import HELD_OBJECT_DIM
from recal.teachers.shield import ShieldConfig, ShieldedAdapter
from recal.safety import EndEffectorFilterConfig

Q0 = standing_configuration()


class Constant:
    """An inner adapter that always proposes the same forward command."""

    def __init__(self, vx=0.8, omega=0.0):
        self.cmd = WBCCommand((vx, 0.0), omega, 1.0, Q0[12:])
        self.resets = 0

    def reset(self, observation):
        self.resets += 1

    def adapt(self, observation, command, privileged):
        return self.cmd, AdapterInfo()


def wall(x, y=(-0.8, 0.8), z=(-0.9, 0.8), step=0.05):
    """Points of a wall facing the robot at distance x [m] ahead (base frame)."""
    ys, zs = np.arange(y[0], y[1] + 1e-9, step), np.arange(z[0], z[1] + 1e-9, step)
    yy, zz = np.meshgrid(ys, zs)
    return np.stack([np.full(yy.size, x), yy.ravel(), zz.ravel()], axis=1).astype(np.float32)


def observation(points=None):
    points = np.zeros((0, 3), np.float32) if points is None else points
    return Observation(Q0, np.zeros(20), np.zeros(3), (1.0, 0.0, 0.0, 0.0), points, np.ones(len(points), bool),
                       np.zeros((3, HELD_OBJECT_DIM)), np.zeros((37, 3)), np.zeros(37, bool))


def test_command_into_a_wall_is_slowed_and_stops_before_it():
    shield = ShieldedAdapter(Constant(vx=0.8))
    cloud = wall(1.5)
    shield.reset(observation(cloud))
    travelled, speeds, barriers = 0.0, [], []
    for _ in range(200):
        obs = observation(cloud - np.float32([travelled, 0.0, 0.0]))
        out, info = shield.adapt(obs, None, None)
        assert info.feasible is True and isinstance(info.inner, AdapterInfo) and info.proposed is shield.inner.cmd
        speeds.append(out.v[0])
        if info.base_result is not None:
            barriers.append(info.base_result.min_barrier)
        # The WBC's lagged velocity (the shield's own tracking model) moves the robot.
        travelled += shield.velocity[0] * 0.02
    assert speeds[0] == pytest.approx(0.8)                       # far away: unchanged
    assert min(speeds) < 0.05 and speeds[-1] < 0.05              # braked to a stop
    assert min(barriers) > -1e-3                                 # never closer than d_min
    front = 1.5 - travelled
    assert 0.1 < front < 0.5                                     # stopped before the wall, near it


def test_no_points_passes_the_command_unchanged():
    inner = Constant(vx=1.7, omega=0.3)   # even outside the WBC envelope: nothing perceived, nothing filtered
    shield = ShieldedAdapter(inner)
    obs = observation()
    shield.reset(obs)
    assert inner.resets == 1
    out, info = shield.adapt(obs, None, None)
    np.testing.assert_array_equal(out.as_vector(), inner.cmd.as_vector())
    assert info.feasible is True and info.base_result is None


def test_far_points_pass_the_command_unchanged():
    shield = ShieldedAdapter(Constant(vx=0.5, omega=0.2))
    obs = observation(wall(3.0))
    shield.reset(obs)
    out, info = shield.adapt(obs, None, None)
    np.testing.assert_allclose(out.as_vector(), shield.inner.cmd.as_vector())
    assert info.feasible is True


def test_nan_points_are_ignored():
    clean = wall(0.3)
    bad = np.full((7, 3), np.nan, np.float32)
    bad[0] = (0.2, 0.0, np.inf)
    dirty = np.concatenate([clean, bad])
    held = np.zeros((3, HELD_OBJECT_DIM))
    a, b = ShieldedAdapter(Constant()), ShieldedAdapter(Constant())
    a.reset(observation(clean))
    b.reset(observation(clean))
    cmd = a.inner.cmd
    out_a, _ = a.shield(cmd, Q0, clean, None, held)
    out_b, info_b = b.shield(cmd, Q0, dirty, None, held)
    assert info_b.n_ignored_points == 7
    np.testing.assert_allclose(out_a.as_vector(), out_b.as_vector(), atol=1e-9)
    assert out_a.v[0] < cmd.v[0] - 0.1                           # the wall itself does slow it
    masked = np.ones(len(dirty), bool)
    masked[len(clean):] = False                                  # masked-out NaN rows: dropped, not counted
    out_c, info_c = b.shield(cmd, Q0, dirty, masked, held)
    assert info_c.n_ignored_points == 0 and np.isfinite(out_c.as_vector()).all()


def test_boxed_in_is_reported_infeasible_with_a_finite_command():
    shield = ShieldedAdapter(Constant(vx=0.5))
    ring = np.concatenate([wall(0.12), wall(-0.2), wall(0.0, y=(0.3, 0.3)), wall(0.0, y=(-0.3, -0.3))])
    ring = np.concatenate([ring, ring[:, [1, 0, 2]]])
    obs = observation(ring.astype(np.float32))
    shield.reset(obs)
    out, info = shield.adapt(obs, None, None)
    assert info.feasible is False
    assert np.isfinite(out.as_vector()).all()


def test_arm_filter_option_moves_the_arm_targets_and_stays_feasible():
    shield = ShieldedAdapter(Constant(vx=0.0), ShieldConfig(arms=EndEffectorFilterConfig(dt=0.02)))
    obs = observation(wall(2.0))
    shield.reset(obs)
    out, info = shield.adapt(obs, None, None)
    assert info.arm_result is not None and info.feasible is True
    np.testing.assert_allclose(out.u, Q0[12:], atol=1e-3)         # targets = current arms: no motion


class Crouch(Constant):
    """Proposes standing still with the arms held, the pelvis lowered to ``eta``."""

    def __init__(self, eta):
        super().__init__(vx=0.0)
        self.cmd = WBCCommand((0.0, 0.0), 0.0, eta, Q0[12:])


def test_arm_filter_stops_a_crouch_above_a_table_under_the_hands():
    from recal.digit import DigitKinematics

    hands = DigitKinematics().hand_positions(Q0)
    gap = 0.10  # table top this far below the lower hand [m]
    # two patches under the hands, clear of the legs
    xs, ys = np.meshgrid(np.arange(0.04, 0.32, 0.02), np.arange(0.26, 0.44, 0.02))
    patch = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, hands[:, 2].min() - gap)], axis=1)
    table = np.concatenate([patch, patch * [1.0, -1.0, 1.0]])
    config = ShieldConfig(arms=EndEffectorFilterConfig(dt=0.02))
    shield = ShieldedAdapter(Crouch(eta=0.80), config)
    shield.reset(observation(table.astype(np.float32)))
    heights, barriers = [], []
    for _ in range(75):  # 1.5 s: the WBC could lower the pelvis by 0.2 m (0.25 m/s) meanwhile
        # the table is fixed in the world: it rises in the base frame as the pelvis goes down
        seen = table + np.array([0.0, 0.0, config.start_height - shield.height])
        out, info = shield.adapt(observation(seen.astype(np.float32)), None, None)
        # both filters keep the same clearance: the base has nothing to undo and stands still
        assert info.feasible is True
        np.testing.assert_array_equal(out.v, [0.0, 0.0])
        assert out.omega == 0.0
        heights.append(shield.height)
        # the exact clearance of the arms, hands and boxes at this step's pose and height
        barriers.append(info.arm_result.min_barrier)
        assert out.eta == pytest.approx(shield.height)   # the height sent is the one the WBC reaches
    drop = config.start_height - min(heights)
    assert drop > 0.02                                   # it did crouch toward the table ...
    assert min(barriers) > -1e-3                         # ... and nothing came closer than d_min
    assert min(barriers) < 0.01                          # (it got there: the barrier was binding)
    assert drop < 0.2 - 1e-3                             # the full 0.2 m the WBC could do was not taken


def test_held_boxes_are_protected_grown_by_the_held_inflation():
    from recal.digit.held_objects import HeldBox, HeldObjects

    held = HeldObjects().attach("right", HeldBox.in_hand((0.05, 0.04, 0.03), reach=0.05)).array()
    obs = replace(observation(wall(1.0)), held_objects=held)
    for inflation in (0.0, 0.01):
        config = ShieldConfig(arms=EndEffectorFilterConfig(), held_inflation=inflation)
        shield = ShieldedAdapter(Constant(), config)
        shield.reset(obs)
        for geometry in (shield.base_filter.geometry, shield.arm_filter.geometry):
            (box,) = [s for s in geometry.specs if s.held]
            np.testing.assert_allclose(box.size, np.array([0.05, 0.04, 0.03]) + inflation)


def test_floor_columns_stand_below_what_is_seen_at_leg_height_only():
    from recal.teachers.shield import FloorColumns

    columns = FloorColumns(source=(0.3, 1.3), levels=(0.05, 0.15), cell=0.05)
    floor = -1.0                                              # pelvis 1 m above the floor
    points = np.array([[0.51, 0.01, -0.5],                    # a crate top, 0.5 m up ...
                       [0.52, 0.02, -0.5],                    # ... the same 5 cm cell: one column
                       [0.61, 0.01, -0.5],                    # the next cell: a second column
                       [0.40, 0.30, 0.5],                     # 1.5 m up: above the source band
                       [0.40, -0.3, -0.8]])                   # 0.2 m up: already at leg height
    out = columns(points, floor)
    np.testing.assert_array_equal(out[:5], points)            # the cloud itself is kept, first
    added = out[5:]
    assert len(added) == 2 * 2                                # two cells x two levels
    np.testing.assert_allclose(np.sort(np.unique(added[:, 2])), [floor + 0.05, floor + 0.15])
    np.testing.assert_allclose(np.unique(added[:, 0]), [0.51, 0.61])
    assert np.all(np.abs(added[:, 1] - 0.01) < 1e-12)
    assert len(columns(points[3:], floor)) == 2               # nothing in the band: nothing added
    with pytest.raises(ValueError, match="source"):
        FloorColumns(source=(0.5, 0.2))
    with pytest.raises(ValueError, match="levels"):
        FloorColumns(levels=(np.nan,))


@pytest.mark.parametrize("columns", [True, False])
def test_a_crate_seen_only_from_above_keeps_the_feet_out_of_it_with_the_columns(columns):
    import coal

    from recal.digit import DigitKinematics
    from recal.digit.collision import protected_geometry
    from recal.teachers.shield import FloorColumns
    from recal.safety import PrimitiveObstacles, compute_distances

    # a crate 0.4 m high, its front face 0.45 m ahead: only its top is in the cloud (a forward
    # camera above it sees the top; the face toward the robot is the floor camera's blind band)
    front, depth, half_width, top = 0.45, 0.4, 0.3, 0.4
    xs, ys = np.meshgrid(np.arange(front, front + depth + 1e-9, 0.02), np.arange(-half_width, half_width + 1e-9, 0.02))
    lid = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, top - 1.0)], axis=1)
    config = ShieldConfig(columns=FloorColumns() if columns else None, memory=None)
    shield = ShieldedAdapter(Constant(vx=0.5), config)
    shield.reset(observation(lid.astype(np.float32)))
    kin = DigitKinematics()
    geometry = protected_geometry(None, model_and_geometry=(kin.model, kin.geometry))
    geometry.update(kin.to_pinocchio(Q0), jacobians=False)
    travelled, clearance = 0.0, []
    for _ in range(150):
        crate = PrimitiveObstacles([coal.Box(depth, 2 * half_width, top)],
                                   [np.array([front + 0.5 * depth - travelled, 0.0, 0.5 * top - 1.0])])
        pairs = compute_distances(geometry, crate, None, 1.0)
        clearance.append(pairs.distance.min() if len(pairs) else 1.0)
        out, info = shield.adapt(observation((lid - [travelled, 0.0, 0.0]).astype(np.float32)), None, None)
        travelled += shield.velocity[0] * 0.02
    if columns:
        assert min(clearance) > 0.0                           # the feet never reached the unseen face
        assert min(clearance) < 0.1                           # (it walked up to it)
    else:
        assert min(clearance) < 0.0                           # the lid alone lets the toes into it
