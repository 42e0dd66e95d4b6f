"""``recal train reach-teacher``: recurrent PPO (rsl-rl) on ``ReachEnv``.

The loop is rsl-rl's ``OnPolicyRunner`` with its PPO and a recurrent actor-critic (two
``RNNModel``: LSTM then MLP; the actor's Gaussian head starts near zero with a modest std, so
training starts from the blind pipeline). The runner prints each iteration (steps per second,
losses, rewards, ETA), writes TensorBoard logs and ``model_<it>.pt`` checkpoints to ``out``;
``resume`` continues from the latest one up to the requested total of environment steps
(fresh episodes, the sampling weights of this invocation). Every invocation is appended to
``train_runs.jsonl`` when it starts and when it ends; ``train.json`` sums them up. ``export``
writes the deployable actor (``RLReachTeacher.load``) with a json of how it was made beside it.
"""

from __future__ import annotations

import json
import math
import re
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .reach_env import ReachEnv, ReachEnvConfig
from .rl_reach import export_checkpoint

ACTOR = {"hidden_dims": [128, 128], "activation": "elu", "obs_normalization": True, "rnn_type": "lstm",
         "rnn_hidden_dim": 128, "rnn_num_layers": 1,
         # Std 0.7 in action units: after the residual's low-pass (ResidualConfig.smoothing) the
         # joint targets see about 0.07 rad of smooth noise, modest enough not to jitter the arm
         # into the boards, while the PPO trust region (a KL) stays wide in action space.
         "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.7, "std_type": "log"}}
CRITIC = {"hidden_dims": [128, 128], "activation": "elu", "obs_normalization": True, "rnn_type": "lstm",
          "rnn_hidden_dim": 128, "rnn_num_layers": 1}


def train_config(num_steps_per_env: int = 64, save_interval: int = 50) -> dict:
    """The rsl-rl runner configuration."""
    return {
        "num_steps_per_env": num_steps_per_env,
        "save_interval": save_interval,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "logger": "tensorboard",
        "algorithm": {"class_name": "PPO", "num_learning_epochs": 5, "num_mini_batches": 4, "clip_param": 0.2,
                      "gamma": 0.99, "lam": 0.95, "value_loss_coef": 1.0, "entropy_coef": 0.002,
                      "learning_rate": 5e-4, "max_grad_norm": 1.0, "schedule": "adaptive", "desired_kl": 0.01},
        "actor": {"class_name": "RNNModel", **ACTOR},
        "critic": {"class_name": "RNNModel", **CRITIC},
    }


def latest_checkpoint(out: Path) -> Path | None:
    found = [(int(m.group(1)), p) for p in Path(out).glob("model_*.pt") if (m := re.fullmatch(r"model_(\d+)\.pt", p.name))]
    return max(found)[1] if found else None


def _runs(log: Path) -> tuple[list[dict], float]:
    """Every invocation in ``train_runs.jsonl`` (the first and each resume: the commands that made
    the weights), with its wall time: start to end, or to the next start for a stopped run."""
    events = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    runs = []
    for k, e in enumerate(events):
        if e["event"] != "start":
            continue
        nxt = events[k + 1] if k + 1 < len(events) else None
        finished = nxt is not None and nxt["event"] == "end"
        wall = nxt["wall_s"] if finished else (nxt["time"] - e["time"] if nxt else None)
        runs.append({"command": e["command"], "iterations": [e["iteration"], nxt["iteration"] if finished else
                     (nxt["iteration"] if nxt else None)], "finished": finished, "wall_s": wall,
                     "env_config": e["env_config"], **({"note": nxt["note"]} if finished and "note" in nxt else {})})
    return runs, float(sum(r["wall_s"] or 0.0 for r in runs))


def run_train(episodes: Callable, steps: int, seed: int, out: str, num_envs: int = 24, num_steps_per_env: int = 64,
              resume: bool = False, export: str | None = None, threads: int = 1, argv: list[str] | None = None,
              env_config: ReachEnvConfig = ReachEnvConfig()) -> dict:
    """Train for ``steps`` environment steps in total (rounded up to whole iterations)."""
    from rsl_rl.runners import OnPolicyRunner

    if steps <= 0:
        raise ValueError(f"steps: must be positive, got {steps}")
    torch.set_num_threads(threads)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    per_iteration = num_envs * num_steps_per_env
    iterations = math.ceil(steps / per_iteration)
    checkpoint = latest_checkpoint(out_dir) if resume else None
    if resume and checkpoint is None:
        raise ValueError(f"resume: no model_<it>.pt in {out_dir}")
    if not resume and latest_checkpoint(out_dir) is not None:
        raise ValueError(f"out: {out_dir} already holds checkpoints (pass --resume to continue)")
    start = 0
    if checkpoint is not None:
        start = int(torch.load(checkpoint, map_location="cpu", weights_only=False)["iter"]) + 1
    torch.manual_seed(seed + start)
    # A resumed run draws fresh episodes (seeded by the iteration), not the first ones again.
    env = ReachEnv(episodes, num_envs, env_config, seed=seed * 100_003 + start)
    cfg = train_config(num_steps_per_env)
    runner = OnPolicyRunner(env, cfg, log_dir=str(out_dir), device="cpu")
    runner.logger.git_status_repos = []  # no git calls from the logger (the venv may sit in a checkout)
    if checkpoint is None:
        head = runner.alg.actor.mlp[-1]  # the residual starts at (nearly) zero: the blind pipeline
        with torch.no_grad():
            head.weight.mul_(0.01)
            head.bias.zero_()
    else:
        runner.load(str(checkpoint))
        print(f"resumed from {checkpoint} at iteration {start}")
    runner.current_learning_iteration = start
    command = "recal " + " ".join(argv) if argv else None
    # Each invocation is logged when it starts, so a run that was stopped is on record too.
    log = out_dir / "train_runs.jsonl"
    with open(log, "a") as fh:
        fh.write(json.dumps({"event": "start", "command": command, "iteration": start, "target": iterations,
                             "time": time.time(), "env_config": asdict(env_config)}) + "\n")
    t0 = time.perf_counter()
    if iterations > start:
        runner.learn(iterations - start)
    wall = time.perf_counter() - t0
    with open(log, "a") as fh:
        fh.write(json.dumps({"event": "end", "iteration": iterations, "wall_s": wall, "time": time.time()}) + "\n")
    rewards = list(runner.logger.rewbuffer)
    record = {
        "command": "recal " + " ".join(argv) if argv else None,
        "steps": iterations * per_iteration, "iterations": iterations, "seed": seed, "num_envs": num_envs,
        "num_steps_per_env": num_steps_per_env, "resumed_from": str(checkpoint) if checkpoint else None,
        "wall_s_this_run": wall, "threads": threads,
        "final_reward_mean_last_100_episodes": float(np.mean(rewards)) if rewards else None,
        "final_episode_length_mean": float(np.mean(runner.logger.lenbuffer)) if rewards else None,
        "train_episodes_last": env.summary(),
        "env_config": asdict(env_config), "train_config": cfg,
    }
    record["runs"], record["wall_s_total"] = _runs(log)
    (out_dir / "train.json").write_text(json.dumps(record, indent=1))
    if export:
        model = {k: v for k, v in cfg["actor"].items() if k != "class_name"}
        export_checkpoint(export, runner.alg.get_policy().state_dict(), model, env_config.residual, record)
        Path(export).with_suffix(".json").write_text(json.dumps(record, indent=1))
        record["export"] = export
    return record
