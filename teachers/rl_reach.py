"""``RLReachTeacher``: the recurrent PPO reach teacher as a ``CommandAdapter``.

Each control step it builds the privileged observation (``ResidualReach.observe``: furniture
boxes, held-object extents, proximity rays, active arms, upper-body contacts, the upstream hand
targets), runs the recurrent actor deterministically (the mean action, its LSTM state carried
between steps and cleared on ``reset``) and returns the blind IK command plus the residual
(height, two 4-d arms). The actor is rsl-rl's ``RNNModel``, as trained by ``recal train
reach-teacher``; a checkpoint holds its weights (with the observation normaliser), its
constructor arguments and the ``ResidualConfig`` it was trained with.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from recal.digit import Command, DigitKinematics, Observation, PrivilegedScene, WBCCommand
from recal.digit.adapters import AdapterInfo

from .reach_env import ACTION_DIM, OBS_DIM, ResidualConfig, ResidualReach

CHECKPOINT_FORMAT = "recal-rl-reach-teacher/1"


@dataclass
class RLReachInfo(AdapterInfo):
    """action: the actor's mean action this step (height, two 4-d arm residuals, normalised);
    blind: the blind IK command it is a residual on."""

    action: np.ndarray | None = None
    blind: WBCCommand | None = None


def build_actor(model: dict):
    """rsl-rl's recurrent actor (``RNNModel``) for the reach observation, from its kwargs."""
    from rsl_rl.models import RNNModel
    from tensordict import TensorDict

    obs = TensorDict({"policy": torch.zeros(1, OBS_DIM)}, batch_size=[1])
    return RNNModel(obs, {"actor": ["policy"]}, "actor", ACTION_DIM, **model)


def export_checkpoint(path: str, actor_state: dict, model: dict, residual: ResidualConfig, meta: dict) -> None:
    """Write a deployable checkpoint: actor weights, model kwargs, residual config, ``meta``."""
    torch.save({"format": CHECKPOINT_FORMAT, "actor_state_dict": actor_state, "model": model,
                "residual": asdict(residual), "meta": meta}, path)


class RLReachTeacher:
    """The recurrent PPO reach teacher (see module docstring)."""

    name = "teacher-rl"

    def __init__(self, actor, residual: ResidualConfig = ResidualConfig(), kin: DigitKinematics | None = None):
        self.actor = actor.eval()
        self.io = ResidualReach(kin, residual)
        self.last_observation, self.last_action = np.zeros(OBS_DIM, np.float32), np.zeros(ACTION_DIM)

    @classmethod
    def load(cls, path: str, kin: DigitKinematics | None = None) -> "RLReachTeacher":
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
        if ckpt.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"path: {path} is not an RL reach teacher checkpoint (format {ckpt.get('format')!r})")
        actor = build_actor(ckpt["model"])
        actor.load_state_dict(ckpt["actor_state_dict"])
        teacher = cls(actor, ResidualConfig(**ckpt["residual"]), kin)
        teacher.meta = ckpt.get("meta", {})
        return teacher

    def reset(self, observation: Observation) -> None:
        self.io.reset(observation.joint_pos)
        self.actor.reset()  # clears the LSTM state

    def adapt(self, observation: Observation, command: Command,
              privileged: PrivilegedScene | None) -> tuple[WBCCommand, RLReachInfo]:
        if privileged is None:
            raise ValueError("privileged: the teacher needs the privileged scene")
        regions = {c.region for c in privileged.contacts}
        obs = self.io.observe(observation.joint_pos, observation.joint_vel, privileged.base_pose,
                              privileged.held_objects, privileged.obstacles, regions, command)
        from tensordict import TensorDict

        with torch.inference_mode():
            action = self.actor(TensorDict({"policy": torch.from_numpy(obs)[None]}, batch_size=[1]))[0].numpy()
        self.last_observation, self.last_action = obs, action.astype(float)
        return self.io.act(self.last_action), RLReachInfo(action=self.last_action, blind=self.io.blind)
