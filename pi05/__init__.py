"""pi05: vision-language-action models (π0.5, π0, π0-FAST) from pure Equinox components."""

from pi05.decode import Generated, Inferred, generate, infer
from pi05.unstack import is_unstacked, stack_layers, unstack_layers
from pi05.vla import (
    VLA,
    Observation,
    VLAConfig,
    check_observation,
    compute_loss,
    embed_prefix,
    embed_suffix,
    loss_terms,
    sample_actions,
    with_config,
)

__all__ = [
    "VLA",
    "Generated",
    "Inferred",
    "Observation",
    "VLAConfig",
    "check_observation",
    "compute_loss",
    "embed_prefix",
    "embed_suffix",
    "generate",
    "infer",
    "is_unstacked",
    "loss_terms",
    "sample_actions",
    "stack_layers",
    "unstack_layers",
    "with_config",
]
