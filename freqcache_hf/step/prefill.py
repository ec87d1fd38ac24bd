"""The prefill stage: a plan's K/V for the prompt positions 0 .. L-2.

Reused positions are gathered from the last prompt's K/V and the frame store (keys re-rotated to
their new positions); the recomputed ones go through the decoder layers
(:func:`freqcache_hf.kv.engine.partial_prefill`); with the blend on (``blend_share``), the reused
positions after the exact prefix are corrected as CacheBlend does and the most deviating ones
recomputed in full.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from freqcache_hf.kv import engine
from freqcache_hf.session import Session
from freqcache_hf.step.plan import ReusePlan
from freqcache_hf.step.vision import Features


@dataclass(frozen=True)
class Prefilled:
    """A plan computed: per layer the K/V ``(1, kv_heads, L-1, head_dim)``, the positions the
    blend recomputed in full (None without it) and the prefill's FLOPs (when counted)."""

    kv: engine.KV
    blended: torch.Tensor | None
    flops: int | None

    def computed_in_full(self, plan: ReusePlan) -> torch.Tensor:
        """The prefill positions that went through every decoder layer: those the plan recomputes
        and those the blend recomputed in full."""
        return plan.recompute if self.blended is None else torch.cat([plan.recompute, self.blended])


def prefill(
    adapter: object,
    session: Session,
    plan: ReusePlan,
    features: Features,
    blend_share: float | None,
    count_flops: bool = False,
) -> Prefilled:
    """The K/V of ``plan``'s prefill positions (``count_flops``: under torch's FLOP counter,
    which slows it several times)."""
    decoder = adapter.decoder
    layout, source = plan.layout, plan.source
    n_prefill = source.shape[0]
    embeds = adapter.text_model.embed_tokens(plan.prompt.request.input_ids[:, :n_prefill])
    for k, image in features.by_image.items():
        span = layout.images[k]
        embeds[0, span.start : span.end] = image.to(embeds.dtype)
    positions = layout.position_ids[:, :n_prefill]
    if bool((source >= 0).any()):
        buffers = engine.gather_history(session.kv, session.cached.position_ids, positions, source, decoder.rotary)
    else:
        buffers = adapter.empty_buffers(n_prefill, embeds)
    for k, entry in plan.stored.items():
        span = layout.images[k]
        kv = entry.kv_on(embeds.device)
        engine.place_stored(buffers, span.start, kv, entry.positions, positions[:, span.start : span.end],
                            decoder.rotary)  # fmt: skip
    if not count_flops:
        return Prefilled(buffers, compute(decoder, embeds, positions, plan, buffers, blend_share), None)
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter:
        blended = compute(decoder, embeds, positions, plan, buffers, blend_share)
    return Prefilled(buffers, blended, counter.get_total_flops())


def compute(
    decoder: engine.Decoder,
    embeds: torch.Tensor,
    positions: torch.Tensor,
    plan: ReusePlan,
    buffers: engine.KV,
    blend_share: float | None,
) -> torch.Tensor | None:
    """The recomputed positions through the decoder; with the blend, the approximate positions
    blended in. Returns the positions the blend recomputed in full (None without it)."""
    if plan.approximate is None:
        engine.partial_prefill(decoder, embeds, positions, plan.recompute, buffers)
        return None
    if not plan.approximate.numel() or len(decoder.text_model.layers) < 2:  # one layer: a blend is full compute
        everything = torch.cat([plan.recompute, plan.approximate]).sort().values
        engine.partial_prefill(decoder, embeds, positions, everything, buffers)
        return plan.approximate
    blend = engine.blend_first_layer(decoder, embeds, positions, plan.recompute, plan.approximate, buffers)
    blended = engine.most_deviating(plan.approximate, blend.deviation, blend_share)
    engine.blend_rest(decoder, blend, plan.recompute, blended, buffers)
    return blended
