"""The gait's motion bound covers the legs as the servo WBC moves them, and the lag margin
with a deceleration limit covers the servo's braking."""

import numpy as np
import pytest

from recal.digit import DigitKinematics, DigitSimulator, Scene
from recal.digit.collision import protected_geometry
from recal.digit.bench import leg_motion
from recal.digit.gait import GaitMotionBound
from recal.digit.wbc import ServoWBC, ServoWBCConfig
from recal.evaluations.commands import NOMINAL_LEFT, NOMINAL_RIGHT
from recal.evaluations.tasks import arms_at_targets
from recal.safety import lag_margin

WALKS = [(0.3, 0.0, 0.0), (1.2, 0.0, 0.0), (0.8, 0.3, 0.0), (1.0, 0.2, -0.5), (-0.5, 0.0, 0.0), (0.0, 0.5, 0.0),
         (0.0, 0.0, 0.8)]


@pytest.mark.parametrize("walk", WALKS, ids=[f"{v}_{vy}_{w}" for v, vy, w in WALKS])
def test_the_gait_bound_covers_every_leg_point_in_every_control_period(walk):
    """Each leg primitive's core vertices, in the base frame, move from one control step to
    the next by at most the bound at the executed velocity: horizontally and vertically."""
    kin = DigitKinematics()
    geometry = protected_geometry()
    bound = GaitMotionBound(geometry)
    sim = DigitSimulator(Scene())
    sim.reset((0.0, 0.0, 1.0, 0.0), arms_at_targets(kin, NOMINAL_LEFT, NOMINAL_RIGHT))
    motion = leg_motion(sim, walk, steps=150)
    legs = motion["legs"]
    assert (legs == np.flatnonzero(bound.legs)).all()
    worst = np.zeros(2)
    for velocity, h, v in zip(motion["velocity"], motion["horizontal"], motion["vertical"]):
        D_h, D_v = bound.displacement(velocity, 0.02)
        worst = np.maximum(worst, [(h / D_h[legs]).max(), (v / D_v[legs]).max()])
    assert worst.max() <= 1.0, worst
    assert worst[0] >= 0.4 * 1.25 / bound.margin  # the legs did move: the bound is not vacuous
    assert not bound.legs[[geometry.index(n) for n in ("torso", "pelvis", "left_hand", "right_forearm")]].any()


@pytest.mark.parametrize("speed", [0.2, 0.6, 1.0, 1.2])
def test_the_lag_margin_covers_the_servo_braking_to_a_stop(speed):
    """From speed v, a stop command: the servo travels at most lag_margin(v, tau, accel)
    beyond the commanded zero, and the first-order margin tau v alone falls short above
    the knee speed accel tau."""
    config = ServoWBCConfig()
    wbc = ServoWBC(config)
    wbc.v_ref = np.array([speed, 0.0])
    travelled, dt = 0.0, config.control_dt
    for _ in range(500):
        dv = np.clip(dt / config.tau * (0.0 - wbc.v_ref), -config.accel * dt, config.accel * dt)
        travelled += dt * wbc.v_ref[0]
        wbc.v_ref = wbc.v_ref + dv
    margin = float(lag_margin(np.array([speed]), config.tau, config.accel)[0])
    assert travelled <= margin + dt * speed  # one period of discretisation
    assert margin <= 1.1 * travelled + 1e-3
    if speed > config.accel * config.tau:
        assert config.tau * speed < travelled


def test_the_base_filter_reads_the_gait_bound_once_per_call_and_as_before():
    """The cloud's band and the rows both need the legs' displacement bound: one evaluation per
    call, at the call's velocity, and the same command as a filter that evaluates it each time."""
    from recal.digit.filters import base_velocity_filter
    from recal.safety import BaseFilterConfig, PointCloudObstacles

    kin = DigitKinematics()
    rng = np.random.default_rng(3)
    wall = np.column_stack([np.full(400, 0.45), rng.uniform(-0.6, 0.6, 400), rng.uniform(0.0, 1.6, 400)])
    cloud = PointCloudObstacles(wall - [0.0, 0.0, 1.0])  # base frame: the pelvis 1 m up
    q = kin.to_pinocchio(arms_at_targets(kin, NOMINAL_LEFT, NOMINAL_RIGHT))
    cached, fresh = (base_velocity_filter(kin, None, BaseFilterConfig()) for _ in range(2))
    calls = []
    evaluate = cached.relative_motion.displacement
    cached.relative_motion.displacement = lambda v, dt: calls.append(np.array(v)) or evaluate(v, dt)
    for v in ([0.6, 0.0, 0.0], [0.3, 0.1, 0.2], [0.6, 0.0, 0.0]):
        n = len(calls)
        a = cached.filter(q, np.array([0.8, 0.0, 0.0]), cloud, current_velocity=np.array(v))
        fresh.barrier._displaced = None                                    # no memory: evaluated every time
        b = fresh.filter(q, np.array([0.8, 0.0, 0.0]), cloud, current_velocity=np.array(v))
        assert len(calls) - n == 1 and np.array_equal(calls[-1], v)        # once, at this call's velocity
        np.testing.assert_array_equal(a.command, b.command)
        assert a.active_pairs                                              # the wall is in range: rows were made
