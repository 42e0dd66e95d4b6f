"""What a teacher keeps from the privileged scene between steps, and its clearance."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from recal.digit import PrivilegedScene
from recal.digit.collision import WorldObstacles


class PrivilegedCache:
    """Checks that a teacher got the privileged scene, notices when the held objects change
    (the protected geometry must be rebuilt), and keeps the obstacles converted to Coal."""

    def __init__(self):
        self._held_key: bytes | None = None
        self._world: WorldObstacles | None = None

    def reset(self, held_objects) -> None:
        self._held_key = held_objects.tobytes()
        self._world = None

    def check(self, privileged: PrivilegedScene | None) -> bool:
        """True when the held objects differ from the last ``reset``. Raises without a scene."""
        if privileged is None:
            raise ValueError("privileged: the teacher needs the privileged scene")
        return privileged.held_objects.tobytes() != self._held_key

    def world(self, privileged: PrivilegedScene) -> WorldObstacles:
        if self._world is None or self._world.source != privileged.obstacles:
            self._world = WorldObstacles(privileged.obstacles)
        return self._world


def grown_clearance(filter_config, margin: float):
    """A copy of a safety filter's config keeping ``margin`` [m] more clearance: its d_min and
    detection range grow by it. ValueError names ``margin`` unless it is finite and >= 0."""
    if not (np.isfinite(margin) and margin >= 0.0):
        raise ValueError(f"margin: expected a finite clearance >= 0 m, got {margin}")
    return replace(filter_config, d_min=filter_config.d_min + margin,
                   detection_range=filter_config.detection_range + margin)
