"""Protecting a robot from its description: ``ProtectedGeometry.from_mjcf`` / ``from_urdf``
enclose every collision object (mesh, cylinder, primitive) and lock a free joint, per-link
overrides change what is protected, and an SRDF's ``disable_collisions`` removes self pairs."""

from __future__ import annotations

import coal
import numpy as np
import pinocchio as pin
import pytest

from recal.safety import ProtectedGeometry
from recal.safety.enclosing import LinkOverride, _inside
from recal.safety.self_collision import SelfCollisionPairs

ARM_MJCF = """<mujoco model="two_link">
  <asset><mesh name="fist" file="fist.obj"/></asset>
  <worldbody>
    <body name="base" pos="0 0 1">
      <freejoint/>
      <geom name="torso" type="box" size="0.1 0.15 0.2"/>
      <body name="upper" pos="0 0.2 0.1">
        <joint name="shoulder" type="hinge" axis="0 1 0"/>
        <geom name="upper_geom" type="cylinder" fromto="0 0 0 0.3 0 0" size="0.04"/>
        <body name="lower" pos="0.3 0 0">
          <joint name="elbow" type="hinge" axis="0 1 0"/>
          <geom name="lower_geom" type="capsule" fromto="0 0 0 0.25 0 0" size="0.035"/>
          <geom name="fist_geom" type="mesh" mesh="fist" pos="0.3 0 0" euler="0.3 0.2 0.1"/>
        </body>
      </body>
    </body>
  </worldbody>
</mujoco>
"""
FIST = np.array([(x * 0.04, y * 0.03, z * 0.05) for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
FIST_FACES = [(1, 2, 4), (1, 4, 3), (5, 7, 8), (5, 8, 6), (1, 5, 6), (1, 6, 2), (3, 4, 8), (3, 8, 7), (1, 3, 7),
              (1, 7, 5), (2, 6, 8), (2, 8, 4)]


@pytest.fixture()
def arm_mjcf(tmp_path):
    (tmp_path / "fist.obj").write_text("".join(f"v {a} {b} {c}\n" for a, b, c in FIST)
                                       + "".join(f"f {a} {b} {c}\n" for a, b, c in FIST_FACES))
    path = tmp_path / "arm.xml"
    path.write_text(ARM_MJCF)
    return path


def _cylinder_surface(radius: float, half_length: float, n: int = 64) -> np.ndarray:
    """Points on a z-axis cylinder's rims (where an enclosing capsule is tightest)."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    rim = np.column_stack([radius * np.cos(a), radius * np.sin(a)])
    return np.vstack([np.column_stack([rim, np.full(n, z)]) for z in (-half_length, half_length)])


def test_mjcf_free_joint_locked_and_every_geom_enclosed(arm_mjcf):
    geo = ProtectedGeometry.from_mjcf(arm_mjcf)
    model = geo.model
    assert model.nq == 2 and [model.names[j] for j in range(1, model.njoints)] == ["shoulder", "elbow"]
    geo.update(pin.neutral(model), jacobians=False)
    np.testing.assert_allclose(geo.positions[geo.index("torso")], 0.0, atol=1e-12)  # the root body is the base
    report = {r.name: r for r in geo.fit_report}
    assert {n: (r.source, r.kind) for n, r in report.items()} == {
        "torso": ("box", "box"), "upper_geom": ("cylinder", "capsule"), "lower_geom": ("capsule", "capsule"),
        "fist_geom": ("mesh", "box")}
    assert report["torso"].overhead == pytest.approx(0.0) and report["lower_geom"].overhead == pytest.approx(0.0)

    source_model = pin.buildModelFromMJCF(str(arm_mjcf))
    source = pin.buildGeomFromMJCF(source_model, str(arm_mjcf), pin.COLLISION)
    objects = {g.name: g for g in source.geometryObjects}
    for name, points in (("fist_geom", FIST), ("upper_geom", _cylinder_surface(0.04, 0.15))):
        g = objects[name]
        in_joint = points @ g.placement.rotation.T + g.placement.translation
        spec = geo.specs[geo.index(name)]
        assert _inside(in_joint, geo.shapes[geo.index(name)], pin.SE3(spec.placement_joint))
        assert report[name].overhead >= 0.0
    # the fitted box is no looser than the fist's own box (it is rotated, the fit finds its frame)
    assert report["fist_geom"].overhead < 1e-6


def test_link_overrides_skip_kind_inflation_and_user_primitives(arm_mjcf):
    base = ProtectedGeometry.from_mjcf(arm_mjcf)
    user = (coal.Sphere(0.2), pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.1])))
    geo = ProtectedGeometry.from_mjcf(arm_mjcf, overrides={
        "upper": LinkOverride(kind="box"), "lower": LinkOverride(inflation=0.01), "base": LinkOverride(primitives=(user,))})
    kinds = {r.name: r.kind for r in geo.fit_report}
    assert kinds["upper_geom"] == "box"
    lower = geo.shapes[geo.index("lower_geom")]
    assert lower.radius == pytest.approx(base.shapes[base.index("lower_geom")].radius + 0.01)
    fist, fist0 = geo.shapes[geo.index("fist_geom")], base.shapes[base.index("fist_geom")]
    np.testing.assert_allclose(fist.halfSide, fist0.halfSide + 0.01)
    assert "torso" not in geo.names and any(isinstance(s, coal.Sphere) and s.radius == 0.2 for s in geo.shapes)
    skipped = ProtectedGeometry.from_mjcf(arm_mjcf, overrides={"lower": LinkOverride(skip=True)})
    assert set(skipped.names) == {"torso", "upper_geom"}
    with pytest.raises(ValueError, match="kind"):
        LinkOverride(kind="cylinder")


def test_urdf_loader_equals_the_g1_helper():
    from recal.safety.robots import G1_URDF, example_robot_data_file, example_robot_data_root, g1_geometry

    try:
        path = example_robot_data_file(G1_URDF)
    except ModuleNotFoundError as e:
        pytest.skip(str(e))
    geo = ProtectedGeometry.from_urdf(path, package_dirs=[example_robot_data_root(path)])
    helper = g1_geometry()
    assert geo.names == helper.names and geo.model.nq == 29
    for a, b in zip(geo.specs, helper.specs):
        assert a.kind == b.kind and a.size == pytest.approx(b.size) and a.link == b.link
        np.testing.assert_allclose(a.placement_joint, b.placement_joint, atol=1e-12)


def test_srdf_disable_collisions_removes_exactly_those_self_pairs(arm_mjcf, tmp_path):
    geo = ProtectedGeometry.from_mjcf(arm_mjcf)
    q = pin.neutral(geo.model)
    moving = np.array([n != "torso" for n in geo.names])
    default = set(SelfCollisionPairs(q, d_min=0.01).names(geo, moving))
    assert ("fist_geom", "torso") in default or ("torso", "fist_geom") in default
    srdf = tmp_path / "arm.srdf"
    srdf.write_text('<robot name="two_link"><disable_collisions link1="base" link2="lower" reason="user"/>'
                    '<disable_collisions link1="base" link2="no_such_link" reason="ignored"/></robot>')
    pairs = set(SelfCollisionPairs(q, d_min=0.01, srdf=str(srdf)).names(geo, moving))
    lower = {"lower_geom", "fist_geom"}
    assert pairs == {p for p in default if not ("torso" in p and set(p) & lower)}
    assert pairs != default
