"""The commit: what a step leaves its session for the next one, in one call.

The K/V of the prompt and of the answer tokens the decode fed back, each position's depth (how
approximate its K/V are, :mod:`freqcache_hf.kv.depth`), the current view with its tokens' reuse
ages and plan, and every image's K/V in the session's frame store.
"""

from __future__ import annotations

import torch

from freqcache_hf.kv.depth import fill_computed
from freqcache_hf.session import KeptStep, Session
from freqcache_hf.step.compute import Computed
from freqcache_hf.step.plan import ReusePlan


def commit(adapter: object, session: Session, computed: Computed, full_next: bool) -> None:
    """Keep a computed step in ``session`` (``full_next``: the margin check asked the next step to
    reuse nothing)."""
    plan, decoded = computed.plan, computed.decoded
    layout, match = plan.layout, plan.match
    kv = adapter.cache_kv(decoded.cache)
    n_cached = kv[0][0].shape[2]
    depth, origin = depths(session, plan, n_cached)
    sequence = decoded.sequences[0]
    session.keep(KeptStep(
        cached=layout.extend(sequence[layout.length : n_cached]), kv=kv, sequence=sequence,
        prompt_length=layout.length, depth=depth, origin=origin, frame=plan.prompt.frame, ages=plan.ages,
        plan=plan.tokens, follow_up=match.follow_up, inputs=computed.inputs, full_next=full_next,
        analysed=plan.analysed,
    ))  # fmt: skip
    session.answers.add(computed.answer, match.follow_up)
    for index, span in enumerate(layout.images):
        moved = index in match.carried or index in match.stored or span.end <= match.n_exact
        if moved and session.store.get(span.key) is not None:
            continue  # the same K/V as the stored ones (now the most recently used)
        session.store.put(span.key, kv, slice(span.start, span.end), layout.position_ids, origin, span.grid)


def depths(session: Session, plan: ReusePlan, n_cached: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Depth and origin depth ``(n_cached,)`` of this step's cached positions: the exact prefix
    keeps its own, moved K/V are one deeper than their origin, computed positions (the last prompt
    token and the answer too) take the deepest before them."""
    source, n_exact = plan.source, plan.match.n_exact
    device = source.device
    origin = torch.zeros(n_cached, dtype=torch.long, device=device)
    computed = torch.ones(n_cached, dtype=torch.bool, device=device)
    if n_exact:
        origin[:n_exact], computed[:n_exact] = session.origin[:n_exact], False
    moved = n_exact + torch.nonzero(source[n_exact:] >= 0).flatten()
    if moved.numel():
        origin[moved], computed[moved] = session.origin[source[moved]], False
    for k, entry in plan.stored.items():
        span = plan.layout.images[k]
        origin[span.start : span.end], computed[span.start : span.end] = entry.origin_depth.to(device), False
    depth = origin + 1  # moved K/V; the exact prefix keeps its own, computed positions are filled
    if n_exact:
        depth[:n_exact] = session.depth[:n_exact]
    fill_computed(depth, origin, computed)
    return depth, origin
