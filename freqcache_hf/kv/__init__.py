"""The KV reuse engine: gather reused K/V from the last step, prefill only the rest."""

from freqcache_hf.kv.engine import (
    MASKED_ATTENTION,
    causal_mask,
    empty_buffers,
    gather_history,
    partial_prefill,
    prefill_attention,
)
from freqcache_hf.kv.layout import ImageSpan, PromptLayout, find_images
from freqcache_hf.kv.matching import Match, build_sources, check_sources, match_prompt
from freqcache_hf.kv.rope import check_rotary_is_a_rotation, rotate, rotation_for

__all__ = [
    "MASKED_ATTENTION",
    "ImageSpan",
    "Match",
    "PromptLayout",
    "build_sources",
    "causal_mask",
    "check_rotary_is_a_rotation",
    "check_sources",
    "empty_buffers",
    "find_images",
    "gather_history",
    "match_prompt",
    "partial_prefill",
    "prefill_attention",
    "rotate",
    "rotation_for",
]
