"""The KV reuse engine: gather reused K/V from the last step, prefill only the rest."""

from freqcache_hf.kv.engine import SUPPORTED_ATTENTION, causal_mask, empty_buffers, gather_history, partial_prefill
from freqcache_hf.kv.layout import ImageSpan, PromptLayout, find_images
from freqcache_hf.kv.rope import check_rotary_is_a_rotation, rotate, rotation_for

__all__ = [
    "SUPPORTED_ATTENTION",
    "ImageSpan",
    "PromptLayout",
    "causal_mask",
    "check_rotary_is_a_rotation",
    "empty_buffers",
    "find_images",
    "gather_history",
    "partial_prefill",
    "rotate",
    "rotation_for",
]
