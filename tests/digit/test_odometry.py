"""CommandOdometry: the reference WBC's tracking model run on the commands it received."""

import numpy as np

from recal.digit import DigitKinematics, DigitSimulator, SimConfig, WBCCommand, standing_configuration
from recal.digit.odometry import CommandOdometry
from recal.digit.wbc import RobotState, ServoWBC


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def test_the_estimate_equals_the_servo_wbcs_references_for_any_commands():
    rng = np.random.default_rng(0)
    wbc, odometry = ServoWBC(), CommandOdometry()
    q = standing_configuration()
    state = RobotState(np.array([0.0, 0.0, 1.0, 0.0]), np.zeros(4), q, np.zeros_like(q))
    wbc.reset(state)
    for _ in range(400):  # commands inside and beyond the envelope, heights beyond the range
        command = WBCCommand(rng.uniform(-2.0, 2.0, 2), rng.uniform(-2.0, 2.0), rng.uniform(0.6, 1.2), q[12:])
        wbc.act(state, command)
        odometry.executed(command.v, command.omega, command.eta)
        np.testing.assert_allclose(odometry.velocity, [*wbc.v_ref, wbc.omega_ref], atol=1e-12)
        assert abs(odometry.height - wbc.height_ref) < 1e-12


def test_motion_reads_the_yaw_change_from_the_imu_and_the_translation_from_the_estimate():
    odometry = CommandOdometry()
    for _ in range(50):
        odometry.executed((0.5, 0.0), 0.0, 1.0)
    first = odometry.motion(_yaw_quat(3.1))       # no previous yaw: the turn-rate estimate (0)
    assert first[2] == 0.0 and abs(first[0] - odometry.velocity[0] * 0.02) < 1e-15
    # across the +-pi seam: +0.1 rad, not -2 pi + 0.1
    assert abs(odometry.motion(_yaw_quat(3.1 + 0.1))[2] - 0.1) < 1e-9


def test_integrated_motion_follows_the_simulated_base_within_a_few_centimetres():
    """On the servoed reference WBC the odometry is off only by the base servo's own lag."""
    kin = DigitKinematics()
    from recal.evaluations.tasks import make_episode

    episode = make_episode("frozen-arm", "easy", 3, kin)
    sim = DigitSimulator(episode.scene, episode.held, config=SimConfig(), seed=3)
    sim.reset(episode.start_pose, episode.start_q)
    odometry = CommandOdometry()
    start = sim.state().base_pose.copy()
    pose = np.zeros(3)                               # x, y, yaw in the start frame
    q = sim.state().q
    for k in range(200):
        command = WBCCommand((0.6, 0.15 * np.sin(k / 30)), 0.3 * np.cos(k / 40), 1.0, q[12:])
        sim.step(command)
        odometry.executed(command.v, command.omega, command.eta)
        dx, dy, dyaw, _ = odometry.motion(sim.observation().base_quat)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        pose += [c * dx - s * dy, s * dx + c * dy, dyaw]
    true = sim.state().base_pose
    c, s = np.cos(start[3]), np.sin(start[3])
    rel = true[:2] - start[:2]
    rel = np.array([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1]])
    travelled = np.hypot(*rel)
    assert travelled > 1.5                                   # it did walk
    assert np.hypot(*(rel - pose[:2])) < 0.08                # measured ~5 cm: the servo lags ~0.1 s more
    assert abs(np.angle(np.exp(1j * (true[3] - start[3] - pose[2])))) < 1e-3   # IMU yaw after the first step (estimated)
