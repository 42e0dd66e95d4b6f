"""The deployable student: a ``CommandAdapter`` that runs a distilled ``RecurrentPolicy``.

It reads the ``Observation`` and the upstream ``Command`` only; ``privileged`` is ignored by
construction (a student must not see the scene). It also reads the blind pipeline's command, computed here with the blind pipeline's own ``HandIK``
(the IK of the hand targets the WBC would have run anyway; no geometry). The LSTM state lives in the adapter:
``reset`` clears it, so adapters can be swapped between two control steps.

Every output is made safe before it leaves: finite and clipped to the blind WBC's command
ranges and the arm joint limits. If the network returns a non-finite value, the adapter
returns the documented safe result instead - zero planar velocity and turn rate, the current
height (the last height this adapter commanded since ``reset``; the Observation carries no
pelvis height, so before any finite output the commanded eta, clipped), and the current arm
joints - sets ``info.fallback`` (a :class:`StudentInfo`) and clears the recurrent state (a NaN state would
poison every later step).

Still base: when the upstream command asks the base to
stand still (v = omega = 0: the stationary reaches), the output keeps that base command and
only the height and arms are adapted. The teacher of those steps is the end-effector filter,
which never moves the base; a student that drives its own states carries locomotion-style base
deflections into reaches, and the base wanders from its spot (docs/experiments.md).

Remembered cloud: a student distilled on data collected with a cloud memory (the checkpoint's
``cloud_memory``, from the data manifest) sees its observations through a
:class:`recal.digit.cloud_memory.RememberedCloud`, as the data did: the current points plus
the remembered ones in the same N slots, carried by the odometry of the commands it sent.
Behind a filter that changes its command, the filter tells it what the WBC received
(``executed``; the shield does), so the odometry follows the executed motion.

Cameras: the checkpoint's ``sensors`` (from the data manifest; absent for the legacy 20 deg rig)
say which depth sensors made its clouds; :func:`sensor_config` returns them, and ``recal eval``
runs a student's episodes with them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from recal.digit.adapters import AdapterInfo
from recal.digit.cloud_memory import CloudMemoryConfig, RememberedCloud
from recal.digit.sensors import SensorConfig
from recal.digit.ik import HandIK
from recal.digit.kinematics import DigitKinematics, joint_limits
from recal.digit.types import Command, Observation, PrivilegedScene, WBCCommand
from recal.digit.wbc import ServoWBCConfig

from .checkpoint import load_checkpoint
from .features import ARM_SLICE, WBC_DIM, step_features, subsample_points
from .onnx_step import OnnxStep
from .policy import FrozenStep, RecurrentPolicy
from .recal_encoder import RecalEncoder


#: the compiled runtimes of a student's network, by name
COMPILED_STEPS = {"torchscript": FrozenStep, "onnx": OnnxStep}
#: how a student's network runs (``StudentAdapter(runtime=...)``)
RUNTIMES = ("eager", *COMPILED_STEPS)


@dataclass(frozen=True)
class CommandLimits:
    """Box the student's output is clipped to (defaults: the reference WBC's command ranges
    and Digit's arm joint limits). Velocities [m/s], turn rate [rad/s], height [m], joints [rad]."""

    v_min: tuple[float, float] = (-ServoWBCConfig.max_backward, -ServoWBCConfig.max_lateral)
    v_max: tuple[float, float] = (ServoWBCConfig.max_forward, ServoWBCConfig.max_lateral)
    omega_max: float = ServoWBCConfig.max_turn
    eta_min: float = ServoWBCConfig.min_height
    eta_max: float = ServoWBCConfig.max_height
    u_min: tuple[float, ...] = tuple(joint_limits()[0][12:])
    u_max: tuple[float, ...] = tuple(joint_limits()[1][12:])

    def clip(self, x: np.ndarray) -> np.ndarray:
        lo = np.array([*self.v_min, -self.omega_max, self.eta_min, *self.u_min])
        hi = np.array([*self.v_max, self.omega_max, self.eta_max, *self.u_max])
        return np.clip(x, lo, hi)


@dataclass
class StudentInfo(AdapterInfo):
    """A student's report of a step.

    fallback: the network's output or state was non-finite and the safe command was sent;
    raw: the network's 12-d output before the gains and clipping; points, points_mask: the
    cloud it read, when that differs from the observation's (a subsample, or the remembered
    cloud); attention (37, N) and sink (37,): head-averaged weights with ``return_attention``;
    n_remembered: points its cloud memory held."""

    fallback: bool = False
    raw: np.ndarray | None = None
    points: np.ndarray | None = None
    points_mask: np.ndarray | None = None
    attention: np.ndarray | None = None
    sink: np.ndarray | None = None
    n_remembered: int | None = None


class StudentAdapter:
    """``CommandAdapter`` around a ``RecurrentPolicy``.

    return_attention: put the RECAL attention into ``info`` (``attention`` (37, N) head-averaged
    weights over the points and ``sink`` (37,), the weight on the sink); costs an explicit
    softmax instead of the fused kernel (off by default: the control loop's path). kin:
    kinematics for the blind IK (a new ``DigitKinematics`` when None). memory: the
    cloud memory the student was trained with (None: the current cloud only; ``load`` reads it
    from the checkpoint). runtime: how the network runs, one of ``RUNTIMES``: "eager" (the
    default, ``recal eval``'s path), "torchscript" (:class:`recal.learning.policy.FrozenStep`, a
    frozen graph traced at the first step with the weights then) or "onnx"
    (:class:`recal.learning.onnx_step.OnnxStep`, an ONNX Runtime session exported at the first
    step; the deployment path): the same outputs to float32 rounding, each faster than the one
    before it (``recal bench student``); the attention needs "eager".
    deflection_gain: on a stand-still command (the stationary reaches, whose teacher is the
    end-effector filter), scale the student's deflection from the blind command, blind + g
    (output - blind), before the clip: one g, or one per command component (v_x, v_y, omega,
    eta, the 8 arm joints); 1: the network's output as it is. A regression student shrinks the teacher's deflections toward their mean; g > 1 undoes
    some of that. Stand-still steps only: applied on the walking steps too, it lost Hard
    adaptive-arm (docs/experiments.md). ``load`` takes it from the checkpoint's
    ``deflection_gain`` (absent: 1). The walking steps take the network's output as it is (a
    checkpoint whose ``walking_gain`` is not 1 is refused by ``load``: the gain was removed).
    points: read at most this many cloud points per step, drawn by the function distillation
    draws with (``recal.learning.features.subsample_points``: valid points first, at random; the
    adapter's torch generator restarts at ``reset``, so an episode replays); None reads the whole cloud. ``load`` takes
    it from the checkpoint's ``deploy_points`` (absent: None).
    """

    def __init__(self, policy: RecurrentPolicy, return_attention: bool = False, kin: DigitKinematics | None = None,
                 memory: CloudMemoryConfig | None = None, runtime: str = "eager", points: int | None = None,
                 deflection_gain: float | np.ndarray = 1.0):
        if points is not None and int(points) < 1:
            raise ValueError(f"points: must be at least 1 or None, got {points}")
        self.deflection_gain, self._deflection_scale = _gain("deflection_gain", deflection_gain)
        self.policy = policy.eval()
        self.points = None if points is None else int(points)
        self._point_rng = torch.Generator().manual_seed(0)
        self.remembered = RememberedCloud(memory) if memory is not None else None
        self._sent: WBCCommand | None = None
        self.limits = CommandLimits()  # the blind WBC's command ranges and the arm joint limits
        self.blind_ik = HandIK(kin)
        self.return_attention = bool(return_attention) and isinstance(policy.encoder, RecalEncoder)
        if runtime not in RUNTIMES:
            raise ValueError(f"runtime: expected one of {', '.join(RUNTIMES)}, got {runtime!r}")
        self.runtime = "eager" if self.return_attention else runtime
        compiled = COMPILED_STEPS.get(self.runtime)
        self.runtime_step = compiled(self.policy) if compiled is not None else None
        self.hidden = None
        self.last_eta: float | None = None

    @classmethod
    def load(cls, path: str, remember: bool = True, **kwargs) -> "StudentAdapter":
        """An adapter from a ``DistillationTrainer`` checkpoint. remember=False: leave the
        checkpoint's cloud memory out (the caller passes remembered observations itself, as
        ``recal collect`` does); ``memory_config(path)`` says which one it is."""
        ckpt = load_checkpoint(path)
        policy = RecurrentPolicy.from_spec(ckpt["policy_spec"], where=path)
        walking = ckpt.get("walking_gain", 1.0)
        if np.any(np.asarray(walking, dtype=float) != 1.0):
            raise ValueError(f"walking_gain: {path} is deployed with walking_gain={walking!r}, a gain this version "
                             "no longer applies (only 1: the network's output as it is)")
        try:
            policy.load_state_dict(ckpt["model"])
        except RuntimeError as exc:  # weights of another network than the spec says
            raise ValueError(f"{path}: its weights do not fit its policy_spec ({str(exc).splitlines()[0]})") from exc
        kwargs.setdefault("points", ckpt.get("deploy_points"))
        kwargs.setdefault("deflection_gain", ckpt.get("deflection_gain", 1.0))
        adapter = cls(policy, memory=memory_config(ckpt) if remember else None, **kwargs)
        adapter.checkpoint_info = {"iteration": ckpt["iteration"], "data_manifest_hash": ckpt["data_manifest_hash"]}
        return adapter

    def reset(self, observation: Observation | None = None) -> None:
        self.hidden = None
        self.last_eta = None
        self._sent = None
        self._point_rng = torch.Generator().manual_seed(0)
        if self.remembered is not None:
            self.remembered.reset()
        self.blind_ik.reset(None if observation is None else observation.joint_pos)

    def warm_up(self, observation: Observation, command: Command) -> None:
        """Build the runtime's graph before a control loop (the first step's trace or export:
        about 1 s for TorchScript, 2 to 4 s for ONNX on this CPU): one ``adapt``, then ``reset``
        to ``observation`` (the graph stays; the episode starts from a clean state)."""
        self.adapt(observation, command)
        self.reset(observation)

    def safe_command(self, observation: Observation, command: Command) -> WBCCommand:
        """The fallback: stop, hold the current height, hold the arms where they are."""
        eta = command.eta if self.last_eta is None else self.last_eta
        x = np.concatenate([[0.0, 0.0, 0.0, eta], observation.joint_pos[ARM_SLICE]])
        return WBCCommand.from_vector(self.limits.clip(x))

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None = None) -> tuple[WBCCommand, StudentInfo]:
        del privileged  # a student must not read the privileged scene
        if self.remembered is not None:
            if self._sent is not None:
                self.remembered.executed(self._sent)
            observation = self.remembered.observe(observation)
        out, info = self._adapt(observation, command)
        if self.remembered is not None:
            if info.points is None:  # what it saw
                info.points, info.points_mask = observation.points, observation.points_mask
            info.n_remembered = self.remembered.n_remembered
        self._sent = out
        return out, info

    def executed(self, command: WBCCommand) -> None:
        """What the WBC received this step, when a filter changed this student's command
        (the odometry of the cloud memory follows it)."""
        self._sent = command

    def _adapt(self, observation: Observation, command: Command) -> tuple[WBCCommand, StudentInfo]:
        info = StudentInfo()
        blind = self.blind_ik(command).as_vector()
        features = step_features(observation, command, blind)
        if self.points is not None and features["points"].shape[1] > self.points:
            features = subsample_points(features, self.points, self._point_rng)
            info.points = features["points"][0].numpy()  # what it read
            info.points_mask = features["points_mask"][0].numpy()
        with torch.inference_mode():
            if self.return_attention:
                out, hidden, attn = self.policy.step(features, self.hidden, return_attention=True)
                w = attn[0].mean(dim=0).numpy()                      # (37, N + 1)
                w = w * observation.query_mask[:, None]
                info.attention, info.sink = w[:, :-1], w[:, -1]
            elif self.runtime_step is not None:
                out, hidden = self.runtime_step(features, self.hidden)
            else:
                out, hidden = self.policy.step(features, self.hidden)
        raw = out[0].numpy().astype(np.float64)  # numpy from here: a torch op costs several numpy ones
        info.raw = raw
        if not np.isfinite(raw).all() or not all(np.isfinite(h.numpy()).all() for h in hidden):
            info.fallback, info.fallback_reason = True, "non-finite: the network's output or state"
            self.hidden = None
            return self.safe_command(observation, command), info
        self.hidden = hidden
        still = command.omega == 0.0 and not np.any(command.v)
        if still and self._deflection_scale is not None:
            raw = blind + self._deflection_scale * (raw - blind)
        x = self.limits.clip(raw)
        if still:
            x[0:3] = 0.0
        self.last_eta = float(x[3])
        return WBCCommand.from_vector(x), info


def _gain(name: str, value: float | np.ndarray) -> tuple[float | np.ndarray, np.ndarray | None]:
    """A deflection gain as given (a float when all components share it) and as the (WBC_DIM,)
    scale to apply (None when it is 1 everywhere); ValueError naming ``name`` when it is not one
    value or one per component, each finite in (0, 3]."""
    try:
        gain = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        gain = None
    gain = np.broadcast_to(gain, (WBC_DIM,)).copy() if gain is not None and gain.size in (1, WBC_DIM) else None
    if gain is None or not (np.all(np.isfinite(gain)) and np.all(gain > 0.0) and np.all(gain <= 3.0)):
        raise ValueError(f"{name}: expected one value or {WBC_DIM} (per command component), "
                         f"each finite in (0, 3], got {value!r}")
    shared = float(gain[0]) if np.all(gain == gain[0]) else gain
    return shared, (None if np.all(gain == 1.0) else gain)


def memory_config(checkpoint: dict | str) -> CloudMemoryConfig | None:
    """The cloud memory a student checkpoint (dict or path) was trained with, None if none."""
    ckpt = load_checkpoint(checkpoint) if isinstance(checkpoint, str) else checkpoint
    config = ckpt.get("cloud_memory")
    return None if config is None else CloudMemoryConfig(**config)


def sensor_config(checkpoint: dict | str, chest_pitch: float | None = None) -> SensorConfig:
    """The depth sensors a student checkpoint (dict or path) was trained with (its data's
    ``sensors``; ``SensorConfig.legacy()``, the chest camera 20 deg down, when it has none). A
    ``chest_pitch`` [deg down] other than its chest camera's raises ValueError naming
    ``chest_pitch``: a student sees through the cameras of its data (in evaluation and in its
    DAgger data alike)."""
    ckpt = load_checkpoint(checkpoint) if isinstance(checkpoint, str) else checkpoint
    config = SensorConfig.from_dict(ckpt.get("sensors"))
    if not config.has_chest_pitch(chest_pitch):
        where = f" {checkpoint}" if isinstance(checkpoint, str) else ""
        raise ValueError(f"chest_pitch: the student{where} was trained with the chest camera at {config.chest_pitch:g} "
                         f"deg, not {chest_pitch:g}; a student sees through the cameras of its data")
    return config
