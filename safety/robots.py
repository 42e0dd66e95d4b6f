"""Robot descriptions shipped in wheels: the Unitree G1 of ``example-robot-data``.

``pip install example-robot-data`` (the ``test`` extra) installs URDFs and meshes under its
cmeel prefix; :func:`example_robot_data_file` finds a file there without network access.
:func:`g1_geometry` loads the 29-dof G1 fixed at its pelvis (the base frame: x forward, y left,
z up) with every collision object enclosed in a primitive
(:meth:`~recal.safety.geometry.ProtectedGeometry.from_urdf`).
"""

from __future__ import annotations

import importlib.metadata
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin

from .geometry import ProtectedGeometry

G1_URDF = "g1_description/urdf/g1_29dof_rev_1_0.urdf"
#: the G1's arm joints, left then right: shoulder pitch, roll, yaw, elbow, wrist roll, pitch, yaw
G1_ARM_JOINTS = tuple(f"{side}_{j}_joint" for side in ("left", "right")
                      for j in ("shoulder_pitch", "shoulder_roll", "shoulder_yaw", "elbow", "wrist_roll",
                                "wrist_pitch", "wrist_yaw"))
#: frames the hand targets track (the wrist's last link; the hand mesh hangs below it)
G1_HANDS = ("left_wrist_yaw_link", "right_wrist_yaw_link")


def example_robot_data_file(relative: str) -> Path:
    """The path of ``robots/<relative>`` in the installed ``example-robot-data`` wheel
    (``ModuleNotFoundError`` naming the package when it is not installed)."""
    try:
        files = importlib.metadata.files("example-robot-data") or []
    except importlib.metadata.PackageNotFoundError:
        raise ModuleNotFoundError("example-robot-data is not installed: pip install example-robot-data") from None
    for f in files:
        if str(f).endswith("robots/" + relative):
            return Path(f.locate())
    raise FileNotFoundError(f"robots/{relative} is not in the example-robot-data wheel")


def example_robot_data_root(path: Path) -> str:
    """The folder that ``package://example-robot-data/...`` resolves against."""
    return str(path).split("/example-robot-data/")[0]


@lru_cache(maxsize=None)
def _g1_models():
    path = example_robot_data_file(G1_URDF)
    model = pin.buildModelFromUrdf(str(path))
    geometry_model = pin.buildGeomFromUrdf(model, str(path), pin.COLLISION,
                                           package_dirs=[example_robot_data_root(path)])
    return model, geometry_model


def g1_geometry(overrides=None) -> ProtectedGeometry:
    """The G1 (29 revolute joints, fixed base at the pelvis) as protected primitives; the
    URDF and meshes are parsed once per process. ``overrides``: per link (see
    :class:`~recal.safety.enclosing.LinkOverride`)."""
    model, geometry_model = _g1_models()
    return ProtectedGeometry.from_collision_model(model, geometry_model.clone(), overrides)


def g1_arms_forward(model: pin.Model) -> np.ndarray:
    """A configuration with both elbows bent and the hands in front of the chest."""
    q = pin.neutral(model)
    for side, s in (("left", 1.0), ("right", -1.0)):
        q[model.joints[model.getJointId(f"{side}_shoulder_pitch_joint")].idx_q] = -0.3
        q[model.joints[model.getJointId(f"{side}_shoulder_roll_joint")].idx_q] = s * 0.25
        q[model.joints[model.getJointId(f"{side}_elbow_joint")].idx_q] = 0.9
    return q
