"""The KV reuse engine: gather reused K/V from the last step, prefill only the rest."""

from freqcache_hf.kv.engine import attend, causal_mask, empty_buffers, gather_history, partial_prefill
from freqcache_hf.kv.layout import ImageSpan, PromptLayout, find_images
from freqcache_hf.kv.matching import Match, build_sources, check_sources, match_prompt
from freqcache_hf.kv.rope import check_rotary_is_a_rotation, rotate, rotate_half

__all__ = [
    "ImageSpan",
    "Match",
    "PromptLayout",
    "attend",
    "build_sources",
    "causal_mask",
    "check_rotary_is_a_rotation",
    "check_sources",
    "empty_buffers",
    "find_images",
    "gather_history",
    "match_prompt",
    "partial_prefill",
    "rotate",
    "rotate_half",
]
