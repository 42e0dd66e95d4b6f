"""The end-effector filter refuses a non-finite current height by name (issue 42), rather than
returning it as the height target."""

import numpy as np
import pytest

from recal.safety import EndEffectorFilter, ProtectedGeometry
from recal.safety.toy_models import planar_arm


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_non_finite_current_height_is_refused_naming_it(bad):
    model, gmodel = planar_arm(3)
    ee = EndEffectorFilter(ProtectedGeometry(model, gmodel), ["joint1", "joint2", "joint3"], ["hand"], use_height=False)
    target = np.array([[0.75, 0.0, 0.5]])
    for height in (None, 0.9):
        with pytest.raises(ValueError, match="current_height"):
            ee.filter(np.zeros(3), height, target, None, current_height=bad)
    assert np.isfinite(ee.filter(np.zeros(3), None, target, None, current_height=0.9).command).all()
