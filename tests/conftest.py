"""Shared fixtures: the real office walk from shared/data (see freqcache_hf.testing.office)."""

from __future__ import annotations

import pytest

from freqcache_hf.testing import OfficeWalk, find_office_dir


@pytest.fixture(scope="session")
def office() -> OfficeWalk:
    if find_office_dir() is None:
        pytest.skip("shared/data/hololens-office is not beside this checkout (set FREQCACHE_OFFICE_DIR)")
    return OfficeWalk()
