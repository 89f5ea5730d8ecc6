"""Learned models: our Pi3X implementation (loads the official checkpoint) and the Glob3R matching head.

Modules: ``rope`` (2D RoPE), ``layers`` (transformer blocks), ``dinov2`` (encoder), ``pi3x_heads``
and ``pi3x`` (the backbone), ``preprocess`` (official input resizing), ``checkpoint`` (finding
and strictly loading weights), ``dpt``, ``refinement`` and ``matching_head`` (the Glob3R head).
"""

from glob3r_ns.models.checkpoint import CheckpointError, load_matching_head, load_pi3x, save_matching_head
from glob3r_ns.models.matching_head import MatchFeatures, MatchingHead, MatchingHeadConfig, MatchOutput
from glob3r_ns.models.pi3x import Pi3X, Pi3XConfig, Pi3XOutput
from glob3r_ns.models.preprocess import images_to_tensor, target_size

__all__ = [
    "CheckpointError",
    "MatchFeatures",
    "MatchOutput",
    "MatchingHead",
    "MatchingHeadConfig",
    "Pi3X",
    "Pi3XConfig",
    "Pi3XOutput",
    "images_to_tensor",
    "load_matching_head",
    "load_pi3x",
    "save_matching_head",
    "target_size",
]
