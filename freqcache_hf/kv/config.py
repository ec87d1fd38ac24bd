"""The KV engine's settings: what may be reused across steps besides the strategy's plan.

One frozen, validated config per controller (``model.freqcache.configure(...)``); the strategy's
own settings are :class:`~freqcache_hf.frequency.FrequencyConfig` (or a baseline's arguments).
Every field is type-checked as the frequency settings are, and an unknown name is refused.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from freqcache_hf.validate import check_fields

# A 7B bf16 model's K/V are about 57 KB a token (28 layers x 4 KV heads x 128 x 2 x 2 bytes), 11 MB
# for a 196-token frame: 4 GiB hold about 370 frames, and fit beside the 15 GB of weights on a 24 GB card.
DEFAULT_MAX_BYTES = 4 * 2**30
Location = Literal["device", "host"]
DepthAction = Literal["image", "prompt"]


@dataclass(frozen=True)
class CacheConfig:
    """Settings of the KV engine (``model.freqcache.configure(...)``).

    Attributes:
        max_bytes: the frame store's budget; 0 turns it off (only images of the last prompt are
            then carried, from the last prompt's K/V).
        location: ``"device"`` (the store beside the model) or ``"host"`` (host memory, pinned on CUDA).
        max_depth: the deepest approximation a reused image or token may reach (see
            :mod:`freqcache_hf.kv.depth`); past it, it is recomputed. None, the default: no bound
            (the strategy's margin check keeps the answers instead; docs/default-preset.md).
        depth_action: what a reuse past ``max_depth`` recomputes: ``"image"`` (that image, or
            those current-view tokens, alone: they come out as deep as what precedes them, so
            once the chain reaches the bound they are recomputed at every later step) or
            ``"prompt"`` (everything from the first approximate position, so depths start again
            at 0).
        blend_share: correct the reused K/V computed in another context, as CacheBlend does
            (:func:`freqcache_hf.kv.engine.blend_first_layer`): every reused position after the exact
            prefix runs through the first layer, and this share of them, those whose second
            layer's K/V moved most, through every layer. None: off (reused K/V are used as they
            are); 0: the second layer's K/V corrected, nothing recomputed in full; 1: full compute.
            Depths (``max_depth``) count every blended position as reused, so the bound stays
            conservative. Off by default (docs/default-preset.md says why).
        reuse_history: move images seen earlier in the session to their new position (off: only
            the exact prefix and the current frame are reused).
        max_text_edit: text may change by this many tokens beside an image without a restart
            (matching rule 3 of :mod:`freqcache_hf.kv.matching`).
        max_vision_frames: vision features kept per session, least recently used out first (a
            7B model's 196-token frame is about 1.4 MB in bf16).
        draft_tokens: the longest answer draft one decode pass verifies: the decode drafts the
            answer from the session's earlier answers (:mod:`freqcache_hf.drafting`) and keeps
            exactly the tokens undrafted greedy decoding chooses, in fewer passes; 0 turns it off.
            Sampled calls, and calls asking for per-token hidden states or attentions, decode
            undrafted (said once).
    """

    max_bytes: int = DEFAULT_MAX_BYTES
    location: Location = "device"
    max_depth: int | None = None
    depth_action: DepthAction = "image"
    blend_share: float | None = None
    reuse_history: bool = True
    max_text_edit: int = 16
    max_vision_frames: int = 256
    draft_tokens: int = 8

    def __post_init__(self) -> None:
        check_fields(self, "cache setting")
        for name, low in (
            ("max_bytes", 0),
            ("max_depth", 0),
            ("max_text_edit", 0),
            ("max_vision_frames", 1),
            ("draft_tokens", 0),
        ):
            value = getattr(self, name)
            if value is not None and value < low:
                raise ValueError(f"cache setting {name} must be at least {low}, got {value}")
        if self.blend_share is not None and not 0.0 <= self.blend_share <= 1.0:
            raise ValueError(f"cache setting blend_share must be between 0 and 1, got {self.blend_share}")

    def replace(self, settings: Mapping[str, object]) -> CacheConfig:
        """A copy with ``settings`` applied, every name and value checked."""
        known = setting_names()
        for name in settings:
            if name not in known:
                raise ValueError(f"unknown cache setting {name!r}; known: {', '.join(known)}")
        return dataclasses.replace(self, **settings)  # type: ignore[arg-type]


def setting_names() -> list[str]:
    """Every field of :class:`CacheConfig`."""
    return [field.name for field in dataclasses.fields(CacheConfig)]


def split_settings(settings: Mapping[str, object] | None) -> tuple[dict[str, object], dict[str, object]]:
    """One settings mapping as the strategy's part and the KV engine's (``CacheConfig`` fields)."""
    cache = {name: value for name, value in (settings or {}).items() if name in setting_names()}
    return {name: value for name, value in (settings or {}).items() if name not in cache}, cache
