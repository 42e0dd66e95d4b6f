"""Faults of ``recal stress``: each changes what it says and nothing else, and an episode under
any of them ends without an exception."""

import dataclasses

import numpy as np
import pytest

from recal.digit import DigitKinematics
from recal.digit.sensors import SensorConfig
from recal.digit.legged import quat_yaw
from recal.evaluations.faults import D455_NOISE_PER_M2, FAULTS, get_fault
from recal.evaluations.methods import make_adapter
from recal.evaluations.runner import make_simulator, play, run_episode
from recal.evaluations.tasks import make_episode

KIN = DigitKinematics()


def _episode(task="frozen-arm", seed=3, fault="none"):
    return get_fault(fault).episode(make_episode(task, "hard", seed, KIN))


def test_sensor_faults_change_the_cameras_and_cannot_reach_a_privileged_teacher():
    cams = SensorConfig()
    assert FAULTS["noise-x4"].sensors(cams).noise_std_per_m2 == 0.02
    assert FAULTS["noise-x2"].sensors(cams).noise_std_per_m2 == 2 * D455_NOISE_PER_M2  # twice the datasheet's
    assert FAULTS["dropout-60"].sensors(cams).dropout == 0.6
    dead = FAULTS["camera-dead"].sensors(cams)
    assert [m.name for m in dead.mounts] == [m.name for m in cams.mounts if m.name != "chest"]
    assert FAULTS["dropout-30"].sensors(None) is None
    for name, fault in FAULTS.items():
        reason = fault.not_applicable(perceives=False, wbc="servo")
        assert (reason is not None) == (fault.kind == "sensor"), name
        assert fault.not_applicable(perceives=True, wbc="servo") is None
    assert FAULTS["lag-x2"].not_applicable(True, "legged") is not None


def test_unknown_fault_is_refused_by_name():
    with pytest.raises(ValueError, match="faults: unknown 'bogus'"):
        get_fault("bogus")


def test_stale_cloud_is_the_cloud_of_delay_steps_ago_with_the_rest_current():
    ep = _episode(task="carrying")
    sim = make_simulator(ep, "blind+shield", 3)
    raw = []
    read = sim.observation
    sim.observation = lambda: raw.append(read()) or raw[-1]
    stale = FAULTS["stale-100ms"].simulator(sim, 3)
    adapter = make_adapter("blind", ep.spec, KIN)
    seen = [step.observation for step, _ in zip(play(ep, stale, adapter), range(12))]
    delay = FAULTS["stale-100ms"].delay
    for k, obs in enumerate(seen):
        assert np.array_equal(obs.points, raw[max(0, k - delay)].points)
        assert np.array_equal(obs.joint_pos, raw[k].joint_pos)
    assert not np.array_equal(raw[10].points, raw[10 - delay].points)  # the clouds did change


def test_odometry_drift_turns_the_reported_yaw_at_its_rate():
    ep = _episode()
    sim = make_simulator(ep, "blind+shield", 3)
    drift = FAULTS["odometry-drift"].simulator(sim, 3)
    adapter = make_adapter("blind", ep.spec, KIN)
    for step, _ in zip(play(ep, drift, adapter), range(60)):
        pass
    true, seen = sim.observation(), drift.observation()
    err = quat_yaw(seen.base_quat) - quat_yaw(true.base_quat)
    assert err == pytest.approx(0.05 * sim.time, abs=1e-9) and err > 0.05
    assert seen.base_ang_vel[2] - true.base_ang_vel[2] == pytest.approx(0.05)
    assert np.array_equal(seen.points, true.points)


def test_tracking_lag_doubles_the_servo_wbc_time_constant():
    ep = _episode()
    sim = make_simulator(ep, "blind", 3)
    tau = sim.wbc.config.tau
    assert FAULTS["lag-x2"].simulator(sim, 3).wbc.config.tau == pytest.approx(2 * tau)


def _base_track(fault, steps=130):
    ep = _episode(fault=fault)
    sim = FAULTS[fault].simulator(make_simulator(ep, "blind", 3), 3)
    adapter = make_adapter("blind", ep.spec, KIN)
    poses = []
    for step in play(ep, sim, adapter):
        poses.append(sim.state().base_pose.copy())
        if step.index == steps:
            break
    return np.array(poses)


def test_a_push_moves_the_pelvis_sideways_from_two_seconds_on():
    free, pushed = _base_track("none"), _base_track("push")
    assert np.allclose(free[:99], pushed[:99])                       # nothing before the first push at 2 s
    lateral = pushed[-1, 1] - free[-1, 1]                             # heading is about +x here
    assert lateral > 0.03                                             # the first push is to the left
    assert np.all(np.isfinite(pushed))


def test_command_faults_change_the_upstream_command_as_named():
    base, fast, jump = _episode(), _episode(fault="speed-x2"), _episode(fault="hand-jump")
    pose = np.zeros(4)
    for t in (0.0, 0.5, 1.2, 2.0, 3.1, 4.0):
        c, f, j = base.command(t, pose), fast.command(t, pose), jump.command(t, pose)
        assert np.allclose(f.v, 2 * c.v) and f.omega == pytest.approx(2 * c.omega)
        offset = np.linalg.norm(j.hand_right - c.hand_right)
        in_window = t >= 1.0 and (t - 1.0) % 2.0 < 0.5
        assert offset == pytest.approx(0.5 if in_window else 0.0)
        assert np.allclose(j.hand_right - c.hand_right, j.hand_left - c.hand_left)


def test_nan_commands_are_held_and_counted_without_an_exception():
    clean = run_episode("carrying", "hard", 7, "blind+shield")
    record = run_episode("carrying", "hard", 7, "blind+shield", fault=get_fault("nan-command"))
    assert record["fault"] == "nan-command"
    assert record["command_faults"] == record["steps"] // 25
    assert np.isfinite(record["dev"]) and record["cf"] in (0, 1)
    assert record["steps"] == clean["steps"]


def test_no_fault_plays_the_episode_of_recal_eval():
    plain = run_episode("reach-held", "hard", 7, "blind+shield")
    none = run_episode("reach-held", "hard", 7, "blind+shield", fault=get_fault("none"))
    assert none.pop("fault") == "none" and none.pop("command_faults") == 0
    none.pop("infeasible_steps")
    for r in (plain, none):
        r.pop("wall_s")
    assert none == plain
