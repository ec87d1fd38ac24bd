"""What a server needs from the library: a session's bytes (``Session.nbytes``), closing one
session without touching another (``close``), and a step record back from its JSON."""

from __future__ import annotations

import json

import pytest
from prompt_helpers import internnav_inputs

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.session import StepRecord


def test_close_drops_one_session_and_its_name(solo_model, frames):
    model, processor = solo_model
    steps = internnav_inputs(processor, frames, 2, num_history=2)
    controller = model.freqcache
    for name in ("close-a", "close-b"):
        with controller.session(name):
            for inputs in steps:
                model.generate(**inputs, max_new_tokens=2, do_sample=False)
    held = controller.sessions["close-b"].nbytes()
    kv = sum(t.numel() * t.element_size() for pair in controller.sessions["close-b"].kv for t in pair)
    assert held > kv > 0  # the K/V and more: the store, the vision features, the frames
    controller.close("close-a")
    assert "close-a" not in controller.sessions and controller.sessions["close-b"].nbytes() == held
    with pytest.raises(FreqCacheError, match="no session of that name"):
        controller.reset("close-a")
    controller.close("never-there")  # a no-op
    with controller.session("close-b"):
        model.generate(**steps[1], max_new_tokens=2, do_sample=False)
        assert controller.last_step.n_reused == controller.last_step.n_tokens  # its history intact


def test_a_step_record_comes_back_from_its_json(solo_model, frames):
    model, processor = solo_model
    with model.freqcache.session("record-json"):
        for inputs in internnav_inputs(processor, frames, 2, num_history=2):
            model.generate(**inputs, max_new_tokens=2, do_sample=False)
        record = model.freqcache.last_step
    again = StepRecord.from_dict(json.loads(json.dumps(record.to_dict())))
    assert again == record and again.reuse_ratio == record.reuse_ratio and again.recomputed == record.recomputed
