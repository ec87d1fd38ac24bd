"""The model-aware checks: each takes planned reuses away as specified, and with every check off
(or at its permissive end) the plan is the frequency modules' own."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.config import Settings
from freqcache_hf.errors import FreqCacheError
from freqcache_hf.prompts import navigation_messages
from freqcache_hf.selection.base import TokenPlan
from freqcache_hf.selection.checks import answer_margin, deviation_check, feature_gate, kv_deviation
from freqcache_hf.testing import SetTheMargin

# The frequency modules at their most permissive, so the checks decide: every aligned token reused.
REUSE_ALL = {
    "token_change_max": 1.0,
    "fixed_alpha": 1.0,
    "edge_refresh": False,
    "min_feature_cosine": None,
    "min_answer_margin": None,
}


def plan_of(mask: list[list[bool]], source: list[list[int]]) -> TokenPlan:
    return TokenPlan(torch.tensor(mask), torch.tensor(source), flushed=False)


def test_the_feature_gate_recomputes_a_token_whose_input_changed():
    plan = plan_of([[True, True, False]], [[0, 1, -1]])
    base = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    current = torch.tensor([[1.0, 0.01], [1.0, 0.0], [5.0, 5.0]])  # token 1 turned by 90 degrees
    gated = feature_gate(plan, current, base, 0.9)
    assert gated.reuse_mask.tolist() == [[True, False, False]]
    assert gated.stats["feature changed"] == 1
    assert feature_gate(plan, current, base, -1.0).reuse_mask.tolist() == [[True, True, False]]
    assert not bool(feature_gate(plan, current, None, -1.0).reuse_mask.any())  # nothing to compare with


def test_the_deviation_check_recomputes_the_share_of_largest_deviation():
    plan = plan_of([[True, True, True, False]], [[0, 1, 2, -1]])
    deviation = torch.tensor([0.1, 0.9, 0.5, 5.0])  # the last reuses nothing: never counted
    assert deviation_check(plan, deviation, 0.0) is plan
    checked = deviation_check(plan, deviation, 0.5)  # ceil(0.5 * 3) = 2
    assert checked.reuse_mask.tolist() == [[True, False, False, False]]
    assert checked.stats["kv deviation"] == 2
    new = torch.randn(4, 8)
    assert torch.allclose(kv_deviation(new, new), torch.zeros(4))
    assert torch.allclose(kv_deviation(new, torch.zeros(4, 8)), torch.ones(4))


def test_the_answer_margin_is_over_the_tokens_left_possible():
    assert answer_margin(torch.tensor([[1.0, 3.5, float("-inf"), 2.0]])) == pytest.approx(1.5)
    assert answer_margin(torch.tensor([[float("-inf"), 2.0]])) == math.inf


@pytest.mark.parametrize("odd", ["nan", "inf", "-inf"])
def test_the_answer_margin_reads_the_finite_scores_whatever_ranks_above_them(odd):
    """The margin takes the top two of all scores where both are finite, else filters: the same
    number as filtering first, with NaN (which topk ranks first) and infinities among them."""
    generator = torch.Generator().manual_seed(0)
    for trial in range(50):
        scores = torch.randn(1, 40, generator=generator)
        holes = torch.randperm(40, generator=generator)[: trial % 5]
        scores[0, holes] = float(odd)
        finite = scores[0][torch.isfinite(scores[0])]
        top = torch.topk(finite, 2).values
        assert answer_margin(scores) == float(top[0] - top[1])


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"min_feature_cosine": 1.5}, "min_feature_cosine is a cosine, in \\[-1, 1\\]"),
        ({"kv_recompute_share": -0.1}, "kv_recompute_share is a share"),
        ({"min_answer_margin": -1}, "min_answer_margin is a logit margin"),
        ({"min_answer_margin": 1, "margin_action": "later"}, "margin_action"),
        ({"min_answer_margin": None, "margin_action": "next"}, "does not read margin_action: min_answer_margin is"),
        ({"min_answer_margin": 1, "margin_tokens": 0}, "margin_tokens is a count of answer tokens"),
        ({"min_answer_margin": None, "margin_tokens": 1}, "does not read margin_tokens: min_answer_margin is not"),
    ],
)
def test_bad_check_settings_are_refused_in_one_line(settings, message):
    with pytest.raises(ValueError, match=message) as caught:
        Settings.parse("freqcache", settings)
    assert "\n" not in str(caught.value)


def test_the_paper_preset_has_no_check_and_the_default_the_embedding_and_margin_checks():
    paper, default = Settings.parse("freqcache-paper").checks, Settings.parse("freqcache").checks
    assert Settings.parse("visual").checks is None  # a baseline reads none of their settings
    assert paper.min_feature_cosine is None and paper.kv_recompute_share == 0 and paper.min_answer_margin is None
    assert default.min_feature_cosine == 0.99  # chosen on 45 val episodes (docs/default-preset.md)
    assert default.kv_recompute_share == 0
    # chosen on 60 val episodes at 8 history frames (docs/default-preset.md, section 12)
    assert (default.min_answer_margin, default.margin_tokens, default.margin_action) == (0.15, 2, "now")


def walk(tiny_model_dir, processor, frames, steps: int, settings: dict, paint: bool = False) -> tuple[list, list]:
    """A robot standing still (each picture new by one pixel; with ``paint`` a block of the third
    step painted over): each step's answer ids and record (with its plan as ``plan``)."""
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config=settings
    ).eval()
    text = processor.apply_chat_template(navigation_messages("Wait here.", "qwen"), add_generation_prompt=True)
    answers, records = [], []
    for step in range(steps):
        still = np.asarray(frames.image(0)).copy()
        still[0, 0, 0] = step
        if paint and step == 2:
            still[56:84, 84:112] = 255 - still[56:84, 84:112]  # token (2, 3), in a 28-pixel grid
        inputs = processor(text=[text], images=[Image.fromarray(still)], return_tensors="pt")
        output = model.generate(**inputs, max_new_tokens=3, do_sample=False)
        answers.append(output[0, inputs["input_ids"].shape[1] :].tolist())
        records.append(model.freqcache.last_step)
        records[-1].plan = model.freqcache.last_plan
    return answers, records


def stock_answers(stock_model, processor, frames, steps: int) -> list:
    text = processor.apply_chat_template(navigation_messages("Wait here.", "qwen"), add_generation_prompt=True)
    answers = []
    for step in range(steps):
        still = np.asarray(frames.image(0)).copy()
        still[0, 0, 0] = step
        inputs = processor(text=[text], images=[Image.fromarray(still)], return_tensors="pt")
        output = stock_model.generate(**inputs, max_new_tokens=3, do_sample=False)
        answers.append(output[0, inputs["input_ids"].shape[1] :].tolist())
    return answers


def test_permissive_checks_leave_the_plan_as_it_was(tiny_model_dir, processor, frames):
    off_answers, off = walk(tiny_model_dir, processor, frames, 3, REUSE_ALL)
    on_answers, on = walk(tiny_model_dir, processor, frames, 3, {**REUSE_ALL, "min_feature_cosine": -1.0})
    assert off[2].n_reused > 0
    assert [r.n_reused for r in on] == [r.n_reused for r in off]
    assert on_answers == off_answers
    assert off[2].latency_ms["checks"] < 1.0  # off: the stage does nothing


def test_a_token_whose_embedding_changed_is_recomputed(tiny_model_dir, processor, frames):
    _, unchecked = walk(tiny_model_dir, processor, frames, 3, REUSE_ALL, paint=True)
    _, checked = walk(tiny_model_dir, processor, frames, 3, {**REUSE_ALL, "min_feature_cosine": 0.9}, paint=True)
    assert unchecked[2].n_reused == unchecked[2].n_tokens  # the pixels alone reuse the painted token too
    assert checked[2].images[-1].recomputed == {"feature changed": 1}
    assert not bool(checked[2].plan.reuse_mask[2, 3])  # the painted token
    assert checked[1].n_reused == checked[1].n_tokens  # an unchanged step keeps every reuse


def test_the_deviation_check_recomputes_its_share(tiny_model_dir, processor, frames):
    _, records = walk(tiny_model_dir, processor, frames, 2, {**REUSE_ALL, "kv_recompute_share": 0.25})
    n = records[1].n_tokens
    assert records[1].images[-1].recomputed["kv deviation"] == math.ceil(0.25 * n)
    assert records[1].n_reused == n - math.ceil(0.25 * n)


def test_a_low_margin_step_is_computed_again_and_equals_stock(tiny_model_dir, processor, frames, stock_model):
    settings = {**REUSE_ALL, "min_answer_margin": 1e9}  # every margin is low
    answers, records = walk(tiny_model_dir, processor, frames, 3, settings)
    assert answers == stock_answers(stock_model, processor, frames, 3)
    for record in records[1:]:
        assert record.n_reused == 0 and record.recomputed == {"low margin": record.n_tokens}
        assert record.answer_margin is not None
    _, never = walk(tiny_model_dir, processor, frames, 2, {**REUSE_ALL, "min_answer_margin": 0.0})
    assert never[1].n_reused == never[1].n_tokens  # a margin is never below 0


def test_a_low_margin_step_keeps_its_exact_prefix_of_stock_kv(tiny_model_dir, processor, frames, stock_model):
    """History prompts: the frame that stays first in the history is in the exact prefix. Once a
    fired step has computed it as stock does (depth 0), the next fired step reuses it and
    recomputes only what follows, and its answer is still stock's."""
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config={**REUSE_ALL, "min_answer_margin": 1e9}
    ).eval()
    images = [frames.image(3 * t) for t in range(3)]
    for t in range(3):  # history [], [0], [0, 1]: frame 0 stays first once it is history
        messages = navigation_messages("Go to the door.", "internvla-n1", n_history=t)
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        inputs = processor(text=[text], images=images[: t + 1], return_tensors="pt")
        reused = model.generate(**inputs, max_new_tokens=3, do_sample=False)
        assert torch.equal(reused, stock_model.generate(**inputs, max_new_tokens=3, do_sample=False))
    record = model.freqcache.last_step
    first, *others = record.images
    assert (first.source, first.depth, first.n_reused) == ("exact", 0, first.n_tokens)  # stock's K/V since step 1
    assert all(image.recomputed == {"low margin": image.n_tokens} for image in others)
    assert record.n_reused == first.n_tokens


@pytest.mark.parametrize("n_tokens", [1, 2, 3])
def test_the_margin_is_the_smallest_of_the_first_answer_tokens(tiny_model_dir, processor, frames, stock_model,
                                                                n_tokens):  # fmt: skip
    from transformers import LogitsProcessorList

    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir,
        cache_strategy="freqcache",
        freqcache_config={"min_answer_margin": 0.0, "margin_tokens": n_tokens},
    ).eval()  # a margin is never below 0: the check reads, never fires
    text = processor.apply_chat_template(navigation_messages("Wait here.", "qwen"), add_generation_prompt=True)
    inputs = processor(text=[text], images=[frames.image(0)], return_tensors="pt")
    second_token = SetTheMargin(0.0, at_length=inputs["input_ids"].shape[1] + 1)  # a tie there, whatever the weights
    gen = {"max_new_tokens": 3, "do_sample": False, "logits_processor": LogitsProcessorList([second_token])}
    output = stock_model.generate(**inputs, **gen, output_scores=True, return_dict_in_generate=True)
    margins = [answer_margin(scores) for scores in output.scores]
    assert margins[0] > 0 and margins[1] == 0  # the tie is in the second token alone
    model.generate(**inputs, **gen)
    assert model.freqcache.last_step.answer_margin == pytest.approx(min(margins[:n_tokens]), abs=1e-4)


@pytest.mark.parametrize("action", ["now", "next"])
def test_a_streamer_is_refused_where_the_margin_check_may_decode_twice(tiny_model_dir, processor, frames, action):
    from transformers import TextStreamer

    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config={"margin_action": action}
    ).eval()
    text = processor.apply_chat_template(navigation_messages("Wait here.", "qwen"), add_generation_prompt=True)
    inputs = processor(text=[text], images=[frames.image(0)], return_tensors="pt")
    streamer = TextStreamer(processor.tokenizer)
    if action == "now":
        with pytest.raises(FreqCacheError, match="a streamer would print two answers"):
            model.generate(**inputs, max_new_tokens=2, streamer=streamer)
    else:
        model.generate(**inputs, max_new_tokens=2, streamer=streamer)
        assert model.freqcache.last_step is not None


def test_a_low_margin_with_next_recomputes_the_following_step(tiny_model_dir, processor, frames):
    settings = {**REUSE_ALL, "min_answer_margin": 1e9, "margin_action": "next"}
    _, records = walk(tiny_model_dir, processor, frames, 4, settings)
    assert records[1].n_reused == records[1].n_tokens  # its answer stands
    assert records[2].n_reused == 0 and records[2].recomputed == {"after low margin": records[2].n_tokens}
    assert records[3].n_reused == records[3].n_tokens  # planned again against the full step
