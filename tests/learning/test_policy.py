"""The recurrent policy: shapes, step equals forward, the residual start, state resets."""

import numpy as np
import pytest
import torch

from recal.digit import Command
from recal.learning import RecurrentPolicy, RunningNormalizer, batch_observations, command_vector
from recal.learning.features import FLAT_DIM, blind_equivalent
from recal.learning.synthetic import synthetic_observation


def small_policy(encoder="recal"):
    kwargs = {"recal": dict(d_model=32, heads=4), "pointnet": dict(widths=(32, 64)), "voxel": dict(channels=(8, 16, 16))}
    return RecurrentPolicy(encoder, proj_dim=64, hidden_size=64, encoder_kwargs=kwargs[encoder])


@pytest.mark.parametrize("encoder", ("recal", "pointnet", "voxel"))
def test_policy_maps_sequences_and_steps_to_wbc_vectors(encoder, make_batch):
    policy = small_policy(encoder)
    out, (h, c) = policy(make_batch(b=3, n=40, t=5))
    assert out.shape == (3, 5, 12) and h.shape == c.shape == (2, 3, 64)
    out, hidden = policy.step(make_batch(b=1, n=40))
    assert out.shape == (1, 12) and torch.isfinite(out).all()


def test_policy_rebuilds_from_its_spec():
    policy = small_policy("pointnet")
    clone = RecurrentPolicy.from_spec(policy.spec())
    clone.load_state_dict(policy.state_dict())
    assert clone.spec() == policy.spec()


def test_step_by_step_equals_forward_over_the_sequence(make_batch):
    policy = small_policy().eval()
    seq = make_batch(b=2, n=30, t=6)
    with torch.no_grad():
        full, hidden_full = policy(seq)
        hidden = None
        for t in range(6):
            out, hidden = policy.step({k: v[:, t] for k, v in seq.items()}, hidden)
            torch.testing.assert_close(out, full[:, t], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(hidden[0], hidden_full[0], rtol=1e-5, atol=1e-5)


def test_state_carries_across_steps_and_reset_lanes_start_fresh(make_batch):
    policy = small_policy().eval()
    step = make_batch(b=2, n=30)
    with torch.no_grad():
        first, hidden = policy.step(step)
        second, _ = policy.step(step, hidden)
        assert not torch.allclose(first, second, atol=1e-6)          # the state carried
        seq = {k: v.unsqueeze(1) for k, v in step.items()}
        out, _ = policy(seq, hidden, reset=torch.tensor([True, False]))
    torch.testing.assert_close(out[0, 0], first[0])                  # lane 0 restarted
    torch.testing.assert_close(out[1, 0], second[1])                 # lane 1 carried on


def test_an_untrained_residual_policy_starts_near_the_blind_equivalent(make_batch):
    batch = make_batch(b=4, n=30, t=3)
    out, _ = small_policy()(batch)
    assert (out - blind_equivalent(batch)).abs().max() < 0.2


def test_the_student_adds_its_arm_head_to_the_blind_ik_solution(make_batch):
    batch = make_batch(b=2, n=30)
    policy = small_policy().eval()
    torch.nn.init.zeros_(policy.head.weight)
    with torch.no_grad():
        out, _ = policy.step(batch)
        torch.testing.assert_close(out[:, 4:], batch["blind"][:, 4:])          # not the current joints
        torch.testing.assert_close(out[:, :4], batch["command"][:, :4])
    missing = {k: v for k, v in batch.items() if k != "blind"}
    with pytest.raises(ValueError, match="blind"):
        policy.step(missing)
    nan = dict(batch, blind=torch.full_like(batch["blind"], float("nan")))
    with pytest.raises(ValueError, match="blind"):
        policy.step(nan)


def test_command_vector_layout():
    cmd = Command((0.4, -0.1), 0.2, 0.95, (0.3, -0.2, 0.1), (0.3, 0.2, -0.1), True)
    np.testing.assert_allclose(command_vector(cmd), [0.4, -0.1, 0.2, 0.95, 0.3, -0.2, 0.1, 0.3, 0.2, -0.1, 1.0], rtol=1e-6)
    assert command_vector(cmd).dtype == np.float32


def test_batch_observations_stacks_and_checks(make_command):
    obs = [synthetic_observation(20, np.random.default_rng(k)) for k in range(3)]
    batch = batch_observations(obs, [make_command()] * 3)
    assert batch["points"].shape == (3, 20, 3) and batch["points"].dtype == torch.float32
    assert batch["proprio"].shape == (3, 47) and batch["held"].shape == (3, 33)
    assert batch["query_mask"].dtype == torch.bool
    with pytest.raises(ValueError, match="commands"):
        batch_observations(obs, [make_command()])
    with pytest.raises(ValueError, match="points"):
        batch_observations([obs[0], synthetic_observation(21)], [make_command()] * 2)


def test_normalizer_statistics_do_not_depend_on_the_batching():
    x = torch.randn(500, FLAT_DIM) * torch.linspace(0.1, 5, FLAT_DIM) + 3.0
    one, split = RunningNormalizer(FLAT_DIM), RunningNormalizer(FLAT_DIM)
    one.update(x)
    for part in x.split(37):
        split.update(part)
    torch.testing.assert_close(split.mean, one.mean)
    torch.testing.assert_close(split.var, one.var)
    y = one(x)
    assert y.mean(0).abs().max() < 1e-4 and (y.std(0, unbiased=False) - 1).abs().max() < 1e-3
    restored = RunningNormalizer(FLAT_DIM)
    restored.load_state_dict(one.state_dict())
    torch.testing.assert_close(restored(x), y)


def test_onnx_step_keeps_a_session_per_batch_size_and_falls_back_when_a_run_fails(make_batch):
    """Batch 1 runs the gathering branch, batch 2 the masked one: each its own session, both
    equal to policy.step; a session that raises mid-run sends the step (and the rest) to eager."""
    from recal.learning.onnx_step import OnnxStep

    policy = RecurrentPolicy("recal", proj_dim=32, hidden_size=32, encoder_kwargs=dict(d_model=32, heads=4)).eval()
    step = OnnxStep(policy)
    for b, n in ((1, 40), (2, 40), (1, 55)):
        batch = make_batch(b=b, n=n, seed=b + n)
        with torch.no_grad():
            out, (h, c) = step(batch)
            ref, (h_ref, c_ref) = policy.step(batch)
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(c, c_ref, rtol=1e-5, atol=1e-6)
    assert len(step.sessions) == 2 and not step.failed          # N=55 reused batch 1's session

    class Broken:
        def run(self, *args, **kwargs):
            raise RuntimeError("session lost")

    step.sessions = {k: Broken() for k in step.sessions}
    batch = make_batch(b=1, n=40)
    with pytest.warns(UserWarning, match="failed"), torch.no_grad():
        out, _ = step(batch)
    torch.testing.assert_close(out, policy.step(batch)[0])
    assert step.failed
