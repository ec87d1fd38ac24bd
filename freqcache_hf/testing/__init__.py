"""Helpers for tests and benchmarks: the shared office walk (real frames with camera poses) and tiny Qwen2.5-VL."""

from freqcache_hf.testing.office import OfficeWalk, find_office_dir
from freqcache_hf.testing.tiny_model import save_tiny_model

__all__ = ["OfficeWalk", "find_office_dir", "save_tiny_model"]
