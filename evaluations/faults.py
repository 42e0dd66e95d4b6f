"""Faults a deployed collision-aware WBC meets, injected into an episode (``recal stress``).

A fault changes one thing between the world and the adapter, and nothing else:

- sensor faults: the depth cameras' noise (2 and 4 times the D455 datasheet's "< 2 % at 4 m",
  ``noise_std_per_m2`` 0.01 and 0.02; the simulator's cameras are noiseless otherwise) and dropout (30 and 60 % of the rays), the chest camera
  dead (only the pelvis camera sees), clouds that arrive late (by 3, 5 and 10 control steps:
  60, 100 and 200 ms at 50 Hz, the rest of the observation current; 50 ms is not a whole number
  of control periods, so the first is rounded up), odometry that drifts (the
  reported yaw and yaw rate off by 0.05 rad/s, growing);
- controller faults: the WBC tracking with twice the lag the filters assume (its base velocity
  time constant 0.5 s instead of 0.25), lateral pushes on the pelvis (250 N for 0.2 s every 2 s,
  alternating sides);
- command faults: a NaN upstream command every 25th step (the control loop holds: see
  ``recal.digit.control_loop``), hand targets jumping 0.5 m for 0.5 s every 2 s, commands at
  twice the speed.

Each fault is a small object with three hooks, used by ``runner.run_episode(..., fault=)``:
``sensors`` (the camera configuration), ``episode`` (the upstream command) and ``simulator``
(a wrapper around what the adapter observes and how the WBC acts). Their randomness is drawn
from the episode's seed, so a stress episode is as reproducible as any other.
"""

from __future__ import annotations

import dataclasses
from collections import deque
from dataclasses import dataclass

import numpy as np

from recal.digit import Command
from recal.digit.sensors import PELVIS_CAMERA, SensorConfig
from recal.digit.wbc import ServoWBC

#: sigma(r) = 0.005 r^2 [m]: the D455 datasheet's "< 2 % at 4 m" (the simulator's default is noiseless)
D455_NOISE_PER_M2 = 0.005


@dataclass(frozen=True)
class Fault:
    """No fault: the episode as ``recal eval`` plays it. ``family`` groups a fault's severities
    (one curve of the figure), ``severity`` is its x value there in ``unit``, ``origin`` the
    value that means no fault (0, or 1 for a multiplier); ``kind`` is sensor, controller,
    command (or none)."""

    name: str = "none"
    family: str = "none"
    kind: str = "none"
    severity: float = 0.0
    unit: str = ""
    origin: float = 0.0

    def not_applicable(self, perceives: bool, wbc: str) -> str | None:
        """Why this fault cannot reach a method (None: it can): a sensor fault cannot reach a
        method that reads no sensor (the privileged teachers see the scene itself)."""
        if self.kind == "sensor" and not perceives:
            return "reads no sensor"
        return None

    def sensors(self, sensors: SensorConfig | None) -> SensorConfig | None:
        """The cameras of a perceiving method under this fault (None: it perceives nothing)."""
        return sensors

    def episode(self, episode):
        """The episode with this fault's upstream command."""
        return episode

    def simulator(self, sim, seed: int):
        """The simulator as the adapter meets it under this fault."""
        return sim


class _SimulatorProxy:
    """The simulator with some calls replaced; everything else is the simulator's own."""

    def __init__(self, sim) -> None:
        self._sim = sim

    def __getattr__(self, name):
        return getattr(self._sim, name)


# ---------------------------------------------------------------------------- sensor faults
@dataclass(frozen=True)
class DepthNoise(Fault):
    """Range noise sigma(r) = ``per_m2`` r^2 [m] on every ray."""

    per_m2: float = 0.01

    def sensors(self, sensors):
        return None if sensors is None else dataclasses.replace(sensors, noise_std_per_m2=self.per_m2)


@dataclass(frozen=True)
class Dropout(Fault):
    """Each ray's hit lost with probability ``p``."""

    p: float = 0.3

    def sensors(self, sensors):
        return None if sensors is None else dataclasses.replace(sensors, dropout=self.p)


@dataclass(frozen=True)
class DeadChestCamera(Fault):
    """Only the pelvis camera sees (the same N points, all from it)."""

    def sensors(self, sensors):
        if sensors is None:
            return None
        alive = tuple(m for m in sensors.mounts if m.name != "chest") or (PELVIS_CAMERA,)
        return dataclasses.replace(sensors, mounts=alive)


class _StaleCloud(_SimulatorProxy):
    def __init__(self, sim, delay: int) -> None:
        super().__init__(sim)
        self._clouds: deque = deque(maxlen=delay + 1)

    def observation(self):
        obs = self._sim.observation()
        self._clouds.append((obs.points, obs.points_mask))
        points, mask = self._clouds[0]  # delay steps old (or the oldest there is, at the start)
        return obs.with_cloud(points, mask)


@dataclass(frozen=True)
class StaleCloud(Fault):
    """The cloud of ``delay`` control steps ago with the rest of the observation current."""

    delay: int = 3

    def simulator(self, sim, seed):
        return _StaleCloud(sim, self.delay)


class _DriftingOdometry(_SimulatorProxy):
    def __init__(self, sim, rate: float) -> None:
        super().__init__(sim)
        self._rate = rate

    def observation(self):
        obs = self._sim.observation()
        err = self._rate * self._sim.time  # [rad]: grows with time
        w, x, y, z = obs.base_quat
        c, s = np.cos(err / 2), np.sin(err / 2)  # q_err (about world z) * q
        quat = (c * w - s * z, c * x - s * y, c * y + s * x, c * z + s * w)
        ang = obs.base_ang_vel + (0.0, 0.0, self._rate)
        return dataclasses.replace(obs, base_quat=np.array(quat), base_ang_vel=ang)


@dataclass(frozen=True)
class OdometryDrift(Fault):
    """The reported yaw off by ``rate`` [rad/s] times t, the yaw rate by ``rate``."""

    rate: float = 0.05

    def simulator(self, sim, seed):
        return _DriftingOdometry(sim, self.rate)


# ---------------------------------------------------------------------------- controller faults
@dataclass(frozen=True)
class TrackingLag(Fault):
    """The servo WBC's base velocity lag ``factor`` times its default (what the filters assume)."""

    factor: float = 2.0

    def not_applicable(self, perceives, wbc):
        return None if wbc == "servo" else "the legged WBC has no first-order lag to scale"

    def simulator(self, sim, seed):
        if isinstance(sim.wbc, ServoWBC):
            config = sim.wbc.config
            sim.wbc = ServoWBC(dataclasses.replace(config, tau=config.tau * self.factor))
            sim.wbc.reset(sim.state())
        return sim


class _Pushed(_SimulatorProxy):
    def __init__(self, sim, force: float, duration: float, period: float) -> None:
        super().__init__(sim)
        self._force, self._duration, self._period = force, duration, period
        self._body = sim.model.body(sim.base_body).id

    def step(self, command):
        t = self._sim.time
        phase, k = t % self._period, int(t // self._period)
        push = k >= 1 and phase < self._duration  # the first one 2 s in
        side = 1.0 if k % 2 else -1.0
        yaw = float(self._sim.state().base_pose[3])
        lateral = np.array([-np.sin(yaw), np.cos(yaw), 0.0])  # the pelvis's left in the world
        self._sim.data.xfrc_applied[self._body, :3] = side * self._force * lateral if push else 0.0
        try:
            return self._sim.step(command)
        finally:
            self._sim.data.xfrc_applied[self._body, :3] = 0.0


@dataclass(frozen=True)
class LateralPush(Fault):
    """``force`` [N] sideways on the pelvis for ``duration`` [s] every ``period`` [s]."""

    force: float = 250.0
    duration: float = 0.2
    period: float = 2.0

    def simulator(self, sim, seed):
        return _Pushed(sim, self.force, self.duration, self.period)


# ---------------------------------------------------------------------------- command faults
def _with_command(episode, command):
    return dataclasses.replace(episode, command=command)


@dataclass(frozen=True)
class NaNCommands(Fault):
    """Every ``every``-th upstream command has NaN velocity (the control loop refuses it)."""

    every: int = 25

    def episode(self, episode):
        upstream, every, calls = episode.command, self.every, [0]

        def command(t, pose):  # the loop asks once per control step
            c = upstream(t, pose)
            calls[0] += 1
            if calls[0] % every == 0:
                return Command(np.array([np.nan, c.v[1]]), c.omega, c.eta, c.hand_right, c.hand_left, c.frozen)
            return c

        return _with_command(episode, command)


@dataclass(frozen=True)
class HandJumps(Fault):
    """Both hand targets ``distance`` [m] off in a random direction for ``duration`` [s] every
    ``period`` [s] (from 1 s in); the direction is drawn from the episode's seed."""

    distance: float = 0.5
    duration: float = 0.5
    period: float = 2.0

    def episode(self, episode):
        upstream = episode.command
        rng = np.random.default_rng([episode.seed, 4242])
        directions = rng.normal(size=(64, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)

        def command(t, pose):
            c = upstream(t, pose)
            k, phase = int((t - 1.0) // self.period), (t - 1.0) % self.period
            if t < 1.0 or phase >= self.duration:
                return c
            off = self.distance * directions[k % len(directions)]
            return Command(c.v, c.omega, c.eta, c.hand_right + off, c.hand_left + off, c.frozen)

        return _with_command(episode, command)


@dataclass(frozen=True)
class FastCommands(Fault):
    """The upstream velocity and turn rate ``factor`` times what the episode asks for."""

    factor: float = 2.0

    def episode(self, episode):
        upstream, f = episode.command, self.factor

        def command(t, pose):
            c = upstream(t, pose)
            return Command(f * c.v, f * c.omega, c.eta, c.hand_right, c.hand_left, c.frozen)

        return _with_command(episode, command)


FAULTS: dict[str, Fault] = {f.name: f for f in (
    Fault(),
    DepthNoise("noise-x2", "depth noise", "sensor", 2.0, "x D455 noise", per_m2=2 * D455_NOISE_PER_M2),
    DepthNoise("noise-x4", "depth noise", "sensor", 4.0, "x D455 noise", per_m2=4 * D455_NOISE_PER_M2),
    Dropout("dropout-30", "dropout", "sensor", 0.3, "rays lost", p=0.3),
    Dropout("dropout-60", "dropout", "sensor", 0.6, "rays lost", p=0.6),
    DeadChestCamera("camera-dead", "camera dead", "sensor", 1.0, "chest camera dead"),
    StaleCloud("stale-60ms", "stale cloud", "sensor", 0.06, "cloud age [s]", delay=3),
    StaleCloud("stale-100ms", "stale cloud", "sensor", 0.10, "cloud age [s]", delay=5),
    StaleCloud("stale-200ms", "stale cloud", "sensor", 0.20, "cloud age [s]", delay=10),
    OdometryDrift("odometry-drift", "odometry drift", "sensor", 0.05, "yaw drift [rad/s]", rate=0.05),
    TrackingLag("lag-x2", "tracking lag", "controller", 2.0, "x assumed lag", 1.0, factor=2.0),
    LateralPush("push", "lateral push", "controller", 250.0, "push [N]"),
    NaNCommands("nan-command", "NaN command", "command", 1.0, "every 25th step"),
    HandJumps("hand-jump", "hand jump", "command", 0.5, "jump [m]"),
    FastCommands("speed-x2", "fast command", "command", 2.0, "x commanded speed", 1.0, factor=2.0),
)}


def get_fault(name: str) -> Fault:
    """The fault named ``name`` (``ValueError`` naming ``faults`` and the known ones otherwise)."""
    if name not in FAULTS:
        raise ValueError(f"faults: unknown {name!r} (expected one of {', '.join(FAULTS)} or all)")
    return FAULTS[name]
