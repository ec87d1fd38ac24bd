"""Per-session state (one robot or episode) and the record of each step."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import NamedTuple

import torch

from freqcache_hf.drafting import RecentAnswers
from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.layout import PromptLayout
from freqcache_hf.kv.lru import Lru
from freqcache_hf.kv.store import FrameStore
from freqcache_hf.names import NO_STRATEGY
from freqcache_hf.selection.base import TokenPlan
from freqcache_hf.timing import SECTIONS


@dataclass
class ImageRecord:
    """What happened to one image of the prompt.

    Attributes:
        role: ``"current"`` (the last image, planned by the strategy) or ``"history"``.
        n_tokens, n_reused: its visual tokens, and how many took K/V from the last step.
        source: ``"exact"`` (inside the exact prefix), ``"last prompt"`` (the same picture found
            in the last prompt, all its K/V moved to the new position), ``"store"`` (the same
            picture found in the session's frame store, moved likewise), ``"strategy"`` (the
            current frame, planned against the last one), or ``None`` (recomputed).
        depth: the deepest approximation among its tokens' K/V (0: what stock would compute;
            see :mod:`freqcache_hf.kv.depth`).
        n_blended: of its reused tokens, how many the blend corrected (``blend_share`` set: their
            first two layers' K/V computed fresh in this prompt, the later layers' reused); those
            it recomputed in full count under ``recomputed["blend"]``.
        vision_cached: the vision tower did not run on it at this step (its features were in the
            session's cache, or every token reused its K/V).
        recomputed: why its other tokens were recomputed, with how many for each reason: a
            restart (``first step``, ``text changed``), ``history off``, ``store miss`` (in
            neither the last prompt nor the frame store), ``size changed`` or ``no earlier
            frame`` (the current frame had nothing of its size to be planned against), ``depth
            bound``, ``age bound``, ``flushed`` (the strategy saw a scene cut), ``strategy``
            (the strategy did not pick them), or one of the model-aware checks
            (:mod:`freqcache_hf.selection.checks`): ``feature changed``, ``kv deviation``, ``low
            margin`` (the step again from stock's K/V), ``after low margin`` (the step after one); ``blend``
            (reused, then recomputed in full by the blend). Empty
            when all its tokens were reused.
        flushed, shift, sim_freq, entropy, alpha, n_candidates: the strategy's analysis
            (current frame only).
    """

    n_tokens: int
    n_reused: int
    flushed: bool
    role: str = "current"
    source: str | None = None
    depth: int = 0
    n_blended: int = 0
    vision_cached: bool = False
    recomputed: dict[str, int] = field(default_factory=dict)
    shift: tuple[int, int] | None = None
    sim_freq: float | None = None
    entropy: float | None = None
    alpha: float | None = None
    n_candidates: int | None = None


@dataclass
class StepRecord:
    """One ``generate`` call under FreqCache. Field names are the CLI's JSON record names.

    Attributes:
        step: index of the step within its session (0 for the first).
        session: the session's name.
        strategy: the cache strategy.
        n_tokens: visual tokens in the prompt.
        n_reused: visual tokens whose K/V came from the previous step.
        n_recomputed: prompt positions that went through the decoder layers in the prefill
            (the last prompt token, computed with the decode, not included).
        n_prefix_reused: prompt positions reused exactly (the prefix equal to the last step's).
        n_prompt: prompt length.
        full_recompute: why nothing was reused (``first step``, ``text changed``), or None.
        follow_up: the prompt continued the last prompt and its answer (a follow-up turn), or
            repeated the last prompt: all reused exactly, nothing planned.
        flushed: the strategy saw a scene cut (for the current frame).
        shift, sim_freq, entropy, alpha, n_candidates: the current frame's analysis (last image).
        images: one record per image.
        recomputed (a property, in the JSON record too): visual tokens recomputed at this step,
            by reason (``ImageRecord.recomputed``; ``no cache strategy`` for a stock step).
        store_images, store_bytes: what the session's frame store holds after the step.
        latency_ms: ``analysis`` (FreqCache's own work before the model runs: image identities,
            prompt matching, the strategy's plan), ``vision``, ``prefill``, ``decode``, ``total``.
        prefill_flops: the prefill's FLOPs, inside ``controller.counting_flops()`` (else None).
        answer_margin: the answer's logit margin (top 1 less top 2; the smallest over its first
            ``margin_tokens`` tokens), measured when the strategy's margin check is on (else None).
        n_answer: the answer's tokens.
        decode_passes: the decode's forward passes (the first computes the prompt's last token
            too); undrafted, one per answer token; after a margin check's fallback, both decodes'.
        n_decoded: the tokens those passes decoded (``n_answer``; after a fallback, both
            decodes' answers): ``n_decoded / decode_passes`` is 1 undrafted.
        n_drafted, n_accepted: draft tokens the decode verified (the cache setting
            ``draft_tokens``), and of them the ones it kept.
    """

    step: int
    session: str
    strategy: str
    n_tokens: int
    n_reused: int
    n_recomputed: int
    n_prefix_reused: int
    n_prompt: int
    full_recompute: str | None
    follow_up: bool
    flushed: bool
    shift: tuple[int, int] | None
    sim_freq: float | None
    entropy: float | None
    alpha: float | None
    n_candidates: int | None
    images: list[ImageRecord]
    store_images: int = 0
    store_bytes: int = 0
    latency_ms: dict[str, float | None] = field(default_factory=dict)
    prefill_flops: int | None = None
    answer_margin: float | None = None
    n_answer: int | None = None
    decode_passes: int | None = None
    n_decoded: int | None = None
    n_drafted: int = 0
    n_accepted: int = 0

    @classmethod
    def stock(cls, step: int, n_tokens: int, n_prompt: int, total_ms: float) -> StepRecord:
        """The record of a step computed without FreqCache (strategy ``none``): nothing reused,
        only the total latency measured."""
        return cls(
            step=step, session="", strategy=NO_STRATEGY, n_tokens=n_tokens, n_reused=0, n_recomputed=n_prompt,
            n_prefix_reused=0, n_prompt=n_prompt, full_recompute=None, follow_up=False, flushed=False, shift=None,
            sim_freq=None, entropy=None, alpha=None, n_candidates=None, images=[],
            latency_ms={**dict.fromkeys(SECTIONS), "total": total_ms},
        )  # fmt: skip

    @property
    def reuse_ratio(self) -> float:
        return self.n_reused / self.n_tokens if self.n_tokens else 0.0

    @property
    def recomputed(self) -> dict[str, int]:
        """Visual tokens recomputed at this step, by reason (see ``ImageRecord.recomputed``)."""
        if self.strategy == NO_STRATEGY:
            return {"no cache strategy": self.n_tokens} if self.n_tokens else {}
        counts: dict[str, int] = {}
        for image in self.images:
            for reason, count in image.recomputed.items():
                counts[reason] = counts.get(reason, 0) + count
        return counts

    @property
    def image_sources(self) -> dict[str, int]:
        """Images by where they were seen: ``last prompt`` (the exact prefix, or moved from the
        last prompt; the K/V read from the frame store when it holds them), ``store`` (seen
        earlier in the session, not in the last prompt), ``strategy`` (the current frame, partly
        reused), ``recomputed``."""
        counts = {"last prompt": 0, "store": 0, "strategy": 0, "recomputed": 0}
        for image in self.images:
            if image.n_reused == 0:
                counts["recomputed"] += 1
            else:
                counts["last prompt" if image.source in ("exact", "last prompt") else image.source] += 1
        return counts

    @classmethod
    def from_dict(cls, record: dict) -> StepRecord:
        """The record back from :meth:`to_dict`'s JSON (a server's response, a JSON line): the
        computed fields are dropped, tuples restored."""
        fields = {name: record[name] for name in cls.__dataclass_fields__ if name in record}
        images = []
        for image in record["images"]:
            values = {name: image[name] for name in ImageRecord.__dataclass_fields__ if name in image}
            values["shift"] = tuple(values["shift"]) if values.get("shift") is not None else None
            images.append(ImageRecord(**values))
        fields["shift"] = tuple(fields["shift"]) if fields.get("shift") is not None else None
        return cls(**{**fields, "images": images})

    def to_dict(self) -> dict:
        """The record as JSON-ready values (the CLI's step records are this, plus the frame name,
        the answer and, with ``--compare``, the comparison)."""
        record = asdict(self)
        record["shift"] = list(self.shift) if self.shift is not None else None
        record["reuse_ratio"] = self.reuse_ratio
        record["image_sources"] = self.image_sources
        record["recomputed"] = self.recomputed
        return record


class Analysed(NamedTuple):
    """The strategy's own plan of the current view against the base's (before any bound), with
    what it was made from: the two pictures' identities and the strategy. A step whose pair is
    the same (a robot standing still) takes it instead of analysing the pictures again; the
    next step's analysis takes ``current``, what the strategy made of the current view
    (``ReuseStrategy.prepare``), as its previous frame instead of making it again."""

    key: tuple
    tokens: TokenPlan
    current: object = None


@dataclass(frozen=True)
class KeptStep:
    """What a step leaves for the next (``Session.keep``): the cached positions and their K/V,
    the output ids, the prompt's length, each position's depth and origin depth, the current
    frame with its tokens' reuse ages and the strategy's plan, and whether it was a follow-up turn."""

    cached: PromptLayout
    kv: list[tuple[torch.Tensor, torch.Tensor]]
    sequence: torch.Tensor
    prompt_length: int
    depth: torch.Tensor
    origin: torch.Tensor
    frame: torch.Tensor
    ages: torch.Tensor | None
    plan: TokenPlan | None
    follow_up: bool
    inputs: torch.Tensor | None = None
    full_next: bool = False
    analysed: Analysed | None = None


@dataclass
class Session:
    """What one session keeps between steps.

    Attributes:
        cached: ids, M-RoPE positions and images of every position whose K/V are kept: the last
            prompt, then the answer tokens the decode fed back.
        kv: per layer, the keys and values ``(1, kv_heads, cached.length, head_dim)``.
        prompt_length: length of the last prompt within ``cached``.
        base_length: length of the base within ``cached``: the last prompt that was not a
            follow-up turn, which the next step is planned against.
        base_frame: the base's current frame as the model saw it (the strategy's reference).
        base_key: that frame's identity (``freqcache_hf.pixels.image_keys``).
        analysed: the strategy's latest analysis of a pair of pictures, and of which.
        base_ages: ``(h, w)`` steps each token of the base's current frame has been reused in a
            row (None: all computed), for the strategy's ``max_reuse_age``.
        current_frame: the last prompt's current frame as the model saw it.
        vision: vision features of the frames seen so far, by picture (the controller sets the
            count they are bounded by, ``max_vision_frames``).
        depth, origin: ``(cached.length,)`` how approximate each cached position's K/V are, and
            the depth its numbers had when computed (see :mod:`freqcache_hf.kv.depth`).
        sequence: the last ``generate``'s output ids ``(L,)`` (the prompt and its answer).
        store: every image's K/V computed in this session, by picture.
        answers: the latest answers, which the decode drafts from (:mod:`freqcache_hf.drafting`).
        base_inputs: ``(h * w, hidden)`` the inputs behind the K/V of the base's current-view
            tokens (kept while a model-aware check reads them; else None).
        full_next: the margin check (``next``) asked the next step to reuse nothing.
    """

    name: str
    steps: int = 0
    cached: PromptLayout | None = None
    kv: list[tuple[torch.Tensor, torch.Tensor]] | None = None
    prompt_length: int = 0
    base_length: int = 0
    base_frame: torch.Tensor | None = None
    base_key: tuple | None = None
    analysed: Analysed | None = None
    base_ages: torch.Tensor | None = None
    base_inputs: torch.Tensor | None = None
    full_next: bool = False
    current_frame: torch.Tensor | None = None
    vision: Lru[torch.Tensor] = field(default_factory=lambda: Lru(CacheConfig().max_vision_frames))
    depth: torch.Tensor | None = None
    origin: torch.Tensor | None = None
    sequence: torch.Tensor | None = None
    store: FrameStore = field(default_factory=lambda: FrameStore(CacheConfig()))
    last_step: StepRecord | None = None
    last_plan: TokenPlan | None = None  # the strategy's plan of the current frame, if one was made
    answers: RecentAnswers = field(default_factory=RecentAnswers)

    def keep(self, step: KeptStep) -> None:
        """Hold ``step``'s cache for the next; a follow-up turn keeps the base it continues (the
        next step is still planned against that base's current frame)."""
        if step.kv[0][0].shape[2] != step.cached.length or step.depth.shape[0] != step.cached.length:
            raise ValueError("the kept K/V, depths and cached positions must have one length")
        self.cached, self.kv, self.sequence = step.cached, step.kv, step.sequence
        self.prompt_length, self.depth, self.origin = step.prompt_length, step.depth, step.origin
        if not step.follow_up:
            self.base_length, self.base_frame, self.base_ages = step.prompt_length, step.frame, step.ages
            self.base_inputs, self.base_key = step.inputs, step.cached.images[-1].key
        if step.analysed is not None:
            self.analysed = step.analysed
        self.full_next = step.full_next
        self.current_frame, self.last_plan = step.frame, step.plan

    def record(self, step: StepRecord) -> None:
        """The record of the step just kept; the session's step count goes on by one."""
        self.last_step = step
        self.steps += 1

    def nbytes(self) -> int:
        """Bytes of tensor storage the session holds: the cached K/V, the frame store, the vision
        features, the kept frames and per-position bookkeeping (storage shared by two of them is
        counted once). What a server bounds its sessions by."""
        tensors = [t for pair in self.kv or [] for t in pair]
        tensors += [t for entry in self.store.entries.values() for pair in entry.kv for t in pair]
        tensors += list(self.vision.entries.values())
        tensors += [self.base_frame, self.current_frame, self.base_ages, self.base_inputs, self.depth, self.origin,
                    self.sequence]  # fmt: skip
        tensors += _tensors_of(self.analysed.current if self.analysed is not None else None)
        storages = {}
        for tensor in tensors:
            if isinstance(tensor, torch.Tensor):
                storage = tensor.untyped_storage()
                storages[(tensor.device, storage.data_ptr())] = storage.nbytes()
        return sum(storages.values())

    def reset(self) -> None:
        """Forget the history: the next step recomputes everything."""
        self.cached = self.kv = self.base_frame = self.base_ages = self.current_frame = self.base_inputs = None
        self.base_key = self.analysed = None
        self.full_next = False
        self.depth = self.origin = self.sequence = None
        self.prompt_length = self.base_length = 0
        self.vision = Lru(self.vision.budget)
        self.store = FrameStore(self.store.config)
        self.answers.clear()
        self.last_step = self.last_plan = None
        self.steps = 0


def _tensors_of(value: object) -> list[torch.Tensor]:
    """The tensors of a tensor or of a dataclass's fields (what a strategy made of a frame)."""
    if isinstance(value, torch.Tensor):
        return [value]
    if is_dataclass(value):
        return [item for f in fields(value) if isinstance(item := getattr(value, f.name), torch.Tensor)]
    return []
