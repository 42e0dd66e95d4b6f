"""The methods of ``recal eval``: a registry of small specs, and the configuration they read.

A method is a :class:`MethodSpec`: how to build its ``CommandAdapter`` for a task, whether it
reads the point cloud (the simulator then runs the depth sensors, about 1 ms per step), which
tasks it applies to, and which student checkpoint it loads. The registry :data:`METHODS`:

- ``blind``: IK of the hand targets, no collision layer; ``teacher``: the task's privileged
  teacher (locomotion or analytic reach).
- ``teacher-mpc``: the locomotion teacher with the receding-horizon base filter
  (``teachers.PredictiveLocomotionTeacher``). On the reach tasks the base stands still, so
  there is nothing to plan: it is the analytic reach teacher there, as ``teacher`` is.
- ``teacher-rl``: the recurrent PPO reach teacher (``teachers.RLReachTeacher``), reach tasks
  only, from ``EvalConfig.rl_teacher`` (default: the package's ``teachers/checkpoints/reach_rl.pt``).
- ``recal``, ``pointnet``, ``voxel``: distilled students (``learning.StudentAdapter``) with
  that encoder, from ``<checkpoint dir>/<encoder>.pt``.
- ``recal+shield``: the RECAL student behind ``teachers.ShieldedAdapter``: the base CBF filter
  on the perceived point cloud, and on the reach tasks (base still, arms moving) and walking
  with swaying arms (the adapter's to move) also the end-effector filter on the arm targets.
- ``blind+shield``: the blind command behind the same shield, no learning anywhere: the runtime
  fallback alone, on the perceived cloud.
- ``<student>@<s>`` (e.g. ``recal@1``, ``recal+shield@1``): the student of training seed s, from
  ``<checkpoint dir>/<encoder>-s<s>.pt``. The table averages a student's seeds.

Configuration is explicit: an :class:`EvalConfig` (checkpoint folder, student runtime, RL
teacher, legged-WBC assets, WBC, chest camera, real-time planning) is built once from the command line and handed
to every worker with its episodes. The environment variables ``RECAL_CHECKPOINT_DIR``,
``RECAL_STUDENT_RUNTIME``, ``RECAL_RL_TEACHER`` and ``RECAL_LEGGED_ASSETS`` are read only by
:meth:`EvalConfig.from_env`, as the defaults of the flags the CLI does not get.
"""

from __future__ import annotations

import functools
import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

from recal.digit import CommandAdapter, DigitKinematics

from .tasks import Task, get_task

CHECKPOINT_ENV = "RECAL_CHECKPOINT_DIR"
STUDENT_RUNTIME_ENV = "RECAL_STUDENT_RUNTIME"
RL_TEACHER_ENV = "RECAL_RL_TEACHER"
LEGGED_ASSETS_ENV = "RECAL_LEGGED_ASSETS"
WBCS = ("servo", "legged")


def _package_dir(package: str) -> Path:
    import importlib

    return Path(importlib.import_module(package).__file__).resolve().parent


@dataclass(frozen=True)
class EvalConfig:
    """What every episode of an evaluation (or a collection) is built with.

    checkpoint_dir: the students' folder (None: the package's ``learning/checkpoints``);
    student_runtime: how student networks run (one of ``recal.learning.RUNTIMES``); rl_teacher:
    the RL reach teacher's checkpoint (None: the package's); legged_assets: the folder of the
    legged WBC's third-party checkpoint and MJCF (None: ``digit.legged``'s own default);
    wbc: "servo" or "legged"; chest_pitch [deg down]: the chest camera of the perceiving
    methods that have no checkpoint of their own (None: the default rig); realtime: run the
    predictive teacher under its wall-clock budget per step (``PredictiveFilterConfig.budget_ms``,
    the one-step filter taking over when it is spent), as on a robot. Off by default: its work
    per step is then bounded by its configuration alone (SQP iterations, route candidates), so
    the same seeds give the same table and the same labels on a quiet or a busy machine.
    threads: the threads of each control loop's pools (``recal.digit.threads``; one worker
    process runs one loop)."""

    checkpoint_dir: Path | None = None
    student_runtime: str = "eager"
    rl_teacher: Path | None = None
    legged_assets: Path | None = None
    wbc: str = "servo"
    chest_pitch: float | None = None
    realtime: bool = False
    threads: int = 1

    def __post_init__(self):
        from recal.learning.student import RUNTIMES

        if self.student_runtime not in RUNTIMES:
            raise ValueError(f"student_runtime: expected one of {', '.join(RUNTIMES)}, got {self.student_runtime!r}")
        if self.wbc not in WBCS:
            raise ValueError(f"wbc: expected one of {WBCS}, got {self.wbc!r}")
        if isinstance(self.threads, bool) or not isinstance(self.threads, int) or self.threads < 1:
            raise ValueError(f"threads: expected an integer >= 1, got {self.threads!r}")
        for name in ("checkpoint_dir", "rl_teacher", "legged_assets"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, Path(value))

    @classmethod
    def from_env(cls, environ: dict | None = None, **given) -> EvalConfig:
        """The config with ``given`` fields (None values count as not given), the others from
        the documented environment variables, else the defaults. A bad value names its variable."""
        env = os.environ if environ is None else environ
        fields = {k: v for k, v in given.items() if v is not None}
        defaults = {"checkpoint_dir": CHECKPOINT_ENV, "student_runtime": STUDENT_RUNTIME_ENV,
                    "rl_teacher": RL_TEACHER_ENV, "legged_assets": LEGGED_ASSETS_ENV}
        for name, variable in defaults.items():
            if name not in fields and env.get(variable):
                fields[name] = env[variable]
        try:
            return cls(**fields)
        except ValueError as exc:
            name = str(exc).partition(":")[0]
            if name in defaults and name not in given:
                raise ValueError(f"{defaults[name]}: {exc}") from exc
            raise

    def students(self) -> Path:
        """The folder the students load from."""
        return self.checkpoint_dir or _package_dir("recal.learning") / "checkpoints"

    def rl_teacher_path(self) -> Path:
        return self.rl_teacher or _package_dir("recal.teachers") / "checkpoints" / "reach_rl.pt"


@dataclass(frozen=True)
class MethodSpec:
    """One method: ``build(task, kin, config, checkpoint)`` makes its adapter (``checkpoint``:
    the student's file, None for the others); ``perceives``: it reads the point cloud;
    ``reach_only``: it has no adapter for locomotion; ``encoder``: the student's encoder (None:
    not a student)."""

    name: str
    build: Callable[[Task, DigitKinematics, EvalConfig, Path | None], CommandAdapter]
    perceives: bool = False
    reach_only: bool = False
    encoder: str | None = None

    def applies(self, task: Task) -> bool:
        return task.kind == "reach" or not self.reach_only

    @property
    def is_student(self) -> bool:
        return self.encoder is not None


# ---------------------------------------------------------------------------- builders
def _blind(task, kin, config, checkpoint):
    from recal.teachers.blind import Blind

    return Blind(kin)


def make_teacher(task: Task | str, kin: DigitKinematics, margin: float = 0.0, wbc: str = "servo"):
    """The task's analytic teacher (``teacher``) for the ``wbc`` underneath, keeping ``margin``
    [m] more clearance than its default config (``recal collect --label-margin``)."""
    task = get_task(task) if isinstance(task, str) else task
    if task.kind == "locomotion":
        from recal.teachers.locomotion import LocomotionTeacher, LocomotionTeacherConfig

        config = LocomotionTeacherConfig().for_wbc(wbc).with_margin(margin)
        return LocomotionTeacher(kin, frozen_arms=task.frozen_arms, config=config)
    from recal.teachers.reach import AnalyticReachTeacher, ReachTeacherConfig

    return AnalyticReachTeacher(kin, ReachTeacherConfig().with_margin(margin))


def _teacher(task, kin, config, checkpoint):
    return make_teacher(task, kin, wbc=config.wbc)


def _teacher_mpc(task, kin, config, checkpoint):
    if task.kind != "locomotion":
        from recal.teachers.reach import AnalyticReachTeacher

        return AnalyticReachTeacher(kin)
    from recal.teachers.predictive import PredictiveLocomotionTeacher, PredictiveTeacherConfig

    from recal.teachers.locomotion import LocomotionTeacherConfig

    teacher_config = PredictiveTeacherConfig(teacher=LocomotionTeacherConfig().for_wbc(config.wbc))
    if not config.realtime:  # its work bounded by its configuration, not by the clock
        teacher_config = replace(teacher_config, planner=replace(teacher_config.planner_config(), budget_ms=None))
    return PredictiveLocomotionTeacher(kin, frozen_arms=task.frozen_arms, config=teacher_config)


def _teacher_rl(task, kin, config, checkpoint):
    import torch

    from recal.teachers.rl_reach import RLReachTeacher

    torch.set_num_threads(1)  # batch-1 inference; the evaluation's workers are the parallelism
    return RLReachTeacher.load(str(config.rl_teacher_path()), kin)


@functools.lru_cache(maxsize=4)
def _compiled_student(path: str, mtime_ns: int, runtime: str):
    """One student per checkpoint file (its path and modification time) and compiled runtime
    in a process, so that an evaluation worker traces or exports it (1 to 4 s) once, not at
    every episode; the control loop resets it at each episode's start (hidden state, cloud
    memory, blind IK, point draws), so an episode plays as on a fresh adapter (tests)."""
    del mtime_ns  # part of the key only: a rewritten checkpoint loads anew
    from recal.learning import StudentAdapter

    return StudentAdapter.load(path, return_attention=False, runtime=runtime)


def _student(task, kin, config, checkpoint):
    """A student on ``config.student_runtime``: a fresh eager one, or this process's compiled one
    for its checkpoint (``_compiled_student``, with its own kinematics)."""
    import torch

    from recal.learning import StudentAdapter

    # Batch-1 inference is fastest on one thread, and the evaluation's workers are the
    # parallelism: more intra-op threads only oversubscribe the cores.
    torch.set_num_threads(1)
    if config.student_runtime == "eager":
        return StudentAdapter.load(str(checkpoint), return_attention=False, kin=kin)
    return _compiled_student(str(checkpoint), checkpoint.stat().st_mtime_ns, config.student_runtime)


def shielded(inner: CommandAdapter, task: Task, kin: DigitKinematics, wbc: str = "servo"):
    """``inner`` behind the shield as ``recal eval`` runs it (``*+shield`` methods), for the
    ``wbc`` underneath."""
    from recal.safety import EndEffectorFilterConfig
    from recal.teachers.shield import ShieldConfig, ShieldedAdapter

    # Reach: the base stands still and the arms are what moves, so the arm filter is on.
    # Walking with the arms the adapter's to move (swaying hands): the arm filter too, at the
    # base filter's clearance (at its own 3 cm the base came that close and the arms grazed
    # walls; validation split: docs/experiments.md). Frozen arms and a held box: base only (with
    # the arm filter as well, hands and forearms were held against bars the cloud missed as often
    # as failures were removed).
    config = ShieldConfig()
    if task.kind == "reach":
        config = replace(config, arms=EndEffectorFilterConfig())
    elif getattr(task, "hands", None) == "swaying":
        config = replace(config, arms=EndEffectorFilterConfig(d_min=config.base.d_min))
    return ShieldedAdapter(inner, config.for_wbc(wbc), kin=kin)


def _shielded(build):
    return lambda task, kin, config, checkpoint: shielded(build(task, kin, config, checkpoint), task, kin, config.wbc)


METHODS: dict[str, MethodSpec] = {m.name: m for m in (
    MethodSpec("blind", _blind),
    MethodSpec("teacher", _teacher),
    MethodSpec("teacher-mpc", _teacher_mpc),
    MethodSpec("teacher-rl", _teacher_rl, reach_only=True),
    MethodSpec("recal", _student, perceives=True, encoder="recal"),
    MethodSpec("pointnet", _student, perceives=True, encoder="pointnet"),
    MethodSpec("voxel", _student, perceives=True, encoder="voxel"),
    MethodSpec("recal+shield", _shielded(_student), perceives=True, encoder="recal"),
    MethodSpec("blind+shield", _shielded(_blind), perceives=True),
)}
METHOD_NAMES = tuple(METHODS)


# ---------------------------------------------------------------------------- method names
def parse_method(method: str) -> tuple[str, int | None]:
    """``"recal@2"`` -> ("recal", 2); ``"teacher"`` -> ("teacher", None). ValueError names
    the field for an unknown method or a seed on a method that is not a student."""
    base, sep, seed = method.partition("@")
    if base not in METHODS:
        raise ValueError(f"methods: unknown {method!r} (expected one of {', '.join(METHODS)}, a student may "
                         "carry a training seed: recal@1)")
    if not sep:
        return base, None
    if not METHODS[base].is_student or not seed.isdigit():
        raise ValueError(f"methods: {method!r}: only students take a training seed, as <student>@<integer>")
    return base, int(seed)


def method_spec(method: str) -> MethodSpec:
    """The spec of ``method`` (seeded or not)."""
    return METHODS[parse_method(method)[0]]


def is_student(method: str) -> bool:
    """Whether ``method`` (seeded or not) is a distilled student."""
    return method_spec(method).is_student


def needs_perception(method: str) -> bool:
    """Whether ``method`` reads the point cloud (the simulator must run the depth sensors)."""
    return method_spec(method).perceives


def applies(method: str, task: str | Task) -> bool:
    """Whether ``method`` has an adapter for ``task`` (a grid such as ``--methods all`` skips the
    cells it has none for)."""
    return method_spec(method).applies(get_task(task) if isinstance(task, str) else task)


def student_checkpoint(method: str, config: EvalConfig = EvalConfig()) -> Path:
    """The checkpoint a student method (``recal``, ``voxel@2``, ...) loads."""
    spec, (_, seed) = method_spec(method), parse_method(method)
    if not spec.is_student:
        raise ValueError(f"method: {method!r} is not a student")
    return checkpoint_path(spec.encoder, seed, config)


def checkpoint_path(encoder: str, seed: int | None = None, config: EvalConfig = EvalConfig()) -> Path:
    """``<dir>/<encoder>.pt``, or ``<dir>/<encoder>-s<seed>.pt`` for a training seed."""
    return config.students() / (f"{encoder}.pt" if seed is None else f"{encoder}-s{seed}.pt")


def student_provenance(method: str, config: EvalConfig = EvalConfig()) -> dict:
    """What the table says about a student: its checkpoint, training seed and the teachers
    that labelled its data (from the record ``recal distill --export`` writes beside it)."""
    from recal.learning.checkpoint import record_path

    path = student_checkpoint(method, config)
    info = {"checkpoint": path.name, "training_seed": parse_method(method)[1], "teachers": None,
            "runtime": config.student_runtime}
    record = record_path(path)
    if record.is_file():
        distill = json.loads(record.read_text()).get("distill", {})
        info["teachers"] = distill.get("data_summary", {}).get("teachers")
        info["data_manifest_hash"] = distill.get("data_manifest_hash")
        if info["training_seed"] is None:
            info["training_seed"] = distill.get("seed")
    return info


def sensors_for(method: str, config: EvalConfig = EvalConfig()):
    """The depth sensors an episode of ``method`` runs with (None: it perceives nothing). A
    student gets the cameras its data was recorded with (``learning.student.sensor_config``);
    a ``config.chest_pitch`` [deg down] other than its own is refused. The other perceiving
    methods get the default ``SensorConfig``, with the chest camera at ``chest_pitch`` if given."""
    from recal.digit.sensors import SensorConfig

    if not needs_perception(method):
        return None
    if is_student(method):
        return _student_sensors(str(student_checkpoint(method, config)), config.chest_pitch)
    return SensorConfig().with_chest_pitch(config.chest_pitch)


@functools.lru_cache(maxsize=16)
def _student_sensors(path: str, chest_pitch: float | None):
    """``learning.student.sensor_config``, read once per checkpoint (every episode asks)."""
    from recal.learning.student import sensor_config

    return sensor_config(path, chest_pitch)


def check_available(method: str, config: EvalConfig = EvalConfig()) -> None:
    """Raise ValueError now (not in a worker, hours in) if ``method`` lacks its checkpoint."""
    spec = method_spec(method)
    if spec.name == "teacher-rl" and not config.rl_teacher_path().is_file():
        raise ValueError(f"method: 'teacher-rl' needs an RL reach teacher checkpoint at {config.rl_teacher_path()} "
                         f"(train one with `recal train reach-teacher --export`, or pass --rl-teacher)")
    if spec.is_student:
        path = student_checkpoint(method, config)
        if not path.is_file():
            raise ValueError(f"method: {method!r} needs a student checkpoint at {path} (train one with "
                             f"`recal distill --export`, or pass --checkpoint-dir with a folder holding {path.name})")
        encoder = _checkpoint_encoder(str(path), path.stat().st_mtime_ns)
        if encoder != spec.encoder:
            raise ValueError(f"method: {method!r} runs a {spec.encoder!r} student, but {path} holds a {encoder!r} "
                             f"one (a {encoder}.pt renamed?)")


@functools.lru_cache(maxsize=16)
def _checkpoint_encoder(path: str, mtime_ns: int) -> str:
    """The encoder of the checkpoint at ``path`` (read once per file version: every episode
    checks it); a missing, truncated or foreign file raises ValueError naming it."""
    del mtime_ns  # part of the key only: a rewritten checkpoint is read anew
    from recal.learning.checkpoint import checkpoint_encoder, load_checkpoint

    return checkpoint_encoder(load_checkpoint(path))


def check_wbc(config: EvalConfig) -> None:
    """Raise ValueError now, once, if ``config.wbc`` cannot be built: the legged WBC's assets
    unset, missing or not what they should be (its checkpoint loaded, its MJCF parsed), rather
    than in every worker at every episode."""
    if config.wbc != "legged":
        return
    import mujoco

    from recal.digit.legged import CHECKPOINT_FILE, load_actor, model_path, resolve_assets

    try:
        folder = resolve_assets(config.legged_assets)
        load_actor(folder / CHECKPOINT_FILE)
        mujoco.MjModel.from_xml_path(str(model_path(folder)))
    except Exception as exc:  # whatever a fake file makes torch or MuJoCo raise, it is bad input
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"legged_assets: {text}" if "legged assets" not in text
                         else text.replace("legged assets", "legged_assets", 1)) from exc


def make_adapter(method: str, task: str | Task, kin: DigitKinematics, config: EvalConfig = EvalConfig()):
    """A ``CommandAdapter`` for ``method`` on ``task``: a fresh one, except a student on a
    compiled runtime, which is this process's one for its checkpoint (``_compiled_student``,
    with its own kinematics; the control loop resets it), wrapped in a fresh shield for ``+shield``."""
    spec = method_spec(method)
    task = get_task(task) if isinstance(task, str) else task
    if not spec.applies(task):
        raise ValueError(f"method: {method!r} is a reach method; task {task.name!r} is locomotion "
                         "(use it with --tasks reach,reach-held)")
    check_available(method, config)
    checkpoint = student_checkpoint(method, config) if spec.is_student else None
    return spec.build(task, kin, config, checkpoint)
