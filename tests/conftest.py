"""Shared fixtures: real office frames (see freqcache_hf.testing.office) and a tiny random model.

``frames`` are the 12 frames bundled in freqcache_hf/data/frames (frame numbers 0, 3, ..., 33): the model
tests use them, so they run the same from a clean clone. ``office`` is the whole walk with its
camera poses (data/hololens-office in the repository); tests that need it skip without it.
"""

from __future__ import annotations

import os

import pytest

from freqcache_hf.bundled import DEMO_FRAMES
from freqcache_hf.testing import OfficeWalk, find_office_dir

BUNDLED_FRAMES = DEMO_FRAMES


@pytest.fixture(scope="session")
def office() -> OfficeWalk:
    if find_office_dir() is None:
        pytest.skip("the office walk (data/hololens-office in the repository) is not there (set FREQCACHE_OFFICE_DIR)")
    return OfficeWalk()


@pytest.fixture()
def runner():
    """Typer's runner: a command invoked in this process, its stdout and stderr apart."""
    from typer.testing import CliRunner

    return CliRunner()


@pytest.fixture()
def no_model_loading(monkeypatch):
    """Fail the test if the CLI loads a model: the error must come first."""
    import freqcache_cli.runner as runner_module

    def refuse(*args, **kwargs):
        raise AssertionError("the model was loaded before the error")

    monkeypatch.setattr(runner_module, "load_model", refuse)
    monkeypatch.setattr(runner_module, "load_checkpoint", refuse)
    monkeypatch.setattr(runner_module, "default_model_dir", refuse)


@pytest.fixture(scope="session")
def rendering() -> None:
    """MiniWorld's headless rendering: skip (the reason names what is missing) where it cannot
    start, or where FREQCACHE_NO_RENDER=1; fail instead where FREQCACHE_REQUIRE_RENDER=1 (CI)."""
    from freqcache_nav.errors import NavError
    from freqcache_nav.world import world

    try:
        world()  # the process's one environment, which the tests then share
    except NavError as error:
        if os.environ.get("FREQCACHE_REQUIRE_RENDER") == "1":
            raise
        pytest.skip(f"needs MiniWorld rendering: {error}")


@pytest.fixture(scope="session")
def frames() -> OfficeWalk:
    return OfficeWalk(BUNDLED_FRAMES)


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> str:
    from freqcache_hf.testing import save_tiny_model

    return str(save_tiny_model(tmp_path_factory.mktemp("tiny") / "model", size="tiny", seed=0))


@pytest.fixture(scope="session")
def policy_model_dir(tmp_path_factory) -> str:
    """The navigation policy's architecture and tokenizer, random weights (``freqcache eval`` tests)."""
    from freqcache_nav.checkpoint import save_untrained_policy

    return str(save_untrained_policy(tmp_path_factory.mktemp("policy") / "model", seed=0))


@pytest.fixture(scope="session")
def processor(tiny_model_dir):
    from transformers import AutoProcessor

    return AutoProcessor.from_pretrained(tiny_model_dir)


@pytest.fixture(scope="session")
def stock_model(tiny_model_dir):
    from transformers import Qwen2_5_VLForConditionalGeneration

    return Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir).eval()


@pytest.fixture(scope="session")
def solo_model(tiny_model_dir):
    """The tiny checkpoint under FreqCache in this process: the reference a served session must
    equal (the server tests; each runs its sessions under names of its own)."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache").eval()
    return model, AutoProcessor.from_pretrained(tiny_model_dir)
