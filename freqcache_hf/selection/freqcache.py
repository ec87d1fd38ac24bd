"""FreqCache (paper Alg. 1) as a strategy, with the measured default or the paper's settings."""

from __future__ import annotations

from typing import ClassVar

import torch

from freqcache_hf.frequency import FrequencyConfig, analyze
from freqcache_hf.selection.base import ReuseStrategy, TokenPlan


class FreqCacheStrategy(ReuseStrategy):
    """Modules I–III and the fusion of Alg. 1 on the frames as the model sees them."""

    name = "freqcache"
    preset = "default"
    overrides: ClassVar[dict[str, object]] = {}  # what an ablation switches off

    def __init__(self, config: FrequencyConfig | dict | None = None) -> None:
        if config is None or isinstance(config, dict):
            config = FrequencyConfig.preset(self.preset, **(config or {}))
        self.config = config.replace(**self.overrides) if self.overrides else config

    def plan(self, prev_frame: torch.Tensor, cur_frame: torch.Tensor) -> TokenPlan:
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
