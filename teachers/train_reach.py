"""``recal train reach-teacher``: recurrent PPO (rsl-rl) on ``ReachEnv``.

The loop is rsl-rl's ``OnPolicyRunner`` with its PPO and a recurrent actor-critic (two
``RNNModel``: LSTM then MLP; the actor's Gaussian head starts near zero with a modest std, so
training starts from the blind pipeline). The runner prints each iteration (steps per second,
losses, rewards, ETA), writes TensorBoard logs and ``model_<it>.pt`` checkpoints to ``out``;
``resume`` continues from the latest one up to the requested total of environment steps
(fresh episodes, the sampling weights of this invocation).

Checkpoints after every iteration (``keep_latest``): besides rsl-rl's every ``save_interval``
iterations, the latest finished iteration is always on disk as ``model_<it>.pt`` (the one
before it removed unless it is an interval one), so a kill or Ctrl-C (SIGTERM too) loses at
most the iteration under way. A resume restores exactly what the checkpoint holds: actor and
critic (their observation normalisers included), the optimiser and the adaptive learning rate,
and the iteration count. What it does not restore is the environment: the episodes in flight
(their simulators, the residual's low-pass, the LSTM states) and the rollout's random draws.
The resumed run starts fresh episodes seeded by the iteration, so from its first iteration on
it is a different (equally valid) sample of training than the uninterrupted run's. Every invocation is appended to
``train_runs.jsonl`` when it starts and when it ends; ``train.json`` sums them up; every finished
training episode's record goes to ``episodes.jsonl`` (CF by task and level as training goes). ``export``
writes the deployable actor (``RLReachTeacher.load``) with a json of how it was made beside it.

``run_warm_start`` DAggers an rsl-rl checkpoint's actor toward the analytic reach teacher and
writes the next ``model_<it>.pt`` into the training directory, logged in the same
``train_runs.jsonl``; ``recal train reach-teacher --resume`` then goes on with PPO from it (not
yet a CLI flag; the shipped checkpoint does not use it).
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from recal.digit import DigitKinematics, DigitSimulator, WBCCommand

from .reach import AnalyticReachTeacher
from .reach_env import ACTION_DIM, ReachEnv, ReachEnvConfig, ResidualReach
from .rl_reach import export_checkpoint

ACTOR = {"hidden_dims": [128, 128], "activation": "elu", "obs_normalization": True, "rnn_type": "lstm",
         "rnn_hidden_dim": 128, "rnn_num_layers": 1,
         # Std 0.7 in action units: after the residual's low-pass (ResidualConfig.smoothing) the
         # joint targets see about 0.07 rad of smooth noise, modest enough not to jitter the arm
         # into the boards, while the PPO trust region (a KL) stays wide in action space.
         "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": 0.7, "std_type": "log"}}
CRITIC = {"hidden_dims": [128, 128], "activation": "elu", "obs_normalization": True, "rnn_type": "lstm",
          "rnn_hidden_dim": 128, "rnn_num_layers": 1}


def train_config(num_steps_per_env: int = 64, save_interval: int = 50, num_envs: int = 24) -> dict:
    """The rsl-rl runner configuration. The recurrent policy's mini-batches split the rollout by
    environment, so there are at most ``num_envs`` of them (rsl-rl-lib >= 5.5.2 refuses more)."""
    return {
        "num_steps_per_env": num_steps_per_env,
        "save_interval": save_interval,
        "obs_groups": {"actor": ["policy"], "critic": ["policy"]},
        "logger": "tensorboard",
        "algorithm": {"class_name": "PPO", "num_learning_epochs": 5, "num_mini_batches": min(4, num_envs), "clip_param": 0.2,
                      "gamma": 0.99, "lam": 0.95, "value_loss_coef": 1.0, "entropy_coef": 0.002,
                      "learning_rate": 5e-4, "max_grad_norm": 1.0, "schedule": "adaptive", "desired_kl": 0.01},
        "actor": {"class_name": "RNNModel", **ACTOR},
        "critic": {"class_name": "RNNModel", **CRITIC},
    }


def latest_checkpoint(out: Path) -> Path | None:
    found = [(int(m.group(1)), p) for p in Path(out).glob("model_*.pt") if (m := re.fullmatch(r"model_(\d+)\.pt", p.name))]
    return max(found)[1] if found else None


def keep_latest(runner, out_dir: Path, save_interval: int) -> None:
    """Make ``runner`` write ``out_dir/model_<it>.pt`` after every iteration, before the
    iteration is logged (so a kill never leaves a logged iteration that no checkpoint holds),
    atomically, and remove the one it wrote the iteration before unless rsl-rl keeps that one
    (``it % save_interval == 0``). Files from before this run are left alone."""
    log = runner.logger.log
    written: list[Path] = []

    def save_then_log(*args, **kwargs):
        it = runner.current_learning_iteration
        path = out_dir / f"model_{it}.pt"
        tmp = out_dir / f"model_{it}.pt.tmp.{os.getpid()}"
        runner.save(str(tmp))
        os.replace(tmp, path)
        if written and written[-1] != path and int(written[-1].stem.split("_")[1]) % save_interval:
            written[-1].unlink(missing_ok=True)
        written.append(path)
        return log(*args, **kwargs)

    runner.logger.log = save_then_log


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")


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
        try:
            start = int(torch.load(checkpoint, map_location="cpu", weights_only=False)["iter"]) + 1
        except Exception as exc:  # empty, truncated or foreign: the user's file, named
            raise ValueError(f"resume: {checkpoint} is not a readable rsl-rl checkpoint ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else ''})") from exc
    torch.manual_seed(seed + start)
    # A resumed run draws fresh episodes (seeded by the iteration), not the first ones again.
    env = ReachEnv(episodes, num_envs, env_config, seed=seed * 100_003 + start, episode_log=out_dir / "episodes.jsonl")
    cfg = train_config(num_steps_per_env, num_envs=num_envs)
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
    keep_latest(runner, out_dir, cfg["save_interval"])
    t0 = time.perf_counter()
    if iterations > start:
        # SIGTERM ends the run as Ctrl-C does: rsl-rl closes its logs, the CLI prints one line
        main_thread = threading.current_thread() is threading.main_thread()  # where handlers can be set
        previous = signal.signal(signal.SIGTERM, _raise_interrupt) if main_thread else None
        try:
            runner.learn(iterations - start)
        finally:
            if main_thread:
                signal.signal(signal.SIGTERM, previous)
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


# ---------------------------------------------------------------------- warm start (DAgger)
@dataclass(frozen=True)
class WarmStartConfig:
    """DAgger of the actor's mean toward the analytic reach teacher (``AnalyticReachTeacher``).

    Round k rolls out ``episodes_per_round`` training episodes; an episode executes the
    teacher's action with probability ``betas[k]``, else the actor's mean action, and every step
    is labelled with the teacher's action (``teacher_action``). After each round the actor is
    fitted to all labels so far (``epochs`` passes, whole episodes through the LSTM, MSE on the
    action). The analytic teacher trades tracking for clearance (Dev 0.05 m, CF 1.00 on every
    reach cell), the trade PPO alone did not find for held boxes entering a tight compartment.

    Measured (from the fine-tune's model_1550.pt, 4 to 6 rounds of 40 to 48 episodes, 4 to 5 min): with
    the earlier residual (``height_scale=0.05``) the teacher's own actions, executed, stayed
    collision-free in only 79 % of the episodes (its pelvis drops of up to 0.16 m are clipped at
    0.1 m); with ``height_scale=0.1`` (the default since) they did in 96 to 100 %, but the cloned actor's own rollouts stalled at
    50 to 68 % CF (50 episodes on Hard: reach 0.46, reach-held 0.50): not yet better than PPO."""

    betas: tuple[float, ...] = (1.0, 0.5, 0.0)
    episodes_per_round: int = 64
    epochs: int = 20
    batch_episodes: int = 16
    learning_rate: float = 1e-3
    seed_offset: int = 30_000_000  # disjoint from ReachEnv's training seeds and the eval seeds
    # PPO goes on from the cloned mean with this action std: the 0.6 to 0.7 of a PPO run knocks a
    # cloned reach into the boards (training CF fell from 0.68 to 0.3 at the first iterations).
    # With no rounds (betas=()) the warm start only sets this std (the shipped checkpoint: 0.35).
    std: float = 0.3


def teacher_action(io: ResidualReach, command: WBCCommand) -> np.ndarray:
    """The action (9,) whose low-passed residual turns the blind command of ``io``'s last
    ``observe`` into ``command`` (height and arm joints), clipped to the action range:
    ``a = (r* - lam r_{t-1}) / (1 - lam)`` with ``r*`` the residual that reproduces ``command``."""
    c = io.config
    target = np.concatenate([[(command.eta - io.blind.eta) / c.height_scale], (np.asarray(command.u) - io.blind.u) / c.arm_scale])
    target = np.clip(target, -c.action_clip, c.action_clip)
    action = (target - c.smoothing * io.residuals[0]) / (1.0 - c.smoothing)
    return np.clip(action, -c.action_clip, c.action_clip)


def _actor_mean(actor, obs: np.ndarray) -> np.ndarray:
    from tensordict import TensorDict

    with torch.inference_mode():
        return actor(TensorDict({"policy": torch.from_numpy(obs)[None]}, batch_size=[1]))[0].numpy().astype(float)


def dagger_episode(episode, seed: int, actor, io: ResidualReach, teacher: AnalyticReachTeacher, execute_teacher: bool,
                   max_contact_steps: int, control_dt: float) -> dict:
    """One labelled episode: observations (T, OBS_DIM), teacher actions (T, 9), whether it stayed
    collision-free. Ends after ``max_contact_steps`` steps in contact, as in ``ReachEnv``."""
    sim = DigitSimulator(episode.scene, episode.held, seed=seed)
    sim.reset(episode.start_pose, episode.start_q)
    held, obstacles = episode.held.array(), tuple(episode.scene.obstacles)
    io.reset(sim.joint_positions())
    teacher.reset(sim.observation())
    actor.reset()
    result, regions = sim.contacts(), set()
    observations, labels, contact_steps = [], [], 0
    for k in range(int(round(episode.duration / control_dt))):
        st = sim.state()
        command = episode.command(k * control_dt, st.base_pose)
        obs = io.observe(st.q, st.qd, st.base_pose, held, obstacles, regions, command)
        label = teacher_action(io, teacher.adapt(sim.observation(), command, sim.privileged(result))[0])
        action = _actor_mean(actor, obs)  # also carries the LSTM state when the teacher acts
        observations.append(obs)
        labels.append(label)
        result = sim.step(io.act(label if execute_teacher else action))
        regions = {c.region for c in result.collisions}
        contact_steps += int(bool(result.collisions))
        if contact_steps >= max_contact_steps:
            break
    return {"obs": np.stack(observations), "labels": np.stack(labels).astype(np.float32), "cf": contact_steps == 0}


def fit_actor(actor, data: list[dict], epochs: int, batch_episodes: int, learning_rate: float,
              rng: np.random.Generator) -> float:
    """Fit the actor's mean action to the labels of whole episodes (padded, masked MSE); the
    observation normaliser stays as it is. Returns the last epoch's mean loss."""
    lstm, mlp, norm = actor.rnn.rnn, actor.mlp, actor.obs_normalizer
    params = list(lstm.parameters()) + list(mlp.parameters())
    optimiser = torch.optim.Adam(params, lr=learning_rate)
    actor.train()
    norm.eval()
    loss_value = float("nan")
    for _ in range(epochs):
        order = rng.permutation(len(data))
        losses = []
        for start in range(0, len(order), batch_episodes):
            batch = [data[i] for i in order[start:start + batch_episodes]]
            steps = max(len(b["obs"]) for b in batch)
            obs = torch.zeros(steps, len(batch), batch[0]["obs"].shape[1])
            labels = torch.zeros(steps, len(batch), ACTION_DIM)
            mask = torch.zeros(steps, len(batch), 1)
            for j, b in enumerate(batch):
                n = len(b["obs"])
                obs[:n, j], labels[:n, j], mask[:n, j] = torch.from_numpy(b["obs"]), torch.from_numpy(b["labels"]), 1.0
            with torch.no_grad():
                x = norm(obs)
            latent, _ = lstm(x)
            loss = (((mlp(latent) - labels) ** 2) * mask).sum() / (mask.sum() * ACTION_DIM)
            optimiser.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            optimiser.step()
            losses.append(float(loss.detach()))
        loss_value = float(np.mean(losses))
    actor.eval()
    return loss_value


def run_warm_start(episodes: Callable, init: str, out: str, seed: int = 0, config: WarmStartConfig = WarmStartConfig(),
                   env_config: ReachEnvConfig = ReachEnvConfig(), threads: int = 1, argv: list[str] | None = None) -> dict:
    """DAgger the actor of the rsl-rl checkpoint ``init`` toward the analytic teacher and write
    ``out/model_<it + 1>.pt`` (critic and optimiser kept), so ``recal train reach-teacher --resume``
    goes on with PPO from it. Logged in ``out/train_runs.jsonl`` like a training run."""
    from .rl_reach import build_actor

    torch.set_num_threads(threads)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = torch.load(init, map_location="cpu", weights_only=False)
    model = {k: v for k, v in train_config()["actor"].items() if k != "class_name"}
    actor = build_actor(model)
    actor.load_state_dict(ckpt["actor_state_dict"])
    actor.eval()
    iteration = int(ckpt["iter"]) + 1
    command = " ".join(argv) if argv else None
    log = out_dir / "train_runs.jsonl"
    with open(log, "a") as fh:
        fh.write(json.dumps({"event": "start", "command": command, "iteration": iteration, "target": iteration + 1,
                             "time": time.time(), "env_config": asdict(env_config),
                             "warm_start": {"init": str(init), **asdict(config)}}) + "\n")
    t0 = time.perf_counter()
    kin = DigitKinematics()
    io = ResidualReach(kin, env_config.residual)
    teacher = AnalyticReachTeacher(kin)
    rng = np.random.default_rng([seed, 7])
    tasks, levels = env_config.tasks, env_config.levels
    p_task = np.asarray(env_config.task_weights, dtype=float) / sum(env_config.task_weights)
    p_level = np.asarray(env_config.level_weights, dtype=float) / sum(env_config.level_weights)
    data, rounds = [], []
    for k, beta in enumerate(config.betas):
        cf = []
        for _ in range(config.episodes_per_round):
            task, level = tasks[rng.choice(len(tasks), p=p_task)], levels[rng.choice(len(levels), p=p_level)]
            ep_seed = config.seed_offset + int(rng.integers(10_000_000))
            ep = episodes(task, level, ep_seed, kin)
            record = dagger_episode(ep, ep_seed, actor, io, teacher, bool(rng.random() < beta),
                                    env_config.max_contact_steps, env_config.residual.control_dt)
            data.append(record)
            cf.append(record["cf"])
        loss = fit_actor(actor, data, config.epochs, config.batch_episodes, config.learning_rate, rng)
        rounds.append({"beta": beta, "cf": float(np.mean(cf)), "loss": loss, "episodes": len(data),
                       "wall_s": time.perf_counter() - t0})
        print(json.dumps({"round": k, **rounds[-1]}), flush=True)
    with torch.no_grad():
        actor.distribution.log_std_param.fill_(math.log(config.std))
    ckpt["actor_state_dict"] = actor.state_dict()
    ckpt["iter"] = iteration
    torch.save(ckpt, out_dir / f"model_{iteration}.pt")
    wall = time.perf_counter() - t0
    note = "DAgger warm start toward the analytic reach teacher: " + json.dumps(rounds)
    with open(log, "a") as fh:
        fh.write(json.dumps({"event": "end", "iteration": iteration + 1, "wall_s": wall, "time": time.time(), "note": note}) + "\n")
    return {"iteration": iteration, "wall_s": wall, "rounds": rounds}

