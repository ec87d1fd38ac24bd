"""Pure frequency-domain math of FreqCache (paper Sections 3–4, Alg. 1).

Torch only, no Transformers: batched over frames, any device, float32 inside.
The one entry point is :func:`analyze` (:func:`frame_spectrum`: a frame's own share of it, to
keep and pass again); the building blocks are public for tests and research.
"""

from freqcache_hf.frequency.analyze import FrameSpectrum, FrequencyPlan, analyze, frame_spectrum
from freqcache_hf.frequency.budget import k_reuse, reuse_budget, spectral_entropy
from freqcache_hf.frequency.config import FrequencyConfig
from freqcache_hf.frequency.edges import (
    block_dct,
    block_dct_energy,
    dct_matrix,
    high_pass_filter,
    refresh_mask,
    to_blocks,
)
from freqcache_hf.frequency.fusion import select_reused
from freqcache_hf.frequency.migration import phase_correlation, source_index, token_change, token_shift
from freqcache_hf.frequency.patches import block_amplitude_similarity, block_pixel_similarity
from freqcache_hf.frequency.spectra import (
    downsample,
    prepare,
    sim_freq,
    spectrum,
    to_luminance,
    window_2d,
)

__all__ = [
    "FrameSpectrum",
    "FrequencyConfig",
    "FrequencyPlan",
    "analyze",
    "block_amplitude_similarity",
    "block_dct",
    "block_dct_energy",
    "block_pixel_similarity",
    "dct_matrix",
    "downsample",
    "frame_spectrum",
    "high_pass_filter",
    "k_reuse",
    "phase_correlation",
    "prepare",
    "refresh_mask",
    "reuse_budget",
    "select_reused",
    "sim_freq",
    "source_index",
    "spectral_entropy",
    "spectrum",
    "to_blocks",
    "to_luminance",
    "token_change",
    "token_shift",
    "window_2d",
]
