"""Training: optimizer, train state, the sharded train step, LoRA / freeze filters, checkpoints, loop.

Public names::

    from pi05.train import OptimConfig, TrainConfig, Trainer, TrainState, LoRARule, Checkpointer
    from pi05.train import LoopConfig, fit, make_mesh, init_distributed
"""

from pi05.train.checkpoint import Checkpointer
from pi05.train.filters import count_params, leaf_paths, trainable_mask
from pi05.train.loop import FitResult, LoopConfig, fit
from pi05.train.lora import LoRA, LoRARule, LoRAWeight, add_lora, lazy, materialize
from pi05.train.optim import OptimConfig, optimizer, schedule
from pi05.train.sharding import init_distributed, make_mesh
from pi05.train.step import TrainConfig, Trainer, TrainState

__all__ = [
    "Checkpointer",
    "FitResult",
    "LoRA",
    "LoRARule",
    "LoRAWeight",
    "LoopConfig",
    "OptimConfig",
    "TrainConfig",
    "TrainState",
    "Trainer",
    "add_lora",
    "count_params",
    "fit",
    "init_distributed",
    "lazy",
    "leaf_paths",
    "make_mesh",
    "materialize",
    "optimizer",
    "schedule",
    "trainable_mask",
]
