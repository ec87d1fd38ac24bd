"""Prompt matching (freqcache_hf.kv.matching) on hand-built token sequences: no model needed."""

from __future__ import annotations

import pytest
import torch

from freqcache_hf.kv.layout import ImageSpan, PromptLayout
from freqcache_hf.kv.matching import (
    DEPTH_BOUND,
    FIRST_STEP,
    STORE_MISS,
    TEXT_CHANGED,
    Match,
    MatchRules,
    build_sources,
    check_sources,
    cut_to_exact_depth_0,
    exact_prefix,
    match_prompt,
)

VISION_START, IMAGE, VISION_END = 900, 901, 902
MARKERS = {VISION_START, VISION_END}
GRID = (2, 2)
SYSTEM = [1, 2, 3, 4]
TASK = [10, 11, 12, 13, 14, 15, 16, 17]  # the instruction
HISTORY_SENTENCE = [20, 21, 22]
SEE, THERE_IS = [30, 31], [32]
END = [40, 41, 42]


def image(key: str, grid: tuple[int, int] = GRID) -> tuple[str, tuple[int, int]]:
    return key, grid


def layout(*parts) -> PromptLayout:
    """Text parts are lists of ids; images are ``image(key)``; positions are simply the indices."""
    ids: list[int] = []
    spans: list[ImageSpan] = []
    for part in parts:
        if isinstance(part, tuple):
            key, grid = part
            ids.append(VISION_START)
            spans.append(ImageSpan(start=len(ids), grid=grid, key=(key,)))
            ids += [IMAGE] * (grid[0] * grid[1])
            ids.append(VISION_END)
        else:
            ids += part
    tensor = torch.tensor(ids)
    return PromptLayout(tensor, torch.arange(len(ids)).expand(3, -1), spans)


def match(previous: PromptLayout, new: PromptLayout, prompt_length=None, base_length=None, max_text_edit=4):
    prompt_length = previous.length if prompt_length is None else prompt_length
    base_length = prompt_length if base_length is None else base_length
    return match_prompt(previous, prompt_length, base_length, new, MatchRules(MARKERS, max_text_edit))


def step_parts(history: list[str], current: str, conjunction=SEE, task=TASK) -> list:
    parts = [SYSTEM, task]
    if history:
        parts += [HISTORY_SENTENCE, *(image(key) for key in history)]
    return [*parts, conjunction, image(current), END]


def step(history: list[str], current: str, conjunction=SEE, task=TASK) -> PromptLayout:
    return layout(*step_parts(history, current, conjunction, task))


def test_first_step_restarts():
    assert match_prompt(None, 0, 0, step([], "a"), MatchRules(MARKERS, 4)).restart == FIRST_STEP


def test_exact_prefix_runs_through_the_same_pictures_and_stops_at_another():
    old, new = step(["a", "b"], "c"), step(["a", "x"], "c")
    first = new.images[0]
    assert exact_prefix(old, new, new.length) == new.images[1].start  # "a" is the same picture
    assert exact_prefix(old, old, old.length - 1) == old.length - 1
    assert exact_prefix(old, new, first.start - 2) == first.start - 2  # the limit holds


def test_a_new_conjunction_keeps_the_history_and_plans_the_current_frame():
    old, new = step(["a", "b"], "c"), step(["a", "b", "c"], "d", conjunction=THERE_IS)
    result = match(old, new)
    assert result.restart is None and not result.follow_up
    assert result.n_exact == new.images[1].end + 1  # through "a" and "b" and b's end marker
    assert result.carried == {2: old.images[2]}  # "c" was the current frame, now history
    assert result.current == old.images[2]


def test_the_history_sentence_appearing_at_step_one_is_a_local_edit():
    old, new = step([], "a"), step(["a"], "b", conjunction=THERE_IS)
    result = match(old, new)
    assert result.restart is None
    assert result.n_exact == len(SYSTEM) + len(TASK)
    assert result.carried == {0: old.images[0]} and result.current == old.images[0]


@pytest.mark.parametrize(
    "task",
    [
        [10, 11, 12, 99, 14, 15, 16, 17],  # one word of the instruction
        [10, 11, 12, 13, 50, 51, 52, 53, 54, 55],  # its second half
    ],
)
def test_another_instruction_restarts(task):
    old = step(["a", "b"], "c")
    assert match(old, step(["a", "b", "c"], "d", task=task)).restart == TEXT_CHANGED
    # Also at an episode's first step, where the history sentence goes too.
    assert match(old, step([], "d", task=task)).restart == TEXT_CHANGED


def test_a_long_edit_beside_an_image_restarts():
    old = step([], "a")
    assert match(old, step([], "b", conjunction=[60, 61, 62, 63, 64])).restart == TEXT_CHANGED
    assert match(old, step([], "b", conjunction=[60, 61, 62, 63])).restart is None


def test_text_after_the_last_image_may_change_freely():
    old = step(["a"], "b")
    new = layout(SYSTEM, TASK, HISTORY_SENTENCE, image("a"), SEE, image("c"), [50, 51, 52, 53, 54, 55, 56])
    assert match(old, new).restart is None


def test_a_follow_up_turn_reuses_the_whole_last_prompt_and_answer():
    prompt = step(["a"], "b")
    answer = [70, 71]
    cached = prompt.extend(torch.tensor(answer))
    follow_up = layout(*step_parts(["a"], "b"), answer, [72], SEE, image("down"), END)
    result = match(cached, follow_up, prompt_length=prompt.length)
    assert result.follow_up and result.restart is None
    assert result.n_exact == cached.length and not result.carried and result.current is None


def test_a_shorter_prompt_is_no_follow_up():
    # The last prompt cut short (its end, the current frame, dropped): matched as a new step.
    old = step(["a"], "b")
    new = layout(SYSTEM, TASK, HISTORY_SENTENCE, image("a"), END)
    result = match(old, new)
    assert not result.follow_up


def test_the_step_after_a_follow_up_is_matched_against_its_base():
    base = step(["a"], "b")
    follow_up = layout(*step_parts(["a"], "b"), [70, 71, 72], SEE, image("down"), END)
    cached = follow_up.extend(torch.tensor([73]))
    result = match(cached, step(["a", "b"], "c"), prompt_length=follow_up.length, base_length=base.length)
    assert result.restart is None and not result.follow_up
    assert result.current == base.images[-1]  # the forward frame, not the look-down view


def test_a_current_frame_of_another_size_is_recomputed():
    old, new = step(["a"], "b"), layout(SYSTEM, TASK, HISTORY_SENTENCE, image("a"), SEE, image("c", (3, 2)), END)
    result = match(old, new)
    assert result.restart is None and result.current is None


def test_sources_follow_the_match_and_check_their_invariants():
    old, new = step(["a", "b"], "c"), step(["a", "b", "c"], "d", conjunction=THERE_IS)
    result = match(old, new)
    strategy = torch.tensor([-1, 0, 1, -1])  # the current frame reuses two tokens
    source = build_sources(result, new, new.length - 1, strategy)
    assert torch.equal(source[: result.n_exact], torch.arange(result.n_exact))
    moved = new.images[2]
    assert torch.equal(source[moved.start : moved.end], torch.arange(old.images[2].start, old.images[2].end))
    current = new.images[3]
    assert source[current.start : current.end].tolist() == [-1, old.images[2].start, old.images[2].start + 1, -1]
    assert (source[current.end :] == -1).all()
    check_sources(source, new, old, result.n_exact)

    source[current.end] = 0  # a text token taking the system prompt's first token: wrong
    with pytest.raises(RuntimeError, match="reuses another token's K/V"):
        check_sources(source, new, old, result.n_exact)


def test_the_cut_keeps_the_depth_0_prefix_and_recomputes_every_image_after_it():
    # depth_action "prompt": frame a is exact at depth 0, frame b in the exact prefix is depth 2,
    # so the cut falls at b's start; b and everything after are recomputed, c keeps its own miss.
    new = layout(*step_parts(["a", "b", "c"], "d"))
    a, b, c, _ = new.images
    depth = torch.zeros(new.length, dtype=torch.long)
    depth[b.start + 1 : b.end] = 2  # the cut lands inside b: it moves to b's start
    given = Match(n_exact=c.start - 1, misses={2: STORE_MISS})
    cut = cut_to_exact_depth_0(given, depth, new)
    assert cut.n_exact == b.start and cut.restart is None
    assert cut.misses == {1: DEPTH_BOUND, 2: STORE_MISS, 3: DEPTH_BOUND}
    assert not cut.carried and not cut.stored and cut.current is None
    depth[a.start] = 1  # the cut at a: the text before the first image stays exact
    assert cut_to_exact_depth_0(given, depth, new).n_exact == a.start
    depth[0] = 1  # no depth-0 prefix at all: a restart
    assert cut_to_exact_depth_0(given, depth, new).restart == DEPTH_BOUND
