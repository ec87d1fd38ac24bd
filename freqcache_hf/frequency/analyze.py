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


@dataclass(frozen=True)
class FrameSpectrum:
    """One frame's own share of the analysis, kept so that a frame is analysed once: as the
    current frame at one step and as the previous one at the next (:func:`frame_spectrum`).
    It keeps no full-size image: the pooled luminance, its spectrum and each token's energy.

    Attributes:
        size: the frame's (H, W).
        pooled: ``(B, H / s, W / s)`` its luminance pooled by ``spectrum_scale`` (s), what
            Module I and the token gate read.
        spectrum: the pooled frame's ``rfft2``, conditioned (mean removed, windowed).
        amplitude: its magnitude.
        energy: ``(B, N)`` Module II's high-frequency energy of each token's block (None when
            made for a previous frame only, which Module II does not read).
        batched: whether the frame came with a batch dimension.
        settings: the settings it was made under (block size, Module I's and II's), checked
            when paired.
    """

    size: tuple[int, int]
    pooled: torch.Tensor
    spectrum: torch.Tensor
    amplitude: torch.Tensor
    energy: torch.Tensor | None
    batched: bool
    settings: tuple

    @property
    def width(self) -> int:
        """Width of the pooled frame (the ``rfft2`` keeps half of it)."""
        return self.pooled.shape[-1]


def frame_spectrum(frame: torch.Tensor, config: FrequencyConfig | None = None, energy: bool = True) -> FrameSpectrum:
    """A frame's own share of :func:`analyze` (``frame`` as ``analyze`` takes it), to pass there
    in its place: the same plan, without transforming the frame again. ``energy=False`` leaves
    out Module II's energies, which only a current frame needs."""
    config = config or FrequencyConfig.default()
    luminance, batched = to_luminance(frame)
    height, width = luminance.shape[-2:]
    if height % config.block_size or width % config.block_size:
        raise ValueError(f"frame size {height}x{width} is not a multiple of the block size {config.block_size}")
    pooled = downsample(luminance, config.spectrum_scale)
    spec = spectrum(prepare(pooled, config.window, config.window_taper))
    blocks = to_blocks(luminance, config.block_size) if energy else None
    energies = None if blocks is None else block_dct_energy(blocks, config.effective_dct_cutoff)
    return FrameSpectrum((height, width), pooled, spec, spec.abs(), energies, batched, _spectrum_settings(config))


def _spectrum_settings(config: FrequencyConfig) -> tuple:
    return config.block_size, config.spectrum_scale, config.window, config.window_taper, config.effective_dct_cutoff


def analyze(
    prev: torch.Tensor | FrameSpectrum, cur: torch.Tensor | FrameSpectrum, config: FrequencyConfig | None = None
) -> FrequencyPlan:
    """Plan which visual tokens of ``cur`` can reuse the K/V computed for ``prev``.

    Args:
        prev, cur: frames as the model sees them (after resizing): ``(H, W)`` luminance or
            ``(3, H, W)`` RGB, floats in [0, 1] or 8-bit integers, or batched ``(B, C, H, W)``
            with C = 1 or 3, pairing ``prev[b]`` with ``cur[b]``. H and W must be multiples of
            ``config.block_size``. Any device; the work runs in float32 on that device. Either
            may be its :func:`frame_spectrum` instead, made under the same ``config``.
        config: hyperparameters; ``FrequencyConfig.default()`` when omitted.

    Returns:
        A :class:`FrequencyPlan`, batched like the input.
    """
    config = config or FrequencyConfig.default()
    prev_s, cur_s = _spectrum_pair(prev, cur, config)
    batch, (height, width) = cur_s.pooled.shape[0], cur_s.size
    grid = (height // config.block_size, width // config.block_size)

    # Module I: one FFT of each frame serves Sim_freq, phase correlation and the entropy. It
    # runs on frames pooled by `spectrum_scale`, which also serve the token gate.
    sim = sim_freq(prev_s.amplitude, cur_s.amplitude, cur_s.width, config.include_dc)
    shift_px, confidence = phase_correlation(prev_s.spectrum, cur_s.spectrum, cur_s.width, config.subpixel,
                                             config.pc_lowpass_sigma, (prev_s.amplitude, cur_s.amplitude))  # fmt: skip
    shift_px = shift_px * config.spectrum_scale
    shift = token_shift(shift_px, config.block_size)
    if not config.migration:
        shift = torch.zeros_like(shift)
    source = source_index(shift, grid)

    # Module II: high-frequency block energy of the current frame (made with its spectrum).
    energy = cur_s.energy
    edges = (
        refresh_mask(energy, config.edge_lambda) if config.edge_refresh else torch.zeros_like(energy, dtype=torch.bool)
    )

    # Module III: the budget from the current frame's spectral entropy.
    entropy = spectral_entropy(cur_s.amplitude, cur_s.width, config.include_dc)
    alpha = reuse_budget(entropy, _n_frequencies(cur_s, config.include_dc), config)
    if config.fixed_alpha is not None:
        alpha = torch.full_like(alpha, config.fixed_alpha)
    budget = k_reuse(alpha, grid[0] * grid[1])

    # The flush, and the per-token gate the paper lacks; then Alg. 1's fusion.
    flushed = (sim < config.tau_mig) | (confidence < config.min_confidence)
    gate = _token_gate(prev_s.pooled, cur_s.pooled, source, config)
    flushed = flushed | gate.flush
    candidates = (gate.matched & ~edges.view(batch, *grid)).flatten(1)
    reuse = select_reused(candidates, energy, budget, flushed).view(batch, *grid)

    plan = FrequencyPlan(
        flushed=flushed, shift=shift, shift_px=shift_px, confidence=confidence, sim_freq=sim, entropy=entropy,
        alpha=alpha, k_reuse=budget, n_candidates=candidates.sum(1), match_share=gate.match_share,
        align_mask=source >= 0, edge_mask=edges.view(batch, *grid), reuse_mask=reuse, source_index=source,
        energy=energy.view(batch, *grid), token_change=gate.change,
    )  # fmt: skip
    return plan if cur_s.batched else plan[0]


def _spectrum_pair(
    prev: torch.Tensor | FrameSpectrum, cur: torch.Tensor | FrameSpectrum, config: FrequencyConfig
) -> tuple[FrameSpectrum, FrameSpectrum]:
    """Both frames' spectra (made here where a frame was given); the same layout, size, device
    and settings, or a ValueError saying which is not."""
    prev_s = prev if isinstance(prev, FrameSpectrum) else frame_spectrum(prev, config, energy=False)
    cur_s = cur if isinstance(cur, FrameSpectrum) else frame_spectrum(cur, config)
    if not prev_s.settings == cur_s.settings == _spectrum_settings(config):
        raise ValueError("a FrameSpectrum given to analyze was made under other settings than its config")
    if cur_s.energy is None:
        raise ValueError("the current frame's FrameSpectrum was made without energies (energy=False)")
    shapes = [(s.pooled.shape[0], *s.size) for s in (prev_s, cur_s)]
    if prev_s.batched != cur_s.batched or shapes[0] != shapes[1]:
        raise ValueError(
            f"prev and cur must have the same layout and size, got (frames, H, W) {shapes[0]} and {shapes[1]}"
            + ("" if prev_s.batched == cur_s.batched else " (one batched, one not)")
        )
    if prev_s.pooled.device != cur_s.pooled.device:
        raise ValueError(f"prev and cur are on different devices ({prev_s.pooled.device}, {cur_s.pooled.device})")
    return prev_s, cur_s


def _n_frequencies(frame: FrameSpectrum, include_dc: bool) -> int:
    """How many frequencies the entropy counts (Eq. 4-4's log N)."""
    height, width = frame.pooled.shape[-2:]
    return height * width - (0 if include_dc else 1)


@dataclass(frozen=True)
class _Gate:
    """The per-token gate's outcome: tokens aligned and unchanged, the share of aligned ones
    within ``cut_change_max``, their change (None with the gate off), and the flush a scene cut
    seen per token adds."""

    matched: torch.Tensor
    match_share: torch.Tensor
    change: torch.Tensor | None
    flush: torch.Tensor


def _token_gate(
    pooled_prev: torch.Tensor, pooled_cur: torch.Tensor, source: torch.Tensor, config: FrequencyConfig
) -> _Gate:
    """Each aligned token's change against its source block, on the pooled frames."""
    batch = source.shape[0]
    aligned = source >= 0
    if not config.token_gate:
        no_flush = torch.zeros(batch, dtype=torch.bool, device=source.device)
        return _Gate(aligned, torch.ones(batch, device=source.device), None, no_flush)
    gate_block = config.block_size // config.spectrum_scale
    change = token_change(to_blocks(pooled_prev, gate_block), to_blocks(pooled_cur, gate_block), source)
    matched = aligned & (change <= config.token_change_max)
    unchanged = aligned & (change <= config.cut_change_max)  # the scene-cut test's own threshold
    match_share = unchanged.flatten(1).sum(1) / aligned.flatten(1).sum(1).clamp_min(1)
    return _Gate(matched, match_share, change, match_share < config.min_match_share)
