"""The reuse-age bound: a token reused max_reuse_age steps in a row is recomputed."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch
from PIL import Image
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf import FreqCacheError
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.frequency import FrequencyConfig
from freqcache_hf.prompts import navigation_messages
from freqcache_hf.selection.age import bound_reuse_age
from freqcache_hf.selection.base import TokenPlan


def plan_of(mask: list[list[bool]], source: list[list[int]]) -> TokenPlan:
    return TokenPlan(torch.tensor(mask), torch.tensor(source), flushed=False)


def test_ages_follow_their_source_tokens():
    # The scene moved one token left: token (0, j) comes from (0, j + 1); (0, 2) is new.
    plan = plan_of([[True, True, False]], [[1, 2, -1]])
    bounded, ages = bound_reuse_age(plan, torch.tensor([[0, 2, 1]]), max_age=None)
    assert bounded is plan and ages.tolist() == [[3, 2, 0]]
    bounded, ages = bound_reuse_age(plan, torch.tensor([[0, 2, 1]]), max_age=2)
    assert bounded.reuse_mask.tolist() == [[False, True, False]] and ages.tolist() == [[0, 2, 0]]
    assert bounded.stats["aged_out"] == 1


def test_without_base_ages_everything_was_computed():
    plan = plan_of([[True, False]], [[0, -1]])
    bounded, ages = bound_reuse_age(plan, None, max_age=1)
    assert bounded.reuse_mask.tolist() == [[True, False]] and ages.tolist() == [[1, 0]]


@pytest.mark.parametrize("value", [0, -1, 1.5, "2"])
def test_the_bound_is_checked(value):
    with pytest.raises(ValueError, match="max_reuse_age"):
        FrequencyConfig.default(max_reuse_age=value)


def test_an_unbounded_default_and_the_setting_by_name():
    assert FrequencyConfig.default().max_reuse_age is None
    assert FrequencyConfig.from_settings("default", {"max_reuse_age": 3}).max_reuse_age == 3
    with pytest.raises(FreqCacheError, match="max_reuse_age"):
        Qwen2_5_VLForConditionalGeneration.from_pretrained(
            "unused", cache_strategy="freqcache", freqcache_config={"max_reuse_age": 0}
        )


def static_scene_masks(frames, processor, tiny_model_dir, max_age: int | None, steps: int = 4) -> list[torch.Tensor]:
    """The current frame's reuse mask at each step of a robot standing still."""
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir,
        cache_strategy="freqcache",
        freqcache_config=random_weight_settings("freqcache", {"max_reuse_age": max_age}),
    ).eval()
    text = processor.apply_chat_template(navigation_messages("Wait here.", "qwen"), add_generation_prompt=True)
    still = np.asarray(frames.image(0)).copy()
    masks = []
    for step in range(steps):
        still[0, 0, 0] = step  # a new picture (an identical one is reused exactly) of the same scene
        inputs = processor(text=[text], images=[Image.fromarray(still)], return_tensors="pt")
        model.generate(**inputs, max_new_tokens=1, do_sample=False)
        plan = model.freqcache.last_plan
        masks.append(plan.reuse_mask.clone() if plan is not None else None)
    return masks


def test_a_token_is_recomputed_after_max_age_reuses(frames, processor, tiny_model_dir):
    unbounded = static_scene_masks(frames, processor, tiny_model_dir, None)
    assert unbounded[0] is None
    assert all(bool((a & b).any()) for a, b in itertools.pairwise(unbounded[1:]))
    bounded = static_scene_masks(frames, processor, tiny_model_dir, 1)
    assert bool(bounded[1].any())
    for previous, current in itertools.pairwise(bounded[1:]):
        assert not bool((previous & current).any())  # still scene: the source of (i, j) is (i, j)
