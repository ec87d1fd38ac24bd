"""Shared fixtures: the real office walk from shared/data (see freqcache_hf.testing.office)."""

from __future__ import annotations

import pytest

from freqcache_hf.testing import OfficeWalk, find_office_dir


@pytest.fixture(scope="session")
def office() -> OfficeWalk:
    if find_office_dir() is None:
        pytest.skip("shared/data/hololens-office is not beside this checkout (set FREQCACHE_OFFICE_DIR)")
    return OfficeWalk()


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> str:
    from freqcache_hf.testing import save_tiny_model

    return str(save_tiny_model(tmp_path_factory.mktemp("tiny") / "model", size="tiny", seed=0))


@pytest.fixture(scope="session")
def processor(tiny_model_dir):
    from transformers import AutoProcessor

    return AutoProcessor.from_pretrained(tiny_model_dir)


@pytest.fixture(scope="session")
def stock_model(tiny_model_dir):
    from transformers import Qwen2_5_VLForConditionalGeneration

    return Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir).eval()
