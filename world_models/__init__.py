"""World models: the GateL0RD cell, baseline RNNs, the shared wrapper and checkpoints.

``world_models`` never imports gymnasium, ``environments``, ``planner`` or ``tasks``.
"""

from world_models.cell import GateL0RDCell, gate_penalty, heaviside_st
from world_models.checkpoint import (
    CheckpointError,
    load_checkpoint,
    save_checkpoint,
    save_ensemble,
)
from world_models.config import MODEL_TYPES, ModelConfig, default_model_config
from world_models.ensemble import Ensemble
from world_models.model import ModelState, Rollout, SequenceOutput, WorldModel, build_model
from world_models.module import GateL0RD

__all__ = [
    "MODEL_TYPES",
    "CheckpointError",
    "Ensemble",
    "GateL0RD",
    "GateL0RDCell",
    "ModelConfig",
    "ModelState",
    "Rollout",
    "SequenceOutput",
    "WorldModel",
    "build_model",
    "default_model_config",
    "gate_penalty",
    "heaviside_st",
    "load_checkpoint",
    "save_checkpoint",
    "save_ensemble",
]
