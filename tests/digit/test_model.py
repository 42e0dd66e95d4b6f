"""The one spec, emitted twice: Pinocchio and MuJoCo must be the same robot."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from recal.digit import (
    ACTUATED_JOINTS,
    QUERY_NAMES,
    SPEC,
    DigitKinematics,
    HeldBox,
    HeldObjects,
    joint_limits,
    load_mujoco,
    load_pinocchio,
    query_points,
    standing_configuration,
    urdf,
    WBCCommand,
)
from recal.digit.queries import BODY_KEYPOINTS, OBJECT_QUERY_SLICES, hand_poses
from recal.digit.simulator import DigitSimulator, Scene, build_model

FACTS_TOTAL_MASS = 47.925  # digit_v3_facts.md, section 3


def _held_everything(kin: DigitKinematics) -> HeldObjects:
    kin.update(standing_configuration())
    poses = hand_poses(kin)
    held = HeldObjects().attach_bimanual((poses["left_hand"], poses["right_hand"]), (0.12, None, 0.1))
    held = held.attach("left", HeldBox((0.05, 0.04, 0.03), (0.06, 0.01, -0.02), (0.9, 0.1, 0.3, 0.2)))
    return held.attach("right", HeldBox((0.07, 0.03, 0.05), (0.02, -0.03, 0.01), (0.8, -0.2, 0.1, 0.4)))


def _mujoco_base_frame(model, data, base_id):
    r = data.xmat[base_id].reshape(3, 3)
    p = data.xpos[base_id]
    return lambda x: (np.asarray(x) - p) @ r


def test_fk_of_every_body_and_all_queries_agree_between_pinocchio_and_mujoco():
    kin = DigitKinematics()
    held = _held_everything(kin)
    mj = build_model(Scene(floor=False), held)
    data = mujoco.MjData(mj)
    rng = np.random.default_rng(0)
    lo, hi = joint_limits()
    qadr = [mj.jnt_qposadr[mj.joint(n).id] for n in ACTUATED_JOINTS]
    base_adr = [mj.jnt_qposadr[mj.joint(n).id] for n in ("base_x", "base_y", "base_z", "base_yaw")]
    base_id = mj.body("base").id
    worst_body, worst_query = 0.0, 0.0
    for _ in range(200):
        q = rng.uniform(lo, hi)
        data.qpos[:] = 0
        data.qpos[qadr] = q
        data.qpos[base_adr] = rng.uniform([-3, -3, 0.8, -np.pi], [3, 3, 1.1, np.pi])
        for side in ("left", "right"):
            data.qpos[mj.jnt_qposadr[mj.joint(f"{side}_tarsus").id]] = -q[ACTUATED_JOINTS.index(f"{side}_knee")]
        mujoco.mj_kinematics(mj, data)
        to_base = _mujoco_base_frame(mj, data, base_id)
        kin.update(q)
        for body in SPEC.bodies:
            p_pin = kin.data.oMf[kin.model.getFrameId(body.name, pin.BODY)].translation
            worst_body = max(worst_body, np.abs(p_pin - to_base(data.xpos[mj.body(body.name).id])).max())
        points, mask = query_points(kin, q, held)
        assert mask.all()
        for k, name in enumerate(BODY_KEYPOINTS):
            worst_query = max(worst_query, np.abs(points[k] - to_base(data.site_xpos[mj.site(name).id])).max())
        signs = np.array([[sx, sy, sz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])
        for slot in ("bimanual", "left", "right"):
            g = mj.geom(f"held_{slot}").id
            corners = data.geom_xpos[g] + (signs * mj.geom_size[g]) @ data.geom_xmat[g].reshape(3, 3).T
            worst_query = max(worst_query, np.abs(points[OBJECT_QUERY_SLICES[slot]] - to_base(corners)).max())
    assert worst_body < 1e-6
    assert worst_query < 1e-6


def test_query_layout_has_37_names_and_masks_inactive_objects():
    assert len(QUERY_NAMES) == 37 and len(set(QUERY_NAMES)) == 37
    kin = DigitKinematics()
    q = standing_configuration()
    _, mask = query_points(kin, q, None)
    assert mask[:13].all() and not mask[13:].any()
    held = _held_everything(kin)
    _, mask = query_points(kin, q, held.detach("bimanual"))
    assert not mask[OBJECT_QUERY_SLICES["bimanual"]].any()
    assert mask[OBJECT_QUERY_SLICES["left"]].all() and mask[OBJECT_QUERY_SLICES["right"]].all()


def test_bimanual_box_sits_between_the_hands():
    kin = DigitKinematics()
    held = _held_everything(kin)
    points, _ = query_points(kin, standing_configuration(), held)
    hands = kin.hand_positions(standing_configuration())
    corners = points[OBJECT_QUERY_SLICES["bimanual"]]
    np.testing.assert_allclose(corners.mean(axis=0), hands.mean(axis=0), atol=1e-9)
    # sized so its sides touch both hand spheres (radius 0.03)
    width = corners[:, 1].max() - corners[:, 1].min()
    assert width == pytest.approx(abs(hands[0, 1] - hands[1, 1]) - 0.06, abs=1e-9)


def test_total_mass_matches_the_facts():
    model, _ = load_pinocchio()
    mj = load_mujoco()
    assert abs(sum(i.mass for i in model.inertias) - FACTS_TOTAL_MASS) < 1.0
    assert abs(mj.body_mass.sum() - FACTS_TOTAL_MASS) < 1.0


def test_joint_limits_are_equal_in_both_models():
    model, _ = load_pinocchio()
    mj = load_mujoco()
    kin = DigitKinematics()
    lo, hi = joint_limits()
    for k, name in enumerate(ACTUATED_JOINTS):
        rng = mj.jnt_range[mj.joint(name).id]
        assert rng[0] == pytest.approx(lo[k], abs=1e-12) and rng[1] == pytest.approx(hi[k], abs=1e-12)
        i = kin.pin_index[k]
        assert model.lowerPositionLimit[i] == pytest.approx(lo[k], abs=1e-12)
        assert model.upperPositionLimit[i] == pytest.approx(hi[k], abs=1e-12)


def test_standing_pose_puts_pelvis_at_one_metre_with_both_feet_on_the_floor():
    sim = DigitSimulator(Scene())
    kin = sim.kin
    kin.update(standing_configuration())
    signs = np.array([[sx, sy, sz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)])
    for side in ("left", "right"):
        g = sim.model.geom(f"{side}_foot").id
        corners = sim.data.geom_xpos[g] + (signs * sim.model.geom_size[g]) @ sim.data.geom_xmat[g].reshape(3, 3).T
        assert abs(corners[:, 2].min()) < 0.005  # lowest sole corner within 5 mm of the floor
    stand = WBCCommand((0, 0), 0.0, 1.0, standing_configuration()[12:])
    for _ in range(50):  # one second of standing
        result = sim.step(stand)
    assert abs(sim.state().base_pose[2] - 1.00) < 0.02
    touching = {c.robot_geom for c in result.foot_contacts}
    assert touching == {"left_foot", "right_foot"}
    assert not result.collisions


def test_emitted_urdf_reloads_with_the_same_collision_volume():
    """The URDF writes each capsule as cylinder + 2 spheres: the same distances to any point."""
    import coal

    model, geom = load_pinocchio()
    urdf_geom = pin.buildGeomFromUrdfString(model, urdf(), pin.COLLISION)
    data = model.createData()
    q = standing_configuration()
    pin.framesForwardKinematics(model, data, DigitKinematics().to_pinocchio(q))
    gd, ud = geom.createData(), urdf_geom.createData()
    pin.updateGeometryPlacements(model, data, geom, gd)
    pin.updateGeometryPlacements(model, data, urdf_geom, ud)
    rng = np.random.default_rng(1)
    probe = coal.Sphere(1e-9)
    for p in rng.uniform([-0.5, -0.5, -1.0], [0.5, 0.5, 0.6], size=(40, 3)):
        tf = coal.Transform3s(np.eye(3), p)
        d_spec = min(_dist(obj, gd.oMg[k], probe, tf) for k, obj in enumerate(geom.geometryObjects))
        d_urdf = min(_dist(obj, ud.oMg[k], probe, tf) for k, obj in enumerate(urdf_geom.geometryObjects))
        assert d_spec == pytest.approx(d_urdf, abs=1e-6)


def _dist(obj, placement, probe, tf):
    import coal

    res = coal.DistanceResult()
    coal.distance(obj.geometry, placement, probe, tf, coal.DistanceRequest(), res)
    return res.min_distance
