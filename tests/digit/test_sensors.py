"""Tests of the egocentric depth sensors on small hand-built MuJoCo scenes.

Every scene has a floor plane (group 2), a "base" body (the pelvis, 1 m above the floor by
default) carrying robot geoms (group 1) and a held box (group 3) where the camera rays pass,
and obstacle boxes (group 0). Obstacles are given in the base frame and placed in the world
through the base pose, so one relative scene can be built at any base pose.
"""

from __future__ import annotations

import math
from dataclasses import replace

import mujoco
import numpy as np
import pytest

from recal.digit.bench import benchmark_sensing
from recal.digit.sensors import (
    CHEST_CAMERA,
    PELVIS_CAMERA,
    CameraMount,
    EgocentricSensors,
    PointCloud,
    SensorConfig,
    pixel_directions,
)

# (centre in the base frame, half-extents) [m]. The torso encloses the chest camera (at
# x = 0.10), so every chest ray starts inside a robot geom; the arms, thigh and held box
# stand in front of the cameras.
TORSO = ((0.0, 0.0, 0.25), (0.11, 0.09, 0.25))
LIMBS = [
    ((0.35, 0.15, 0.2), (0.04, 0.04, 0.15)),  # left forearm, in front of the chest camera
    ((0.35, -0.15, 0.2), (0.04, 0.04, 0.15)),  # right forearm
    ((0.2, 0.0, -0.3), (0.05, 0.15, 0.2)),  # thighs, in front of the pelvis camera
]
ROBOT_BOXES = [TORSO, *LIMBS]
HELD_BOXES = [((0.55, 0.0, 0.1), (0.1, 0.15, 0.1))]
WALL = ((1.2, 0.0, -0.2), (0.2, 0.6, 0.6))  # world z 0.2 .. 1.4, 1 m ahead
CRATE_ON_FLOOR = ((0.9, -0.5, -0.75), (0.15, 0.15, 0.25))  # world z 0 .. 0.5


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def make_scene(
    obstacles=(WALL,),
    robot=True,
    held=True,
    robot_boxes=ROBOT_BOXES,
    base_pos=(0.0, 0.0, 1.0),
    base_yaw=0.0,
) -> tuple[mujoco.MjModel, mujoco.MjData]:
    rot = yaw_matrix(base_yaw)
    quat = f"{math.cos(base_yaw / 2)} 0 0 {math.sin(base_yaw / 2)}"

    def box(name, centre, half, group, frame_rot=None, frame_pos=None):
        c = np.asarray(centre, dtype=float)
        if frame_rot is not None:
            c = np.asarray(frame_pos, dtype=float) + frame_rot @ c
            q = f' quat="{quat}"'
        else:
            q = ""
        return (
            f'<geom name="{name}" type="box" group="{group}" pos="{c[0]:.17g} {c[1]:.17g} {c[2]:.17g}"{q} '
            f'size="{half[0]} {half[1]} {half[2]}"/>'
        )

    world = [box(f"obstacle{i}", c, h, 0, rot, base_pos) for i, (c, h) in enumerate(obstacles)]
    body = []
    if robot:
        body += [box(f"robot{i}", c, h, 1) for i, (c, h) in enumerate(robot_boxes)]
    if held:
        body += [box(f"held{i}", c, h, 3) for i, (c, h) in enumerate(HELD_BOXES)]
    if not body:  # a body needs something; a site does not take part in ray casting
        body = ['<site name="marker"/>']
    xml = f"""<mujoco>
  <worldbody>
    <geom name="floor" type="plane" group="2" size="20 20 0.1"/>
    {"".join(world)}
    <body name="base" pos="{base_pos[0]!r} {base_pos[1]!r} {base_pos[2]!r}" quat="{quat}">
      {"".join(body)}
    </body>
  </worldbody>
</mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def box_sdf(points: np.ndarray, centre, half) -> np.ndarray:
    """Signed distance of base-frame points to an axis-aligned (in the base frame) box."""
    q = np.abs(np.asarray(points, dtype=float) - np.asarray(centre)) - np.asarray(half)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def valid_points(cloud: PointCloud) -> np.ndarray:
    return cloud.points[cloud.mask].astype(float)


def sense(config=None, rng_seed=0, **scene):
    model, data = make_scene(**scene)
    return EgocentricSensors(model, config).sense(data, np.random.default_rng(rng_seed))


# Far more points than hits, so the cloud holds every valid hit.
ALL_HITS = SensorConfig(n_points=20000)


def test_box_in_front_produces_points_on_its_faces():
    cloud = sense(ALL_HITS)
    pts = valid_points(cloud)
    assert cloud.n_valid > 300
    assert np.abs(box_sdf(pts, *WALL)).max() < 1e-4
    # The front face (x = 1.0) is what the cameras see first.
    assert np.mean(np.abs(pts[:, 0] - 1.0) < 1e-4) > 0.9


def test_noisy_points_stay_within_three_sigma_and_noise_grows_with_range():
    near = ((1.0, 0.0, -0.2), (0.05, 0.3, 0.3))
    far = ((3.0, 0.8, -0.6), (0.05, 0.6, 0.4))  # world z 0 .. 0.8
    config = SensorConfig(mounts=(CHEST_CAMERA,), n_points=20000, noise_std=0.002, noise_std_per_m2=0.004)
    cloud = sense(config, obstacles=(near, far), robot=False, held=False)
    pts = valid_points(cloud)
    r = np.linalg.norm(pts - np.array(CHEST_CAMERA.position), axis=1)
    sigma = config.noise_std + config.noise_std_per_m2 * r**2
    residual = np.minimum(np.abs(box_sdf(pts, *near)), np.abs(box_sdf(pts, *far)))
    # Noise moves a point along its ray, so its distance to the surface is at most |noise|.
    assert np.mean(residual <= 3.0 * sigma) > 0.99
    assert residual.max() <= 5.0 * sigma.max()
    on_near, on_far = r < 1.5, r > 2.5
    assert on_near.sum() > 50 and on_far.sum() > 50
    # sigma(1 m) = 6 mm, sigma(3.2 m) = 43 mm: the noise is there and grows with range.
    assert residual[on_near].mean() > 0.3 * config.noise_std
    assert residual[on_far].std() > 3.0 * residual[on_near].std()


def test_cloud_has_no_points_on_robot_held_object_or_floor():
    obstacles = (WALL, CRATE_ON_FLOOR)
    cloud = sense(ALL_HITS, obstacles=obstacles)
    pts = valid_points(cloud)
    assert cloud.n_valid > 300
    for centre, half in ROBOT_BOXES + HELD_BOXES:
        assert box_sdf(pts, centre, half).min() > 1e-3
    z_world = pts[:, 2] + 1.0
    assert z_world.min() >= ALL_HITS.floor_height
    on_obstacle = np.min([np.abs(box_sdf(pts, c, h)) for c, h in obstacles], axis=0)
    assert on_obstacle.max() < 1e-4
    # The crate touches the floor; its visible faces still give points above the threshold.
    assert (np.abs(box_sdf(pts, *CRATE_ON_FLOOR)) < 1e-4).sum() > 20


def test_scene_geoms_are_in_view_when_their_groups_are_enabled():
    # Guards the exclusion tests: the robot, held object and floor really are where the rays
    # pass, so their absence from the cloud is the filter's doing.
    every_group = SensorConfig(n_points=20000, obstacle_groups=(0, 1, 2, 3), floor_height=-1.0, min_range=0.0)
    pts = valid_points(sense(every_group))
    # The chest camera starts inside the torso: its rays leave through the torso's front face.
    assert (np.abs(pts[:, 0] - (TORSO[0][0] + TORSO[1][0])) < 1e-4).sum() > 1000
    assert (np.abs(box_sdf(pts, *LIMBS[2])) < 1e-4).sum() > 10  # thighs
    assert (np.abs(pts[:, 2] + 1.0) < 1e-4).sum() > 100  # floor at world z = 0
    # Without the torso in the way, the chest camera sees the forearms and the held box.
    pts = valid_points(sense(every_group, robot_boxes=LIMBS))
    for centre, half in LIMBS + HELD_BOXES:
        assert (np.abs(box_sdf(pts, centre, half)) < 1e-4).sum() > 10


def test_robot_between_camera_and_box_does_not_hide_the_box():
    with_robot = sense(ALL_HITS, robot=True, held=True)
    without_robot = sense(ALL_HITS, robot=False, held=False)
    assert with_robot.n_valid == without_robot.n_valid > 300
    np.testing.assert_array_equal(with_robot.mask, without_robot.mask)
    np.testing.assert_allclose(with_robot.points, without_robot.points, atol=1e-6)
    # The forearms and the held box do stand in front of the wall: casting against them
    # (torso left out, it would block the whole chest camera) hides much of it.
    blocked = sense(SensorConfig(n_points=20000, obstacle_groups=(0, 1, 3)), robot_boxes=LIMBS)
    on_wall = np.abs(box_sdf(valid_points(blocked), *WALL)) < 1e-4
    assert on_wall.sum() < with_robot.n_valid - 100


def test_cloud_in_base_frame_is_unchanged_when_base_moves_and_yaws():
    config = SensorConfig(n_points=512, noise_std=0.005, dropout=0.1)
    obstacles = (WALL, CRATE_ON_FLOOR)
    home = sense(config, rng_seed=3, obstacles=obstacles)
    moved = sense(config, rng_seed=3, obstacles=obstacles, base_pos=(1.3, -0.7, 1.0), base_yaw=0.9)
    assert home.n_valid == moved.n_valid > config.n_points  # subsampling is exercised too
    np.testing.assert_array_equal(home.mask, moved.mask)
    np.testing.assert_allclose(home.points, moved.points, atol=1e-5)


def test_same_seed_gives_identical_cloud_and_another_seed_does_not():
    config = SensorConfig(n_points=512, noise_std=0.005, dropout=0.2)
    model, data = make_scene(obstacles=(WALL, CRATE_ON_FLOOR))
    sensors = EgocentricSensors(model, config)
    a = sensors.sense(data, np.random.default_rng(7))
    b = sensors.sense(data, np.random.default_rng(7))
    c = sensors.sense(data, np.random.default_rng(8))
    assert a.n_valid == b.n_valid
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.mask, b.mask)
    assert not np.array_equal(a.points, c.points)


def test_dropout_reduces_n_valid_by_its_probability():
    clean = sense(ALL_HITS)
    dropped = sense(SensorConfig(n_points=20000, dropout=0.5))
    assert 0.4 < dropped.n_valid / clean.n_valid < 0.6
    assert dropped.mask.sum() == dropped.n_valid


def test_more_hits_than_n_points_are_subsampled_without_replacement():
    full = valid_points(sense(ALL_HITS))
    small = sense(SensorConfig(n_points=256))
    assert small.n_valid == full.shape[0] > 256
    assert small.mask.all()
    pts = small.points.astype(float)
    assert np.unique(pts, axis=0).shape[0] == 256
    # Every kept point is one of the hits.
    nearest = np.min(np.linalg.norm(pts[:, None, :] - full[None, :, :], axis=2), axis=1)
    assert nearest.max() < 1e-6


def test_fewer_hits_than_n_points_are_padded_with_masked_zeros():
    cloud = sense(SensorConfig(n_points=4096))
    assert cloud.points.shape == (4096, 3) and cloud.points.dtype == np.float32
    assert cloud.mask.shape == (4096,) and cloud.mask.dtype == bool
    assert 0 < cloud.n_valid < 4096
    assert cloud.mask.sum() == cloud.n_valid
    assert cloud.mask[: cloud.n_valid].all()
    assert not cloud.points[~cloud.mask].any()


def test_empty_scene_gives_all_false_mask_and_zeros():
    cloud = sense(obstacles=())
    assert cloud.n_valid == 0
    assert cloud.points.shape == (1024, 3) and cloud.points.dtype == np.float32
    assert not cloud.mask.any()
    assert not cloud.points.any()
    assert np.isfinite(cloud.points).all()


def test_hits_outside_the_range_limits_are_dropped():
    assert sense(ALL_HITS).n_valid > 0
    assert sense(SensorConfig(n_points=20000, max_range=0.8)).n_valid == 0
    # A wall 5 cm in front of the pelvis camera: too close for a depth sensor.
    close = ((0.22, 0.0, 0.0), (0.05, 2.0, 0.5))
    cloud = sense(SensorConfig(mounts=(PELVIS_CAMERA,), n_points=20000, min_range=0.3), obstacles=(close,), robot=False)
    assert cloud.n_valid == 0


@pytest.mark.parametrize(("config", "top"), [(SensorConfig(height=256, n_points=100000), 1.38),
                                              (replace(SensorConfig.legacy(), height=256, n_points=100000), 1.7)])
def test_the_mounts_see_from_the_floor_up_two_metres_ahead(config, top):
    # A thin post 2 m ahead, sampled with a tall image to resolve the vertical coverage: from the
    # floor to 1.38 m with the chest camera 30 deg down (nothing in the scenes but shelves standing
    # on the floor is higher than 1.25 m), to 1.7 m with the legacy rig's 20 deg.
    post = ((2.05, 0.0, 0.0), (0.05, 0.05, 1.0))  # world z 0 .. 2
    z_world = np.sort(valid_points(sense(config, obstacles=(post,), robot=False, held=False))[:, 2] + 1.0)
    assert z_world[0] < 0.05 and top < z_world[-1] < top + 0.1
    assert np.diff(z_world).max() < 0.03  # the two fields of view overlap: no gap


def test_pixel_directions_span_the_field_of_view():
    dirs = pixel_directions(48, 32, math.radians(87.0), math.radians(58.0))
    assert dirs.shape == (48 * 32, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    yaw = np.degrees(np.arctan2(dirs[:, 1], dirs[:, 0]))
    pitch = np.degrees(np.arctan2(dirs[:, 2], dirs[:, 0]))
    # Pixel centres lie half a pixel inside the edges of 87 x 58 degrees.
    assert 42.0 < yaw.max() < 43.5 and -43.5 < yaw.min() < -42.0
    assert 28.0 < pitch.max() < 29.0 and -29.0 < pitch.min() < -28.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_points": 0}, "n_points"),
        ({"width": 0}, "width"),
        ({"height": 2.5}, "height"),
        ({"fov_horizontal": math.pi}, "fov_horizontal"),
        ({"fov_vertical": float("nan")}, "fov_vertical"),
        ({"min_range": -0.1}, "min_range"),
        ({"max_range": 0.05}, "max_range"),
        ({"floor_height": float("inf")}, "floor_height"),
        ({"noise_std": -1e-3}, "noise_std"),
        ({"noise_std_per_m2": float("nan")}, "noise_std_per_m2"),
        ({"dropout": 1.0}, "dropout"),
        ({"obstacle_groups": (6,)}, "obstacle_groups"),
        ({"obstacle_groups": ()}, "obstacle_groups"),
        ({"mounts": ()}, "mounts"),
        ({"base_body": ""}, "base_body"),
    ],
)
def test_bad_config_raises_value_error_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"\b{field}\b"):
        SensorConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"position": (0.1, 0.0)}, "position"),
        ({"position": (0.1, float("nan"), 0.0)}, "position"),
        ({"pitch_down": 2.0}, "pitch_down"),
    ],
)
def test_bad_camera_mount_raises_value_error_naming_the_field(kwargs, field):
    args = {"name": "cam", "position": (0.1, 0.0, 0.4), "pitch_down": 0.3} | kwargs
    with pytest.raises(ValueError, match=rf"\b{field}\b"):
        CameraMount(**args)


def test_missing_base_body_and_non_finite_pose_raise_value_error():
    model, data = make_scene()
    with pytest.raises(ValueError, match="base_body"):
        EgocentricSensors(model, SensorConfig(base_body="pelvis"))
    sensors = EgocentricSensors(model)
    data.xpos[sensors._base_id, 0] = np.nan
    with pytest.raises(ValueError, match="xpos"):
        sensors.sense(data, np.random.default_rng(0))


def test_benchmark_reports_percentiles():
    result = benchmark_sensing(n_calls=5)
    assert 0.0 < result["sense_ms_p50"] <= result["sense_ms_p99"]
    assert result["n_rays"] == 2 * 48 * 32
    assert result["n_valid_mean"] > 0


def test_a_chest_camera_tilted_30_deg_closes_the_band_at_a_shelf_front():
    # A shelf board edge 0.38 m ahead, 4 cm tall at +0.05 m in the base frame: between the
    # chest camera's lower edge (49 deg down at 20 deg tilt) and the pelvis camera's upper one.
    board = ((0.40, 0.0, 0.05), (0.02, 0.3, 0.02))
    config = SensorConfig(height=128, n_points=100000)
    seen = {pitch: len(valid_points(sense(config.with_chest_pitch(pitch), obstacles=(board,), robot=False, held=False)))
            for pitch in (20.0, 30.0)}
    assert seen[20.0] == 0 and seen[30.0] > 50
    assert config.with_chest_pitch(30.0).chest_pitch == pytest.approx(30.0)
    assert SensorConfig.from_dict(config.with_chest_pitch(30.0).to_dict()) == config.with_chest_pitch(30.0)
    assert SensorConfig().chest_pitch == pytest.approx(30.0)  # the default rig
    legacy = {k: v for k, v in SensorConfig().to_dict().items() if k != "mounts"}  # manifests before the mounts
    assert SensorConfig.from_dict(legacy) == SensorConfig.legacy() == SensorConfig().with_chest_pitch(20.0)
    assert SensorConfig.from_dict(None).chest_pitch == pytest.approx(20.0)  # a checkpoint without sensors
    assert SensorConfig.from_dict(SensorConfig.legacy().to_dict()) == SensorConfig.legacy()
    with pytest.raises(ValueError, match="chest_pitch"):
        SensorConfig().with_chest_pitch(float("nan"))
    with pytest.raises(ValueError, match="chest_pitch"):
        SensorConfig(mounts=(PELVIS_CAMERA,)).with_chest_pitch(30.0)
