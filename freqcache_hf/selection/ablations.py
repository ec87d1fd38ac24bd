"""FreqCache with one module switched off (the paper's ablations, Table 3)."""

from __future__ import annotations

from typing import ClassVar

from freqcache_hf.selection.freqcache import FreqCacheStrategy


class FreqCacheNoMigration(FreqCacheStrategy):
    """Module I's alignment off: every token is compared with the token at its own position."""

    name = "freqcache-no-migration"
    overrides: ClassVar[dict[str, object]] = {"migration": False}


class FreqCacheNoEdge(FreqCacheStrategy):
    """Module II off: no token is refreshed for its edge energy."""

    name = "freqcache-no-edge"
    overrides: ClassVar[dict[str, object]] = {"edge_refresh": False}


class FreqCacheFixedBudget(FreqCacheStrategy):
    """Module III off: a fixed 30 % budget instead of the entropy-driven alpha_t."""

    name = "freqcache-fixed-budget"
    overrides: ClassVar[dict[str, object]] = {"fixed_alpha": 0.3}
