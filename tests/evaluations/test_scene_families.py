"""Scene families: each makes what it says for the three locomotion tasks, labels passable
scenes by its rule, and leaves the three levels' episodes as they were."""

import numpy as np
import pytest

from recal.digit import DigitKinematics
from recal.evaluations.scene_families import FAMILIES, GAP_BAND, HELD_OUT, gap_bounds
from recal.evaluations.tasks import LOCOMOTION_TASKS, body_extent, expand_levels, make_episode, plays

KIN = DigitKinematics()


def _gap_width(episode):
    left, right = (o for o in episode.scene.obstacles if o.name.startswith("gap_jamb"))
    inner = [o.position[:2] - o.size[0] * o.rotation[:2, 0] for o in (left, right)]  # x: outward from the gap
    return float(np.linalg.norm(inner[0] - inner[1]))


@pytest.mark.parametrize("task", LOCOMOTION_TASKS)
def test_gaps_are_passable_exactly_when_the_body_fits_sideways(task):
    labels = []
    for seed in range(24):
        ep = make_episode(task, "gap", seed, KIN)
        sideways, _ = gap_bounds(body_extent(KIN, ep.start_q, ep.held))
        width = _gap_width(ep)
        assert abs(width - sideways) >= GAP_BAND - 1e-9             # never on the bound
        assert ep.passable == (width > sideways)
        labels.append(ep.passable)
    assert 6 <= sum(labels) <= 18                                     # both kinds, about half each


def test_frozen_arm_gaps_are_narrower_than_walking_straight_in_needs():
    for seed in range(24):
        ep = make_episode("frozen-arm", "gap", seed, KIN)
        _, straight = gap_bounds(body_extent(KIN, ep.start_q, ep.held))
        assert _gap_width(ep) < straight                              # only a sideways body passes


@pytest.mark.parametrize("family, passable", [("bar", False), ("dead-end", False), ("centreline", True),
                                              ("oblique", True), ("fast", True)])
def test_each_family_is_labelled_by_its_construction(family, passable):
    for seed in range(6):
        ep = make_episode("adaptive-arm", family, seed, KIN)
        assert ep.passable is passable
    if family == "bar":
        (bar,) = [o for o in ep.scene.obstacles if o.name == "bar"]
        bottom = bar.position[2] - bar.size[2]
        assert 0.64 <= bottom <= 1.30 and bar.size[0] >= 1.4          # across the whole way, at hip or chest


def test_a_centreline_obstacle_sits_on_the_path_and_the_track_goes_round_it():
    from recal.evaluations.scene_families import generate_family_scene

    for seed in range(6):
        loco, _ = generate_family_scene("centreline", seed, "frozen-arm", body_extent(
            KIN, make_episode("frozen-arm", "centreline", seed, KIN).start_q, make_episode(
                "frozen-arm", "centreline", seed, KIN).held))
        (o,) = loco.obstacles
        assert abs(o.position[1]) <= 0.05 and np.max(np.abs(loco.offsets)) > 0.4


def test_fast_operators_walk_at_1_to_1_2_m_s_and_the_levels_keep_theirs():
    fast = [make_episode("carrying", "fast", s, KIN).operator_speed for s in range(8)]
    hard = [make_episode("carrying", "hard", s, KIN).operator_speed for s in range(8)]
    assert all(1.0 <= v <= 1.2 for v in fast) and all(0.5 <= v <= 0.8 for v in hard)


def test_families_are_deterministic_and_locomotion_only():
    for family in FAMILIES + HELD_OUT:
        a, b = make_episode("frozen-arm", family, 3, KIN), make_episode("frozen-arm", family, 3, KIN)
        assert [(o.name, o.position.tolist()) for o in a.scene.obstacles] == \
            [(o.name, o.position.tolist()) for o in b.scene.obstacles]
        assert not plays("reach", family) and plays("carrying", family)
    with pytest.raises(ValueError, match="locomotion scene family"):
        make_episode("reach", "gap", 0, KIN)


def test_levels_flag_expands_all_and_families():
    assert expand_levels("all") == ["easy", "medium", "hard"]
    assert expand_levels("families") == list(FAMILIES)
    assert expand_levels("hard,gap") == ["hard", "gap"]
    assert expand_levels("all,families") == ["easy", "medium", "hard", *FAMILIES]  # a recipe's every scene
    assert expand_levels("held-out") == list(HELD_OUT) and not set(HELD_OUT) & set(expand_levels("all,families"))
    with pytest.raises(ValueError, match="levels: unknown 'narrow'"):
        expand_levels("narrow")


@pytest.mark.parametrize("task", ["adaptive-arm", "frozen-arm", "carrying"])
def test_held_out_families_stand_into_the_path_and_stay_passable(task):
    from recal.evaluations.scene_families import BodyExtent, generate_family_scene

    body = BodyExtent(0.6, 0.9)
    for seed in range(12):
        slalom, _ = generate_family_scene("slalom", seed, task, body)
        ys = [o.position[1] for o in slalom.scene.obstacles]
        assert len(ys) >= 2 and all(a * b < 0 for a, b in zip(ys, ys[1:]))                # alternate sides
        edges = [abs(o.position[1]) - o.size[0 if o.kind == "cylinder" else 1] for o in slalom.scene.obstacles]
        assert all(0.1 - 1e-9 <= e <= 0.25 + 1e-9 for e in edges)                          # nearer than the body's 0.4 m
        turn, _ = generate_family_scene("corridor-turn", seed, task, body)
        assert turn.path.shape == (4, 2) and abs(abs(turn.path[-1, 1]) - 2.5) < 1e-9        # a 90 degree turn
        table, _ = generate_family_scene("table", seed, task, body)
        tops = [o for o in table.scene.obstacles if o.name.endswith("_top")]
        assert len(tops) == 2 and all(0.94 <= o.position[2] + o.size[2] <= 1.05 for o in tops)
        assert all(0.15 - 1e-9 <= abs(o.position[1]) - o.size[1] <= 0.35 + 1e-9 for o in tops)  # the edge in reach
        shelf, _ = generate_family_scene("overhang", seed, task, body)
        board = next(o for o in shelf.scene.obstacles if o.name == "overhang_board")
        assert 0.98 <= board.position[2] <= 1.4 and abs(board.position[1]) - board.size[1] < 0.41
        for scene in (slalom, turn, table, shelf):
            assert scene.passable and scene.offsets is not None                             # a way exists
