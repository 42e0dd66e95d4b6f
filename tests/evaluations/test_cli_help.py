"""`recal distill --help` and `recal collect --help` list only the options a committed recipe,
the shipped students' commands, a test or the docs use (issue 40)."""

import re

import pytest

from recal.evaluations.cli import main

#: distill options no shipped student or recipe was trained with (removed; git history keeps them)
REMOVED_DISTILL = ("--previous-input", "--no-previous-input", "--previous-base", "--previous-noise",
                   "--relative-values", "--barrier-weight", "--barrier-margin", "--blind-input", "--no-blind-input",
                   "--distance-bias", "--no-distance-bias", "--stationary-base-weight")
#: what the recipe's distill stages pass, the shipped students' commands name, and the docs show
KEPT_DISTILL = ("--encoder", "--seed", "--data", "--out", "--iterations", "--resume", "--batch-size", "--lr",
                "--lr-min", "--threads", "--device", "--train-points", "--unsafe-step-weight", "--init",
                "--checkpoint-every", "--export")
#: what the recipe's collect stages pass (and --label-margin, --barrier-rows: the shipped student's
#: chain and --unsafe-step-weight's rows; --reach-teacher, --loco-teacher: the paper's teachers as labels)
KEPT_COLLECT = ("--tasks", "--levels", "--episodes", "--seed", "--workers", "--student", "--beta",
                "--reach-teacher", "--loco-teacher", "--label-margin", "--barrier-rows", "--memory",
                "--chest-pitch", "--out")


def _help(capsys, command: str) -> set[str]:
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    return set(re.findall(r"--[a-z][a-z-]*", capsys.readouterr().out))


def test_distill_help_lists_no_removed_option(capsys):
    options = _help(capsys, "distill")
    assert not options & set(REMOVED_DISTILL)
    assert set(KEPT_DISTILL) <= options


def test_collect_help_lists_the_recipes_options_and_no_removed_distill_option(capsys):
    options = _help(capsys, "collect")
    assert set(KEPT_COLLECT) <= options
    assert not options & set(REMOVED_DISTILL)           # its help names no removed distill option either


def test_average_help_has_no_walking_gain(capsys):
    assert "--walking-gain" not in _help(capsys, "average")
