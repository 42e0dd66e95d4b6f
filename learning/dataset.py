"""Distillation data on disk: per-writer shards of whole episodes, manifests, and 64-step chunks.

Layout of a data folder::

    shard-<writer>-<k:05d>.pt     torch.save dict of stacked per-step tensors (see STEP_KEYS)
    manifest-<writer>.json        what one writer has finished: its shards and their episodes
    manifest.json                 ``merge_manifests``: all writers together

One ``ShardWriter`` per process, each with its own ``writer_id``: writers never touch each
other's files, so collection runs in parallel without locks. Files are written to a temporary
name and renamed, so a crash leaves either the old or the new file, never half of one. An
episode counts as done once its shard is in the writer's manifest; a restarted writer with the
same id skips done episodes (``is_done``) and continues its shard numbering. Episodes still
buffered when a process dies are simply collected again.

``ChunkDataset`` cuts every episode into consecutive ``chunk_len``-step chunks (the last one
zero-padded, ``mask`` False on padding) for truncated BPTT. Shards are opened with
``torch.load(mmap=True)`` and kept in a small LRU, so memory stays bounded by the OS page
cache, not by the data set.
"""

from __future__ import annotations

import glob
import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from recal.digit.types import Command, Observation

from .features import WBC_DIM, observation_arrays

FORMAT = "recal-distill-shards"
FORMAT_VERSION = 1
#: Per-step tensors of a shard (besides the feature dict): teacher label c^tea (12), the
#: per-component loss weight (12), the blind (IK-only) command (12, NaN when not given), the
#: command executed at the step (12, NaN when not given; shards from before it lack the key),
#: and the shard-local episode index of the step. Writers with ``barrier_rows`` K > 0 also store
#: ``barrier`` (K, 13): the teacher's barrier rows on the command (see ``barrier_record``).
LABEL_KEYS = ("label", "weight", "blind", "executed")
#: An unused barrier slot: 0 . c <= 1, met by every command.
INACTIVE_ROW = (0.0,) * WBC_DIM + (1.0,)
BARRIER_WIDTH = WBC_DIM + 1


def barrier_record(G, h, command, k: int) -> np.ndarray:
    """(k, 13) float32 rows ``[g, h]``, ``g . c <= h`` on the 12-d WBC command vector ``c``:
    the ``k`` rows of ``G c <= h`` (G (m, 12), or narrower for the leading components, e.g. a
    base filter's (m, 3) rows on (v_x, v_y, omega); None: none) with the least slack at
    ``command`` (the teacher's), each scaled to a unit ``g``, so ``g . c - h`` is how far a
    command lies outside the row's half-space in command units. Unused slots hold
    ``INACTIVE_ROW``; rows with a zero or non-finite gradient are dropped."""
    out = np.tile(np.asarray(INACTIVE_ROW, np.float32), (k, 1))
    if G is None or k == 0 or len(h) == 0:
        return out
    G = np.asarray(G, float)
    if G.ndim != 2 or G.shape[1] > WBC_DIM:
        raise ValueError(f"G: expected (m, <= {WBC_DIM}) rows, got shape {G.shape}")
    G = np.pad(G, ((0, 0), (0, WBC_DIM - G.shape[1])))
    h = np.asarray(h, float)
    norm = np.linalg.norm(G, axis=1)
    ok = (norm > 1e-9) & np.isfinite(h) & np.isfinite(G).all(axis=1)
    if not ok.any():
        return out
    G, h = G[ok] / norm[ok, None], h[ok] / norm[ok]
    order = np.argsort(h - G @ np.asarray(command, float), kind="stable")[:k]
    out[: len(order), :WBC_DIM] = G[order]
    out[: len(order), WBC_DIM] = h[order]
    return out


def _atomic_write_bytes(path: str, write) -> None:
    tmp = f"{path}.tmp.{os.getpid()}"
    write(tmp)
    os.replace(tmp, path)


def remove_orphan_temporaries(out_dir: str) -> list[str]:
    """Delete the temporary files a killed writer left in ``out_dir`` (``shard-*.pt.tmp.<pid>``,
    ``manifest-*.json.tmp.<pid>``: written, never renamed, so never part of the data); returns
    their paths. Call it before any writer of the folder starts: it cannot tell a dead
    writer's temporary from a live one's."""
    found = sorted(glob.glob(os.path.join(out_dir, "shard-*.pt.tmp.*")) +
                   glob.glob(os.path.join(out_dir, "manifest-*.json.tmp.*")))
    for path in found:
        os.remove(path)
    return found


def _write_json(path: str, data: dict) -> None:
    def write(tmp):
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=1, sort_keys=True)
    _atomic_write_bytes(path, write)


@dataclass
class _Episode:
    episode_id: str
    task: str
    level: str
    seed: int
    teacher: str
    steps: list[dict[str, np.ndarray]]


class ShardWriter:
    """Append labelled steps episode by episode; write shards of at most ``shard_episodes``
    episodes or ``max_shard_steps`` steps (whichever fills first).

    out_dir: the data folder; writer_id: unique per process and stable across restarts (it
    names this writer's files); teacher: default teacher name for episodes; version: a data
    version string recorded in the manifest.
    """

    def __init__(self, out_dir: str, chunk_len: int = 64, shard_episodes: int = 32, max_shard_steps: int = 8192,
                 writer_id: str = "w0", teacher: str = "", version: str = "1", barrier_rows: int = 0):
        if not writer_id or any(c in writer_id for c in "/\\ "):
            raise ValueError(f"writer_id: must be a non-empty name without '/', '\\' or spaces, got {writer_id!r}")
        if chunk_len < 1 or shard_episodes < 1 or max_shard_steps < 1:
            raise ValueError("chunk_len, shard_episodes, max_shard_steps: must be positive")
        if barrier_rows < 0:
            raise ValueError(f"barrier_rows: must be >= 0, got {barrier_rows}")
        os.makedirs(out_dir, exist_ok=True)
        self.out_dir, self.writer_id = out_dir, writer_id
        self.chunk_len, self.shard_episodes, self.max_shard_steps = chunk_len, shard_episodes, max_shard_steps
        self.teacher, self.version = teacher, version
        self.manifest_path = os.path.join(out_dir, f"manifest-{writer_id}.json")
        if os.path.exists(self.manifest_path):
            with open(self.manifest_path) as fh:
                self.manifest = json.load(fh)
        else:
            self.manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, "writer": writer_id,
                             "chunk_len": chunk_len, "teacher": teacher, "version": version,
                             "n_points": None, "shards": [], "episodes": []}
        self.barrier_rows = int(self.manifest.get("barrier_rows", barrier_rows))
        if self.barrier_rows != barrier_rows:
            raise ValueError(f"barrier_rows: {self.manifest_path} was written with {self.barrier_rows}, got {barrier_rows}")
        if self.barrier_rows:
            self.manifest["barrier_rows"] = self.barrier_rows
        self._done = {e["id"] for e in self.manifest["episodes"]}
        self._pending: list[_Episode] = []
        self._current: _Episode | None = None

    # -- progress ---------------------------------------------------------------------------
    @property
    def done_episodes(self) -> set[str]:
        """Ids of episodes that are on disk (in this writer's manifest)."""
        return set(self._done)

    def is_done(self, episode_id) -> bool:
        return str(episode_id) in self._done

    # -- writing ----------------------------------------------------------------------------
    def begin_episode(self, episode_id, task: str = "", level: str = "", seed: int = 0, teacher: str | None = None) -> None:
        if self._current is not None:
            raise RuntimeError("begin_episode: the previous episode was not ended (call end_episode)")
        eid = str(episode_id)
        if eid in self._done or any(e.episode_id == eid for e in self._pending):
            raise ValueError(f"episode_id: {eid!r} is already written")
        self._current = _Episode(eid, str(task), str(level), int(seed), self.teacher if teacher is None else teacher, [])

    def add(self, observation: Observation, command: Command, label, weight=1.0, blind=None, barrier=None,
            executed=None) -> None:
        """One step: the student's observation and command, the teacher's WBC command vector
        ``label`` (12,), a loss weight (scalar or (12,)), optionally the blind command (12,),
        for a writer with ``barrier_rows`` K the step's barrier rows (K, 13) (``barrier_record``;
        None: no row this step), and the command executed at this step (12,)."""
        if self._current is None:
            raise RuntimeError("add: no episode begun (call begin_episode)")
        rec = observation_arrays(observation, command)
        label = np.asarray(label, dtype=np.float32)
        if label.shape != (WBC_DIM,) or not np.all(np.isfinite(label)):
            raise ValueError(f"label: expected a finite ({WBC_DIM},) vector, got shape {label.shape}")
        weight = np.broadcast_to(np.asarray(weight, dtype=np.float32), (WBC_DIM,)).copy()
        if not np.all(np.isfinite(weight)) or np.any(weight < 0):
            raise ValueError("weight: must be finite and non-negative")
        blind = np.full(WBC_DIM, np.nan, np.float32) if blind is None else np.asarray(blind, dtype=np.float32)
        if blind.shape != (WBC_DIM,):
            raise ValueError(f"blind: expected shape ({WBC_DIM},), got {blind.shape}")
        n = self.manifest["n_points"]
        if n is None:
            self.manifest["n_points"] = rec["points"].shape[0]
        elif rec["points"].shape[0] != n:
            raise ValueError(f"points: this data set has N = {n} points per step, got {rec['points'].shape[0]}")
        executed = np.full(WBC_DIM, np.nan, np.float32) if executed is None else np.asarray(executed, np.float32)
        if executed.shape != (WBC_DIM,):
            raise ValueError(f"executed: expected shape ({WBC_DIM},), got {executed.shape}")
        rec.update(label=label, weight=weight, blind=blind, executed=executed)
        if self.barrier_rows:
            k = self.barrier_rows
            barrier = barrier_record(None, None, label, k) if barrier is None else np.asarray(barrier, dtype=np.float32)
            if barrier.shape != (k, BARRIER_WIDTH) or not np.all(np.isfinite(barrier)):
                raise ValueError(f"barrier: expected finite ({k}, {BARRIER_WIDTH}) rows, got shape {barrier.shape}")
            rec["barrier"] = barrier
        elif barrier is not None:
            raise ValueError("barrier: this writer records no barrier rows (barrier_rows=0)")
        self._current.steps.append(rec)

    def end_episode(self) -> None:
        """Finish the episode; write a shard when the buffer is full."""
        if self._current is None:
            raise RuntimeError("end_episode: no episode begun")
        ep, self._current = self._current, None
        if not ep.steps:
            return
        self._pending.append(ep)
        steps = sum(len(e.steps) for e in self._pending)
        if len(self._pending) >= self.shard_episodes or steps >= self.max_shard_steps:
            self.flush()

    def discard_episode(self) -> None:
        """Drop the episode in progress (e.g. it failed)."""
        self._current = None

    def flush(self) -> None:
        """Write the buffered episodes as one shard and record them in the manifest."""
        if not self._pending:
            return
        k = len(self.manifest["shards"])
        name = f"shard-{self.writer_id}-{k:05d}.pt"
        while os.path.exists(os.path.join(self.out_dir, name)):   # an orphan from a crash: skip its name
            k += 1
            name = f"shard-{self.writer_id}-{k:05d}.pt"
        steps = [s for e in self._pending for s in e.steps]
        data = {key: torch.from_numpy(np.stack([s[key] for s in steps])) for key in steps[0]}
        data["episode"] = torch.cat([torch.full((len(e.steps),), i, dtype=torch.int32) for i, e in enumerate(self._pending)])
        _atomic_write_bytes(os.path.join(self.out_dir, name), lambda tmp: torch.save(data, tmp))
        start = 0
        for e in self._pending:
            self.manifest["episodes"].append({"id": e.episode_id, "task": e.task, "level": e.level, "seed": e.seed,
                                              "teacher": e.teacher, "shard": name, "start": start,
                                              "length": len(e.steps)})
            self._done.add(e.episode_id)
            start += len(e.steps)
        self.manifest["shards"].append({"file": name, "episodes": len(self._pending), "steps": len(steps)})
        _write_json(self.manifest_path, self.manifest)
        self._pending = []

    def close(self) -> dict:
        """Flush what is buffered (an unfinished episode is dropped) and return the manifest."""
        self._current = None
        self.flush()
        _write_json(self.manifest_path, self.manifest)
        return self.manifest

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def load_manifest(data_dir: str | Sequence[str]) -> dict:
    """All writers' manifests of a folder merged into one (not written; see ``merge_manifests``).

    A list of folders (e.g. the teacher-acted data and DAgger rounds) gives one manifest over
    all of them: ``sources`` lists the folders and every episode names its folder in ``dir``
    (shard names repeat across folders). A one-folder list is that folder's manifest.
    """
    if not isinstance(data_dir, str):
        dirs = [str(d) for d in data_dir]
        if not dirs:
            raise ValueError("data_dir: no folder given")
        if len(dirs) == 1:
            return load_manifest(dirs[0])
        return _join_manifests(dirs)
    paths = sorted(glob.glob(os.path.join(data_dir, "manifest-*.json")))
    if not paths:
        raise FileNotFoundError(f"data_dir: no manifest-*.json in {data_dir!r}")
    merged: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION, "writers": [], "shards": [],
                              "episodes": []}
    seen: dict[str, str] = {}
    manifests = []
    for path in paths:
        with open(path) as fh:
            m = json.load(fh)
        manifests.append(m)
        if m.get("format") != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} manifest")
        for key in ("chunk_len", "n_points"):
            if m.get(key) is not None:
                if merged.get(key) not in (None, m[key]):
                    raise ValueError(f"{key}: writers disagree ({merged[key]} vs {m[key]} in {path})")
                merged[key] = m[key]
        merged["writers"].append({"writer": m["writer"], "teacher": m["teacher"], "version": m["version"]})
        merged["shards"].extend(m["shards"])
        for e in m["episodes"]:
            if e["id"] in seen:
                raise ValueError(f"episode {e['id']!r}: written by two writers ({seen[e['id']]}, {m['writer']})")
            seen[e["id"]] = m["writer"]
            merged["episodes"].append(e)
    _set_cloud_memory(merged, manifests, f"the writers of {data_dir!r}")
    _set_sensors(merged, manifests, f"the writers of {data_dir!r}")
    _set_barrier_rows(merged, manifests)
    return _summarised(merged)


def _set_barrier_rows(target: dict, manifests: list[dict]) -> None:
    """``barrier_rows``: the most any of ``manifests`` recorded (a ``ChunkDataset`` gives the
    others' steps inactive rows up to it); absent when none did, so older hashes stay."""
    k = max((int(m.get("barrier_rows", 0)) for m in manifests), default=0)
    if k:
        target["barrier_rows"] = k


def _set_cloud_memory(target: dict, manifests: list[dict], where: str) -> None:
    """Put the ``cloud_memory`` all ``manifests`` share into ``target``; ValueError if they
    differ (a student trains on one kind of cloud). Without one the key stays absent, so the
    hashes of data recorded before the memory existed do not change."""
    memories = {json.dumps(m.get("cloud_memory"), sort_keys=True) for m in manifests}
    if len(memories) > 1:
        raise ValueError(f"cloud_memory: {where} were recorded with different cloud memories "
                         f"({', '.join(sorted(memories))}); a student trains on one kind of cloud")
    if manifests[0].get("cloud_memory") is not None:
        target["cloud_memory"] = manifests[0]["cloud_memory"]


def _set_sensors(target: dict, manifests: list[dict], where: str) -> None:
    """Put the depth sensors all ``manifests`` were recorded with into ``target`` (as
    ``SensorConfig.to_dict``) unless they are the legacy rig (``SensorConfig.legacy()``, chest
    camera 20 deg down); ValueError if they differ (a student is trained for one camera rig).
    Writers that predate the mounts in their ``sensors`` recorded the legacy rig; the key stays
    absent for it, so those hashes do not change."""
    from recal.digit.sensors import SensorConfig

    configs = {json.dumps(SensorConfig.from_dict(m.get("sensors")).to_dict(), sort_keys=True) for m in manifests}
    if len(configs) > 1:
        raise ValueError(f"sensors: {where} were recorded with different depth sensors ({' vs '.join(sorted(configs))}); "
                         "a student trains on one camera rig")
    config = json.loads(configs.pop())
    if config != SensorConfig.legacy().to_dict():
        target["sensors"] = config


def _summarised(manifest: dict) -> dict:
    """``manifest`` with its teachers, seeds and counts filled in from its episodes and shards."""
    manifest["teachers"] = sorted({e["teacher"] for e in manifest["episodes"]})
    manifest["seeds"] = sorted({e["seed"] for e in manifest["episodes"]})
    manifest["counts"] = {"shards": len(manifest["shards"]), "episodes": len(manifest["episodes"]),
                          "steps": sum(s["steps"] for s in manifest["shards"])}
    return manifest


def _join_manifests(dirs: list[str]) -> dict:
    parts = [load_manifest(d) for d in dirs]
    n_points = {p.get("n_points") for p in parts} - {None}
    chunk_len = {p.get("chunk_len") for p in parts} - {None}
    if len(n_points) > 1 or len(chunk_len) > 1:
        raise ValueError(f"data_dir: folders disagree on n_points {sorted(n_points)} or chunk_len {sorted(chunk_len)}")
    joined: dict[str, Any] = {"format": FORMAT, "format_version": FORMAT_VERSION, "sources": dirs, "writers": [],
                              "shards": [], "episodes": [], "n_points": next(iter(n_points), None),
                              "chunk_len": next(iter(chunk_len), None)}
    _set_cloud_memory(joined, parts, f"the folders {dirs}")
    _set_sensors(joined, parts, f"the folders {dirs}")
    _set_barrier_rows(joined, parts)
    seen: dict[str, str] = {}
    for d, m in zip(dirs, parts):
        joined["writers"].extend(dict(w, dir=d) for w in m["writers"])
        joined["shards"].extend(dict(s, dir=d) for s in m["shards"])
        for e in m["episodes"]:
            if e["id"] in seen:
                raise ValueError(f"episode {e['id']!r}: in two folders ({seen[e['id']]}, {d})")
            seen[e["id"]] = d
            joined["episodes"].append(dict(e, dir=d))
    return _summarised(joined)


def merge_manifests(data_dir: str) -> dict:
    """Merge every writer's manifest and write the result to ``data_dir/manifest.json``."""
    merged = load_manifest(data_dir)
    _write_json(os.path.join(data_dir, "manifest.json"), merged)
    return merged


def manifest_hash(manifest: dict | str) -> str:
    """sha256 (hex, 16 chars) of a manifest's canonical JSON: which data a checkpoint saw.
    Accepts a manifest dict or a data folder."""
    if isinstance(manifest, str):
        manifest = load_manifest(manifest)
    blob = json.dumps(manifest, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


class ChunkDataset(Dataset):
    """Fixed-length chunks of episodes: item k is a dict of (chunk_len, ...) tensors.

    Keys: the feature dict, ``label`` (T, 12), ``weight`` (T, 12), ``blind`` (T, 12), ``mask``
    (T,) bool (False on padding after an episode's end), ``episode`` (global episode index),
    ``chunk`` (position of the chunk in its episode; 0 = the LSTM state starts fresh),
    ``executed`` (T, 12): the command executed at the step (NaN where the shard did not record it),
    and ``barrier`` (T, K, 13) when any folder recorded K barrier rows (steps without: inactive rows).
    data_dir: a folder or a list of folders (``load_manifest``); max_open_shards bounds how
    many memory-mapped shards stay open.
    """

    def __init__(self, data_dir: str | Sequence[str], chunk_len: int = 64, max_open_shards: int = 8):
        if not isinstance(data_dir, str) and len(data_dir) == 1:
            data_dir = str(data_dir[0])
        self.data_dir, self.chunk_len, self.max_open_shards = data_dir, int(chunk_len), int(max_open_shards)
        self.manifest = load_manifest(data_dir)
        self.episodes = self.manifest["episodes"]
        if not self.episodes:
            raise ValueError(f"data: {data_dir} holds no finished episode")
        for e in self.episodes:  # a missing shard is named now, not at the iteration that first reads it
            name = self._shard_path(e)
            if not os.path.isfile(name):
                raise ValueError(f"data: shard {name} is in the manifest but not on disk")
        self.barrier_rows = int(self.manifest.get("barrier_rows", 0))
        # (episode index, chunk position, first step in shard, steps in chunk)
        self.index: list[tuple[int, int, int, int]] = []
        self.episode_chunks: list[list[int]] = []
        for ei, e in enumerate(self.episodes):
            chunks = []
            for c, s in enumerate(range(0, e["length"], self.chunk_len)):
                chunks.append(len(self.index))
                self.index.append((ei, c, e["start"] + s, min(self.chunk_len, e["length"] - s)))
            self.episode_chunks.append(chunks)
        self._open: OrderedDict[str, dict[str, torch.Tensor]] = OrderedDict()

    def manifest_hash(self) -> str:
        return manifest_hash(self.manifest)

    def __len__(self) -> int:
        return len(self.index)

    def _shard_path(self, episode: dict) -> str:
        return os.path.join(episode.get("dir", self.data_dir), episode["shard"])

    def _shard(self, episode: dict) -> dict[str, torch.Tensor]:
        name = self._shard_path(episode)
        if name in self._open:
            self._open.move_to_end(name)
            return self._open[name]
        try:
            data = torch.load(name, mmap=True, weights_only=True)
        except Exception as exc:  # truncated or foreign: torch raises anything from EOFError to RuntimeError
            raise ValueError(f"data: shard {name} is unreadable (truncated or not a shard: "
                             f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from exc
        self._open[name] = data
        while len(self._open) > self.max_open_shards:
            self._open.popitem(last=False)
        return data

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        ei, c, start, n = self.index[k]
        shard = self._shard(self.episodes[ei])
        t = self.chunk_len
        out = {}
        for key, x in shard.items():
            if key == "episode":
                continue
            piece = x[start : start + n]
            if n < t:
                pad = torch.zeros((t - n, *piece.shape[1:]), dtype=piece.dtype)
                piece = torch.cat([piece, pad])
            else:
                piece = piece.clone()
            out[key] = piece
        k_rows = self.barrier_rows
        if k_rows and out.get("barrier", torch.empty(0, 0)).shape[1] != k_rows:
            rows = torch.tensor(INACTIVE_ROW, dtype=torch.float32).repeat(t, k_rows, 1)
            if "barrier" in out:
                rows[:, : out["barrier"].shape[1]] = out["barrier"]
            out["barrier"] = rows
        mask = torch.zeros(t, dtype=torch.bool)
        mask[:n] = True
        out["mask"] = mask
        if "executed" not in out:  # shards from before the key: NaN, as the writer stores "not given"
            out["executed"] = torch.full((t, WBC_DIM), float("nan"))
        out["episode"] = torch.tensor(ei)
        out["chunk"] = torch.tensor(c)
        return out
