"""recal train reach-teacher after a kill: the last finished iteration is on disk, exactly, and
the resume goes on from it (fresh episodes: see ``teachers.train_reach``)."""

import pytest
import torch

from recal.evaluations.tasks import make_episode
from recal.teachers.reach_env import ReachEnv
from recal.teachers.train_reach import latest_checkpoint, run_train

RUN = dict(seed=0, num_envs=2, num_steps_per_env=8)  # 16 environment steps per iteration


@pytest.fixture(autouse=True)
def _threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _same(a, b, where: str) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for k in a:
            _same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b)):
            _same(x, y, f"{where}[{k}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    else:
        assert a == b, where


def test_a_killed_training_keeps_its_last_finished_iteration_exactly_and_resumes_from_it(tmp_path, monkeypatch):
    two = tmp_path / "two"
    run_train(make_episode, steps=32, out=str(two), **RUN)  # the reference: two whole iterations

    killed = tmp_path / "killed"
    step, calls = ReachEnv.step, []

    def killed_in_the_third_iteration(self, actions):
        calls.append(1)
        if len(calls) == 2 * 8 + 3:
            raise KeyboardInterrupt
        return step(self, actions)

    monkeypatch.setattr(ReachEnv, "step", killed_in_the_third_iteration)
    with pytest.raises(KeyboardInterrupt):
        run_train(make_episode, steps=64, out=str(killed), **RUN)
    monkeypatch.setattr(ReachEnv, "step", step)

    # model_0 is rsl-rl's interval checkpoint; model_1 the latest, kept after its iteration
    assert sorted(p.name for p in killed.glob("model_*.pt")) == ["model_0.pt", "model_1.pt"]
    kept = torch.load(killed / "model_1.pt", weights_only=False)
    reference = torch.load(two / "model_1.pt", weights_only=False)
    _same(kept, reference, "model_1")  # weights, normalisers, optimiser, iteration: bit for bit

    record = run_train(make_episode, steps=64, out=str(killed), resume=True, **RUN)
    assert latest_checkpoint(killed).name == "model_3.pt"
    assert [r["iterations"] for r in record["runs"]] == [[0, 2], [2, 4]]  # no iteration run twice
    assert [r["finished"] for r in record["runs"]] == [False, True]
    assert sorted(p.name for p in killed.glob("model_*.pt")) == ["model_0.pt", "model_1.pt", "model_3.pt"]
