"""Answer drafting: the decode verifies a draft from the session's earlier answers and returns
exactly the tokens of undrafted decoding, in fewer passes."""

from __future__ import annotations

import warnings

import pytest
import torch
from transformers import LogitsProcessorList, Qwen2_5_VLForConditionalGeneration, StoppingCriteria

import freqcache_hf  # noqa: F401
from freqcache_hf.drafting import CONTINUES, NONE, REALIGNED, SAME_PLACE, RecentAnswers, draft
from freqcache_hf.errors import FreqCacheError, FreqCacheWarning
from freqcache_hf.testing import SetTheMargin

FRAMES = (0, 3, 6, 9, 12)


# --- the rules -------------------------------------------------------------------------------


def test_a_draft_continues_the_latest_answer_that_begins_as_this_one():
    answers = [(1, 2, 3, 9), (1, 5, 6, 9)]
    assert draft(answers, (), 8) == draft(answers, (), 8)
    assert draft(answers, (), 8).tokens == (1, 2, 3, 9) and draft(answers, (), 8).rule == CONTINUES
    assert draft(answers, (1, 5), 8).tokens == (6, 9)  # the older answer that begins so
    assert draft(answers, (1, 2), 1).tokens == (3,)  # at most the longest asked for


def test_after_a_rejection_a_draft_realigns_on_two_or_three_tokens_then_keeps_its_place():
    answers = [(7, 7, 4, 4, 4, 9)]
    assert draft(answers, (8, 7, 4), 8) == draft(answers, (8, 7, 4), 8)
    realigned = draft(answers, (8, 7, 4), 8)
    assert realigned.rule == REALIGNED and realigned.tokens == (4, 4, 9)  # after the latest "7 4"
    # "312 145" then "315 147": after "315" no two tokens recur, so the digits keep their place.
    same_place = draft([(3, 1, 2, 0, 1, 4, 5)], (3, 1, 5), 8)
    assert same_place.rule == SAME_PLACE and same_place.tokens == (0, 1, 4, 5)


def test_no_earlier_answer_or_no_room_drafts_nothing():
    assert draft([], (), 8).rule == NONE
    assert draft([(1, 2)], (3, 4, 5), 8) == draft([(1, 2)], (3, 4, 5), 8)
    assert draft([(1, 2)], (3, 4, 5), 8).tokens == ()
    assert draft([(1, 2)], (), 0).tokens == ()


def test_recent_answers_keep_each_kind_of_turn_latest_first():
    answers = RecentAnswers(kept=2)
    for tokens, follow_up in (((1,), False), ((2,), True), ((3,), False), ((4,), False)):
        answers.add(tokens, follow_up)
    assert answers.for_turn(False) == [(4,), (3,), (2,)]  # its own kind (two kept), then the other's
    assert answers.for_turn(True) == [(2,), (4,), (3,)]
    answers.clear()
    assert answers.for_turn(False) == []


# --- through the model ---------------------------------------------------------------------


class Script:
    """A logits processor that forces this step's answer, token by token (``answers[step]``;
    past its end, the end of turn): it reads only the answer so far, as a grammar does."""

    def __init__(self, prompt_length: int, answer: list[int], end: int) -> None:
        self.prompt_length, self.answer, self.end = prompt_length, answer, end

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        position = input_ids.shape[1] - self.prompt_length
        token = self.answer[position] if position < len(self.answer) else self.end
        forced = torch.full_like(scores, -1e4)
        forced[:, token] = scores[:, token]
        return forced


def image_inputs(processor, frame, text="Walk to the door."):
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": text}]}]
    prompt = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[prompt], images=[frame], return_tensors="pt")


def loaded(tiny_model_dir, **settings):
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config=settings
    ).eval()


def run_loop(model, processor, frames, kwargs_for_step, frame_indices=FRAMES):
    """Each step's output and record."""
    steps = []
    for step, index in enumerate(frame_indices):
        inputs = image_inputs(processor, frames.image(index))
        output = model.generate(**inputs, **kwargs_for_step(step, inputs))
        steps.append((output, model.freqcache.last_step))
    return steps


def greedy(step, inputs):
    return {"max_new_tokens": 6, "do_sample": False, "return_dict_in_generate": True, "output_scores": True,
            "output_logits": True}  # fmt: skip


def test_drafting_returns_the_tokens_and_scores_of_undrafted_decoding(tiny_model_dir, processor, frames):
    drafted = run_loop(loaded(tiny_model_dir), processor, frames, greedy)
    undrafted = run_loop(loaded(tiny_model_dir, draft_tokens=0), processor, frames, greedy)
    for (out, record), (ref, ref_record) in zip(drafted, undrafted, strict=True):
        assert torch.equal(out.sequences, ref.sequences)
        assert len(out.scores) == len(ref.scores) == len(out.logits)
        for mine, theirs in zip(out.scores + out.logits, ref.scores + ref.logits, strict=True):
            torch.testing.assert_close(mine, theirs, atol=1e-4, rtol=1e-4)
        assert ref_record.n_drafted == 0 and ref_record.decode_passes == ref_record.n_answer
        assert record.n_answer == ref_record.n_answer and record.n_accepted <= record.n_drafted
    assert drafted[0][1].n_drafted == 0  # nothing to draft from at the first step
    assert sum(record.n_drafted for _, record in drafted) > 0


def scripted(answers, end):
    def kwargs(step, inputs):
        script = Script(inputs["input_ids"].shape[1], answers[step], end)
        return {"max_new_tokens": 8, "do_sample": False, "logits_processor": LogitsProcessorList([script])}

    return kwargs


def test_a_repeated_answer_takes_one_pass_and_a_changed_one_realigns(tiny_model_dir, processor, frames):
    end = processor.tokenizer.convert_tokens_to_ids("<|im_end|>")
    answers = [[11, 12, 13, 14], [11, 12, 13, 14], [11, 99, 13, 14], [11, 99, 13, 14, 15, 16, 17, 18]]
    model = loaded(tiny_model_dir)
    steps = run_loop(model, processor, frames, scripted(answers, end), FRAMES[:4])
    undrafted = run_loop(loaded(tiny_model_dir, draft_tokens=0), processor, frames, scripted(answers, end), FRAMES[:4])
    for (out, _), (ref, _) in zip(steps, undrafted, strict=True):
        assert torch.equal(out, ref)
    records = [record for _, record in steps]
    assert [r.n_answer for r in records] == [5, 5, 5, 8]  # the end token is an answer token; then the length
    assert records[0].decode_passes == 5 and records[0].n_drafted == 0
    assert (records[1].decode_passes, records[1].n_drafted, records[1].n_accepted) == (1, 4, 4)
    # 11 accepted, 12 rejected (99 kept), then "13 14" at the same place, accepted: two passes.
    assert (records[2].decode_passes, records[2].n_accepted) == (2, 3)
    # The length ends it: the last draft stops before the token that reaches max_new_tokens.
    assert records[3].decode_passes == 4 and records[3].n_answer == 8  # 11 99 13 14 drafted, then one at a time


def test_a_draft_rejected_at_its_first_token_ends_drafting_for_the_call(tiny_model_dir, processor, frames):
    end = processor.tokenizer.convert_tokens_to_ids("<|im_end|>")
    answers = [[11, 12, 13, 14], [21, 22, 23, 24]]
    steps = run_loop(loaded(tiny_model_dir), processor, frames, scripted(answers, end), FRAMES[:2])
    record = steps[1][1]
    # One verify pass of the old answer (nothing kept), then one token a pass: nothing re-drafted.
    assert (record.n_drafted, record.n_accepted, record.decode_passes) == (4, 0, 5)
    assert steps[1][0][0, -5:].tolist() == [21, 22, 23, 24, end]


class StopAfter(StoppingCriteria):
    """Stops once the answer holds ``token``."""

    def __init__(self, prompt_length: int, token: int) -> None:
        self.prompt_length, self.token = prompt_length, token

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor | None, **kwargs) -> torch.Tensor:
        return (input_ids[:, self.prompt_length :] == self.token).any(dim=1)


def test_drafting_stops_where_a_stopping_criterion_stops_undrafted_decoding(tiny_model_dir, processor, frames):
    end = processor.tokenizer.convert_tokens_to_ids("<|im_end|>")
    answers = [[11, 12, 13, 14, 15]] * 3

    def kwargs(step, inputs):
        length = inputs["input_ids"].shape[1]
        return {**scripted(answers, end)(step, inputs), "stopping_criteria": [StopAfter(length, 13)]}

    drafted = run_loop(loaded(tiny_model_dir), processor, frames, kwargs, FRAMES[:3])
    undrafted = run_loop(loaded(tiny_model_dir, draft_tokens=0), processor, frames, kwargs, FRAMES[:3])
    for (out, _), (ref, _) in zip(drafted, undrafted, strict=True):
        assert torch.equal(out, ref) and out[0, -1] == 13
    assert drafted[1][1].n_accepted == 2  # "11 12" accepted, 13 the pass's own token: one pass
    assert drafted[1][1].decode_passes == 1


class Collect:
    """A streamer that keeps what it is given."""

    def __init__(self) -> None:
        self.puts: list[list[int]] = []
        self.ended = 0

    def put(self, value: torch.Tensor) -> None:
        self.puts.append(value.flatten().tolist())

    def end(self) -> None:
        self.ended += 1


def test_a_streamer_gets_the_prompt_then_each_answer_token_once(tiny_model_dir, processor, frames):
    end = processor.tokenizer.convert_tokens_to_ids("<|im_end|>")
    answers = [[11, 12, 13, 14]] * 3
    model = loaded(tiny_model_dir, min_answer_margin=None)
    streamers = []

    def kwargs(step, inputs):
        streamers.append(Collect())
        return {**scripted(answers, end)(step, inputs), "streamer": streamers[-1]}

    steps = run_loop(model, processor, frames, kwargs, FRAMES[:3])
    for streamer, (output, _) in zip(streamers, steps, strict=True):
        prompt_length = len(streamer.puts[0])
        streamed = [token for put in streamer.puts[1:] for token in put]
        assert streamed == output[0, prompt_length:].tolist() == [11, 12, 13, 14, end]
        assert streamer.ended == 1
    assert steps[2][1].decode_passes == 1


def test_drafting_under_a_firing_margin_check_returns_full_computes_answer(tiny_model_dir, processor, frames):
    # A tie on every answer token: the check fires on every reusing step and computes it again.
    def kwargs(step, inputs):
        return {"max_new_tokens": 4, "do_sample": False, "logits_processor": LogitsProcessorList([SetTheMargin(0.0)])}

    settings = {"min_answer_margin": 0.5, "margin_action": "now"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FreqCacheWarning)
        drafted = run_loop(loaded(tiny_model_dir, **settings), processor, frames, kwargs)
        undrafted = run_loop(loaded(tiny_model_dir, draft_tokens=0, **settings), processor, frames, kwargs)
    stock = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir).eval()
    for index, (out, _), (ref, _) in zip(FRAMES, drafted, undrafted, strict=True):
        assert torch.equal(out, ref)
        assert torch.equal(out, stock.generate(**image_inputs(processor, frames.image(index)), **kwargs(0, None)))
    fired = [record for _, record in drafted if "low margin" in record.recomputed]
    assert fired and all(record.decode_passes >= 2 for record in fired)  # both decodes counted
    assert all(record.n_decoded == 2 * record.n_answer for record in fired)
    undrafted_fired = [record for _, record in undrafted if "low margin" in record.recomputed]
    assert all(record.decode_passes == record.n_decoded for record in undrafted_fired)  # one token a pass
    assert any(record.n_accepted for record in fired)  # the second decode drafts from the first's answer


class ScriptWithMargins(Script):
    """``Script`` with the runner-up 5 below the forced token along the scripted answer, and tied
    with it after any other prefix (a draft token the model rejects)."""

    def __call__(self, input_ids: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        answer_so_far = input_ids[0, self.prompt_length :].tolist()
        position = len(answer_so_far)
        token = self.answer[position] if position < len(self.answer) else self.end
        forced = torch.full_like(scores, -1e4)
        forced[:, token] = 0.0
        forced[:, (token + 1) % scores.shape[-1]] = -5.0 if answer_so_far == self.answer[:position] else 0.0
        return forced


def test_the_margin_check_reads_the_answers_own_scores_not_a_rejected_drafts(tiny_model_dir, processor, frames):
    end = processor.tokenizer.convert_tokens_to_ids("<|im_end|>")
    answers = [[11, 12, 13], [11, 99, 13], [11, 12, 13]]

    def kwargs(step, inputs):
        script = ScriptWithMargins(inputs["input_ids"].shape[1], answers[step], end)
        return {"max_new_tokens": 4, "do_sample": False, "logits_processor": LogitsProcessorList([script])}

    model = loaded(tiny_model_dir, min_answer_margin=1.0, margin_tokens=3)
    records = [record for _, record in run_loop(model, processor, frames, kwargs, FRAMES[:3])]
    assert records[1].n_drafted > records[1].n_accepted  # 12 was drafted and rejected: its scores tied
    assert [record.answer_margin for record in records[1:]] == [5.0, 5.0]
    assert not any("low margin" in record.recomputed for record in records)


@pytest.mark.parametrize("option", [{"do_sample": True, "top_k": 5}, {"output_hidden_states": True}])
def test_a_call_drafting_cannot_serve_decodes_undrafted_and_says_so_once(tiny_model_dir, processor, frames, option):
    model = loaded(tiny_model_dir)

    def kwargs(step, inputs):
        return {"max_new_tokens": 3, "return_dict_in_generate": True, **option}

    with pytest.warns(FreqCacheWarning, match="decode without drafts") as said:
        steps = run_loop(model, processor, frames, kwargs, FRAMES[:3])
    assert len([w for w in said if "without drafts" in str(w.message)]) == 1
    assert all(record.n_drafted == 0 and record.decode_passes == record.n_answer for _, record in steps)


@pytest.mark.parametrize("value", [-1, 2.5, "8", True])
def test_a_bad_draft_setting_is_one_clear_error(tiny_model_dir, value):
    with pytest.raises(FreqCacheError, match="draft_tokens"):
        loaded(tiny_model_dir, draft_tokens=value)


def test_the_draft_setting_round_trips_and_zero_turns_drafting_off(tiny_model_dir, processor, frames):
    model = loaded(tiny_model_dir, draft_tokens=3)
    assert model.freqcache.settings()["cache"]["draft_tokens"] == 3
    model.freqcache.configure(draft_tokens=0)
    steps = run_loop(model, processor, frames, greedy, FRAMES[:3])
    assert all(record.n_drafted == 0 for _, record in steps)
