"""Test and benchmark helpers: tiny random checkpoints, the office walk, stock references, a
logits processor that fixes the answer's margin."""

from freqcache_hf.checkpoints import random_weight_settings, save_tiny_model
from freqcache_hf.testing.margins import SetTheMargin
from freqcache_hf.testing.office import OfficeWalk, find_office_dir
from freqcache_hf.testing.stock import stock_kv

__all__ = ["OfficeWalk", "SetTheMargin", "find_office_dir", "random_weight_settings", "save_tiny_model", "stock_kv"]
