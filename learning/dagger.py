"""DAgger-style collection: the student acts, the teacher labels, a ShardWriter records.

Simulator-agnostic: the caller runs the episode loop and calls ``step`` once per control step
with what the simulator gave it. Each step

    label  = teacher.adapt(observation, command, privileged)      the teacher's c^tea
    blind  = blind.adapt(observation, command)                     the IK-only command
    weight = label_weight(blind, label)                            emphasis on corrections
    barrier = barrier_record(*teacher_rows(info), label, K)     with a writer's barrier_rows K
    act    = teacher's c^tea with probability beta, else the student's c^
    record   the step, with the executed command (``act``)

so the data covers the states the student itself visits (beta = 1: plain behaviour cloning
of the teacher; anneal beta toward 0 over collection rounds). Both adapters are reset at
``begin_episode``; the student never receives the privileged scene.

Teachers that integrate their own plan (arm joints, height, a rate limit) would otherwise
label from where *they* would be, not from where the student drove the robot. After a step
in which the student's command was executed, a teacher with a ``sync(observation, executed,
privileged)`` method is told the executed command and re-plans from the measured state, so
each label is the teacher's action from the state in the data.

``plan_from`` says which state that is: "measured" (the measured joints and height) or
"executed" (the command the student sent, as if the teacher had: the label is then that command
plus one safe step, consistent with teacher-acted data, where the label is the executed command
and the next label continues from it). The default is "measured".

Remembered clouds (``remember``, a ``RememberedCloud``): the recorded observation and the
student's carry the current plus the remembered points, moved by the odometry of the commands
executed (teacher's or student's, whichever acted); the teacher and the blind pipeline read the
sensor's observation. A student trained on such data must then be given without its own memory
(``StudentAdapter.load(path, remember=False)``): the collector's is the one it sees.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from recal.digit.adapters import AdapterInfo, CommandAdapter, ReplansFromExecuted, TracksExecutedCommand, check_plan_from
from recal.digit.cloud_memory import RememberedCloud
from recal.digit.types import Command, Observation, PrivilegedScene, WBCCommand

from .dataset import ShardWriter, barrier_record
from .distill import label_weight
from .features import ARM_SLICE, WBC_DIM


def teacher_rows(info: AdapterInfo) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The barrier rows a teacher's filters met this step, on the 12-d WBC command vector:
    ``G c <= h`` with G (m, 12), or (None, None) without any.

    From ``info`` (what ``adapt`` returned): ``base_result`` (a base filter's ``FilterResult``,
    rows on (v_x, v_y, omega)) and ``arm_result`` (an end-effector filter's
    ``EndEffectorResult``, rows on its decision x = (dq, dz) in ``ARM_JOINT_NAMES`` order). The
    arm rows are moved from displacements to the command's absolute targets, the arm joints
    (u) and the height (eta): ``g . (c - c_plan) <= h`` with ``c_plan`` the targets less x,
    i.e. the configuration the filter linearised at."""
    Gs, hs = [], []
    rows = None if info.base_result is None else info.base_result.rows
    if rows is not None and len(rows.h):
        G = np.zeros((len(rows.h), WBC_DIM))
        G[:, 0:3] = rows.G
        Gs.append(G)
        hs.append(np.asarray(rows.h, float))
    arm = info.arm_result
    rows = None if arm is None else arm.rows
    if rows is not None and len(rows.h) and arm.arm_joint_targets is not None:
        x = np.asarray(arm.command, float)
        targets = np.asarray(arm.arm_joint_targets, float)
        n = len(targets)
        # another robot's arm (not the WBC's 8 joints) gives no rows on this command
        if n == WBC_DIM - 4 and x.shape[0] in (n, n + 1) and rows.G.shape[1] == x.shape[0]:
            absolute = targets if x.shape[0] == n else np.append(targets, arm.height_target)
            G = np.zeros((len(rows.h), WBC_DIM))
            G[:, 4:] = rows.G[:, :n]
            if x.shape[0] == n + 1:
                G[:, 3] = rows.G[:, n]
            Gs.append(G)
            hs.append(np.asarray(rows.h, float) + rows.G @ (absolute - x))
    if not Gs:
        return None, None
    return np.concatenate(Gs), np.concatenate(hs)


def hold_arms_blind(observation: Observation, command: Command) -> WBCCommand:
    """A blind command without IK: the commanded base motion and the current arm joints.
    Pass the blind pipeline's adapter (``blind=teachers.Blind(kin)``: IK of the hand targets)
    for the true blind pipeline."""
    return WBCCommand(command.v, command.omega, command.eta, observation.joint_pos[ARM_SLICE])


@dataclass
class CollectionInfo(AdapterInfo):
    """A collection step: the teacher's filter results (``base_result``, ``arm_result``) and
    its whole report (``teacher``), and whether the student's command was the one executed."""

    teacher: AdapterInfo | None = None
    student_acted: bool = False


class DAggerCollector:
    """teacher, student: ``CommandAdapter``s (student None = teacher-only collection);
    beta: probability that the teacher's command is executed; rng: for that coin; blind: the
    blind pipeline as an adapter (e.g. ``teachers.Blind``; None: :func:`hold_arms_blind`).

    The collector is itself a ``CommandAdapter`` (its command is the executed one), so a
    collection episode runs through the same control loop as an evaluation:
    ``open_episode``, then the loop (which resets the collector with the first observation),
    then ``end_episode``. ``begin_episode`` + ``step`` drive it by hand."""

    def __init__(self, teacher: CommandAdapter, writer: ShardWriter, student: CommandAdapter | None = None,
                 beta: float = 0.0, blind: CommandAdapter | None = None,
                 rng: np.random.Generator | None = None, remember: RememberedCloud | None = None,
                 plan_from: str = "measured"):
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta: expected a probability in [0, 1], got {beta}")
        self.plan_from = check_plan_from(plan_from)
        self.teacher, self.student, self.writer = teacher, student, writer
        self.beta = 1.0 if student is None else float(beta)
        self.blind = blind
        self.rng = rng or np.random.default_rng(0)
        self._executed_student: WBCCommand | None = None
        self.remember = remember
        self._executed: WBCCommand | None = None
        self._teacher_info = AdapterInfo()

    def open_episode(self, episode_id, task: str = "", level: str = "", seed: int = 0) -> bool:
        """Start recording an episode; False (and nothing recorded) if the writer already has
        it, so a restarted collection skips it."""
        if self.writer.is_done(episode_id):
            return False
        self.writer.begin_episode(episode_id, task, level, seed)
        return True

    def reset(self, observation: Observation) -> None:
        """Reset the teacher, the student, the blind pipeline and the cloud memory."""
        self.teacher.reset(observation)
        if self.student is not None:
            self.student.reset(observation)
        if self.blind is not None:
            self.blind.reset(observation)
        self._executed_student = None
        self._executed = None
        if self.remember is not None:
            self.remember.reset()

    def begin_episode(self, observation: Observation, episode_id, task: str = "", level: str = "", seed: int = 0) -> bool:
        """``open_episode`` and ``reset``: for a caller that runs its own loop over ``step``."""
        if not self.open_episode(episode_id, task, level, seed):
            return False
        self.reset(observation)
        return True

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None) -> tuple[WBCCommand, "CollectionInfo"]:
        """``step`` as a ``CommandAdapter``: the executed command and what the teacher said."""
        act = self.step(observation, command, privileged)
        return act, CollectionInfo(self._teacher_info.base_result, self._teacher_info.arm_result,
                                   teacher=self._teacher_info, student_acted=self._executed_student is not None)

    def _blind(self, observation: Observation, command: Command) -> WBCCommand:
        if self.blind is None:
            return hold_arms_blind(observation, command)
        return self.blind.adapt(observation, command, None)[0]

    def step(self, observation: Observation, command: Command, privileged: PrivilegedScene) -> WBCCommand:
        """Label and record this step; return the command to execute."""
        if self._executed_student is not None and isinstance(self.teacher, ReplansFromExecuted):
            if self.plan_from == "executed":
                self.teacher.sync(observation, self._executed_student, privileged, plan_from="executed")
            else:
                self.teacher.sync(observation, self._executed_student, privileged)
        self._executed_student = None
        label, info = self.teacher.adapt(observation, command, privileged)
        self._teacher_info = info
        blind = self._blind(observation, command).as_vector()
        barrier = None
        if self.writer.barrier_rows:
            G, h = teacher_rows(info)
            barrier = barrier_record(G, h, label.as_vector(), self.writer.barrier_rows)
        seen = observation
        if self.remember is not None:
            if self._executed is not None:
                self.remember.executed(self._executed)
            seen = self.remember.observe(observation)
        if self.student is None or self.rng.random() < self.beta:
            if self.student is not None:
                self.student.adapt(seen, command, None)   # keep its recurrent state in step
                if isinstance(self.student, TracksExecutedCommand):
                    self.student.executed(label)          # ... and its previous command the one executed
            self._executed = label
        else:
            self._executed_student = self.student.adapt(seen, command, None)[0]
            self._executed = self._executed_student
        self.writer.add(seen, command, label.as_vector(), label_weight(blind, label.as_vector()), blind, barrier,
                        executed=self._executed.as_vector())
        return self._executed

    def end_episode(self) -> None:
        self.writer.end_episode()
