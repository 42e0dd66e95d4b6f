"""Teacher-forced imitation error of a student on recorded data (``recal imitation``).

The student runs over whole recorded episodes as the data saw them (the recorded
observations, its recurrent state carried from chunk to chunk, the recorded previous
commands), and each of its commands is compared with the teacher's label of that step, per
task and level. Beside the error it reports two properties of the labels themselves: how far
a label's arm targets move from the step before (``label_step``) and how far they lead the
measured arm joints (``plan_lead``): the analytic teachers integrate a plan the servo follows,
and a student reads only the measured joints.

All arm figures are per step the largest arm-joint difference [rad]; ``base_error`` is the
norm of the (v_x, v_y) difference [m/s], ``omega_error`` [rad/s], ``height_error`` [m].
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np

from recal.learning.dataset import ChunkDataset
from recal.learning.features import WBC_ARM_SLICE
from recal.learning.replay import replay_episode
from recal.learning.student import StudentAdapter

QUANTILES = {"mean": None, "median": 0.5, "p90": 0.9}


def _summary(x: np.ndarray) -> dict[str, float]:
    return {name: float(np.mean(x) if q is None else np.quantile(x, q)) for name, q in QUANTILES.items()}


def imitation_error(checkpoint: str, data: str | list[str], episodes_per_cell: int | None = 10,
                    points: int | None = None) -> dict:
    """Per ``task/level`` of the data: the student's error against the labels and the labels'
    step and lead, each as mean / median / p90 over the steps of the first
    ``episodes_per_cell`` episodes of the cell (None: all). points: as ``recal.learning.replay.replay_episode``
    (default: the checkpoint's ``deploy_points``, else the whole cloud)."""
    if episodes_per_cell is not None and episodes_per_cell < 1:
        raise ValueError(f"episodes_per_cell: must be at least 1 or None, got {episodes_per_cell}")
    # the deployed student's policy and point count (None: the checkpoint's deploy_points)
    student = StudentAdapter.load(checkpoint, remember=False, **({} if points is None else {"points": points}))
    policy, points = student.policy, student.points
    dataset = ChunkDataset(data)
    cells: dict[str, list[int]] = defaultdict(list)
    for i, e in enumerate(dataset.episodes):
        cell = cells[f"{e.get('task', '')}/{e.get('level', '')}"]
        if episodes_per_cell is None or len(cell) < episodes_per_cell:
            cell.append(i)
    if not cells:
        raise ValueError(f"data: {data} holds no episodes")
    report = {}
    for cell, episodes in sorted(cells.items()):
        rows = defaultdict(list)
        for i in episodes:
            run = replay_episode(policy, dataset, i, points)
            c, y, q = student.limits.clip(run["command"]), run["label"], run["arms"]
            rows["arm_error"].append(np.abs(c[:, WBC_ARM_SLICE] - y[:, WBC_ARM_SLICE]).max(axis=1))
            rows["base_error"].append(np.linalg.norm(c[:, 0:2] - y[:, 0:2], axis=1))
            rows["omega_error"].append(np.abs(c[:, 2] - y[:, 2]))
            rows["height_error"].append(np.abs(c[:, 3] - y[:, 3]))
            rows["label_step"].append(np.abs(np.diff(y[:, WBC_ARM_SLICE], axis=0)).max(axis=1))
            rows["plan_lead"].append(np.abs(y[:, WBC_ARM_SLICE] - q).max(axis=1))
        report[cell] = {"episodes": len(episodes), "steps": int(sum(len(r) for r in rows["arm_error"])),
                        **{name: _summary(np.concatenate(r)) for name, r in rows.items()}}
    return {"checkpoint": checkpoint, "data": data if isinstance(data, str) else ",".join(data),
            "points": points, "cells": report}
