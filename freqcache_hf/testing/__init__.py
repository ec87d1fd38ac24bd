"""Helpers for tests and benchmarks: the shared office walk (real frames with camera poses)."""

from freqcache_hf.testing.office import OfficeWalk, find_office_dir

__all__ = ["OfficeWalk", "find_office_dir"]
