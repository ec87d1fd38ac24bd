"""Matching a new prompt against the session's cached sequence: which positions reuse K/V, from where.

The session keeps the K/V of its last prompt and of the tokens generated for it (``cached``), and
the ``base``: the last prompt that was not a follow-up turn, which the next step is planned against.
Nothing here assumes a prompt template; the prompt is read as a sequence of text tokens and
images (an image with its vision start / end markers counts as one segment, identified by its
pixels). The rules, in order:

1. **Exact prefix.** The longest run of positions equal to the cached sequence — the same tokens,
   and the same pictures where images sit — reuses its K/V exactly: everything before them is
   identical, so they are what the model would compute.
2. **Follow-up turn.** A prompt that starts with the whole last prompt (and, as far as they match,
   the tokens generated for it) continues the conversation: its exact prefix is reused and
   everything after it is computed. Nothing is approximated. (The last prompt sent again is
   treated the same way: all of it is the exact prefix.)
3. **Text edits.** Otherwise the prompt is compared with the base segment by segment. Text may
   change only near an image: each edit, with the text between it and the nearest image, spans
   at most ``max_text_edit`` tokens (InternNav's random words before the current frame, its
   history sentence appearing at step 1). Any other change — another instruction — restarts:
   nothing is reused. Text after the last image is free to change: it is recomputed, and
   nothing reused depends on it (causal attention). An edit that close to an image cannot be
   told from such a phrase: a new episode whose instruction differs only in its last words
   right before an image is caught only by the strategy's flush (call ``reset()`` between
   episodes).
4. **Images by identity.** An image of the last prompt seen again (any slot before the last)
   takes all its K/V from there, moved to its new position by re-rotation (approximate: they
   were computed under the text and images before it in the last prompt). An image that was not
   in the last prompt but is in the session's frame store (``freqcache_hf.kv.store``) takes its
   K/V from the store the same way.
5. **The current frame** (the last image) is planned by the strategy against the base's current
   frame when both have the same grid; otherwise it is recomputed.
6. Everything else — changed or new text, text after a change, tokens the strategy does not
   reuse — is recomputed.
"""

from __future__ import annotations

from collections.abc import Container
from dataclasses import dataclass, field
from difflib import SequenceMatcher

import torch

from freqcache_hf.kv.layout import ImageSpan, PromptLayout

FIRST_STEP = "first step"
TEXT_CHANGED = "text changed"
# Why an image of the new prompt is recomputed (``Match.misses``), besides a restart.
HISTORY_OFF = "history off"  # reuse_history is off: only the exact prefix and the current frame
STORE_MISS = "store miss"  # in neither the last prompt nor the frame store
SIZE_CHANGED = "size changed"  # the current frame's grid differs from the base's current frame
NO_EARLIER_FRAME = "no earlier frame"  # the base has no image to plan the current frame against
DEPTH_BOUND = "depth bound"  # a reuse in the prompt would pass max_depth (set by the controller)


@dataclass
class Match:
    """How a new prompt relates to the session's cache.

    Attributes:
        n_exact: positions ``0 .. n_exact-1`` reuse the cached K/V exactly.
        follow_up: the prompt continues (or repeats) the last prompt (rule 2).
        restart: why nothing is reused (``first step``, ``text changed``), or None.
        carried: new image index -> the same picture in the cached sequence (rule 4).
        stored: new image index -> its key in the frame store (rule 4, images not in the
            cached sequence).
        current: the base's current image, which the strategy plans the new current image
            against (rule 5), or None.
        misses: new image index -> why it is recomputed whole (``HISTORY_OFF``, ``STORE_MISS``,
            ``SIZE_CHANGED``, ``NO_EARLIER_FRAME``, ``DEPTH_BOUND``); empty after a restart,
            whose reason is ``restart``.
    """

    n_exact: int = 0
    follow_up: bool = False
    restart: str | None = None
    carried: dict[int, ImageSpan] = field(default_factory=dict)
    stored: dict[int, tuple] = field(default_factory=dict)
    current: ImageSpan | None = None
    misses: dict[int, str] = field(default_factory=dict)


def exact_prefix(cached: PromptLayout, new: PromptLayout, limit: int) -> int:
    """Length of the longest common prefix of ``new`` and ``cached`` (at most ``limit``) in which
    every image is the same picture at the same place."""
    n = min(limit, cached.length, new.length)
    same = new.input_ids[:n] == cached.input_ids[:n].to(new.input_ids.device)
    n = int(same.long().cumprod(0).sum())
    cached_at = {span.start: span for span in cached.images}
    for span in new.images:
        if span.start >= n:
            break
        earlier = cached_at.get(span.start)
        if earlier is None or earlier.grid != span.grid or earlier.key != span.key:
            return span.start  # image placeholders are all one token id: the pixels decide
    return n


def _segments(layout: PromptLayout, markers: Container[int]) -> list[object]:
    """The sequence as text token ids and one ``("image", key)`` symbol per image, the image's
    vision start / end markers folded into it."""
    ids = layout.input_ids.tolist()
    symbols: list[object] = []
    start = 0
    for span in [*layout.images, None]:
        text = ids[start : len(ids) if span is None else span.start]
        if span is not None and text and text[-1] in markers:  # the vision start before the image
            text.pop()
        if start > 0 and text and text[0] in markers:  # the vision end after the one before
            text = text[1:]
        symbols += text
        if span is not None:
            symbols.append(("image", span.key))
            start = span.end
    return symbols


def _is_image(symbol: object) -> bool:
    return isinstance(symbol, tuple)


def _reach(symbols: list[object], lo: int, hi: int) -> int:
    """Text tokens from an edit ``symbols[lo:hi]`` to its nearest image, the edit's own included
    (0 beyond them when the edit holds an image)."""
    own = sum(not _is_image(s) for s in symbols[lo:hi])
    if any(_is_image(s) for s in symbols[lo:hi]):
        return own
    after = next((k for k in range(hi, len(symbols)) if _is_image(symbols[k])), None)
    before = next((k for k in range(lo - 1, -1, -1) if _is_image(symbols[k])), None)
    gaps = []
    if after is not None:
        gaps.append(after - hi)
    if before is not None:
        gaps.append(lo - 1 - before)
    return own + min(gaps) if gaps else len(symbols)


def text_edits_are_local(base: PromptLayout, new: PromptLayout, markers: set[int], max_text_edit: int) -> bool:
    """Rule 3: every difference between the two sequences before their last image lies within
    ``max_text_edit`` text tokens of an image, on both sides (the edit and the text between it
    and the image counted)."""
    old, cur = _segments(base, markers), _segments(new, markers)
    old_tail, new_tail = _after_last_image(old), _after_last_image(cur)
    for tag, i1, i2, j1, j2 in SequenceMatcher(None, old, cur, autojunk=False).get_opcodes():
        # Text after the last image is recomputed, and nothing reused depends on it.
        i2, j2 = min(i2, max(i1, old_tail)), min(j2, max(j1, new_tail))
        if tag == "equal" or (i1 == i2 and j1 == j2):
            continue
        if max(_reach(old, i1, i2), _reach(cur, j1, j2)) > max_text_edit:
            return False
    return True


def _after_last_image(symbols: list[object]) -> int:
    return next((k + 1 for k in range(len(symbols) - 1, -1, -1) if _is_image(symbols[k])), 0)


@dataclass(frozen=True)
class MatchRules:
    """What rules 3 and 4 allow.

    Attributes:
        markers: the vision start / end token ids.
        max_text_edit: rule 3's bound.
        reuse_history: rule 4 on (off: only the exact prefix and the current frame are reused).
    """

    markers: Container[int]
    max_text_edit: int
    reuse_history: bool = True


def match_prompt(
    cached: PromptLayout | None,
    prompt_length: int,
    base_length: int,
    new: PromptLayout,
    rules: MatchRules,
    stored_keys: Container[tuple] = (),
) -> Match:
    """Apply rules 1-5 to ``new`` (see the module docstring).

    Args:
        cached: ids, positions and images of every cached position (the last prompt and the
            tokens generated for it), or None on a session's first step.
        prompt_length: length of the last prompt within ``cached``.
        base_length: length of the base within ``cached`` (a prefix of it).
        new: the new prompt.
        rules: the vision markers and what rules 3 and 4 allow.
        stored_keys: the keys of the images in the session's frame store.
    """
    if cached is None:
        return Match(restart=FIRST_STEP)
    n_prefill = new.length - 1  # the last prompt token goes with the decode
    n_exact = exact_prefix(cached, new, n_prefill)
    repeats = n_exact == n_prefill and new.length == prompt_length
    if n_exact >= prompt_length or repeats:  # continues the last prompt, or is the same prompt again
        return Match(n_exact=n_exact, follow_up=True)
    base = cached.truncate(base_length)
    if not text_edits_are_local(base, new, rules.markers, rules.max_text_edit):
        return Match(restart=TEXT_CHANGED)

    match = Match(n_exact=min(n_exact, base_length))
    by_key = {span.key: span for span in cached.images}
    for index, span in enumerate(new.images[:-1]):
        if span.end <= match.n_exact:
            continue
        earlier = by_key.get(span.key)
        if not rules.reuse_history:
            match.misses[index] = HISTORY_OFF
        elif earlier is not None and earlier.grid == span.grid:
            match.carried[index] = earlier
        elif earlier is None and span.key in stored_keys:
            match.stored[index] = span.key
        else:
            match.misses[index] = STORE_MISS
    current, reference = new.images[-1], base.images[-1] if base.images else None
    if current.end <= match.n_exact:
        return match
    if reference is None:
        match.misses[len(new.images) - 1] = NO_EARLIER_FRAME
    elif reference.grid != current.grid:
        match.misses[len(new.images) - 1] = SIZE_CHANGED
    else:
        match.current = reference
    return match


def cut_to_exact_depth_0(match: Match, depth: torch.Tensor, new: PromptLayout, reason: str = DEPTH_BOUND) -> Match:
    """``match`` cut to the part of its exact prefix whose cached ``depth`` is 0 (moved back to
    the start of an image it would cut inside), with every image after the cut recomputed (its
    miss ``reason`` unless it had another). Depth-0 K/V are stock's own, so what follows the cut
    is computed as full compute computes it: the KV engine's ``depth_action="prompt"`` (reason
    ``DEPTH_BOUND``) and the margin check's second pass. A cut at 0 is a restart for ``reason``."""
    approximate = torch.nonzero(depth[: match.n_exact] > 0).flatten()
    n_exact = int(approximate[0]) if approximate.numel() else match.n_exact
    n_exact = next((span.start for span in new.images if span.start < n_exact < span.end), n_exact)
    if n_exact == 0:
        return Match(restart=reason)
    misses = {k: match.misses.get(k, reason) for k, span in enumerate(new.images) if span.end > n_exact}
    return Match(n_exact=n_exact, misses=misses)


def build_sources(
    match: Match, new: PromptLayout, n_prefill: int, current_sources: torch.Tensor | None
) -> torch.Tensor:
    """Each prefill position's source index in the cached sequence (-1: recompute).

    Args:
        match: the match of ``new``.
        new: the new prompt.
        n_prefill: positions to fill (the prompt less its last token).
        current_sources: for the current image's tokens, row-major, the flat index of each
            token's source in ``match.current``'s grid, -1 where it is recomputed (the
            strategy's decision); None when there is no current-frame reuse.
    """
    device = new.input_ids.device
    source = torch.full((n_prefill,), -1, dtype=torch.long, device=device)
    source[: match.n_exact] = torch.arange(match.n_exact, device=device)
    for index, earlier in match.carried.items():
        span = new.images[index]
        source[span.start : span.end] = torch.arange(earlier.start, earlier.end, device=device)
    if match.current is not None and current_sources is not None:
        span = new.images[-1]
        current_sources = current_sources.to(device)
        if current_sources.numel() != span.length or int(current_sources.max()) >= match.current.length:
            raise RuntimeError("FreqCache plan invariant violated: the strategy's grid is not the image's token grid")
        picked = current_sources >= 0
        offsets = torch.nonzero(picked).flatten()
        source[span.start + offsets] = match.current.start + current_sources[picked]
    return source


def check_sources(source: torch.Tensor, new: PromptLayout, cached: PromptLayout | None, n_exact: int) -> None:
    """The plan's invariants: every source exists and holds the same token id as the position
    that reuses it; the exact prefix sits at unchanged positions."""
    reused = torch.nonzero(source >= 0).flatten()
    if not reused.numel():
        return
    if cached is None or int(source.max()) >= cached.length:
        raise RuntimeError("FreqCache plan invariant violated: a source outside the cached sequence")
    cached_ids = cached.input_ids.to(source.device)
    if not torch.equal(new.input_ids[reused], cached_ids[source[reused]]):
        raise RuntimeError("FreqCache plan invariant violated: a position reuses another token's K/V")
    exact = slice(0, n_exact)
    if not torch.equal(new.position_ids[:, exact], cached.position_ids[:, exact].to(new.position_ids.device)):
        raise RuntimeError("FreqCache plan invariant violated: the exact prefix moved")
