"""FreqCache's own work is not done twice: a prompt layout seen before is not laid out again,
and a pair of pictures analysed before is not analysed again; either way the step is the same."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from transformers import Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.models.backends import backend


def image_inputs(processor, frame, text="Walk to the door."):
    """The text before the image, as InternNav's prompt ends with the current view: a changed
    text leaves the image out of the exact prefix, so its view is planned."""
    messages = [{"role": "user", "content": [{"type": "text", "text": text}, {"type": "image"}]}]
    prompt = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[prompt], images=[frame], return_tensors="pt")


def loaded(tiny_model_dir):
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache").eval()


def test_a_layout_seen_before_takes_its_positions_from_the_last_few(tiny_model_dir, processor, frames, monkeypatch):
    model = loaded(tiny_model_dir)
    adapter = model.freqcache._adapter
    computed = []
    stock = type(backend()).rope_index
    monkeypatch.setattr(type(backend()), "rope_index", lambda self, *a: computed.append(1) or stock(self, *a))
    texts = ["Walk to the door.", "Walk to the door.", "Turn left.", "Walk to the door."]
    for index, text in zip((0, 3, 6, 9), texts, strict=True):
        inputs = image_inputs(processor, frames.image(index), text)
        model.generate(**inputs, max_new_tokens=1)
        from freqcache_hf.step.request import Request

        request = Request.pop_from(None, dict(inputs), model.config.image_token_id)
        positions, deltas = stock(backend(), model, request.input_ids, request.image_grid_thw,
                                  request.attention_mask, request.mm_token_type_ids)  # fmt: skip
        kept, kept_deltas = adapter.rope_index(request)
        assert torch.equal(kept, positions) and torch.equal(kept_deltas, deltas)
    assert len(computed) == 2  # two layouts, each computed once


STILL = [
    (0, "Walk to the door."),
    (3, "Walk to the door."),
    (3, "Walk to the doors."),
    (3, "Walk to the door."),
    (6, "Walk to the doors."),
]


@contextlib.contextmanager
def without_the_memo() -> Iterator[None]:
    """Sessions that forget their last analysis after every step: every pair is analysed, every
    frame prepared, as the steps were before either was kept."""
    from freqcache_hf.session import Session

    keep = Session.keep

    def keep_without_memo(self, step):
        keep(self, step)
        self.analysed = None

    Session.keep = keep_without_memo
    try:
        yield
    finally:
        Session.keep = keep


def replayed_without_the_memo(tiny_model_dir, processor, frames):
    """The last step's reuse where every pair is analysed."""
    model = loaded(tiny_model_dir)
    with without_the_memo():
        for index, text in STILL:
            model.generate(**image_inputs(processor, frames.image(index), text), max_new_tokens=1)
    return model.freqcache.last_step.n_reused


def test_a_pair_of_pictures_seen_before_is_not_analysed_again(tiny_model_dir, processor, frames):
    model = loaded(tiny_model_dir)
    strategy = model.freqcache.strategy
    calls = []
    plan = strategy.plan
    strategy.plan = lambda prev, cur: calls.append(1) or plan(prev, cur)
    # The robot stands still on frame 3; the text changes a little (an identical prompt would be
    # reused whole, nothing planned), so each step plans its view against the last.
    for index, text in STILL:
        model.generate(**image_inputs(processor, frames.image(index), text), max_new_tokens=1)
        assert model.freqcache.last_step.images[-1].source in (None, "strategy")
    # Step 1 analyses (0, 3) and step 2 (3, 3); step 3 is (3, 3) again; step 4 (3, 6).
    assert len(calls) == 3
    assert model.freqcache.last_step.n_reused == replayed_without_the_memo(tiny_model_dir, processor, frames)


def test_a_new_strategy_analyses_a_pair_it_has_not_seen(tiny_model_dir, processor, frames):
    model = loaded(tiny_model_dir)
    for index, text in STILL[:3]:
        model.generate(**image_inputs(processor, frames.image(index), text), max_new_tokens=1)
    model.freqcache.configure(fixed_alpha=1.0)  # a new strategy object: its plan may differ
    calls = []
    plan = model.freqcache.strategy.plan
    model.freqcache.strategy.plan = lambda prev, cur: calls.append(1) or plan(prev, cur)
    model.generate(**image_inputs(processor, frames.image(3), STILL[3][1]), max_new_tokens=1)
    assert calls == [1]


WALK = [(0, "Walk to the door."), (3, "Walk to the doors."), (6, "Walk to the door."), (9, "Walk to the doors.")]


def walked(model, processor, frames):
    """Each step's record (timings aside) over ``WALK``: every step plans a new view."""
    records = []
    for index, text in WALK:
        model.generate(**image_inputs(processor, frames.image(index), text), max_new_tokens=1)
        record = model.freqcache.last_step.to_dict()
        records.append({k: v for k, v in record.items() if k != "latency_ms"})
    return records


def test_a_frame_is_prepared_once_as_the_current_view_and_then_as_the_previous(tiny_model_dir, processor, frames):
    model = loaded(tiny_model_dir)
    strategy = model.freqcache.strategy
    prepared = []
    prepare = strategy.prepare
    strategy.prepare = lambda frame: prepared.append(1) or prepare(frame)
    records = walked(model, processor, frames)
    # Step 1 prepares frames 0 and 3; steps 2 and 3 only their own view.
    assert len(prepared) == 4 and all(r["images"][-1]["source"] == "strategy" for r in records[1:])
    with without_the_memo():
        assert walked(loaded(tiny_model_dir), processor, frames) == records
