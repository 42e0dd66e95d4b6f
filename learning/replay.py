"""Teacher-forced replay of a recorded episode through a student.

The episode is replayed as the data saw it (the recorded observations and previous commands,
the recurrent state carried from chunk to chunk), so each of the student's commands can be
compared with the teacher's label of that step (``recal imitation``).
"""

from __future__ import annotations

import numpy as np
import torch

from .dataset import ChunkDataset
from .features import ARM_SLICE, subsample_points
from .policy import RecurrentPolicy


def replay_episode(policy: RecurrentPolicy, dataset: ChunkDataset, episode: int, points: int | None = None
                   ) -> dict[str, np.ndarray]:
    """One recorded episode, teacher-forced: ``command`` (T, 12) the policy's raw (unclipped)
    commands, ``label`` (T, 12) and ``arms`` (T, 8) the measured arm joints. points: cloud
    points read per step (a deployed student's ``points``; None: all), drawn as
    ``StudentAdapter`` draws them."""
    generator = torch.Generator().manual_seed(0)
    hidden = None
    rows: dict[str, list[np.ndarray]] = {"command": [], "label": [], "arms": []}
    with torch.inference_mode():
        for k in dataset.episode_chunks[episode]:
            item = dataset[k]
            batch = {key: value.unsqueeze(0) for key, value in item.items() if value.dim() > 0}
            if points is not None:
                batch = subsample_points(batch, points, generator)
            out, hidden = policy(batch, hidden)
            valid = item["mask"].numpy()
            rows["command"].append(out[0].double().numpy()[valid])
            rows["label"].append(item["label"].double().numpy()[valid])
            rows["arms"].append(item["proprio"].double().numpy()[valid][:, ARM_SLICE])
    return {key: np.concatenate(value) for key, value in rows.items()}
