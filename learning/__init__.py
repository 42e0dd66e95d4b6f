"""recal.learning: the RECAL student, its PointNet and Voxel baselines, and distillation.

- Features and the running normaliser (:mod:`.features`).
- Geometry encoders, one per module (:mod:`.recal_encoder`, :mod:`.pointnet_encoder`,
  :mod:`.voxel_encoder`) behind one recurrent policy (:mod:`.policy`).
- Sharded episode data and 64-step chunks (:mod:`.dataset`), the distillation runner
  (:mod:`.distill`), the checkpoint format (:mod:`.checkpoint`), DAgger collection
  (:mod:`.dagger`), teacher-forced replay (:mod:`.replay`) and the deployable
  ``StudentAdapter`` (:mod:`.student`), whose network runs eagerly, as a frozen TorchScript
  graph (``policy.FrozenStep``) or in ONNX Runtime (:mod:`.onnx_step`).
- Outside the library API: synthetic observations (:mod:`.synthetic`) and the students'
  benchmarks (:mod:`.bench`), imported by name where needed.

Depends on ``recal.digit`` only (types and layout); labellers are any ``CommandAdapter``.
"""

from .checkpoint import average_checkpoints, load_checkpoint
from .dagger import DAggerCollector, hold_arms_blind, teacher_rows
from .dataset import ChunkDataset, ShardWriter, barrier_record, load_manifest, manifest_hash, merge_manifests
from .distill import DistillConfig, DistillationTrainer, cosine_lr, label_weight, unsafe_steps
from .features import (RunningNormalizer, batch_observations, collate_features, command_vector,
                       observation_arrays, step_features)
from .pointnet_encoder import PointNetEncoder
from .policy import ENCODERS, RecurrentPolicy, make_encoder
from .recal_encoder import RecalEncoder
from .student import RUNTIMES, CommandLimits, StudentAdapter, StudentInfo
from .voxel_encoder import VoxelEncoder

__all__ = [
    "ChunkDataset",
    "DAggerCollector",
    "CommandLimits",
    "DistillConfig",
    "DistillationTrainer",
    "ENCODERS",
    "PointNetEncoder",
    "RecalEncoder",
    "RUNTIMES",
    "RecurrentPolicy",
    "RunningNormalizer",
    "ShardWriter",
    "StudentAdapter",
    "StudentInfo",
    "VoxelEncoder",
    "barrier_record",
    "batch_observations",
    "collate_features",
    "command_vector",
    "cosine_lr",
    "label_weight",
    "hold_arms_blind",
    "load_checkpoint",
    "average_checkpoints",
    "load_manifest",
    "make_encoder",
    "manifest_hash",
    "merge_manifests",
    "observation_arrays",
    "step_features",
    "teacher_rows",
    "unsafe_steps",
]
