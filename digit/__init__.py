"""recal.digit: the simplified Agility Digit V3, its simulator and the reference blind WBC.

- One spec (:mod:`.spec`) emitted as URDF for Pinocchio and MJCF for MuJoCo (:mod:`.model`).
- The 37-point query layout and held objects (:mod:`.queries`, :mod:`.held_objects`).
- The interface types of a control step (:mod:`.types`), the ``BlindWBC`` protocol and the
  servoed stand-in WBC (:mod:`.wbc`), hand IK (:mod:`.ik`), the simulator (:mod:`.simulator`)
  and egocentric depth sensing (:mod:`.sensors`).
- The ``CommandAdapter`` protocol, the typed ``AdapterInfo`` and ``CollisionAwareWBC`` (an
  adapter in front of a blind WBC, swappable between steps) (:mod:`.adapters`); the one control
  loop that drives a simulator with it (:mod:`.control_loop`); Digit's safety filters as every
  teacher and the shield build them (:mod:`.filters`). The shield itself, the runtime fallback,
  is a teacher-side adapter: ``recal.teachers.shield``.
"""

from .adapters import AdapterInfo, CollisionAwareWBC, CommandAdapter, TracksExecutedCommand
from .control_loop import CommandSource, ControlStep, run_control_loop
from .held_objects import HeldBox, HeldObjects
from .ik import HandIK, IKConfig
from .kinematics import DigitKinematics, joint_limits, standing_configuration
from .model import load_mujoco, load_pinocchio, mjcf, urdf
from .queries import QUERY_NAMES, query_points
from .scene import Scene
from .sim_base import SimConfig, StepResult
from .simulator import DigitSimulator
from .spec import ACTUATED_JOINTS, ARM_JOINT_NAMES, SPEC, STANDING_HEIGHT
from .types import Command, Contact, Observation, Obstacle, PrivilegedScene, WBCCommand
from .wbc import BlindWBC, RobotState, ServoWBC, ServoWBCConfig, WBCAction

__all__ = [
    "ACTUATED_JOINTS",
    "AdapterInfo",
    "CommandSource",
    "ControlStep",
    "TracksExecutedCommand",
    "run_control_loop",
    "ARM_JOINT_NAMES",
    "BlindWBC",
    "CollisionAwareWBC",
    "Command",
    "CommandAdapter",
    "Contact",
    "DigitKinematics",
    "DigitSimulator",
    "HandIK",
    "HeldBox",
    "HeldObjects",
    "IKConfig",
    "Observation",
    "Obstacle",
    "PrivilegedScene",
    "QUERY_NAMES",
    "RobotState",
    "SPEC",
    "STANDING_HEIGHT",
    "Scene",
    "ServoWBC",
    "ServoWBCConfig",
    "SimConfig",
    "StepResult",
    "WBCAction",
    "WBCCommand",
    "joint_limits",
    "load_mujoco",
    "load_pinocchio",
    "mjcf",
    "query_points",
    "standing_configuration",
    "urdf",
]
