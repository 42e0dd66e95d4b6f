"""The runner: the same seed gives the same table, and an interrupted run resumes."""

import json

import pytest

from recal.evaluations.runner import run_eval
from recal.evaluations.table import format_table


def _strip(records):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in records]


def test_same_seed_gives_the_same_results_and_table(tmp_path):
    a = run_eval("blind,teacher", "frozen-arm,reach", "hard", 1, 3, 1, tmp_path / "a")
    b = run_eval("blind,teacher", "frozen-arm,reach", "hard", 1, 3, 2, tmp_path / "b")
    assert _strip(a) == _strip(b)
    assert format_table(a) == format_table(b)


def test_an_interrupted_run_resumes_without_repeating_episodes(tmp_path):
    out = tmp_path / "run"
    run_eval("blind", "reach", "easy", 1, 0, 1, out)
    first = (out / "results.jsonl").read_text().splitlines()
    records = run_eval("blind", "reach", "easy,hard", 1, 0, 1, out)
    lines = (out / "results.jsonl").read_text().splitlines()
    assert lines[: len(first)] == first and len(lines) == 2
    assert [r["level"] for r in records] == ["easy", "hard"]
    assert json.loads((out / "results.json").read_text())[0] == json.loads(first[0])


def test_a_reach_only_method_is_skipped_on_locomotion_cells():
    from recal.evaluations.tasks import LOCOMOTION_TASKS, REACH_TASKS
    from recal.evaluations.methods import METHODS, applies

    assert all(applies(m, t) for m in METHODS if m != "teacher-rl" for t in LOCOMOTION_TASKS + REACH_TASKS)
    assert [m for m, spec in METHODS.items() if spec.reach_only] == ["teacher-rl"]
    assert all(applies("teacher-rl", t) for t in REACH_TASKS)
    assert not any(applies("teacher-rl", t) for t in LOCOMOTION_TASKS)


def test_the_shield_alone_keeps_the_blind_command_off_what_the_cameras_see():
    from recal.digit import DigitKinematics
    from recal.evaluations.methods import make_adapter, needs_perception
    from recal.evaluations.runner import run_episode

    assert needs_perception("blind+shield") and not needs_perception("blind")
    # Easy frozen-arm seed 5: the blind command drives into an obstacle in front of the cameras
    blind = run_episode("frozen-arm", "easy", 5, "blind")
    shielded = run_episode("frozen-arm", "easy", 5, "blind+shield")
    assert blind["cf"] == 0 and blind["time_in_contact_s"] > 0.0
    assert shielded["cf"] == 1 and shielded["min_distance"] > 0.0
    assert shielded["progress"] > 0.9  # it went round, not stopped in front
    arms = {task: make_adapter("blind+shield", task, DigitKinematics()).config.arms is not None for task in ("reach", "carrying")}
    assert arms == {"reach": True, "carrying": False}


def test_the_config_comes_from_flags_then_the_environment_and_a_bad_value_is_named():
    from recal.evaluations import methods
    from recal.evaluations.methods import EvalConfig

    assert EvalConfig.from_env({}) == EvalConfig()
    env = {methods.STUDENT_RUNTIME_ENV: "onnx", methods.CHECKPOINT_ENV: "/ckpts"}
    config = EvalConfig.from_env(env)
    assert config.student_runtime == "onnx" and str(config.students()) == "/ckpts"
    assert EvalConfig.from_env(env, student_runtime="eager").student_runtime == "eager"  # a flag beats the variable
    with pytest.raises(ValueError, match=methods.STUDENT_RUNTIME_ENV):
        EvalConfig.from_env({methods.STUDENT_RUNTIME_ENV: "fast"})
    with pytest.raises(ValueError, match="student_runtime"):
        EvalConfig(student_runtime="fast")
    with pytest.raises(ValueError, match="wbc"):
        EvalConfig(wbc="wheels")


def test_the_student_runtime_is_the_configs():
    from recal.evaluations import methods
    from recal.evaluations.methods import EvalConfig

    assert make_student("recal").runtime == "eager"
    onnx = EvalConfig(student_runtime="onnx")
    student = make_student("recal", onnx)
    assert student.runtime == "onnx" and student.runtime_step is not None
    assert methods.student_provenance("recal", onnx)["runtime"] == "onnx"


def make_student(method, config=None):
    from recal.digit import DigitKinematics
    from recal.evaluations.methods import EvalConfig, make_adapter

    return make_adapter(method, "reach", DigitKinematics(), config or EvalConfig())


def test_a_compiled_student_is_built_once_per_process_and_each_episode_replays():
    from recal.evaluations import methods
    from recal.evaluations.methods import EvalConfig
    from recal.evaluations.runner import run_episode

    onnx = EvalConfig(student_runtime="onnx")
    methods._compiled_student.cache_clear()
    first, second = make_student("recal", onnx), make_student("recal", onnx)
    assert first is second and first.runtime_step is not None
    assert make_student("recal") is not make_student("recal")  # eager: loaded per episode
    # the reset at each episode's start leaves nothing of the one before: the same episode
    # twice through the one cached student, a different one between them
    a = run_episode("reach-held", "hard", 3, "recal", config=onnx)
    run_episode("reach-held", "easy", 4, "recal", config=onnx)
    b = run_episode("reach-held", "hard", 3, "recal", config=onnx)
    assert methods._compiled_student.cache_info().currsize == 1
    assert _strip([a]) == _strip([b])
    assert a["student"]["runtime"] == "onnx"
