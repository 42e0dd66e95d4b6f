"""A learned legged blind WBC: a public Digit V3 locomotion policy behind ``BlindWBC``.

``LeggedWBC`` runs the pretrained blind, flat-ground locomotion actor of the Oregon State
Dynamic Robotics Laboratory (``roadrunner``, MIT licence; facts in
``reference/legged_wbc_facts.md``) on the full closed-chain Digit V3 model. The checkpoint and
the MJCF are third-party data, never part of this repository: they are loaded from a folder the
user names (an argument, else ``$RECAL_LEGGED_ASSETS``) holding ``locomotion_actor.pt`` and
``digit-v3-fast.xml`` / ``digit-v3.xml``.

The network, rebuilt from the facts: a 2-layer LSTM of 64 units over the 70 raw observation
values (no input normalisation) and a linear head to 20 unbounded actions. Each 50 Hz step:

    h        += omega * control_dt                     (the heading integrator)
    o_t       = [q_heading(h)^-1 * q_torso (4), (w_z, w_y, -w_x) (3),
                 motor q (20), motor qd (20), passive q (10), passive qd (10), (v_x, v_y, omega) (3)]
    a_t, hc   = actor(o_t, hc)
    target    = a_t + STANDING_OFFSET                  (20 PD set-points, motor order)
    target[arms] = command.u                           (arm override)

A turn command is heading tracking: the policy sees its torso yaw relative to ``h``.

Arm override and masking. The 8 arm set-points come from ``WBCCommand.u``, not the policy.
With ``mask_arm_observation`` (default) the policy is shown, in place of the true arm
state, the arm set-points it itself produced at the previous step (its own action + offset)
and zero arm velocity: per the facts every arm pose then walks at 0.49-0.50 m/s, while
showing the true arm state slows a box-carry pose to 0.44 m/s and far reaches to 0.37 m/s.

Height. The policy has no height input: ``WBCCommand.eta`` is ignored (one
``warnings.warn`` per controller the first time a command's eta differs from the standing
height by more than ``eta_tolerance``). The pelvis stays near 1.0 m.

Actuation model (what the simulator must apply to the set-points; see
:class:`recal.digit.legged_sim.LeggedSimulator`): per 0.5 ms physics substep, actuator
command u = KP (target - q) / gear [N m at the motor], delayed by 3 ms (6 substeps), then
clipped by a speed-dependent limit |u| <= clip(2 c_max - w_max |actuator velocity|, 0, c_max),
with c_max the actuator's ctrl range and w_max = 2 c_max / (no-load speed [rpm] * 2 pi / 60)
(the no-load speed is the first ``user`` value of the actuator). The D term is MuJoCo joint
damping KD on the motor joints. KP / KD are joint-side gains [N m/rad], [N m s/rad].

Joint order. ``WBCAction.joint_targets`` of this WBC are in the facts' *motor order*
(``MOTOR_JOINTS``: MJCF actuator order), not the LLAPI order of ``ServoWBC``.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .types import N_ARM_JOINTS, WBCCommand
from .wbc import RobotState, WBCAction

ASSETS_ENV = "RECAL_LEGGED_ASSETS"
CHECKPOINT_FILE = "locomotion_actor.pt"
MODEL_FILES = ("digit-v3-fast.xml", "digit-v3.xml")

OBS_DIM = 70
ACTION_DIM = 20
LSTM_UNITS = 64
LSTM_LAYERS = 2

_MOTORS_ONE_SIDE = (
    ("leg", "hip-roll"), ("leg", "hip-yaw"), ("leg", "hip-pitch"), ("leg", "knee"), ("leg", "toe-a"),
    ("leg", "toe-b"), ("arm", "shoulder-roll"), ("arm", "shoulder-pitch"), ("arm", "shoulder-yaw"), ("arm", "elbow"),
)
#: MJCF joint (= actuator) names in motor order: left leg 6, left arm 4, then the right side.
MOTOR_JOINTS: tuple[str, ...] = tuple(f"{side}-{limb}/{j}" for side in ("left", "right") for limb, j in _MOTORS_ONE_SIDE)
PASSIVE_JOINTS: tuple[str, ...] = tuple(
    f"{side}-leg/{j}" for side in ("left", "right") for j in ("shin", "tarsus", "heel-spring", "toe-pitch", "toe-roll")
)
# Generalized-coordinate indices of the full model (floating base first: 7 qpos, 6 qvel).
MOTOR_QPOS = np.array([7, 8, 9, 14, 18, 23, 30, 31, 32, 33, 34, 35, 36, 41, 45, 50, 57, 58, 59, 60])
MOTOR_QVEL = np.array([6, 7, 8, 12, 16, 20, 26, 27, 28, 29, 30, 31, 32, 36, 40, 44, 50, 51, 52, 53])
PASSIVE_QPOS = np.array([15, 16, 17, 28, 29, 42, 43, 44, 55, 56])
PASSIVE_QVEL = np.array([13, 14, 15, 24, 25, 37, 38, 39, 48, 49])
NQ, NV = 61, 54
#: Positions in motor order of the 8 arm joints, in ``WBCCommand.u`` order (left roll, pitch,
#: yaw, elbow, then right).
ARM_MOTORS = np.array([6, 7, 8, 9, 16, 17, 18, 19])

#: Added to the action to form the PD set-point (motor order) [rad].
STANDING_OFFSET = np.array([
    0.33302015, -0.02661787, 0.19236959, 0.22897105, -0.01297343, -0.02038523,
    -0.10554271, 0.89485253, -0.00863756, 0.34478028,
    -0.33302007, 0.02661954, -0.19238219, -0.22897119, 0.01412999, 0.01937679,
    0.1054447, -0.89489043, 0.00885979, -0.34472329,
])
_KP_SIDE = (80.0, 80.0, 110.0, 140.0, 40.0, 40.0, 80.0, 80.0, 50.0, 80.0)
_KD_SIDE = (8.0, 8.0, 10.0, 12.0, 6.0, 6.0, 9.0, 9.0, 7.0, 9.0)
#: Joint-side PD gains in motor order: kp [N m/rad] (divided by the gear into a motor command),
#: kd [N m s/rad] (applied as MuJoCo joint damping).
KP = np.array(_KP_SIDE * 2)
KD = np.array(_KD_SIDE * 2)
PHYSICS_DT = 0.0005  # [s], the timestep the policy was trained at (40 substeps per step)
ACTUATION_DELAY_SUBSTEPS = 6  # 3 ms at PHYSICS_DT

#: The loop-closed reset configuration of the XML (qpos, 61): base at 1.0 m, upright.
RESET_QPOS = np.array([
    0, 0, 1, 1, 0, 0, 0, 0.33302015,
    -0.026617873, 0.19236959, 0.99340973, -0.0010412615, 0.0018253431, 0.11459792, 0.22897105, 0.0014852783,
    -0.23145569, 0.00045585792, -0.012973432, 0.98932771, 0.14552476, 0.0017363086, 0.00708679, -0.020385231,
    0.98803543, 0.15387663, 6.5976956e-05, 0.010390584, -0.0035277855, -0.055499207, -0.10554271, 0.89485253,
    -0.008637564, 0.34478028, -0.33302007, 0.026619536, -0.19238219, 0.99340966, 0.0010448145, 0.0018248964,
    -0.11459855, -0.22897119, -0.0014863697, 0.23145498, -0.00045342579, 0.014129994, 0.98932365, -0.14552155,
    0.0018017761, -0.0076772613, 0.01937679, 0.98804142, -0.1538724, 1.2607384e-05, -0.0098711779, 0.0023687421,
    0.055555968, 0.1054447, -0.89489043, 0.008859794, -0.34472329,
])
#: The arm set-points of the standing pose, in ``WBCCommand.u`` order.
STANDING_ARMS = STANDING_OFFSET[ARM_MOTORS].copy()
STANDING_BASE_HEIGHT = 1.0  # [m]


# ------------------------------------------------------------------------------ assets


def resolve_assets(path: str | os.PathLike | None = None) -> Path:
    """The asset folder: ``path``, else ``$RECAL_LEGGED_ASSETS``; it must hold the checkpoint.

    Raises ``FileNotFoundError`` naming the folder (and where it came from) when it or the
    checkpoint is missing.
    """
    if path is None:
        env = os.environ.get(ASSETS_ENV)
        if not env:
            raise FileNotFoundError(
                f"legged assets: no folder given and ${ASSETS_ENV} is not set; point it at a folder holding "
                f"{CHECKPOINT_FILE} and {' / '.join(MODEL_FILES)}"
            )
        path, source = env, f"${ASSETS_ENV}"
    else:
        source = "the assets argument"
    folder = Path(path).expanduser()
    if not folder.is_dir():
        raise FileNotFoundError(f"legged assets: folder {str(folder)!r} (from {source}) does not exist")
    if not (folder / CHECKPOINT_FILE).is_file():
        raise FileNotFoundError(f"legged assets: {str(folder / CHECKPOINT_FILE)!r} (from {source}) does not exist")
    return folder


def model_path(assets: str | os.PathLike | None = None, fast: bool = True) -> Path:
    """The full Digit MJCF in the asset folder: the fast model (simple collision shapes, the one
    the policy was trained on) by default, else the mesh model."""
    folder = resolve_assets(assets)
    name = MODEL_FILES[0] if fast else MODEL_FILES[1]
    if not (folder / name).is_file():
        raise FileNotFoundError(f"legged assets: {str(folder / name)!r} does not exist")
    return folder / name


# ------------------------------------------------------------------------------ the network


class LocomotionActor(nn.Module):
    """o (70) -> 2-layer LSTM(64) -> linear -> action (20), unbounded."""

    def __init__(self):
        super().__init__()
        self.lstm = nn.LSTM(OBS_DIM, LSTM_UNITS, num_layers=LSTM_LAYERS)
        self.means = nn.Linear(LSTM_UNITS, ACTION_DIM)

    def forward(self, obs: torch.Tensor, hc: tuple[torch.Tensor, torch.Tensor] | None = None):
        """obs (T, B, 70) -> actions (T, B, 20) and the new (h, c), each (2, B, 64)."""
        out, hc = self.lstm(obs, hc)
        return self.means(out), hc


def load_actor(checkpoint: str | os.PathLike) -> LocomotionActor:
    """Rebuild the actor from its checkpoint (``torch.load(..., weights_only=True)``), checking
    the metadata the facts list (70 inputs, 20 outputs, recurrent [64, 64], no normalisation)."""
    ckpt = torch.load(checkpoint, weights_only=True, map_location="cpu")
    expected = {"obs_dim": OBS_DIM, "action_dim": ACTION_DIM, "layers": [LSTM_UNITS] * LSTM_LAYERS, "is_recurrent": True}
    for key, value in expected.items():
        if ckpt.get(key) != value:
            raise ValueError(f"checkpoint {str(checkpoint)!r}: {key} is {ckpt.get(key)!r}, expected {value!r}")
    if ckpt.get("welford_state_n", 1) != 1:
        raise ValueError(f"checkpoint {str(checkpoint)!r}: input normalisation is not supported")
    actor = LocomotionActor()
    actor.load_state_dict(ckpt["model_state_dict"], strict=True)
    actor.eval()
    for p in actor.parameters():
        p.requires_grad_(False)
    return actor


# ------------------------------------------------------------------------------ state


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions (w, x, y, z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_yaw(q: np.ndarray) -> float:
    """Yaw [rad] (rotation about world z) of a quaternion (w, x, y, z)."""
    w, x, y, z = q
    return float(np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))


@dataclass(frozen=True)
class LeggedState(RobotState):
    """A ``RobotState`` of the full model plus its generalized coordinates.

    The inherited fields describe the robot as the simplified model sees it (so any consumer
    of ``RobotState`` works): base_pose (x, y, z, yaw), base_vel (world vx, vy, vz, yaw rate),
    q, qd (20,) in LLAPI order (hip/knee/arm motor angles; toe pitch and roll from the passive
    toe joints). ``qpos`` (61,) and ``qvel`` (54,) are the full model's: base position, base
    quaternion (w, x, y, z) in the world, then the joints; qvel[3:6] is the base angular
    velocity in the base (torso) frame.
    """

    qpos: np.ndarray = None  # type: ignore[assignment]
    qvel: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self):
        for name, n in (("qpos", NQ), ("qvel", NV)):
            value = getattr(self, name)
            if value is None:
                raise ValueError(f"{name}: a LeggedState needs the full model's {name} ({n},)")
            arr = np.asarray(value, dtype=float)
            if arr.shape != (n,):
                raise ValueError(f"{name}: expected shape ({n},), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{name}: contains NaN or infinite values")

    @property
    def base_quat(self) -> np.ndarray:
        """Torso orientation (w, x, y, z) in the world."""
        return np.asarray(self.qpos[3:7])

    @property
    def base_ang_vel_body(self) -> np.ndarray:
        """Torso angular velocity [rad/s] in the torso frame."""
        return np.asarray(self.qvel[3:6])


# ------------------------------------------------------------------------------ the WBC


@dataclass(frozen=True)
class LeggedWBCConfig:
    """Settings of :class:`LeggedWBC`.

    Command limits (clipped, the documented safe result): the facts measured the policy at
    v_x in [-0.3, 1.0] m/s, v_y up to 0.3 m/s and omega 0.5 rad/s; the envelope here is a little
    wider than that and not validated beyond it. eta_tolerance [m]: a commanded height further
    than this from ``STANDING_BASE_HEIGHT`` triggers the one-time warning (height is ignored).
    """

    control_dt: float = 0.02
    mask_arm_observation: bool = True
    max_forward: float = 1.0
    max_backward: float = 0.5
    max_lateral: float = 0.4
    max_turn: float = 1.0
    eta_tolerance: float = 0.02


class LeggedWBC:
    """The learned legged blind WBC (see module docstring). Not thread-safe (recurrent state)."""

    def __init__(self, assets: str | os.PathLike | None = None, config: LeggedWBCConfig = LeggedWBCConfig()):
        self.assets = resolve_assets(assets)
        self.config = config
        self.control_dt = config.control_dt
        self.actor = load_actor(self.assets / CHECKPOINT_FILE)
        self.heading = 0.0
        self._hc: tuple[torch.Tensor, torch.Tensor] | None = None
        self._last_targets = STANDING_OFFSET.copy()
        self._eta_warned = False

    # -------------------------------------------------------------- episode
    def reset(self, state: RobotState) -> None:
        """Zero the LSTM state; the heading starts at the torso's yaw."""
        state = self._check(state)
        self._hc = None
        self.heading = quat_yaw(state.base_quat)
        self._last_targets = STANDING_OFFSET.copy()
        self._last_targets[ARM_MOTORS] = state.qpos[MOTOR_QPOS[ARM_MOTORS]]

    @staticmethod
    def _check(state: RobotState) -> LeggedState:
        if not isinstance(state, LeggedState):
            raise TypeError(
                f"state: LeggedWBC needs a LeggedState (full-model qpos/qvel), got {type(state).__name__}; "
                "run it in recal.digit.legged_sim.LeggedSimulator"
            )
        return state

    def clip_command(self, command: WBCCommand) -> tuple[np.ndarray, float]:
        """(v, omega) clipped to the envelope; warns once if a height is commanded."""
        c = self.config
        if not self._eta_warned and abs(command.eta - STANDING_BASE_HEIGHT) > c.eta_tolerance:
            warnings.warn(
                f"LeggedWBC: base height is not commandable (the policy has no height input); "
                f"eta = {command.eta:.3f} m is ignored (this warning is shown once)",
                stacklevel=3,
            )
            self._eta_warned = True
        v = np.array([np.clip(command.v[0], -c.max_backward, c.max_forward),
                      np.clip(command.v[1], -c.max_lateral, c.max_lateral)])
        return v, float(np.clip(command.omega, -c.max_turn, c.max_turn))

    def observation(self, state: LeggedState, v: np.ndarray, omega: float) -> np.ndarray:
        """The 70 raw observation values (float32) at the current heading (facts order)."""
        h = self.heading
        q_heading_inv = np.array([np.cos(h / 2), 0.0, 0.0, -np.sin(h / 2)])
        quat = quat_multiply(q_heading_inv, state.base_quat / np.linalg.norm(state.base_quat))
        w = state.base_ang_vel_body
        motor_q = state.qpos[MOTOR_QPOS].copy()
        motor_qd = state.qvel[MOTOR_QVEL].copy()
        if self.config.mask_arm_observation:
            motor_q[ARM_MOTORS] = self._last_targets[ARM_MOTORS]
            motor_qd[ARM_MOTORS] = 0.0
        obs = np.concatenate([
            quat, (w[2], w[1], -w[0]), motor_q, motor_qd, state.qpos[PASSIVE_QPOS], state.qvel[PASSIVE_QVEL],
            (v[0], v[1], omega),
        ])
        return obs.astype(np.float32)

    def act(self, state: RobotState, command: WBCCommand) -> WBCAction:
        """PD set-points (20, motor order) for the next control period; ``base_servo`` None."""
        state = self._check(state)
        v, omega = self.clip_command(command)
        self.heading += omega * self.control_dt
        obs = self.observation(state, v, omega)
        with torch.inference_mode():
            action, self._hc = self.actor(torch.from_numpy(obs).view(1, 1, OBS_DIM), self._hc)
        policy_targets = action.view(ACTION_DIM).numpy().astype(np.float64) + STANDING_OFFSET
        self._last_targets = policy_targets
        targets = policy_targets.copy()
        targets[ARM_MOTORS] = command.u
        return WBCAction(targets, None)


def standing_command(v=(0.0, 0.0), omega: float = 0.0, arms: np.ndarray | None = None) -> WBCCommand:
    """A ``WBCCommand`` at the standing height with the standing arm pose (or ``arms``)."""
    u = STANDING_ARMS if arms is None else np.asarray(arms, dtype=float)
    if u.shape != (N_ARM_JOINTS,):
        raise ValueError(f"arms: expected shape ({N_ARM_JOINTS},), got {u.shape}")
    return WBCCommand(np.asarray(v, dtype=float), omega, STANDING_BASE_HEIGHT, u)
