"""DAgger collection: the teacher labels every step, the student acts, data lands in shards."""

import numpy as np
import pytest

from recal.digit import WBCCommand
from recal.learning import ChunkDataset, DAggerCollector, ShardWriter, StudentAdapter, RecurrentPolicy
from recal.learning.synthetic import synthetic_observation


class BrakingTeacher:
    """Halves the commanded forward speed; reads the privileged scene it is given."""

    def __init__(self):
        self.resets = 0
        self.seen_privileged = []

    def reset(self, observation):
        self.resets += 1

    def adapt(self, observation, command, privileged):
        self.seen_privileged.append(privileged)
        return WBCCommand(command.v * 0.5, command.omega, command.eta, observation.joint_pos[12:20]), {}


class SpyStudent:
    def __init__(self):
        self.privileged = []

    def reset(self, observation):
        pass

    def adapt(self, observation, command, privileged):
        self.privileged.append(privileged)
        return WBCCommand(command.v, command.omega, command.eta, observation.joint_pos[12:20]), {}


def test_student_acts_teacher_labels_and_weights_mark_the_correction(tmp_path, make_command):
    teacher, student = BrakingTeacher(), SpyStudent()
    writer = ShardWriter(str(tmp_path))
    dagger = DAggerCollector(teacher, writer, student, beta=0.0)
    obs = synthetic_observation(16)
    assert dagger.begin_episode(obs, "ep0", task="locomotion", level="hard", seed=3)
    cmd = make_command(vx=0.8)
    for _ in range(5):
        act = dagger.step(obs, cmd, privileged="scene")
        np.testing.assert_allclose(act.v, cmd.v)                      # beta 0: the student's command
    dagger.end_episode()
    writer.close()
    assert teacher.resets == 1 and teacher.seen_privileged == ["scene"] * 5
    assert student.privileged == [None] * 5
    item = ChunkDataset(str(tmp_path))[0]
    np.testing.assert_allclose(item["label"][:5, 0].numpy(), 0.4, rtol=1e-6)
    assert (item["weight"][:5, :3] == 5.0).all() and (item["weight"][:5, 3:] == 1.0).all()
    assert not dagger.begin_episode(obs, "ep0")                           # done: skipped on restart


def test_teacher_only_collection_executes_the_label(tmp_path, make_command):
    dagger = DAggerCollector(BrakingTeacher(), ShardWriter(str(tmp_path)))
    obs = synthetic_observation(16)
    dagger.begin_episode(obs, 1)
    act = dagger.step(obs, make_command(vx=0.8), privileged=None)
    np.testing.assert_allclose(act.v[0], 0.4)


def test_a_real_student_adapter_can_be_the_actor(tmp_path, make_command):
    student = StudentAdapter(RecurrentPolicy("voxel", proj_dim=32, hidden_size=32, encoder_kwargs=dict(channels=(8, 8, 8))))
    dagger = DAggerCollector(BrakingTeacher(), ShardWriter(str(tmp_path)), student, beta=0.5,
                             rng=np.random.default_rng(1))
    obs = synthetic_observation(16)
    dagger.begin_episode(obs, 1)
    for _ in range(4):
        assert np.all(np.isfinite(dagger.step(obs, make_command(), privileged=None).as_vector()))


class PlanningTeacher(BrakingTeacher):
    """Records the ``sync`` calls a stateful teacher gets."""

    def __init__(self):
        super().__init__()
        self.synced = []

    def sync(self, observation, executed, privileged):
        self.synced.append((len(self.seen_privileged), executed.v[0]))


def test_a_planning_teacher_replans_from_the_state_after_each_student_step(tmp_path, make_command):
    teacher = PlanningTeacher()
    dagger = DAggerCollector(teacher, ShardWriter(str(tmp_path)), SpyStudent(), beta=0.5,
                             rng=np.random.default_rng(3))
    obs = synthetic_observation(16)
    dagger.begin_episode(obs, "ep")
    executed = [float(dagger.step(obs, make_command(vx=0.8), privileged="scene").v[0]) for _ in range(12)]
    student_steps = [k for k, v in enumerate(executed) if v == 0.8]
    assert 0 < len(student_steps) < 12                                   # both acted
    # sync before step k + 1 exactly when the student's command was executed at step k
    assert [k for k, _ in teacher.synced] == [k + 1 for k in student_steps if k + 1 < 12]
    assert all(v == 0.8 for _, v in teacher.synced)


def test_the_analytic_teachers_sync_to_the_measured_state():
    from recal.digit import DigitKinematics
    from recal.teachers.locomotion import LocomotionTeacher
    from recal.teachers.reach import AnalyticReachTeacher

    kin = DigitKinematics()
    obs = synthetic_observation(16)
    moved = synthetic_observation(16, np.random.default_rng(5))
    executed = WBCCommand((0.3, -0.1), 0.2, 0.9, moved.joint_pos[12:20])
    reach = AnalyticReachTeacher(kin)
    reach.reset(obs)
    reach.sync(moved, executed, None)
    np.testing.assert_array_equal(reach.plan, moved.joint_pos)
    assert reach.height == 0.9
    loco = LocomotionTeacher(kin)
    loco.reset(obs)
    loco.sync(moved, executed)
    np.testing.assert_array_equal(loco.arms, moved.joint_pos[12:20])
    np.testing.assert_allclose(loco.previous, [0.3, -0.1, 0.2])


def test_with_a_cloud_memory_the_data_and_the_student_see_the_points_the_executed_commands_carried(tmp_path,
                                                                                                 make_command):
    from dataclasses import replace

    from recal.digit.cloud_memory import CloudMemoryConfig, RememberedCloud
    from recal.digit.odometry import CommandOdometry

    class Seen(SpyStudent):
        def __init__(self):
            super().__init__()
            self.clouds = []

        def adapt(self, observation, command, privileged):
            self.clouds.append(observation.points[observation.points_mask].copy())
            return super().adapt(observation, command, privileged)

    student = Seen()
    dagger = DAggerCollector(BrakingTeacher(), ShardWriter(str(tmp_path)), student, beta=1.0,
                             remember=RememberedCloud(CloudMemoryConfig(voxel=0.001)))
    base = synthetic_observation(16)
    first = replace(base, points=np.zeros((16, 3), np.float32) + [0.9, 0.2, 0.1], points_mask=np.eye(16, dtype=bool)[0])
    empty = replace(base, points_mask=np.zeros(16, dtype=bool))
    dagger.begin_episode(first, "ep")
    cmd = make_command(vx=0.8)
    reference, x, z = CommandOdometry(), 0.9, 0.1
    for k in range(6):
        act = dagger.step(first if k == 0 else empty, cmd, privileged=None)
        if k < 5:
            reference.executed(act.v, act.omega, act.eta)      # beta 1: the teacher's (halved) command acted
            x -= reference.velocity[0] * 0.02
            z -= reference.last_dz                              # eta 0.95: the pelvis lowers, the world rises
    dagger.end_episode()
    dagger.writer.close()
    item = ChunkDataset(str(tmp_path))[0]
    assert item["points_mask"][:6].sum(dim=1).tolist() == [1] * 6          # recorded: the remembered point
    recorded = item["points"][5][item["points_mask"][5]].numpy()
    np.testing.assert_allclose(recorded, [[x, 0.2, z]], atol=1e-5)
    assert z > 0.12
    np.testing.assert_allclose(student.clouds[5], recorded)                 # the student saw the same cloud


class RecordingStudent(SpyStudent):
    """A student that is told what was executed (as ``StudentAdapter.executed``)."""

    def __init__(self):
        super().__init__()
        self.told = []

    def executed(self, command):
        self.told.append(float(command.v[0]))


def test_the_executed_command_is_recorded_and_a_student_is_told_the_teachers(tmp_path, make_command):
    student = RecordingStudent()
    dagger = DAggerCollector(BrakingTeacher(), ShardWriter(str(tmp_path)), student, beta=0.5,
                             rng=np.random.default_rng(3))
    obs = synthetic_observation(16)
    dagger.begin_episode(obs, "ep")
    acts = [dagger.step(obs, make_command(vx=0.8), privileged=None).as_vector() for _ in range(12)]
    dagger.end_episode()
    dagger.writer.close()
    item = ChunkDataset(str(tmp_path))[0]
    np.testing.assert_allclose(item["executed"][:12].numpy(), np.array(acts), rtol=1e-6)
    teacher_steps = [k for k, a in enumerate(acts) if abs(a[0] - 0.4) < 1e-9]
    assert 0 < len(teacher_steps) < 12 and student.told == [0.4] * len(teacher_steps)


def test_the_analytic_teachers_can_replan_from_the_executed_command():
    from recal.digit import DigitKinematics
    from recal.teachers.locomotion import LocomotionTeacher
    from recal.teachers.reach import AnalyticReachTeacher

    kin = DigitKinematics()
    obs = synthetic_observation(16)
    moved = synthetic_observation(16, np.random.default_rng(5))
    executed = WBCCommand((0.3, -0.1), 0.2, 0.93, moved.joint_pos[12:20] + 0.05)
    reach = AnalyticReachTeacher(kin)
    reach.reset(obs)
    reach.sync(moved, executed, None, plan_from="executed")
    np.testing.assert_array_equal(reach.plan[:12], moved.joint_pos[:12])
    np.testing.assert_array_equal(reach.plan[12:], executed.u)
    assert reach.height == 0.93
    loco = LocomotionTeacher(kin)
    loco.reset(obs)
    loco.sync(moved, executed, plan_from="executed")
    np.testing.assert_array_equal(loco.arms, executed.u)
    for teacher in (reach, loco):
        with pytest.raises(ValueError, match="plan_from"):
            teacher.sync(moved, executed, None, plan_from="target")


class PlanFromTeacher(PlanningTeacher):
    def sync(self, observation, executed, privileged, plan_from="measured"):
        self.synced.append(plan_from)


def test_the_teachers_plan_labels_from_the_measured_state_unless_told_otherwise(tmp_path, make_command):
    obs = synthetic_observation(16)
    for expected in ("measured", "executed"):
        teacher = PlanFromTeacher()
        kwargs = {} if expected == "measured" else {"plan_from": expected}
        dagger = DAggerCollector(teacher, ShardWriter(str(tmp_path / expected)), SpyStudent(), beta=0.0, **kwargs)
        assert dagger.plan_from == expected
        dagger.begin_episode(obs, "ep")
        for _ in range(3):
            dagger.step(obs, make_command(), privileged=None)
        assert teacher.synced == [expected] * 2
    with pytest.raises(ValueError, match="plan_from"):
        DAggerCollector(PlanFromTeacher(), ShardWriter(str(tmp_path / "x")), SpyStudent(), plan_from="target")


@pytest.mark.parametrize("plan_from", ["measured", "executed"])
def test_frozen_arms_keep_the_targets_they_froze_at_after_a_sync(plan_from, make_command):
    from recal.digit import DigitKinematics
    from recal.teachers.locomotion import LocomotionTeacher

    loco = LocomotionTeacher(DigitKinematics(), frozen_arms=True)
    obs = synthetic_observation(16)
    loco.reset(obs)
    held = loco._arm_step(obs.joint_pos, make_command(vx=0.5), None, {})[12:20].copy()
    np.testing.assert_array_equal(held, obs.joint_pos[12:20])
    drifted = synthetic_observation(16, np.random.default_rng(5))
    loco.sync(drifted, WBCCommand((0.5, 0.0), 0.0, 1.0, drifted.joint_pos[12:20] + 0.2), plan_from=plan_from)
    q = loco._arm_step(drifted.joint_pos, make_command(vx=0.5), None, {})
    np.testing.assert_array_equal(q[12:20], held)
    np.testing.assert_array_equal(q[:12], drifted.joint_pos[:12])


def test_an_unknown_plan_from_is_refused_by_name(tmp_path):
    from recal.digit import DigitKinematics
    from recal.teachers.reach import AnalyticReachTeacher

    with pytest.raises(ValueError, match="plan_from"):
        DAggerCollector(BrakingTeacher(), ShardWriter(str(tmp_path)), SpyStudent(), plan_from="planned")
    teacher = AnalyticReachTeacher(DigitKinematics())
    obs = synthetic_observation(16)
    teacher.reset(obs)
    with pytest.raises(ValueError, match="plan_from"):
        teacher.sync(obs, WBCCommand((0.0, 0.0), 0.0, 1.0, obs.joint_pos[12:20]), None, plan_from="planned")
