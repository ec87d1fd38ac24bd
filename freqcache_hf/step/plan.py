"""What a step reuses: the prompt as read, and a frozen plan of every prefill position's source.

A :class:`ReusePlan` is made by the planner (:mod:`freqcache_hf.step.planner`), narrowed by the
gates (:mod:`freqcache_hf.step.gates`) and computed by the prefill; none of them changes a plan,
each returns a new one. Its positions are the prompt's but the last (``0 .. L-2``): the last
prompt token goes with the decode.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import torch

from freqcache_hf.kv.layout import PromptLayout
from freqcache_hf.kv.matching import Match, build_sources, check_sources
from freqcache_hf.kv.store import StoredImage
from freqcache_hf.selection.base import TokenPlan
from freqcache_hf.session import Analysed, Session
from freqcache_hf.step.request import Request


@dataclass(frozen=True)
class Prompt:
    """A request as FreqCache reads it.

    Attributes:
        request: the prompt's tensors.
        slices: each image's pixel rows and its (t, h, w) patch grid.
        layout: token ids, M-RoPE positions ``(3, L)`` and image spans (each image keyed by its pixels).
        rope_deltas: what the stock decode needs to continue M-RoPE after the prompt.
        frame: the current view (the last image) as the model saw it, ``(3, H, W)`` in [0, 1].
    """

    request: Request
    slices: list[tuple[torch.Tensor, torch.Tensor]]
    layout: PromptLayout
    rope_deltas: torch.Tensor
    frame: torch.Tensor


class CurrentPlan(NamedTuple):
    """The strategy's plan of the current view (within the bounds, and the gates once they ran),
    ``(h, w)`` how many steps in a row each of its tokens has been reused, and the strategy's own
    analysis it came from (kept for a step with the same pair of pictures)."""

    tokens: TokenPlan
    ages: torch.Tensor
    analysed: Analysed | None = None


@dataclass(frozen=True)
class ReusePlan:
    """Every prefill position's source, and why the others are recomputed.

    Attributes:
        prompt: the prompt planned.
        match: how it matches the session's cache (exact prefix, images carried from the last
            prompt or found in the frame store, the current view's reference, each miss's reason).
        stored: image index -> its K/V in the frame store (images of ``match.stored``, and those of
            ``match.carried`` the store holds: their keys are rotated from where they were computed).
        current: the current view's plan, or None where the current view is not planned.
        source: ``(L-1,)`` each position's source in the cached sequence, -1 where it has none
            (a stored image's positions take theirs from the store).
        recompute: the positions that go through the decoder layers.
        approximate: with the blend on, every reused position after the exact prefix (computed in
            another context); None without it.
    """

    prompt: Prompt
    match: Match
    stored: dict[int, StoredImage]
    current: CurrentPlan | None
    source: torch.Tensor
    recompute: torch.Tensor
    approximate: torch.Tensor | None

    @property
    def layout(self) -> PromptLayout:
        return self.prompt.layout

    @property
    def tokens(self) -> TokenPlan | None:
        """The strategy's plan of the current view, or None."""
        return None if self.current is None else self.current.tokens

    @property
    def analysed(self) -> Analysed | None:
        """The strategy's own analysis of the current view's pair of pictures, or None."""
        return None if self.current is None else self.current.analysed

    @property
    def ages(self) -> torch.Tensor | None:
        """Each current-view token's reuse age ``(h, w)``, or None."""
        return None if self.current is None else self.current.ages

    def with_tokens(self, tokens: TokenPlan, blend: bool) -> ReusePlan:
        """This plan with a narrower plan of the current view (a gate's: the same sources, no
        reuse this one does not plan): ages kept where tokens stay reused, the dropped tokens
        recomputed, every other source as :func:`sourced` made and checked it."""
        same_sources = tokens.source_index is self.tokens.source_index or torch.equal(
            tokens.source_index, self.tokens.source_index
        )
        if not same_sources or bool((tokens.reuse_mask & ~self.tokens.reuse_mask).any()):
            raise RuntimeError("FreqCache plan invariant violated: a gate added or moved a reuse of the current view")
        ages = torch.where(tokens.reuse_mask.to(self.ages.device), self.ages, 0)
        current = CurrentPlan(tokens, ages, self.current.analysed)
        dropped = torch.nonzero((self.tokens.reuse_mask & ~tokens.reuse_mask).flatten()).flatten()
        source = self.source.clone()
        source[self.layout.images[-1].start + dropped.to(source.device)] = -1
        return _with_sources(self.prompt, self.match, self.stored, current, source, blend)


def sourced(
    prompt: Prompt,
    match: Match,
    stored: dict[int, StoredImage],
    current: CurrentPlan | None,
    session: Session,
    blend: bool,
) -> ReusePlan:
    """The plan whose sources follow from ``match``, ``stored`` and ``current``, checked against
    the plan's invariants (every source holds the same token id; the exact prefix has not moved);
    ``blend``: also list the approximate positions the blend reads."""
    layout = prompt.layout
    tokens = None if current is None else current.tokens
    reused = None if tokens is None else torch.where(tokens.reuse_mask, tokens.source_index, -1).flatten()
    carried = dataclasses.replace(match, carried={k: v for k, v in match.carried.items() if k not in stored})
    source = build_sources(carried, layout, layout.length - 1, reused)
    check_sources(source, layout, session.cached, match.n_exact)
    return _with_sources(prompt, match, stored, current, source, blend)


def _with_sources(
    prompt: Prompt,
    match: Match,
    stored: dict[int, StoredImage],
    current: CurrentPlan | None,
    source: torch.Tensor,
    blend: bool,
) -> ReusePlan:
    """The plan of ``source``: the positions it recomputes (neither sourced nor stored) and, with
    the blend, the approximate ones."""
    layout = prompt.layout
    taken = source >= 0
    for k in stored:
        taken[layout.images[k].start : layout.images[k].end] = True
    recompute = torch.nonzero(~taken).flatten()
    approximate = match.n_exact + torch.nonzero(taken[match.n_exact :]).flatten() if blend else None
    return ReusePlan(prompt, match, stored, current, source, recompute, approximate)
