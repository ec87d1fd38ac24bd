"""``analyze``: Modules I–III and the fusion of Alg. 1 on a pair of frames, as one reuse plan."""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from freqcache_hf.frequency.budget import k_reuse, reuse_budget, spectral_entropy
from freqcache_hf.frequency.config import FrequencyConfig
from freqcache_hf.frequency.edges import block_dct_energy, refresh_mask, to_blocks
from freqcache_hf.frequency.fusion import select_reused
from freqcache_hf.frequency.migration import phase_correlation, source_index, token_change, token_shift
from freqcache_hf.frequency.spectra import downsample, prepare, sim_freq, spectrum, to_luminance


@dataclass
class FrequencyPlan:
    """The reuse plan for the current frame against the previous one.

    Tensors carry a leading batch dimension when ``analyze`` got batched frames; grids are
    ``(h, w) = (H / P, W / P)`` in the model's row-major token order.

    Attributes:
        flushed: scene cut, reuse nothing: Sim_freq < tau_mig, a correlation peak below
            min_confidence, or too few aligned tokens past the gate.
        shift: (di, dj) token shift, long; source of token (i, j) is (i - di, j - dj).
        shift_px: (dy, dx) shift estimated by phase correlation, in pixels.
        confidence: height of the phase-correlation peak (1 for a pure circular shift).
        sim_freq: Eq. 3-3, amplitude-spectrum cosine of the two frames.
        entropy: Eq. 3-6, spectral entropy of the current frame in nats.
        alpha: the reuse budget alpha_t (Eq. 4-4).
        k_reuse: floor(alpha_t * N).
        n_candidates: K_candidate, tokens that are aligned, not edges and past the gate.
        match_share: share of aligned tokens past the token gate (1 when the gate is off).
        align_mask: Eq. 4-2, the token has a source inside the previous grid.
        edge_mask: Eq. 4-3, the token carries edge energy and must be refreshed.
        reuse_mask: the tokens to reuse (K_final of them).
        source_index: flat index of each token's source in the previous grid, -1 if none.
        energy: E of Eq. 3-5 for each token.
        token_change: the gate's per-token change against its source (inf without a source);
            ``None`` when the gate is off.
    """

    flushed: torch.Tensor
    shift: torch.Tensor
    shift_px: torch.Tensor
    confidence: torch.Tensor
    sim_freq: torch.Tensor
    entropy: torch.Tensor
    alpha: torch.Tensor
    k_reuse: torch.Tensor
    n_candidates: torch.Tensor
    match_share: torch.Tensor
    align_mask: torch.Tensor
    edge_mask: torch.Tensor
    reuse_mask: torch.Tensor
    source_index: torch.Tensor
    energy: torch.Tensor
    token_change: torch.Tensor | None

    @property
    def grid(self) -> tuple[int, int]:
        """(h, w) of the token grid."""
        return tuple(self.reuse_mask.shape[-2:])  # type: ignore[return-value]

    @property
    def n_tokens(self) -> int:
        """N, the visual tokens of one frame."""
        h, w = self.grid
        return h * w

    @property
    def n_reused(self) -> torch.Tensor:
        """K_final, the number of reused tokens."""
        return self.reuse_mask.flatten(-2).sum(-1)

    @property
    def batch_size(self) -> int | None:
        """Pairs in a batched plan, ``None`` for a single one."""
        return self.reuse_mask.shape[0] if self.reuse_mask.ndim == 3 else None

    def __getitem__(self, index: int) -> FrequencyPlan:
        """The plan of one pair of a batched plan."""
        if self.batch_size is None:
            raise TypeError("this plan is not batched")
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return FrequencyPlan(**{k: (None if v is None else v[index]) for k, v in values.items()})

    def to(self, device: torch.device | str) -> FrequencyPlan:
        """The same plan with every tensor on ``device``."""
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return FrequencyPlan(**{k: (None if v is None else v.to(device)) for k, v in values.items()})


def analyze(prev: torch.Tensor, cur: torch.Tensor, config: FrequencyConfig | None = None) -> FrequencyPlan:
    """Plan which visual tokens of ``cur`` can reuse the K/V computed for ``prev``.

    Args:
        prev, cur: frames as the model sees them (after resizing): ``(H, W)`` luminance or
            ``(3, H, W)`` RGB, floats in [0, 1] or 8-bit integers, or batched ``(B, C, H, W)``
            with C = 1 or 3, pairing ``prev[b]`` with ``cur[b]``. H and W must be multiples of
            ``config.block_size``. Any device; the work runs in float32 on that device.
        config: hyperparameters; ``FrequencyConfig.default()`` when omitted.

    Returns:
        A :class:`FrequencyPlan`, batched like the input.
    """
    config = config or FrequencyConfig.default()
    prev_l, prev_batched = to_luminance(prev)
    cur_l, cur_batched = to_luminance(cur)
    if prev_batched != cur_batched or prev_l.shape != cur_l.shape:
        raise ValueError(
            f"prev and cur must have the same layout and size, got {tuple(prev.shape)} and {tuple(cur.shape)}"
        )
    if prev_l.device != cur_l.device:
        raise ValueError(f"prev and cur are on different devices ({prev_l.device}, {cur_l.device})")
    batch, height, width = cur_l.shape
    block = config.block_size
    if height % block or width % block:
        raise ValueError(f"frame size {height}x{width} is not a multiple of the block size {block}")
    grid = (height // block, width // block)
    n_tokens = grid[0] * grid[1]

    # Module I: one FFT of both frames serves Sim_freq, phase correlation and the entropy. It
    # runs on frames pooled by `scale`, which also serve the token gate.
    scale = config.spectrum_scale
    pooled = torch.cat([downsample(prev_l, scale), downsample(cur_l, scale)])
    conditioned = prepare(pooled, config.window, config.window_taper)
    analysed_width = conditioned.shape[-1]
    spec = spectrum(conditioned)
    amplitude = spec.abs()
    spec_prev, spec_cur = spec[:batch], spec[batch:]
    amp_prev, amp_cur = amplitude[:batch], amplitude[batch:]
    sim = sim_freq(amp_prev, amp_cur, analysed_width, config.include_dc)
    shift_px, confidence = phase_correlation(
        spec_prev, spec_cur, analysed_width, config.subpixel, config.pc_lowpass_sigma, (amp_prev, amp_cur)
    )
    shift_px = shift_px * scale
    shift = token_shift(shift_px, block)
    if not config.migration:
        shift = torch.zeros_like(shift)
    source = source_index(shift, grid)
    aligned = source >= 0

    # Module II: high-frequency block energy of the current frame.
    blocks_cur = to_blocks(cur_l, block)
    energy = block_dct_energy(blocks_cur, config.effective_dct_cutoff)
    edges = (
        refresh_mask(energy, config.edge_lambda) if config.edge_refresh else torch.zeros_like(energy, dtype=torch.bool)
    )

    # Module III: the budget from the current frame's spectral entropy.
    entropy = spectral_entropy(amp_cur, analysed_width, config.include_dc)
    n_frequencies = conditioned.shape[-2] * analysed_width - (0 if config.include_dc else 1)
    alpha = reuse_budget(entropy, n_frequencies, config)
    if config.fixed_alpha is not None:
        alpha = torch.full_like(alpha, config.fixed_alpha)
    budget = k_reuse(alpha, n_tokens)

    flushed = (sim < config.tau_mig) | (confidence < config.min_confidence)
    change = None
    matched = aligned
    n_aligned = aligned.flatten(1).sum(1)
    match_share = torch.ones_like(sim)
    if config.token_gate:
        gate_block = block // scale
        change = token_change(to_blocks(pooled[:batch], gate_block), to_blocks(pooled[batch:], gate_block), source)
        matched = aligned & (change <= config.token_change_max)
        match_share = matched.flatten(1).sum(1) / n_aligned.clamp_min(1)
        flushed = flushed | (match_share < config.min_match_share)

    candidates = (matched & ~edges.view(batch, *grid)).flatten(1)
    reuse = select_reused(candidates, energy, budget, flushed).view(batch, *grid)

    plan = FrequencyPlan(
        flushed=flushed,
        shift=shift,
        shift_px=shift_px,
        confidence=confidence,
        sim_freq=sim,
        entropy=entropy,
        alpha=alpha,
        k_reuse=budget,
        n_candidates=candidates.sum(1),
        match_share=match_share,
        align_mask=aligned,
        edge_mask=edges.view(batch, *grid),
        reuse_mask=reuse,
        source_index=source,
        energy=energy.view(batch, *grid),
        token_change=change,
    )
    return plan if cur_batched else plan[0]
