"""DUET (+NOT-FOUND): VLN-DUET's dual-scale graph transformer as a trainable, replayable agent.

Public API (also what ROAM's room navigator builds on): ``DuetModel`` and the configs
(``ModelConfig``, ``MODEL_CONFIGS``, ``TrainConfig``, ``train_config``), checkpoints
(``load_checkpoint``, ``save_checkpoint``, ``find_selected``, ``import_duet``), training
(``train``, ``Target``, ``full_targets``, ``reach_targets``) and the navigation loop
(``Navigator``, ``TopoMap``). Names are imported on first use, so that ``agents.duet.cli``
(read by ``harness --help``) does not pull in torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "CheckpointError": "checkpoint", "ImportReport": "checkpoint",
    "LoadedCheckpoint": "checkpoint", "find_selected": "checkpoint",
    "import_duet": "checkpoint", "load_checkpoint": "checkpoint",
    "save_checkpoint": "checkpoint",
    "MODEL_CONFIGS": "config", "TRAIN_CONFIGS": "config", "DuetConfig": "config",
    "ModelConfig": "config", "TrainConfig": "config", "model_config": "config",
    "train_config": "config",
    "DuetModel": "model", "parameter_count": "model",
    "Navigator": "policy", "TopoMap": "policy", "Pose": "features", "view_pose": "features",
    "Target": "train", "TrainResult": "train", "full_targets": "train",
    "reach_targets": "train", "train": "train",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'agents.duet' has no attribute {name!r}")
    return getattr(importlib.import_module(f"agents.duet.{mod}"), name)
