"""Replays are identical: a fixed set of episodes (every method, every task, Easy and Hard)
gives the records and traces committed before the architecture redesign (``replay_cases``).

A refactor that is meant to keep behaviour (a module moved, a loop merged, a registry for an
if/elif) must pass this unchanged; a change that is meant to alter behaviour re-records the
reference and says so in its commit.
"""

import numpy as np
import pytest

from replay_cases import case_key, cases, load_reference, replay_all

#: Joint angles [rad] and pelvis pose [m, rad] may differ by floating-point rounding only: the
#: same maths in another order of operations (a QP's rows assembled by other code) differs in
#: its last digits, and the servo's dynamics carry that along (seen: 2e-9 rad after 0.3 s).
#: A behaviour change moves them by millimetres and milliradians.
TRACE_TOLERANCE = 1e-6
#: Record values (distances [m], forces [N], Dev) likewise (seen: 3e-11 m).
RECORD_TOLERANCE = 1e-6


@pytest.fixture(scope="module")
def replays():
    return replay_all()


@pytest.fixture(scope="module")
def reference():
    return load_reference()


def test_the_reference_covers_every_method_and_task(reference):
    from recal.evaluations.methods import METHOD_NAMES
    from recal.evaluations.tasks import TASK_NAMES

    recorded = {tuple(k.split("/")) for k in reference}
    assert {m for m, _, _ in recorded} == set(METHOD_NAMES)
    assert {t for _, t, _ in recorded} == set(TASK_NAMES)
    assert len(recorded) == len(cases()) == 84


def _differences(got, want, path=""):
    """Every leaf where two records differ beyond rounding (``RECORD_TOLERANCE``)."""
    if isinstance(want, dict):
        keys = set(got) | set(want)
        return [d for k in sorted(keys) for d in _differences(got.get(k), want.get(k), f"{path}.{k}")]
    if isinstance(want, float) and isinstance(got, float):
        close = got == pytest.approx(want, rel=RECORD_TOLERANCE, abs=RECORD_TOLERANCE)
        return [] if close else [f"{path}: {got} != {want}"]
    return [] if got == want else [f"{path}: {got!r} != {want!r}"]


@pytest.mark.parametrize("case", cases(), ids=lambda c: case_key(*c))
def test_an_episode_replays_as_recorded(case, replays, reference):
    got, want = replays[case_key(*case)], reference[case_key(*case)]
    # the fields recorded then (a record may have gained fields since: success, final hand error)
    assert not _differences({k: got["record"].get(k) for k in want["record"]}, want["record"])
    assert len(got["trace"]) == len(want["trace"])
    np.testing.assert_allclose(np.array(got["trace"]), np.array(want["trace"]), rtol=0, atol=TRACE_TOLERANCE)
