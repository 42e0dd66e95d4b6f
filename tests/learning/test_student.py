"""The StudentAdapter: a CommandAdapter that never returns NaN and never reads privileged data."""

import dataclasses

import numpy as np
import pytest
import torch

from recal.digit import PrivilegedScene, WBCCommand
from recal.digit.adapters import CommandAdapter
from recal.learning import CommandLimits, RecurrentPolicy, StudentAdapter
from recal.learning.synthetic import synthetic_observation


def small_adapter(encoder="recal", **kwargs):
    enc = {"recal": dict(d_model=32, heads=4), "pointnet": dict(widths=(32, 64)), "voxel": dict(channels=(8, 8, 8))}
    return StudentAdapter(RecurrentPolicy(encoder, proj_dim=64, hidden_size=64, encoder_kwargs=enc[encoder]), **kwargs)


@pytest.mark.parametrize("encoder", ("recal", "pointnet", "voxel"))
def test_student_is_a_command_adapter_returning_a_finite_wbc_command(encoder, make_command):
    adapter = small_adapter(encoder)
    assert isinstance(adapter, CommandAdapter)
    obs = synthetic_observation(50)
    adapter.reset(obs)
    out, info = adapter.adapt(obs, make_command(), None)
    assert isinstance(out, WBCCommand) and np.all(np.isfinite(out.as_vector()))
    assert info.fallback is False


def test_state_carries_across_adapt_calls_and_reset_clears_it(make_command):
    adapter = small_adapter()
    obs = synthetic_observation(50)
    adapter.reset(obs)
    first = adapter.adapt(obs, make_command())[1].raw
    second = adapter.adapt(obs, make_command())[1].raw
    assert not np.allclose(first, second, atol=1e-7)
    adapter.reset(obs)
    np.testing.assert_allclose(adapter.adapt(obs, make_command())[1].raw, first, rtol=1e-6, atol=1e-7)


def test_nan_weights_give_the_documented_safe_command(make_command):
    adapter = small_adapter()
    with torch.no_grad():
        adapter.policy.head.bias.fill_(float("nan"))
    obs = synthetic_observation(50)
    cmd = make_command(vx=0.8)
    adapter.reset(obs)
    out, info = adapter.adapt(obs, cmd)
    assert info.fallback is True and adapter.hidden is None
    np.testing.assert_array_equal(out.v, [0.0, 0.0])
    assert out.omega == 0.0 and out.eta == pytest.approx(cmd.eta)
    np.testing.assert_allclose(out.u, CommandLimits().clip(np.r_[0, 0, 0, 1, obs.joint_pos[12:20]])[4:])


def test_nan_fallback_holds_the_last_commanded_height(make_command):
    adapter = small_adapter()
    obs = synthetic_observation(50)
    good, _ = adapter.adapt(obs, make_command())
    with torch.no_grad():
        adapter.policy.head.weight.fill_(float("nan"))
    out, info = adapter.adapt(obs, make_command())
    assert info.fallback and out.eta == pytest.approx(good.eta)


def test_outputs_are_clipped_to_the_wbc_ranges(make_command):
    adapter = small_adapter()
    with torch.no_grad():
        adapter.policy.head.bias.copy_(torch.tensor([50.0, -50, 50, 50, 50, -50, 50, 50, 50, 50, -50, 50]))
    out, _ = adapter.adapt(synthetic_observation(50), make_command())
    lim = CommandLimits()
    assert out.v[0] == lim.v_max[0] and out.v[1] == lim.v_min[1] and out.omega == lim.omega_max
    assert out.eta == lim.eta_max and out.u[1] == lim.u_min[1] and out.u[0] == lim.u_max[0]


def test_privileged_scene_is_ignored(make_command):
    obs = synthetic_observation(50)
    scene = PrivilegedScene((), np.zeros(4), np.zeros((3, 11)))
    a, b = small_adapter(), small_adapter()
    b.policy.load_state_dict(a.policy.state_dict())
    np.testing.assert_array_equal(a.adapt(obs, make_command(), scene)[0].as_vector(),
                                  b.adapt(obs, make_command(), None)[0].as_vector())


def test_recal_student_reports_its_attention(make_command):
    obs = synthetic_observation(50)
    _, info = small_adapter(return_attention=True).adapt(obs, make_command())
    assert info.attention.shape == (37, 50) and info.sink.shape == (37,)
    total = info.attention.sum(1) + info.sink
    np.testing.assert_allclose(total[obs.query_mask], 1.0, rtol=1e-5)
    assert np.all(total[~obs.query_mask] == 0) and np.all(info.attention[:, ~obs.points_mask] == 0)
    assert small_adapter().adapt(obs, make_command())[1].attention is None  # off by default: the fused kernel


def test_the_student_reads_the_blind_pipelines_ik(make_command):
    adapter = small_adapter()
    torch.nn.init.zeros_(adapter.policy.head.weight)
    obs = synthetic_observation(50)
    adapter.reset(obs)
    cmd = make_command()
    out, _ = adapter.adapt(obs, cmd)
    from recal.digit import HandIK
    ik = HandIK()
    ik.reset(obs.joint_pos)
    expected = ik(cmd).as_vector()
    np.testing.assert_allclose(out.as_vector(), CommandLimits().clip(expected), atol=1e-5)
    assert np.max(np.abs(expected[4:] - obs.joint_pos[12:20])) > 0.05     # IK moved the arms


def test_a_stand_still_command_keeps_the_base_still_and_a_walking_one_is_adapted(make_command):
    adapter = small_adapter()
    with torch.no_grad():
        adapter.policy.head.bias[0:3] = torch.tensor([0.3, -0.2, 0.1])  # a student that deflects the base
    obs = synthetic_observation(50)
    adapter.reset(obs)
    still = dataclasses.replace(make_command(vx=0.0), omega=0.0)
    out, info = adapter.adapt(obs, still)
    np.testing.assert_array_equal(out.as_vector()[0:3], 0.0)
    assert np.abs(info.raw[0:3]).min() > 0.05                       # the network did deflect it
    walking = adapter.adapt(obs, make_command(vx=0.4))[0].as_vector()
    assert abs(walking[1]) > 0.05  # a walking command's base is the student's


def test_a_memory_student_sees_a_point_out_of_view_carried_by_the_command_the_wbc_received(make_command):
    from dataclasses import replace

    from recal.digit import WBCCommand
    from recal.digit.cloud_memory import CloudMemoryConfig

    policy = RecurrentPolicy("recal", proj_dim=32, hidden_size=32)
    base = synthetic_observation(16)
    first = replace(base, points=np.zeros((16, 3), np.float32) + [0.9, 0.2, 0.1], points_mask=np.eye(16, dtype=bool)[0])
    empty = replace(base, points_mask=np.zeros(16, dtype=bool))
    seen = {}
    for told in (False, True):
        student = StudentAdapter(policy, memory=CloudMemoryConfig(voxel=0.001), return_attention=False)
        student.reset(first)
        for k in range(10):
            _, info = student.adapt(first if k == 0 else empty, make_command(vx=0.8))
            if told:   # a filter stopped the base: the odometry must follow what was executed
                student.executed(WBCCommand((0.0, 0.0), 0.0, 1.0, base.joint_pos[12:20]))
        assert info.n_remembered == 1 and info.points_mask.sum() == 1
        seen[told] = info.points[info.points_mask][0]
    np.testing.assert_allclose(seen[True][:2], [0.9, 0.2], atol=1e-6)       # stopped: the point stays
    assert abs(seen[False][0] - 0.9) > 0.01                                  # its own command moved it


def _compiled_count(adapter) -> int:
    """Graphs (TorchScript: one per input signature) or sessions (ONNX: one per signature but
    the cloud size, which is dynamic) built."""
    step = adapter.runtime_step
    return len(step.graphs) if adapter.runtime == "torchscript" else len(step.sessions)


@pytest.mark.parametrize("runtime", ("torchscript", "onnx"))
@pytest.mark.parametrize("encoder", ("recal", "pointnet", "voxel"))
def test_a_compiled_student_matches_the_eager_one_step_by_step(encoder, runtime, make_command):
    """The TorchScript and ONNX runtimes give the same commands (float32 rounding) over an
    episode with its recurrent state; a second point count mid-episode gets its own TorchScript
    graph, and the same ONNX session (the point axis is dynamic)."""
    eager = small_adapter(encoder)
    compiled = small_adapter(encoder, runtime=runtime)
    compiled.policy.load_state_dict(eager.policy.state_dict())
    rng = np.random.default_rng(4)
    for n in (60, 60, 60, 90, 60):
        obs = synthetic_observation(n, rng)
        a = eager.adapt(obs, make_command())[1].raw
        b = compiled.adapt(obs, make_command())[1].raw
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    assert not compiled.runtime_step.failed
    assert _compiled_count(compiled) == {"torchscript": 2, "onnx": 1}[runtime]
    for h_eager, h_compiled in zip(eager.hidden, compiled.hidden):
        torch.testing.assert_close(h_compiled, h_eager, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("runtime,target", (("torchscript", torch.jit), ("onnx", torch.onnx)))
def test_a_student_whose_compilation_fails_runs_eagerly(runtime, target, make_command, monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError(f"no {runtime} here")

    monkeypatch.setattr(target, "trace" if runtime == "torchscript" else "export", broken)
    eager, compiled = small_adapter(), small_adapter(runtime=runtime)
    compiled.policy.load_state_dict(eager.policy.state_dict())
    obs = synthetic_observation(40)
    with pytest.warns(UserWarning, match="failed"):
        b = compiled.adapt(obs, make_command())[1].raw
    np.testing.assert_array_equal(b, eager.adapt(obs, make_command())[1].raw)
    assert compiled.runtime_step.failed


@pytest.mark.parametrize("runtime", ("torchscript", "onnx"))
def test_a_warmed_up_student_has_its_graph_and_starts_the_episode_clean(runtime, make_command):
    eager = small_adapter()
    compiled = small_adapter(runtime=runtime)
    compiled.policy.load_state_dict(eager.policy.state_dict())
    rng = np.random.default_rng(6)
    first, second = synthetic_observation(60, rng), synthetic_observation(60, rng)
    compiled.warm_up(first, make_command())
    assert _compiled_count(compiled) == 1 and compiled.hidden is None
    eager.reset(first)  # the state warm_up leaves: reset to its observation
    compiled_raw = compiled.adapt(second, make_command())[1].raw
    np.testing.assert_allclose(compiled_raw, eager.adapt(second, make_command())[1].raw, rtol=1e-5, atol=1e-6)
    assert _compiled_count(compiled) == 1


def test_an_unknown_runtime_is_refused_and_the_attention_runs_eagerly():
    with pytest.raises(ValueError, match="runtime"):
        small_adapter(runtime="tensorrt")
    adapter = small_adapter(runtime="onnx", return_attention=True)
    assert adapter.runtime == "eager" and adapter.runtime_step is None


def test_a_student_with_deploy_points_reads_that_many_valid_points_and_replays_after_reset(make_command):
    """points=K: K cloud points per step, valid ones first (as in distillation), the draw
    restarting at reset; a cloud of K points or fewer is read whole."""
    adapter = small_adapter(points=32)
    obs = synthetic_observation(100, np.random.default_rng(2), valid_fraction=0.5)
    adapter.reset(obs)
    infos = [adapter.adapt(obs, make_command())[1] for _ in range(3)]
    for info in infos:
        assert info.points.shape == (32, 3) and info.points_mask.all()
        rows = {tuple(p) for p in obs.points[obs.points_mask]}
        assert all(tuple(p) in rows for p in info.points)
    assert not np.array_equal(infos[0].points, infos[1].points)  # a fresh draw per step
    adapter.reset(obs)
    again = adapter.adapt(obs, make_command())[1]
    np.testing.assert_array_equal(again.points, infos[0].points)
    np.testing.assert_array_equal(again.raw, infos[0].raw)
    # the same network on exactly those points gives the same command
    whole = small_adapter()
    whole.policy.load_state_dict(adapter.policy.state_dict())
    seen = dataclasses.replace(obs, points=infos[0].points, points_mask=infos[0].points_mask)
    whole.reset(seen)
    np.testing.assert_allclose(whole.adapt(seen, make_command())[1].raw, infos[0].raw, rtol=1e-6, atol=1e-7)
    small = synthetic_observation(20)
    assert small_adapter(points=32).adapt(small, make_command())[1].points is None
    with pytest.raises(ValueError, match="points"):
        small_adapter(points=0)


def test_load_takes_deploy_points_from_the_checkpoint(tmp_path):
    from recal.learning.checkpoint import CHECKPOINT_FORMAT, load_checkpoint

    adapter = small_adapter()
    ckpt = {"format": CHECKPOINT_FORMAT, "model": adapter.policy.state_dict(), "policy_spec": adapter.policy.spec(),
            "iteration": 0, "data_manifest_hash": "x", "deploy_points": 48}
    torch.save(ckpt, tmp_path / "s.pt")
    assert load_checkpoint(str(tmp_path / "s.pt"))["deploy_points"] == 48
    assert StudentAdapter.load(str(tmp_path / "s.pt")).points == 48
    assert StudentAdapter.load(str(tmp_path / "s.pt"), points=None).points is None
    del ckpt["deploy_points"]
    torch.save(ckpt, tmp_path / "s.pt")
    assert StudentAdapter.load(str(tmp_path / "s.pt")).points is None


def test_the_shipped_student_loads_with_the_dagger_chain_that_made_it(make_command):
    """learning/checkpoints/recal.pt: the DAgger chain from recal-c30 seed 0 (kept beside it), with
    every command, and the deployment gain its json and table row name; it sees the remembered
    cloud on the 30 deg rig, as its data did."""
    import json
    from pathlib import Path

    import recal.evaluations
    import recal.learning
    from recal.learning.student import sensor_config

    folder = Path(recal.learning.__file__).parent / "checkpoints"
    path, start = folder / "recal.pt", folder / "recal-c30-s0" / "recal.pt"
    if not (path.is_file() and start.is_file()):
        pytest.skip("the shipped students are not in this checkout")
    record = json.loads(path.with_suffix(".json").read_text())
    commands = record["commands"]
    start_commands = json.loads(start.with_suffix(".json").read_text())["commands"]
    assert commands[: len(start_commands)] == start_commands            # the chain starts at seed 0
    assert sum(c.startswith("recal collect") and "--student" in c for c in commands) >= 20
    assert commands[-1] == record["command"] and commands[-1].startswith("recal average")
    table = (Path(recal.evaluations.__file__).parent / "results" / "students" / "table.md").read_text()
    assert f"| {record['row']} |" in table and f"| {record['weights_row']} |" in table
    assert StudentAdapter.load(str(path)).deflection_gain == record["deployment"]["deflection_gain"]
    for student in (path, start):
        adapter = StudentAdapter.load(str(student))
        assert adapter.remembered is not None and adapter.points is None
        assert sensor_config(str(student)).has_chest_pitch(30.0)
        obs = synthetic_observation(1024)
        adapter.reset(obs)
        out, info = adapter.adapt(obs, make_command())
        assert np.all(np.isfinite(out.as_vector())) and not info.fallback


def test_a_deflection_gain_scales_the_students_step_away_from_the_blind_command(make_command, tmp_path):
    """deflection_gain g on a stand-still command: blind + g (network - blind), one g or one per
    component; a walking command is left as the network gave it; from the checkpoint's field of
    that name; refused, naming it, where g is not one value or 12, each in (0, 3]."""
    name = "deflection_gain"
    from recal.digit import Command, HandIK
    from recal.learning.checkpoint import CHECKPOINT_FORMAT

    obs = synthetic_observation(50)
    gain = np.r_[1.0, 1.0, 1.0, 1.5, np.full(8, 0.5)]
    plain = small_adapter()
    scaled = small_adapter(**{name: gain})
    scaled.policy.load_state_dict(plain.policy.state_dict())
    standing = Command((0.0, 0.0), 0.0, 0.95, (0.3, -0.25, 0.0), (0.3, 0.25, 0.0), False)
    walking = make_command(vx=0.3)
    cases = ((standing, True), (walking, False))
    for cmd, scaled_here in cases:
        ik = HandIK()
        ik.reset(obs.joint_pos)
        blind = ik(cmd).as_vector()
        for adapter in (plain, scaled):
            adapter.reset(obs)
        raw = plain.adapt(obs, cmd)[1].raw
        out, info = scaled.adapt(obs, cmd)
        np.testing.assert_allclose(info.raw, raw, rtol=1e-6, atol=1e-7)   # the network's own output
        expected = CommandLimits().clip(blind + gain * (raw - blind) if scaled_here else raw)
        if cmd is standing:
            expected[0:3] = 0.0                                               # the still-base rule
        np.testing.assert_allclose(out.as_vector(), expected, atol=1e-5)
        moved = np.max(np.abs(out.as_vector()[3:] - CommandLimits().clip(raw)[3:]))
        assert (moved > 1e-4) == scaled_here                                  # height and arms scaled
    ckpt = {"format": CHECKPOINT_FORMAT, "model": plain.policy.state_dict(), "policy_spec": plain.policy.spec(),
            "iteration": 0, "data_manifest_hash": "x", name: 1.1}
    torch.save(ckpt, tmp_path / "s.pt")
    assert StudentAdapter.load(str(tmp_path / "s.pt")).deflection_gain == 1.1
    assert getattr(StudentAdapter.load(str(tmp_path / "s.pt"), **{name: 1.0}), name) == 1.0
    for bad in (0.0, -1.0, float("nan"), float("inf"), 3.5, [1.0, 2.0], np.ones(5), "high", None):
        with pytest.raises(ValueError, match=name):
            small_adapter(**{name: bad})


@pytest.mark.parametrize("runtime", ("torchscript", "onnx"))
def test_one_compiled_graph_follows_the_number_of_valid_points_and_active_queries(runtime, make_command):
    """The RECAL graph gathers the valid points and active queries inside: one graph (or
    session) per cloud size, right for every count (none valid, none active included)."""
    eager = small_adapter()
    compiled = small_adapter(runtime=runtime)
    compiled.policy.load_state_dict(eager.policy.state_dict())
    rng = np.random.default_rng(5)
    for valid, active in ((0.9, 13), (0.3, 21), (0.0, 29), (1.0, 37), (0.6, 0), (0.9, 13)):
        obs = synthetic_observation(60, rng, valid_fraction=valid)
        qmask = np.zeros(37, dtype=bool)
        qmask[:active] = True
        obs = dataclasses.replace(obs, query_mask=qmask)
        a = eager.adapt(obs, make_command())[1].raw
        b = compiled.adapt(obs, make_command())[1].raw
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6, err_msg=f"valid {valid}, active {active}")
    assert _compiled_count(compiled) == 1 and not compiled.runtime_step.failed
