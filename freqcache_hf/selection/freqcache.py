"""FreqCache (paper Alg. 1) as a strategy, with the measured default or the paper's settings."""

from __future__ import annotations

from collections.abc import Mapping
from typing import ClassVar

import torch

from freqcache_hf.frequency import FrameSpectrum, FrequencyConfig, analyze, frame_spectrum
from freqcache_hf.selection.base import ReuseStrategy, TokenPlan


class FreqCacheStrategy(ReuseStrategy):
    """Modules I–III and the fusion of Alg. 1 on the frames as the model sees them."""

    name = "freqcache"
    preset = "default"
    checks_preset = "default"
    overrides: ClassVar[dict[str, object]] = {}  # what an ablation switches off

    def __init__(self, config: FrequencyConfig | Mapping[str, object] | None = None) -> None:
        """``config``: settings applied to this strategy's preset (a mapping of ``FrequencyConfig``
        fields), or a ``FrequencyConfig`` built from that same preset. Raises ValueError for an
        unknown setting, a value of the wrong type, a config of another preset, or a setting that
        contradicts what this strategy switches off."""
        if isinstance(config, FrequencyConfig):
            if config.preset_name != self.preset:
                raise ValueError(
                    f"strategy {self.name!r} uses the {self.preset!r} preset, but the FrequencyConfig given was "
                    f"built from {config.preset_name!r}; pass the settings to change as a dict instead"
                )
            preset = FrequencyConfig.preset(self.preset)
            changed = {name for name in self.overrides if getattr(config, name) != getattr(preset, name)}
        else:
            changed = set(config or {})
            config = FrequencyConfig.from_settings(self.preset, dict(config or {}))
        for name, value in self.overrides.items():
            if name in changed and getattr(config, name) != value:
                raise ValueError(f"strategy {self.name!r} sets {name}={value!r}; it cannot be changed")
        self.config = config.replace(**self.overrides) if self.overrides else config
        unread = self.config.unread()
        for name in sorted(changed - set(self.overrides)):
            if name in unread:
                raise ValueError(f"strategy {self.name!r} does not read {name}: {unread[name]}")

    @property
    def max_reuse_age(self) -> int | None:
        return self.config.max_reuse_age

    def prepare(self, frame: torch.Tensor) -> FrameSpectrum:
        """The frame's own share of the analysis (pooled luminance, spectrum, tokens' energies), made
        once a frame."""
        return frame_spectrum(frame, self.config)

    def plan(self, prev_frame: torch.Tensor | FrameSpectrum, cur_frame: torch.Tensor | FrameSpectrum) -> TokenPlan:
        analysis = analyze(prev_frame, cur_frame, self.config)
        return TokenPlan(
            reuse_mask=analysis.reuse_mask,
            source_index=analysis.source_index,
            flushed=bool(analysis.flushed),
            details=analysis,
        )


class FreqCachePaperStrategy(FreqCacheStrategy):
    """FreqCache with the paper's literal formulas and values (``FrequencyConfig.paper()``)."""

    name = "freqcache-paper"
    preset = "paper"
    checks_preset = "off"
