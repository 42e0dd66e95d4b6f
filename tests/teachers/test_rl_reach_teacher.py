"""The RL reach teacher as a ``CommandAdapter``: save/load, train/deploy parity, method wiring."""

import numpy as np
import pytest
import torch

from recal.digit import CommandAdapter, DigitKinematics, DigitSimulator
from recal.evaluations.tasks import make_episode
from recal.evaluations.methods import make_adapter
from recal.teachers.reach_env import ACTION_DIM, ReachEnv, ResidualConfig
from recal.teachers.rl_reach import RLReachTeacher, build_actor, export_checkpoint
from recal.teachers.train_reach import ACTOR

MODEL = {k: v for k, v in ACTOR.items() if k != "class_name"}


@pytest.fixture(scope="module")
def kin():
    return DigitKinematics()


def _random_actor(seed=0):
    torch.manual_seed(seed)
    actor = build_actor(MODEL)
    with torch.no_grad():
        actor.mlp[-1].weight.normal_(0.0, 0.3)  # an untrained head would act as zero
    return actor


def _play(teacher, episode, steps):
    sim = DigitSimulator(episode.scene, episode.held)
    sim.reset(episode.start_pose, episode.start_q)
    obs, result = sim.observation(), sim.contacts()
    teacher.reset(obs)
    out = []
    for k in range(steps):
        command = episode.command(k * 0.02, sim.state().base_pose)
        wbc, info = teacher.adapt(obs, command, sim.privileged(result))
        out.append(wbc.as_vector())
        result = sim.step(wbc)
        obs = sim.observation()
    return np.array(out)


def test_a_saved_and_loaded_teacher_acts_identically(tmp_path, kin):
    teacher = RLReachTeacher(_random_actor(), ResidualConfig(arm_scale=0.2), kin)
    assert isinstance(teacher, CommandAdapter)
    path = tmp_path / "reach_rl.pt"
    export_checkpoint(str(path), teacher.actor.state_dict(), MODEL, teacher.io.config, {"note": "test"})
    loaded = RLReachTeacher.load(str(path), kin)
    assert loaded.io.config == teacher.io.config and loaded.meta == {"note": "test"}
    episode = make_episode("reach-held", "hard", 0, kin)
    a = _play(teacher, episode, 40)
    b = _play(loaded, make_episode("reach-held", "hard", 0, kin), 40)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a[:, 4:] - a[0, 4:]).max() > 1e-3  # it acted (the arms moved off the start)
    # reset clears the recurrent state: a second episode repeats the first exactly.
    np.testing.assert_array_equal(_play(loaded, make_episode("reach-held", "hard", 0, kin), 40), a)


def test_the_teacher_sees_what_the_environment_trained_it_on(kin):
    """The deployed adapter builds the same observation as ``ReachEnv`` for the same episode."""
    env = ReachEnv(make_episode, num_envs=1, seed=5)
    slot = env.slots[0]
    teacher = RLReachTeacher(_random_actor(1), kin=kin)
    episode = make_episode(slot.task, slot.level, slot.seed, kin)
    sim = DigitSimulator(episode.scene, episode.held)
    sim.reset(episode.start_pose, episode.start_q)
    obs, result = sim.observation(), sim.contacts()
    teacher.reset(obs)
    env_obs = env.get_observations()["policy"][0].numpy()
    for k in range(30):
        command = episode.command(k * 0.02, sim.state().base_pose)
        wbc, info = teacher.adapt(obs, command, sim.privileged(result))
        np.testing.assert_allclose(teacher.last_observation, env_obs, atol=1e-6)
        result = sim.step(wbc)
        obs = sim.observation()
        env_obs, _, done, _ = env.step(torch.from_numpy(info.action.astype(np.float32))[None])
        env_obs = env_obs["policy"][0].numpy()
        if done[0]:  # the environment moved on to its next episode
            break
    assert k >= 10


def test_teacher_rl_is_a_reach_method(kin):
    with pytest.raises(ValueError, match="'teacher-rl' is a reach method"):
        make_adapter("teacher-rl", "adaptive-arm", kin)


def test_actions_are_clipped_to_the_residual_range(kin):
    teacher = RLReachTeacher(_random_actor(), kin=kin)
    episode = make_episode("reach", "easy", 0, kin)
    sim = DigitSimulator(episode.scene, episode.held)
    sim.reset(episode.start_pose, episode.start_q)
    teacher.reset(sim.observation())
    teacher.adapt(sim.observation(), episode.command(0.0, sim.state().base_pose), sim.privileged())
    c = teacher.io.config
    big = teacher.io.act(np.full(ACTION_DIM, 100.0))
    assert big.eta <= teacher.io.blind.eta + c.height_scale * c.action_clip + 1e-12
    assert np.all(big.u - teacher.io.blind.u <= c.arm_scale * c.action_clip + 1e-12)


def test_collect_can_take_its_reach_labels_from_the_rl_teacher(tmp_path):
    from recal.evaluations.collect import run_collect
    from recal.evaluations.methods import EvalConfig

    path = tmp_path / "reach_rl.pt"
    export_checkpoint(str(path), _random_actor().state_dict(), MODEL, ResidualConfig(), {})
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        manifest = run_collect("reach", "easy", 1, seed=4, workers=1, out=tmp_path / "data", progress=False,
                               reach_teacher="teacher-rl", config=EvalConfig(rl_teacher=path))
    finally:
        torch.set_num_threads(threads)
    assert manifest["failed"] == [] and manifest["teachers"] == ["RLReachTeacher"]
    with pytest.raises(ValueError, match="teacher-rl"):
        run_collect("reach", "easy", 1, out=tmp_path / "data2", progress=False, reach_teacher="teacher-rl",
                    config=EvalConfig(rl_teacher=tmp_path / "missing.pt"))


def test_training_checkpoints_resumes_and_exports_a_loadable_teacher(tmp_path, kin):
    from recal.teachers.train_reach import latest_checkpoint, run_train

    threads = torch.get_num_threads()
    out = tmp_path / "run"
    try:
        first = run_train(make_episode, steps=16, seed=0, out=str(out), num_envs=2, num_steps_per_env=8,
                          argv=["train", "reach-teacher"])
        assert first["iterations"] == 1 and latest_checkpoint(out).name == "model_0.pt"
        assert list(out.glob("events.out.tfevents.*"))  # TensorBoard logs
        with pytest.raises(ValueError, match="resume"):
            run_train(make_episode, steps=32, seed=0, out=str(out), num_envs=2, num_steps_per_env=8)
        export = tmp_path / "reach_rl.pt"
        second = run_train(make_episode, steps=32, seed=0, out=str(out), num_envs=2, num_steps_per_env=8,
                           resume=True, export=str(export), argv=["train", "reach-teacher", "--resume"])
    finally:
        torch.set_num_threads(threads)
    assert latest_checkpoint(out).name == "model_1.pt"
    assert [r["iterations"] for r in second["runs"]] == [[0, 1], [1, 2]]
    assert all(r["finished"] for r in second["runs"]) and second["wall_s_total"] > 0
    teacher = RLReachTeacher.load(str(export), kin)
    assert teacher.meta["steps"] == 32 and export.with_suffix(".json").exists()


def test_the_shipped_teacher_loads_with_the_command_that_made_it(kin):
    import json

    from recal.evaluations.methods import EvalConfig

    path = EvalConfig().rl_teacher_path()
    assert path.is_file() and path.stat().st_size < 5e6
    record = json.loads(path.with_suffix(".json").read_text())
    assert record["runs"][0]["command"].startswith("recal train reach-teacher") and record["steps"] > 0
    teacher = make_adapter("teacher-rl", "reach", kin)
    out = _play(teacher, make_episode("reach", "easy", 0, kin), 5)
    assert np.isfinite(out).all()


def test_the_teacher_action_reproduces_the_command_it_labels(kin):
    from recal.digit import WBCCommand
    from recal.teachers.reach_env import ResidualReach
    from recal.teachers.train_reach import teacher_action

    episode = make_episode("reach-held", "hard", 0, kin)
    sim = DigitSimulator(episode.scene, episode.held)
    sim.reset(episode.start_pose, episode.start_q)
    io = ResidualReach(kin)
    io.reset(sim.joint_positions())
    st = sim.state()
    io.observe(st.q, st.qd, st.base_pose, episode.held.array(), tuple(episode.scene.obstacles), set(),
               episode.command(0.0, st.base_pose))
    io.residuals[0] = 0.05  # a residual left from earlier steps: the label undoes its low-pass
    wanted = WBCCommand((0.0, 0.0), 0.0, io.blind.eta - 0.004, io.blind.u + 0.02)
    done = io.act(teacher_action(io, wanted))
    assert abs(done.eta - wanted.eta) < 1e-9 and np.abs(done.u - wanted.u).max() < 1e-9
    far = WBCCommand((0.0, 0.0), 0.0, io.blind.eta - 1.0, io.blind.u)
    assert np.abs(teacher_action(io, far)).max() <= io.config.action_clip  # clipped to the action range


def test_the_warm_start_fits_the_teacher_and_hands_over_to_ppo(tmp_path):
    import json

    from recal.teachers.train_reach import WarmStartConfig, latest_checkpoint, run_train, run_warm_start

    threads = torch.get_num_threads()
    out = tmp_path / "run"
    try:
        run_train(make_episode, steps=16, seed=0, out=str(out), num_envs=2, num_steps_per_env=8, argv=["train"])
        config = WarmStartConfig(betas=(1.0, 0.0), episodes_per_round=1, epochs=3)
        record = run_warm_start(make_episode, str(out / "model_0.pt"), str(out), config=config, argv=["warm-start"])
        assert latest_checkpoint(out).name == "model_1.pt" and record["iteration"] == 1
        assert record["rounds"][-1]["loss"] < 10.0 and [r["beta"] for r in record["rounds"]] == [1.0, 0.0]
        final = run_train(make_episode, steps=48, seed=0, out=str(out), num_envs=2, num_steps_per_env=8,
                          resume=True, argv=["train", "--resume"])
    finally:
        torch.set_num_threads(threads)
    assert [r["command"] for r in final["runs"]] == ["recal train", "warm-start", "recal train --resume"]
    assert [r["iterations"] for r in final["runs"]] == [[0, 1], [1, 2], [2, 3]] and "DAgger" in final["runs"][1]["note"]
    events = [json.loads(line) for line in (out / "train_runs.jsonl").read_text().splitlines()]
    assert events[2]["warm_start"]["episodes_per_round"] == 1


def test_the_warm_start_flag_refuses_a_run_that_already_holds_checkpoints(tmp_path, capsys):
    """``recal train reach-teacher --warm-start CK`` starts a run: an OUT with a checkpoint (or
    --resume) is a clear error naming the option, before any training."""
    from recal.evaluations.cli import main

    out = tmp_path / "run"
    out.mkdir()
    (out / "model_3.pt").write_bytes(b"")
    for extra in ([], ["--resume"]):
        with pytest.raises(SystemExit) as exc:
            main(["train", "reach-teacher", "--steps", "16", "--out", str(out), "--warm-start", str(out / "model_3.pt"),
                  *extra])
        assert exc.value.code == 2 and "warm_start" in capsys.readouterr().err
