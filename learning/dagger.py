"""DAgger-style collection: the student acts, the teacher labels, a ShardWriter records.

Simulator-agnostic: the caller runs the episode loop and calls ``step`` once per control step
with what the simulator gave it. Each step

    label  = teacher.adapt(observation, command, privileged)      the teacher's c^tea
    blind  = blind_fn(observation, command)                        the IK-only command
    weight = label_weight(blind, label)                            emphasis on corrections
    barrier = barrier_record(info["base_result"].rows, label, K)  with a writer's barrier_rows K
    act    = teacher's c^tea with probability beta, else the student's c^

so the data covers the states the student itself visits (beta = 1: plain behaviour cloning
of the teacher; anneal beta toward 0 over collection rounds). Both adapters are reset at
``begin_episode``; the student never receives the privileged scene.

Teachers that integrate their own plan (arm joints, height, a rate limit) would otherwise
label from where *they* would be, not from where the student drove the robot. After a step
in which the student's command was executed, a teacher with a ``sync(observation, executed,
privileged)`` method is told the executed command and re-plans from the measured state, so
each label is the teacher's action from the state in the data.

Remembered clouds (``remember``, a ``RememberedCloud``): the recorded observation and the
student's carry the current plus the remembered points, moved by the odometry of the commands
executed (teacher's or student's, whichever acted); the teacher and the blind pipeline read the
sensor's observation. A student trained on such data must then be given without its own memory
(``StudentAdapter.load(path, remember=False)``): the collector's is the one it sees.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from recal.digit.adapters import CommandAdapter
from recal.digit.cloud_memory import RememberedCloud
from recal.digit.types import Command, Observation, PrivilegedScene, WBCCommand

from .dataset import ShardWriter, barrier_record
from .distill import label_weight
from .features import ARM_SLICE


def hold_arms_blind(observation: Observation, command: Command) -> WBCCommand:
    """A blind command without IK: the commanded base motion and the current arm joints.
    Pass an IK-based ``blind_fn`` (e.g. ``lambda o, c: HandIK()(c, o.joint_pos[12:20])``) for
    the true blind pipeline."""
    return WBCCommand(command.v, command.omega, command.eta, observation.joint_pos[ARM_SLICE])


class DAggerCollector:
    """teacher, student: ``CommandAdapter``s (student None = teacher-only collection);
    beta: probability that the teacher's command is executed; rng: for that coin."""

    def __init__(self, teacher: CommandAdapter, writer: ShardWriter, student: CommandAdapter | None = None,
                 beta: float = 0.0, blind_fn: Callable[[Observation, Command], WBCCommand] = hold_arms_blind,
                 rng: np.random.Generator | None = None, remember: RememberedCloud | None = None):
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"beta: expected a probability in [0, 1], got {beta}")
        self.teacher, self.student, self.writer = teacher, student, writer
        self.beta = 1.0 if student is None else float(beta)
        self.blind_fn = blind_fn
        self.rng = rng or np.random.default_rng(0)
        self._executed_student: WBCCommand | None = None
        self.remember = remember
        self._executed: WBCCommand | None = None

    def begin_episode(self, observation: Observation, episode_id, task: str = "", level: str = "", seed: int = 0) -> bool:
        """Reset both adapters and start recording; False (and nothing recorded) if the
        writer already has this episode, so a restarted collection skips it."""
        if self.writer.is_done(episode_id):
            return False
        self.teacher.reset(observation)
        if self.student is not None:
            self.student.reset(observation)
        self.writer.begin_episode(episode_id, task, level, seed)
        self._executed_student = None
        self._executed = None
        if self.remember is not None:
            self.remember.reset()
        return True

    def step(self, observation: Observation, command: Command, privileged: PrivilegedScene) -> WBCCommand:
        """Label and record this step; return the command to execute."""
        if self._executed_student is not None and hasattr(self.teacher, "sync"):
            self.teacher.sync(observation, self._executed_student, privileged)
        self._executed_student = None
        label, info = self.teacher.adapt(observation, command, privileged)
        blind = self.blind_fn(observation, command).as_vector()
        barrier = None
        if self.writer.barrier_rows:
            rows = getattr(info.get("base_result"), "rows", None)
            barrier = barrier_record(rows, label.as_vector(), self.writer.barrier_rows)
        seen = observation
        if self.remember is not None:
            if self._executed is not None:
                self.remember.executed(self._executed)
            seen = self.remember.observe(observation)
        self.writer.add(seen, command, label.as_vector(), label_weight(blind, label.as_vector()), blind, barrier)
        if self.student is None or self.rng.random() < self.beta:
            if self.student is not None:
                self.student.adapt(seen, command, None)   # keep its recurrent state in step
            self._executed = label
            return label
        self._executed_student = self.student.adapt(seen, command, None)[0]
        self._executed = self._executed_student
        return self._executed_student

    def end_episode(self) -> None:
        self.writer.end_episode()
