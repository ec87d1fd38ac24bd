"""Module III: spectral entropy (Eq. 3-6) and the adaptive reuse budget alpha_t (Eq. 4-4)."""

from __future__ import annotations

import math

import torch

from freqcache_hf.frequency.config import FrequencyConfig
from freqcache_hf.frequency.spectra import frame_sum, rfft_weights


def spectral_entropy(amplitude: torch.Tensor, width: int, include_dc: bool) -> torch.Tensor:
    """Eq. 3-6: Shannon entropy (nats) of P(u, v) = A^2 / sum A^2, one value per frame ``(B,)``.

    Takes ``rfft2`` amplitudes; bins count as often as they stand in the full spectrum.
    """
    power = amplitude.square()
    weight = rfft_weights(power.shape[-2], power.shape[-1], width, power.device, include_dc)
    total = frame_sum(weight * power, keepdim=True).clamp_min(1e-30)
    p = power / total
    return -frame_sum(weight * p * torch.log(p.clamp_min(1e-30)))


def reuse_budget(entropy: torch.Tensor, n_frequencies: int, config: FrequencyConfig) -> torch.Tensor:
    """Eq. 4-4: alpha_t = alpha_min + (alpha_max - alpha_min) * exp(-Psi), Psi normalised as
    ``config.entropy_norm`` says (see :class:`FrequencyConfig`)."""
    if config.entropy_norm == "raw":
        psi = entropy
    else:
        psi = entropy / math.log(n_frequencies)
        if config.entropy_norm == "calibrated":
            psi = ((psi - config.entropy_ref) / config.entropy_temperature).clamp_min(0.0)
    return config.alpha_min + (config.alpha_max - config.alpha_min) * torch.exp(-psi)


def k_reuse(alpha: torch.Tensor, n_tokens: int) -> torch.Tensor:
    """K_reuse = floor(alpha_t * N), long ``(B,)``."""
    return torch.floor(alpha * n_tokens + 1e-6).to(torch.long)
