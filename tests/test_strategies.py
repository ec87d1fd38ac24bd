"""Every registered strategy yields valid plans; each ablation really switches its module off."""

from __future__ import annotations

import pytest
import torch

from freqcache_hf import FreqCacheError
from freqcache_hf.frequency import FrequencyConfig
from freqcache_hf.selection import (
    STRATEGIES,
    FreqCacheStrategy,
    ReuseStrategy,
    TokenPlan,
    make_strategy,
    register_strategy,
)

PAIRS = [(30, 33), (100, 103), (25, 157), (60, 60)]


@pytest.mark.parametrize("name", list(STRATEGIES))
def test_every_strategy_yields_valid_plans(office, name):
    strategy = make_strategy(name)
    for a, b in PAIRS:
        plan = strategy.plan(office.frame(a), office.frame(b))
        assert isinstance(plan, TokenPlan)
        assert plan.reuse_mask.shape == plan.source_index.shape == (14, 14)
        assert plan.source_index.min() >= -1 and plan.source_index.max() < 196
        assert not (plan.reuse_mask & (plan.source_index < 0)).any()
        if plan.flushed:
            assert plan.n_reused == 0
        if isinstance(strategy, FreqCacheStrategy):
            details = plan.details
            candidates = details.align_mask & ~details.edge_mask
            if details.token_change is not None:
                candidates &= details.token_change <= strategy.config.token_change_max
            assert not (plan.reuse_mask & ~candidates).any()
            assert plan.n_reused == (0 if plan.flushed else min(int(details.k_reuse), int(candidates.sum())))


def test_visual_reuses_up_to_its_top_k_on_identical_frames(office):
    frame = office.frame(40)
    for top_k in (0.25, 0.5, 1.0):
        plan = make_strategy("visual", {"top_k": top_k}).plan(frame, frame)
        assert plan.n_reused == int(top_k * 196)
    with pytest.raises(FreqCacheError, match="would reuse nothing"):
        make_strategy("visual", {"threshold": 1.01})


def test_naive_freq_reuses_identical_patches_and_fewer_after_motion(office):
    strategy = make_strategy("naive-freq")
    assert strategy.plan(office.frame(40), office.frame(40)).n_reused == 196
    assert strategy.plan(office.frame(40), office.frame(43)).n_reused < 196


def test_no_migration_keeps_every_token_in_place(office):
    big = office.frame(100, size=(672, 588))
    prev, cur = big[:, 98:490, 140:532], big[:, 98:490, 112:504]  # content moves right by one token
    assert make_strategy("freqcache").plan(prev, cur).details.shift.tolist() == [0, 1]
    plan = make_strategy("freqcache-no-migration").plan(prev, cur)
    assert plan.details.shift.tolist() == [0, 0]
    assert torch.equal(plan.source_index, torch.arange(196).view(14, 14))


def test_no_edge_marks_no_edges(office):
    frame = torch.full((3, 392, 392), 0.2)
    frame[:, :, 150:] = 0.8
    assert make_strategy("freqcache").plan(frame, frame).details.edge_mask.any()
    assert not make_strategy("freqcache-no-edge").plan(frame, frame).details.edge_mask.any()


def test_fixed_budget_ignores_entropy(office):
    strategy = make_strategy("freqcache-fixed-budget")
    alphas = [float(strategy.plan(office.frame(i), office.frame(i + 3)).details.alpha) for i in (20, 157, 360)]
    assert alphas == pytest.approx([0.3, 0.3, 0.3])
    adaptive = {float(make_strategy("freqcache").plan(office.frame(i), office.frame(i + 3)).details.alpha)
                for i in (20, 157, 360)}  # fmt: skip
    assert len(adaptive) == 3


def test_ablations_keep_user_settings():
    strategy = make_strategy("freqcache-no-edge", FrequencyConfig.default(alpha_max=0.7))
    assert strategy.config.alpha_max == 0.7 and strategy.config.edge_refresh is False


def test_bad_strategy_settings_are_clear():
    with pytest.raises(FreqCacheError, match="unknown setting 'speed' for strategy 'visual'; known: threshold"):
        make_strategy("visual", {"speed": 3})
    with pytest.raises(
        FreqCacheError, match="setting threshold of strategy 'visual' must be a finite number, got 'high'"
    ):
        make_strategy("visual", {"threshold": "high"})
    with pytest.raises(
        FreqCacheError, match=r"setting block_size of strategy 'naive-freq' must be an integer, got 27\.5"
    ):
        make_strategy("naive-freq", {"block_size": 27.5})
    with pytest.raises(FreqCacheError, match="not a FrequencyConfig"):
        make_strategy("naive-freq", FrequencyConfig.default())


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        ({"nosuch": 1}, "unknown FreqCache setting 'nosuch'; known: block_size, spectrum_scale"),
        ({"tau_mig": "abc"}, "FreqCache setting tau_mig must be a finite number, got 'abc'"),
        ({"tau_mig": float("nan")}, "FreqCache setting tau_mig must be a finite number, got nan"),
        ({"token_gate": 1}, "FreqCache setting token_gate must be true or false, got 1"),
        ({"window": "gauss"}, "FreqCache setting window must be one of 'none', 'hann', 'tukey', got 'gauss'"),
        ({"preset_name": "paper"}, "unknown FreqCache setting 'preset_name'"),
        ({"dct_cutoff": 2.5}, "FreqCache setting dct_cutoff must be an integer or null, got 2.5"),
    ],
)
def test_freqcache_settings_are_checked(settings, message):
    with pytest.raises(FreqCacheError, match=message):
        make_strategy("freqcache", settings)


@pytest.mark.parametrize("name", ["freqcache", "freqcache-paper", "freqcache-no-edge"])
def test_a_strategy_keeps_its_own_preset(name):
    # The config actually used, not the label: settings apply on top of the strategy's preset.
    strategy = make_strategy(name, {"alpha_max": 0.6})
    preset = STRATEGIES[name].preset
    assert strategy.config == FrequencyConfig.preset(preset, alpha_max=0.6).replace(**STRATEGIES[name].overrides)
    other = FrequencyConfig.paper() if preset == "default" else FrequencyConfig.default()
    with pytest.raises(FreqCacheError, match=f"strategy '{name}' uses the '{preset}' preset"):
        make_strategy(name, other)


def test_an_ablation_refuses_to_switch_its_module_back_on():
    with pytest.raises(FreqCacheError, match="'freqcache-no-edge' sets edge_refresh=False"):
        make_strategy("freqcache-no-edge", {"edge_refresh": True})
    assert make_strategy("freqcache-no-edge", {"edge_refresh": False}).config.edge_refresh is False


def test_users_can_register_their_own_strategy(frames, tiny_model_dir, processor):
    from transformers import Qwen2_5_VLForConditionalGeneration

    class EveryOtherToken(ReuseStrategy):
        name = "every-other-token"

        def plan(self, prev_frame, cur_frame):
            h, w = cur_frame.shape[-2] // 28, cur_frame.shape[-1] // 28
            source = torch.arange(h * w).view(h, w)
            return TokenPlan(reuse_mask=source % 2 == 0, source_index=source, flushed=False)

    register_strategy(EveryOtherToken)
    try:
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="every-other-token")
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Go."}]}]
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        for index in (30, 33):
            model.generate(
                **processor(text=[text], images=[frames.image(index)], return_tensors="pt"), max_new_tokens=2
            )
        assert model.freqcache.last_step.n_reused == 98
    finally:
        STRATEGIES.pop("every-other-token")
