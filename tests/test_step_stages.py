"""The step's stages one at a time (``freqcache_hf.step``): a plan in, a plan out; each stage's
result is a new frozen value and leaves the session as it was."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from prompt_helpers import internnav_inputs
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.selection.checks import FEATURE_CHANGED, KV_DEVIATION, LOW_MARGIN
from freqcache_hf.step import gates
from freqcache_hf.step.compute import Call, compute
from freqcache_hf.step.plan import sourced
from freqcache_hf.step.planner import Planner
from freqcache_hf.step.request import Request
from freqcache_hf.step.verify import margin_verdict
from freqcache_hf.timing import Clock


@pytest.fixture(scope="module")
def loop(tiny_model_dir, frames):
    """A model whose default session has run three steps of InternNav's prompt (two history
    frames), and the processor inputs of a fourth."""
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache").eval()
    processor = AutoProcessor.from_pretrained(tiny_model_dir)
    steps = internnav_inputs(processor, frames, steps=4, num_history=2)
    for inputs in steps[:3]:
        model.generate(**inputs, max_new_tokens=1)
    return model, steps[3]


def planned(model, inputs, changes=None):
    """The planner's plan of ``inputs`` against the model's default session, and its parts."""
    settings = model.freqcache._settings.replace(changes or {})
    planner = Planner(model.freqcache._adapter, settings)
    request = Request.pop_from(None, dict(inputs), model.config.image_token_id)
    session = model.freqcache.sessions["default"]
    return planner, session, settings, planner.plan(session, planner.read(request))


def test_the_planner_reuses_the_exact_prefix_moves_history_and_plans_the_current_view(loop):
    model, inputs = loop
    before = model.freqcache.last_step
    _, session, _, plan = planned(model, inputs)
    assert plan.match.n_exact > 0 and plan.match.restart is None
    assert plan.tokens is not None and plan.tokens.n_reused > 0  # the current view planned by the strategy
    reused = plan.source >= 0
    assert torch.equal(plan.source[: plan.match.n_exact], torch.arange(plan.match.n_exact))
    assert not bool(reused[plan.recompute].any())  # a position is reused or recomputed, never both
    assert model.freqcache.last_step is before and session.steps == 3  # planning changed nothing


def test_the_fallback_keeps_only_the_exact_prefix_at_depth_0(loop):
    model, inputs = loop
    planner, session, _, plan = planned(model, inputs)
    fallback = planner.fallback(session, plan)
    n_exact = fallback.match.n_exact
    assert fallback.tokens is None and fallback.stored == {}
    assert n_exact <= plan.match.n_exact and bool((session.depth[:n_exact] == 0).all())
    assert bool((fallback.source[n_exact:] == -1).all())  # everything after it is recomputed
    assert set(fallback.match.misses.values()) == {LOW_MARGIN}
    assert plan.tokens is not None  # the plan it came from is as it was


def test_a_depth_bound_of_0_recomputes_every_moved_image(loop):
    model, inputs = loop
    _, _, _, plan = planned(model, inputs, {"max_depth": 0})
    assert plan.match.carried == {} and plan.stored == {}
    assert "depth bound" in plan.match.misses.values()


def evidence_for(plan, cosine: float, hidden: int = 64) -> gates.Evidence:
    """Evidence whose every planned reuse has feature cosine ``cosine`` with its source (features
    of the tiny model's width)."""
    n = plan.tokens.reuse_mask.numel()
    base = torch.zeros(n, hidden)
    base[:, 0] = 1.0
    current = torch.zeros(n, hidden)
    current[:, 0] = cosine
    current[:, 1] = math.sqrt(1 - cosine**2)
    return gates.Evidence(current, base)


@pytest.mark.parametrize(("cosine", "kept"), [(1.0, True), (0.5, False)])
def test_the_embedding_gate_narrows_a_plan_and_leaves_it_whole(loop, cosine, kept):
    model, inputs = loop
    _, _, settings, plan = planned(model, inputs)
    narrowed = gates.narrow(model.freqcache._adapter, plan, evidence_for(plan, cosine), settings.checks, blend=False)
    assert narrowed is not plan and plan.tokens.n_reused > 0
    if kept:
        assert torch.equal(narrowed.source, plan.source)
    else:
        assert narrowed.tokens.n_reused == 0 and narrowed.tokens.stats[FEATURE_CHANGED] == plan.tokens.n_reused
        assert narrowed.recompute.numel() == plan.recompute.numel() + plan.tokens.n_reused


def test_the_deviation_gate_takes_its_share_of_the_reuses(loop):
    model, inputs = loop
    _, _, settings, plan = planned(model, inputs)
    checks = dataclasses.replace(settings.checks, min_feature_cosine=None, kv_recompute_share=0.5)
    narrowed = gates.narrow(model.freqcache._adapter, plan, evidence_for(plan, 1.0), checks, blend=False)
    assert narrowed.tokens.stats[KV_DEVIATION] == math.ceil(0.5 * plan.tokens.n_reused)


@pytest.mark.parametrize("blend", [False, True])
def test_a_narrowed_plan_is_the_plan_sourced_afresh(loop, blend):
    """A gate's narrowing only recomputes the tokens it dropped: the sources, recomputed and
    approximate positions are those the planner would derive from the narrower plan."""
    model, inputs = loop
    _, session, settings, plan = planned(model, inputs)
    checks = dataclasses.replace(settings.checks, min_feature_cosine=None, kv_recompute_share=0.5)
    narrowed = gates.narrow(model.freqcache._adapter, plan, evidence_for(plan, 1.0), checks, blend=blend)
    assert 0 < narrowed.tokens.n_reused < plan.tokens.n_reused
    afresh = sourced(plan.prompt, plan.match, plan.stored, narrowed.current, session, blend)
    assert torch.equal(narrowed.source, afresh.source) and torch.equal(narrowed.recompute, afresh.recompute)
    assert (narrowed.approximate is None) == (not blend)
    assert not blend or torch.equal(narrowed.approximate, afresh.approximate)
    with pytest.raises(RuntimeError, match="a gate added or moved a reuse"):
        narrowed.with_tokens(plan.tokens, blend)


def test_with_no_base_inputs_the_gate_keeps_nothing(loop):
    model, inputs = loop
    _, _, settings, plan = planned(model, inputs)
    evidence = gates.Evidence(evidence_for(plan, 1.0).current, None)
    narrowed = gates.narrow(model.freqcache._adapter, plan, evidence, settings.checks, blend=False)
    assert narrowed.tokens.n_reused == 0


def test_the_margin_verdict_judges_only_a_step_that_reused_another_contexts_kv(loop):
    model, inputs = loop
    planner, session, settings, plan = planned(model, inputs, {"min_answer_margin": 0.15})
    call = Call({"max_new_tokens": 1}, Clock(torch.device("cpu")))
    computed = compute(model.freqcache._adapter, session, plan, settings, call)
    assert computed.margin is not None
    sure, unsure = dataclasses.replace(computed, margin=10.0), dataclasses.replace(computed, margin=0.0)
    assert margin_verdict(session, sure, settings.checks) is False
    assert margin_verdict(session, unsure, settings.checks) is True
    fallback = compute(model.freqcache._adapter, session, planner.fallback(session, plan), settings, call)
    assert margin_verdict(session, dataclasses.replace(fallback, margin=0.0), settings.checks) is None
    assert margin_verdict(session, unsure, dataclasses.replace(settings.checks, min_answer_margin=None)) is None
    assert session.steps == 3  # computing a plan commits nothing
