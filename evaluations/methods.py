"""Method names of ``recal eval`` and the adapters behind them.

- ``blind``: IK of the hand targets, no collision layer; ``teacher``: the task's privileged
  teacher (locomotion or analytic reach).
- ``teacher-mpc``: the locomotion teacher with the receding-horizon base filter
  (``teachers.PredictiveLocomotionTeacher``). On the reach tasks the base stands still, so
  there is nothing to plan: it is the analytic reach teacher there, as ``teacher`` is.
- ``teacher-rl``: the recurrent PPO reach teacher (``teachers.RLReachTeacher``), reach tasks
  only, loaded from ``$RECAL_RL_TEACHER`` if set, else the package's
  ``teachers/checkpoints/reach_rl.pt``.
- ``recal``, ``pointnet``, ``voxel``: distilled students (``learning.StudentAdapter``) with
  that encoder, loaded from ``<checkpoint dir>/<encoder>.pt``.
- ``recal+shield``: the RECAL student behind ``digit.shield.ShieldedAdapter``: the base
  CBF filter on the perceived point cloud, and on the reach tasks (base still, arms moving)
  also the end-effector filter on the arm targets.
- ``blind+shield``: the blind command behind the same shield, no learning anywhere: the
  runtime fallback alone, on the perceived cloud. Beside ``recal+shield`` it tells what the
  student adds to the shield, and beside ``teacher`` what perception costs the filters.
- ``<student>@<s>`` (e.g. ``recal@1``, ``recal+shield@1``): the student of training seed s,
  loaded from ``<checkpoint dir>/<encoder>-s<s>.pt``. The table averages a student's seeds
  (mean and spread over seeds) and says which teachers labelled its data.

Student runtime: ``RECAL_STUDENT_RUNTIME`` (one of ``recal.learning.RUNTIMES``; default
"eager") says how the students' networks run (``StudentAdapter(runtime=...)``): e.g.
``RECAL_STUDENT_RUNTIME=onnx recal eval ...`` plays the deployment path; each record's
``student`` entry names it. A compiled runtime's student is built once per worker process
and checkpoint and reset at each episode (eager students are loaded per episode).

Checkpoint dir: the environment variable ``RECAL_CHECKPOINT_DIR`` if set, else the
``checkpoints/`` folder of the installed ``recal.learning`` package (where the shipped
checkpoints live). An environment variable rather than a ``recal eval`` option because the
evaluation's worker processes inherit it unchanged: e.g.
``RECAL_CHECKPOINT_DIR=runs/ckpts recal eval --methods recal,pointnet ...``.

Students see the egocentric point cloud, so ``needs_perception`` is True for them and the
runner turns the depth sensors on (about 1 ms per step); blind and teacher runs keep them off.
"""

from __future__ import annotations

import functools
import os
from pathlib import Path

from recal.digit import DigitKinematics

STUDENTS = {"recal": "recal", "pointnet": "pointnet", "voxel": "voxel", "recal+shield": "recal"}
METHODS = ("blind", "teacher", "teacher-mpc", "teacher-rl", "recal", "pointnet", "voxel", "recal+shield",
           "blind+shield")
CHECKPOINT_ENV = "RECAL_CHECKPOINT_DIR"
STUDENT_RUNTIME_ENV = "RECAL_STUDENT_RUNTIME"
RL_TEACHER_ENV = "RECAL_RL_TEACHER"


def parse_method(method: str) -> tuple[str, int | None]:
    """``"recal@2"`` -> ("recal", 2); ``"teacher"`` -> ("teacher", None). ValueError names
    the field for an unknown method or a seed on a method that is not a student."""
    base, sep, seed = method.partition("@")
    if base not in METHODS:
        raise ValueError(f"methods: unknown {method!r} (expected one of {', '.join(METHODS)}, a student may "
                         "carry a training seed: recal@1)")
    if not sep:
        return base, None
    if base not in STUDENTS or not seed.isdigit():
        raise ValueError(f"methods: {method!r}: only students take a training seed, as <student>@<integer>")
    return base, int(seed)


def is_student(method: str) -> bool:
    """Whether ``method`` (seeded or not) is a distilled student."""
    return parse_method(method)[0] in STUDENTS


def needs_perception(method: str) -> bool:
    """Whether ``method`` reads the point cloud (the simulator must run the depth sensors)."""
    return is_student(method) or parse_method(method)[0] == "blind+shield"


def sensors_for(method: str, chest_pitch: float | None = None):
    """The depth sensors an episode of ``method`` runs with (None: it perceives nothing). A
    student gets the cameras its data was recorded with (``learning.student.sensor_config``);
    a ``chest_pitch`` [deg down] other than its own is refused. The other perceiving methods
    get the default ``SensorConfig``, with the chest camera at ``chest_pitch`` if given."""
    from recal.digit.sensors import SensorConfig

    if not needs_perception(method):
        return None
    if is_student(method):
        return _student_sensors(str(student_checkpoint(method)), chest_pitch)
    return SensorConfig().with_chest_pitch(chest_pitch)


@functools.lru_cache(maxsize=16)
def _student_sensors(path: str, chest_pitch: float | None):
    """``learning.student.sensor_config``, read once per checkpoint (every episode asks)."""
    from recal.learning.student import sensor_config

    return sensor_config(path, chest_pitch)


def checkpoint_dir() -> Path:
    """``$RECAL_CHECKPOINT_DIR``, else the package's ``learning/checkpoints``."""
    env = os.environ.get(CHECKPOINT_ENV)
    if env:
        return Path(env)
    import recal.learning

    return Path(recal.learning.__file__).resolve().parent / "checkpoints"


def checkpoint_path(encoder: str, seed: int | None = None) -> Path:
    """``<dir>/<encoder>.pt``, or ``<dir>/<encoder>-s<seed>.pt`` for a training seed."""
    return checkpoint_dir() / (f"{encoder}.pt" if seed is None else f"{encoder}-s{seed}.pt")


def student_checkpoint(method: str) -> Path:
    """The checkpoint a student method (``recal``, ``voxel@2``, ...) loads."""
    base, seed = parse_method(method)
    if base not in STUDENTS:
        raise ValueError(f"method: {method!r} is not a student")
    return checkpoint_path(STUDENTS[base], seed)


def student_provenance(method: str) -> dict:
    """What the table says about a student: its checkpoint, training seed and the teachers
    that labelled its data (from the json ``recal distill --export`` writes beside it)."""
    import json

    path = student_checkpoint(method)
    info = {"checkpoint": path.name, "training_seed": parse_method(method)[1], "teachers": None,
            "runtime": student_runtime()}
    record = path.with_suffix(".json")
    if record.is_file():
        distill = json.loads(record.read_text()).get("distill", {})
        info["teachers"] = distill.get("data_summary", {}).get("teachers")
        info["data_manifest_hash"] = distill.get("data_manifest_hash")
        if info["training_seed"] is None:
            info["training_seed"] = distill.get("seed")
    return info


def student_runtime() -> str:
    """``$RECAL_STUDENT_RUNTIME``, else "eager"; ValueError naming the variable for an unknown one."""
    from recal.learning.student import RUNTIMES

    runtime = os.environ.get(STUDENT_RUNTIME_ENV) or "eager"
    if runtime not in RUNTIMES:
        raise ValueError(f"{STUDENT_RUNTIME_ENV}: expected one of {', '.join(RUNTIMES)}, got {runtime!r}")
    return runtime


def rl_teacher_path() -> Path:
    """``$RECAL_RL_TEACHER``, else the package's ``teachers/checkpoints/reach_rl.pt``."""
    env = os.environ.get(RL_TEACHER_ENV)
    if env:
        return Path(env)
    import recal.teachers

    return Path(recal.teachers.__file__).resolve().parent / "checkpoints" / "reach_rl.pt"


def applies(method: str, task: str) -> bool:
    """Whether ``method`` has an adapter for ``task`` (``teacher-rl`` is a reach teacher; a grid
    such as ``--methods all`` skips the cells it has none for)."""
    from .episodes import REACH_TASKS

    return parse_method(method)[0] != "teacher-rl" or task in REACH_TASKS


def check_available(method: str) -> None:
    """Raise ValueError now (not in a worker, hours in) if ``method`` lacks its checkpoint."""
    if method == "teacher-rl" and not rl_teacher_path().is_file():
        raise ValueError(f"method: 'teacher-rl' needs an RL reach teacher checkpoint at {rl_teacher_path()} (train "
                         f"one with `recal train reach-teacher --export`, or set {RL_TEACHER_ENV})")
    if is_student(method):
        student_runtime()
        path = student_checkpoint(method)
        if not path.is_file():
            raise ValueError(f"method: {method!r} needs a student checkpoint at {path} (train one with "
                             f"`recal distill --export`, or point {CHECKPOINT_ENV} at a folder with {path.name})")


def shielded(inner, task: str, kin: DigitKinematics):
    """``inner`` behind the shield as ``recal eval`` runs it (``*+shield`` methods)."""
    from recal.digit.shield import ShieldConfig, ShieldedAdapter
    from recal.safety import EndEffectorFilterConfig

    from .episodes import REACH_TASKS

    # Reach: the base stands still and the arms are what moves, so the arm filter is on.
    # Locomotion: base only. On Hard adaptive-arm the arm filter as well removed 4 of the
    # 5 failures of the base-only shield but added 4 others (hands and forearms held
    # against bars its cloud missed) and one on Medium: CF 0.90 either way.
    arms = EndEffectorFilterConfig() if task in REACH_TASKS else None
    return ShieldedAdapter(inner, ShieldConfig(arms=arms), kin=kin)


def make_teacher(task: str, kin: DigitKinematics, margin: float = 0.0):
    """The task's analytic teacher (``teacher``), keeping ``margin`` [m] more clearance than its
    default config (``recal collect --label-margin``)."""
    from .episodes import LOCOMOTION_TASKS

    if task in LOCOMOTION_TASKS:
        from recal.teachers.locomotion import LocomotionTeacher, LocomotionTeacherConfig

        return LocomotionTeacher(kin, frozen_arms=task != "adaptive-arm",
                                 config=LocomotionTeacherConfig().with_margin(margin))
    from recal.teachers.reach import AnalyticReachTeacher, ReachTeacherConfig

    return AnalyticReachTeacher(kin, ReachTeacherConfig().with_margin(margin))


@functools.lru_cache(maxsize=4)
def _compiled_student(path: str, mtime_ns: int, runtime: str):
    """One student per checkpoint file (its path and modification time) and compiled runtime
    in a process, so that an evaluation worker traces or exports it (1 to 4 s) once, not at
    every episode; ``play`` resets it at each episode's start (hidden state, cloud memory,
    blind IK, point draws), so an episode plays as on a fresh adapter (tests)."""
    del mtime_ns  # part of the key only: a rewritten checkpoint loads anew
    from recal.learning import StudentAdapter

    return StudentAdapter.load(path, return_attention=False, runtime=runtime)


def make_adapter(method: str, task: str, kin: DigitKinematics):
    """A ``CommandAdapter`` for ``method`` on ``task``: a fresh one, except a student on a
    compiled runtime, which is this process's one for its checkpoint (``_compiled_student``,
    with its own kinematics; ``play`` resets it), wrapped in a fresh shield for ``+shield``."""
    from .episodes import LOCOMOTION_TASKS

    if method in ("blind", "blind+shield"):
        from recal.teachers.blind import Blind

        return Blind(kin) if method == "blind" else shielded(Blind(kin), task, kin)
    if method == "teacher":
        return make_teacher(task, kin)
    if method == "teacher-mpc":
        if task in LOCOMOTION_TASKS:
            from recal.teachers.predictive import PredictiveLocomotionTeacher

            return PredictiveLocomotionTeacher(kin, frozen_arms=task != "adaptive-arm")
        from recal.teachers.reach import AnalyticReachTeacher

        return AnalyticReachTeacher(kin)
    if method == "teacher-rl":
        if not applies(method, task):
            raise ValueError(f"method: 'teacher-rl' is a reach teacher; task {task!r} is locomotion "
                             "(use it with --tasks reach,reach-held)")
        import torch

        from recal.teachers.rl_reach import RLReachTeacher

        check_available(method)
        torch.set_num_threads(1)  # batch-1 inference; the evaluation's workers are the parallelism
        return RLReachTeacher.load(str(rl_teacher_path()), kin)
    if is_student(method):
        import torch

        from recal.learning import StudentAdapter

        check_available(method)
        path = student_checkpoint(method)
        # Batch-1 inference is fastest on one thread, and the evaluation's workers are the
        # parallelism: more intra-op threads only oversubscribe the cores.
        torch.set_num_threads(1)
        runtime = student_runtime()
        if runtime == "eager":
            student = StudentAdapter.load(str(path), return_attention=False, kin=kin)
        else:
            student = _compiled_student(str(path), path.stat().st_mtime_ns, runtime)
        if parse_method(method)[0] == "recal+shield":
            return shielded(student, task, kin)
        return student
    raise ValueError(f"method: unknown {method!r} (expected one of {', '.join(METHODS)})")
