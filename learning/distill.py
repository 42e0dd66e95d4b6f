"""Distillation: a recurrent student regresses the teacher's WBC command over 64-step chunks.

    L = sum_{t,k} w_tk m_t Huber_beta(c^_tk, c^tea_tk) / (12 sum_t m_t),    beta = 0.1

Huber_beta is PyTorch's ``smooth_l1_loss`` (0.5 x^2 / beta below beta, |x| - beta / 2
above): quadratic for errors under 0.1 (m/s, rad/s, m, rad), linear beyond, so rare large
corrections do not dominate the gradient. m_t masks padding; w_tk are the per-component
weights the writer stored (``label_weight``): larger where the teacher deflects the base or
moves a hand away from the blind command, the rare events that matter (paper, Student
Distillation). On steps whose command asks the base to stand still (v = omega = 0: the
stationary reach tasks) the base components' weights are multiplied by
``STATIONARY_BASE_WEIGHT``: there the label is exactly zero, and a small velocity error that
Huber prices low (0.05 m/s costs 0.0125) integrates into a base that walks away from its
spot (0.05 m/s over a 12 s reach is 0.6 m).

Truncated BPTT with carried state: the batch is ``batch_size`` lanes, each walking through
one episode's chunks in order. The LSTM state is carried (detached) from one chunk to the
next of the same episode and zeroed when a lane starts a new episode. The learning rate
follows a cosine from ``lr`` to ``lr_min`` over ``total_iterations`` (then stays at lr_min);
it is a function of the iteration alone, so a resumed run continues the same schedule.

Exact resume: a training checkpoint holds, beside the weights and the optimiser, the trainer's
state (``trainer_state``: the numpy and torch generators, torch's global generator, the episode
queue, each lane's remaining chunks and the carried LSTM state), so a run resumed from any of
its checkpoints draws the same batches and takes the same steps as one never stopped: its loss
curve and final weights are the uninterrupted run's, bit for bit (tests). The latest checkpoint
(``LATEST_CHECKPOINT`` in the log folder) is written with every periodic one and when a SIGINT
or SIGTERM arrives (at the end of the iteration under way, so it never holds half an update);
a resumed trainer drops the logged rows past its iteration, so ``metrics.csv`` holds every
iteration once.

Unsafe-step weight (``unsafe_step_weight`` > 1, DAgger data with barrier rows): the imitation
weights of a step are multiplied by it where the command *executed* at collection (the acting
student's) lies more than ``UNSAFE_TOL`` outside one of the teacher's rows, i.e. where the
student that collected the data was driving toward an obstacle. Still the imitation loss,
toward the teacher's label: the steps that precede a student's close passes count more, no
row is imposed on the new student's command.

Removed (git history keeps them; no shipped student used them): a barrier term on the
student's command (``barrier_weight``, ``barrier_margin``: its students held back rather than
became collision-free), noise on a previous-command input (``previous_noise``) and a
configurable ``stationary_base_weight``. ``DistillationTrainer.resume`` ignores them in an
older checkpoint's config at the value still trained with and refuses any other by name.
"""

from __future__ import annotations

import csv
import math
import os
import signal
import threading
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from tqdm.auto import tqdm

from .checkpoint import load_checkpoint, save_checkpoint, training_checkpoint
from .dataset import ChunkDataset
from .features import subsample_points
from .policy import RecurrentPolicy

#: How far (command units) an executed command must lie outside a teacher row to make its step
#: an unsafe one (``unsafe_steps``).
UNSAFE_TOL = 0.01
#: The trainer's latest checkpoint in its log folder: what ``recal distill --resume`` continues.
LATEST_CHECKPOINT = "checkpoint.pt"
#: Factor on the base components' loss weights on stand-still steps (module docstring): the
#: shipped students' weighting (1 was the paper's weighting alone, the first students').
STATIONARY_BASE_WEIGHT = 10.0
#: The stored config's format (its ``version`` key): 2 since the removal of the fields below; a
#: config without the key is 1, and there a missing field meant the value listed below.
CONFIG_VERSION = 2
#: ``DistillConfig`` fields of older checkpoints that this version no longer has: the value it
#: still trains with (a config that stores it resumes, the field ignored) and the value a
#: version-1 config without the field meant (checkpoints from before ``stationary_base_weight``
#: trained with the paper's weighting alone).
REMOVED_CONFIG_FIELDS: dict[str, tuple[float, float]] = {
    "stationary_base_weight": (STATIONARY_BASE_WEIGHT, 1.0),
    "barrier_weight": (0.0, 0.0),
    "barrier_margin": (0.0, 0.0),
    "previous_noise": (0.0, 0.0),
}


def label_weight(blind_vector, teacher_vector, gain: float = 4.0, base_scale: float = 0.1,
                 height_scale: float = 0.02, arm_scale: float = 0.1) -> np.ndarray:
    """Per-component loss weights (12,) from how far the teacher moved off the blind command.

    Components are grouped: base (v_x, v_y, omega), height (eta), left arm (u_1..4), right arm
    (u_5..8). A group's weight is 1 + gain * min(|teacher_g - blind_g| / scale_g, 1), so an
    unchanged command weighs 1 and a full correction weighs 1 + gain. Scales: 0.1 m/s (rad/s)
    of base deflection, 2 cm of height, 0.1 rad (norm over the arm's 4 joints) of arm motion:
    about the smallest corrections a teacher makes on purpose rather than by noise.
    """
    blind = np.asarray(blind_vector, dtype=np.float64)
    teacher = np.asarray(teacher_vector, dtype=np.float64)
    if blind.shape != (12,) or teacher.shape != (12,):
        raise ValueError(f"blind_vector, teacher_vector: expected (12,), got {blind.shape}, {teacher.shape}")
    d = teacher - blind
    w = np.ones(12, dtype=np.float32)
    for sl, scale in ((slice(0, 3), base_scale), (slice(3, 4), height_scale), (slice(4, 8), arm_scale),
                      (slice(8, 12), arm_scale)):
        w[sl] = 1.0 + gain * min(float(np.linalg.norm(d[sl])) / scale, 1.0)
    return w


def stationary_weighting(weight: torch.Tensor, command: torch.Tensor, factor: float) -> torch.Tensor:
    """``weight`` (..., 12) with its base components (v_x, v_y, omega) times ``factor`` on the
    steps whose ``command`` (..., 11) asks the base to stand still (v = omega = 0)."""
    if factor == 1.0:
        return weight
    still = (command[..., 0:3] == 0).all(-1, keepdim=True)
    scale = torch.ones_like(weight)
    scale[..., 0:3] = torch.where(still, weight.new_tensor(float(factor)), weight.new_tensor(1.0))
    return weight * scale


def unsafe_steps(executed: torch.Tensor, rows: torch.Tensor, tol: float = UNSAFE_TOL) -> torch.Tensor:
    """(...) bool: steps whose executed command (..., 12) lies more than ``tol`` outside one of
    the rows (..., K, 13) ``[g, h]``, ``g . c <= h``; a NaN command (not recorded) is not unsafe."""
    excess = torch.einsum("...kj,...j->...k", rows[..., :-1], executed) - rows[..., -1]
    return (excess > tol).any(-1)


def cosine_lr(iteration: int, total: int, lr: float, lr_min: float) -> float:
    """lr_min + (lr - lr_min) (1 + cos(pi min(i / total, 1))) / 2."""
    x = min(iteration / max(total, 1), 1.0)
    return lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * x))


@dataclass(frozen=True)
class DistillConfig:
    """batch_size: lanes per iteration; total_iterations: length of the cosine schedule;
    grad_clip: max gradient norm; normalizer_chunks: chunks used to fit the normaliser before
    the first step; log_every / checkpoint_every in iterations (0 = never); train_points: if
    set, each training step sees a random subset of that many cloud points (valid points
    first), a cheaper step and a point-dropout augmentation (every encoder is invariant to
    the points' order and count, so the student still deploys on the full cloud);
    unsafe_step_weight: factor on the weights of the steps where the acting student left a
    teacher row (module docstring; 1: none)."""

    batch_size: int = 16
    chunk_len: int = 64
    lr: float = 1e-4
    lr_min: float = 1e-5
    total_iterations: int = 20000
    weight_decay: float = 1e-4
    huber_beta: float = 0.1
    grad_clip: float = 1.0
    normalizer_chunks: int = 256
    log_every: int = 10
    checkpoint_every: int = 1000
    seed: int = 0
    progress: bool = True
    device: str = "cpu"
    train_points: int | None = None
    unsafe_step_weight: float = 1.0


class _CsvLog:
    def __init__(self, path: str):
        self.path = path
        self.fields: list[str] | None = None

    def write(self, row: dict) -> None:
        new = not os.path.exists(self.path)
        if self.fields is None:
            self.fields = list(row)
        with open(self.path, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)

    def keep_until(self, iteration: int) -> None:
        """Drop the rows past ``iteration`` and a torn last row: a run stopped after its last
        checkpoint had logged them, and its resume logs those iterations again."""
        if not os.path.exists(self.path):
            return
        with open(self.path, newline="") as fh:
            reader = csv.DictReader(fh)
            fields, rows = reader.fieldnames, [r for r in reader if _row_iteration(r) is not None]
        kept = [r for r in rows if _row_iteration(r) <= iteration]
        if not kept or not fields:
            os.remove(self.path)
            self.fields = None
            return
        tmp = f"{self.path}.tmp.{os.getpid()}"
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            w.writerows(kept)
        os.replace(tmp, self.path)
        self.fields = list(fields)


def _row_iteration(row: dict) -> int | None:
    """A logged row's iteration, None for a row cut short by a kill mid-write."""
    if any(v is None or v == "" for v in row.values()):
        return None
    try:
        return int(row["iteration"])
    except (KeyError, ValueError):
        return None


class _DeferredInterrupt:
    """SIGINT and SIGTERM while training take effect at the end of the iteration under way, so
    the checkpoint written then holds a whole update (a second signal acts at once, as usual).
    Only in the main thread, where Python runs signal handlers."""

    def __init__(self):
        self.received: int | None = None
        self._previous: dict[int, object] = {}

    def __enter__(self) -> "_DeferredInterrupt":
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.received = signum
        self._restore()

    def _restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}

    def __exit__(self, *exc) -> None:
        self._restore()


class DistillationTrainer:
    """Runner in the rsl_rl manner: owns the optimiser, the lanes, logs and checkpoints.

    policy: the student; dataset: a ``ChunkDataset``; log_dir: where metrics.csv (and
    TensorBoard events, if ``tensorboard`` is installed) and checkpoints go (None: nowhere).
    """

    def __init__(self, policy: RecurrentPolicy, dataset: ChunkDataset, config: DistillConfig = DistillConfig(),
                 log_dir: str | None = None):
        if len(dataset) == 0:
            raise ValueError("dataset: empty")
        if config.unsafe_step_weight != 1.0 and not getattr(dataset, "barrier_rows", 0):
            raise ValueError("unsafe_step_weight: the data has no barrier rows (collect it with recal collect "
                             "--barrier-rows K)")
        self.policy = policy.to(config.device)
        self.dataset, self.config, self.log_dir = dataset, config, log_dir
        self.optimizer = torch.optim.AdamW(policy.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.iteration = 0
        self.data_hash = dataset.manifest_hash()
        self._rng = np.random.default_rng(config.seed)
        self._torch_rng = torch.Generator().manual_seed(config.seed)
        self._queue: list[int] = []
        self._lanes: list[list[int]] = [[] for _ in range(config.batch_size)]
        self._hidden = None
        self._csv = self._tb = None
        if log_dir is not None:
            os.makedirs(log_dir, exist_ok=True)
            self._csv = _CsvLog(os.path.join(log_dir, "metrics.csv"))

    @property
    def latest_path(self) -> str | None:
        """Where the latest checkpoint goes (``LATEST_CHECKPOINT`` in the log folder; None: no folder)."""
        return None if self.log_dir is None else os.path.join(self.log_dir, LATEST_CHECKPOINT)

    def _open_logs(self) -> None:
        """Trim the logs to this trainer's iteration (a resumed run logs the rest again) and open
        TensorBoard (optional) with the events past it purged."""
        if self._csv is not None:
            self._csv.keep_until(self.iteration)
        if self.log_dir is not None and self._tb is None:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self._tb = SummaryWriter(self.log_dir, purge_step=self.iteration + 1 if self.iteration else None)
            except ImportError:  # tensorboard is optional; the CSV log is always written
                self._tb = None

    # -- data -------------------------------------------------------------------------------
    def _next_episode(self) -> int:
        if not self._queue:
            self._queue = list(self._rng.permutation(len(self.dataset.episode_chunks)))
        return int(self._queue.pop())

    def _next_batch(self) -> dict[str, torch.Tensor]:
        items = []
        for lane in self._lanes:
            if not lane:
                lane.extend(self.dataset.episode_chunks[self._next_episode()])
            items.append(self.dataset[lane.pop(0)])
        batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
        if self.config.train_points is not None:
            batch = subsample_points(batch, self.config.train_points, self._torch_rng)
        return {k: v.to(self.config.device) for k, v in batch.items()}

    @torch.no_grad()
    def fit_normalizer(self) -> None:
        """Fit the policy's normaliser on up to ``normalizer_chunks`` random chunks."""
        n = min(self.config.normalizer_chunks, len(self.dataset))
        for k in self._rng.choice(len(self.dataset), size=n, replace=False):
            item = self.dataset[int(k)]
            self.policy.normalizer.update(self.policy.flat_inputs(item), item["mask"])

    # -- training ---------------------------------------------------------------------------
    def loss(self, batch: dict[str, torch.Tensor], hidden=None):
        """(weighted Huber loss, new hidden) of one batch of chunks."""
        feats = {k: batch[k] for k in self.policy.feature_keys}
        pred, hidden = self.policy(feats, hidden, reset=batch["chunk"] == 0)
        mask = batch["mask"].to(pred.dtype).unsqueeze(-1)
        per = F.smooth_l1_loss(pred, batch["label"], reduction="none", beta=self.config.huber_beta)
        weight = stationary_weighting(batch["weight"], batch["command"], STATIONARY_BASE_WEIGHT)
        if self.config.unsafe_step_weight != 1.0:
            unsafe = unsafe_steps(batch["executed"], batch["barrier"]).unsqueeze(-1)
            weight = weight * torch.where(unsafe, weight.new_tensor(self.config.unsafe_step_weight), weight.new_tensor(1.0))
        loss = (per * weight * mask).sum() / (mask.sum() * pred.shape[-1]).clamp_min(1.0)
        return loss, hidden

    def learn(self, num_iterations: int) -> dict[str, float]:
        """Run ``num_iterations`` more gradient steps; returns the last logged metrics. A SIGINT
        or SIGTERM ends the iteration under way, writes the latest checkpoint and raises
        ``KeyboardInterrupt``."""
        c = self.config
        if self.policy.normalizer.count.item() == 0:
            self.fit_normalizer()
        self._open_logs()
        self.policy.train()
        metrics: dict[str, float] = {}
        start = self.iteration
        bar = tqdm(range(start, start + num_iterations), disable=not c.progress, desc="distill")
        with _DeferredInterrupt() as interrupt:
            for it in bar:
                metrics = self._step(it)
                if c.progress:
                    bar.set_postfix(loss=f"{metrics['loss']:.4f}")
                if c.log_every and self.iteration % c.log_every == 0:
                    self._log(metrics)
                if self.log_dir and c.checkpoint_every and self.iteration % c.checkpoint_every == 0:
                    self.save(os.path.join(self.log_dir, f"model_{self.iteration}.pt"))
                    self.save(self.latest_path)
                if interrupt.received is not None:
                    bar.close()
                    where = f"; saved {self.save(self.latest_path)}" if self.log_dir else ""
                    raise KeyboardInterrupt(f"interrupted at iteration {self.iteration}{where}")
        if self._tb is not None:
            self._tb.flush()
        return metrics

    def _step(self, it: int) -> dict[str, float]:
        """One gradient step at iteration ``it``; its metrics."""
        c = self.config
        t0 = time.perf_counter()
        lr = cosine_lr(it, c.total_iterations, c.lr, c.lr_min)
        for g in self.optimizer.param_groups:
            g["lr"] = lr
        batch = self._next_batch()
        loss, hidden = self.loss(batch, self._hidden)
        self._hidden = tuple(h.detach() for h in hidden)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(self.policy.parameters(), c.grad_clip)
        self.optimizer.step()
        self.iteration = it + 1
        metrics = {"iteration": self.iteration, "loss": loss.item(), "lr": lr, "grad_norm": float(grad_norm),
                   "steps": int(batch["mask"].sum()), "seconds": time.perf_counter() - t0}
        return metrics

    def _log(self, metrics: dict) -> None:
        if self._csv is not None:
            self._csv.write(metrics)
        if self._tb is not None:
            for k in ("loss", "lr", "grad_norm"):
                self._tb.add_scalar(f"distill/{k}", metrics[k], metrics["iteration"])

    # -- checkpoints ------------------------------------------------------------------------
    def checkpoint(self) -> dict:
        ckpt = training_checkpoint(self.policy, self.optimizer, self.iteration, self.config, self.data_hash,
                                   self.dataset.manifest)
        ckpt["config"] = {"version": CONFIG_VERSION, **ckpt["config"]}
        ckpt["trainer_state"] = self.trainer_state()
        return ckpt

    def trainer_state(self) -> dict:
        """What the next iterations draw from besides the weights and the optimiser: the
        generators, the episode queue, the lanes and the carried LSTM state."""
        return {
            "numpy_rng": self._rng.bit_generator.state,
            "torch_rng": self._torch_rng.get_state(),
            "torch_global_rng": torch.get_rng_state(),
            "queue": [int(k) for k in self._queue],  # plain ints: a weights-only load reads no numpy
            "lanes": [[int(k) for k in lane] for lane in self._lanes],
            "hidden": None if self._hidden is None else [h.detach().cpu() for h in self._hidden],
        }

    def save(self, path: str) -> str:
        """Write a plain ``torch.save`` dict (atomically) and return the path."""
        return save_checkpoint(self.checkpoint(), path)

    def load(self, path: str, strict_data: bool = False) -> None:
        """Restore model, normaliser, optimiser, iteration and, from a checkpoint that has it,
        the trainer's state (``trainer_state``: the run goes on exactly as if never stopped).

        A checkpoint without it (older ones) restarts the lanes at fresh episodes. strict_data:
        refuse a checkpoint trained on other data (its manifest hash differs); otherwise the
        difference is allowed (e.g. DAgger data grew) and recorded in ``self.resumed_from_hash``;
        the trainer's state is then not restored (its lanes index the other data's chunks).
        """
        ckpt = load_checkpoint(path, self.config.device)
        if strict_data and ckpt["data_manifest_hash"] != self.data_hash:
            raise ValueError(f"data_manifest_hash: checkpoint {ckpt['data_manifest_hash']} != data {self.data_hash}")
        try:
            self.policy.load_state_dict(ckpt["model"])
            self.policy.normalizer.load_state_dict(ckpt["normalizer"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
        except KeyError as exc:
            raise ValueError(f"{path}: not a training checkpoint (no {exc}; an exported student cannot be "
                             "resumed, start from it with --init)") from exc
        except RuntimeError as exc:
            raise ValueError(f"{path}: holds another network than this trainer's ({str(exc).splitlines()[0]})") from exc
        self.iteration = int(ckpt["iteration"])
        self.resumed_from_hash = ckpt["data_manifest_hash"]
        self._hidden = None
        self._queue = []
        self._lanes = [[] for _ in range(self.config.batch_size)]
        state = ckpt.get("trainer_state")
        if state is not None and ckpt["data_manifest_hash"] == self.data_hash \
                and len(state["lanes"]) == self.config.batch_size:
            self._restore_state(state)

    def _restore_state(self, state: dict) -> None:
        self._rng.bit_generator.state = state["numpy_rng"]
        self._torch_rng.set_state(state["torch_rng"])
        torch.set_rng_state(state["torch_global_rng"])
        self._queue = [int(k) for k in state["queue"]]
        self._lanes = [[int(k) for k in lane] for lane in state["lanes"]]
        hidden = state["hidden"]
        self._hidden = None if hidden is None else tuple(h.to(self.config.device) for h in hidden)

    @classmethod
    def resume(cls, path: str, dataset: ChunkDataset, log_dir: str | None = None, **overrides) -> "DistillationTrainer":
        """A trainer rebuilt from a checkpoint (its policy spec and config, ``overrides`` applied)."""
        ckpt = load_checkpoint(path)
        if "config" not in ckpt or "optimizer" not in ckpt:
            raise ValueError(f"{path}: not a training checkpoint (an exported student cannot be resumed, start "
                             "from it with --init)")
        config = DistillConfig(**{**removed_config_fields(ckpt["config"], path), **overrides})
        trainer = cls(RecurrentPolicy.from_spec(ckpt["policy_spec"], where=path), dataset, config, log_dir)
        trainer.load(path)
        return trainer


def removed_config_fields(config: dict, where: str = "") -> dict:
    """A checkpoint's stored ``config`` without the fields this version removed
    (``REMOVED_CONFIG_FIELDS``); ValueError naming the field and ``where`` (the checkpoint's
    path) when one holds another value than the one still trained with: resuming would then
    train with another loss than the run began with."""
    kept = {k: v for k, v in config.items() if k != "version"}
    old = config.get("version", 1) < CONFIG_VERSION   # there a missing field meant its old default
    for name, (trained, missing) in REMOVED_CONFIG_FIELDS.items():
        value = kept.pop(name) if name in kept else (missing if old else trained)
        if value != trained:
            stored = repr(value) if name in config else f"absent, i.e. {missing!r}"
            raise ValueError(f"{name}: {where + ' ' if where else ''}was trained with {name}={stored}, which this "
                             f"version no longer trains with (only {trained!r}; git history has the code)")
    return kept
