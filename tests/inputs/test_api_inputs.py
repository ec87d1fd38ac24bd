"""The Python API on a new user's inputs: every unsupported mode refused in one line, every
setting checked where it is given, the stock arm answering every call, records that say why."""

from __future__ import annotations

import inspect

import pytest
import torch
from prompt_helpers import INSTRUCTION, internnav_inputs
from transformers import AutoProcessor, GenerationConfig, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf import FreqCacheError
from freqcache_hf.checkpoints import random_weight_settings
from freqcache_hf.models.qwen2_5_vl import FreqCacheController
from freqcache_hf.models.stock import StockController
from freqcache_hf.selection import make_strategy


def load(path, strategy="freqcache", config=None):
    return Qwen2_5_VLForConditionalGeneration.from_pretrained(
        path, cache_strategy=strategy, freqcache_config=random_weight_settings(strategy, config)
    ).eval()


def inputs_of(processor, frame, text="Walk to the door."):
    messages = [{"role": "user", "content": [{"type": "text", "text": text}, {"type": "image"}]}]
    prompt = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[prompt], images=[frame], return_tensors="pt")


@pytest.fixture(scope="module")
def model(tiny_model_dir):
    return load(tiny_model_dir)


# --- generate modes the reusing generate cannot run -------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "fragment"),
    [({"num_beams": 2}, "num_beams=2"), ({"do_sample": True, "num_return_sequences": 2}, "num_return_sequences=2"),
     ({"generation_config": GenerationConfig(num_beams=3, max_new_tokens=2)}, "num_beams=3"),
     ({"prompt_lookup_num_tokens": 2}, "assisted decoding"), ({"cache_implementation": "static"}, "static")],
)  # fmt: skip
def test_unsupported_generate_modes_are_one_line_errors(model, processor, frames, kwargs, fragment):
    inputs = inputs_of(processor, frames.image(0))
    with pytest.raises(FreqCacheError, match=fragment) as caught:
        model.generate(**inputs, **{"max_new_tokens": 2, **kwargs})
    assert "\n" not in str(caught.value)
    assert model.freqcache.stock_generate(**inputs, max_new_tokens=2, num_beams=2).shape[0] == 1  # stock runs it


def test_greedy_and_sampling_still_run(model, processor, frames):
    inputs = inputs_of(processor, frames.image(0))
    model.generate(**inputs, max_new_tokens=2, do_sample=False)
    torch.manual_seed(0)
    model.generate(**inputs, max_new_tokens=2, do_sample=True)
    assert model.freqcache.last_step is not None


def test_an_answer_past_the_models_positions_is_refused(model, processor, frames):
    inputs = inputs_of(processor, frames.image(0))
    positions = model.config.get_text_config().max_position_embeddings
    with pytest.raises(FreqCacheError, match=f"the model's {positions} positions"):
        model.generate(**inputs, max_new_tokens=positions)


# --- the stock arm answers every call ---------------------------------------------------------


def public_names(cls: type, instance: object) -> set[str]:
    return {name for name in [*dir(cls), *vars(instance)] if not name.startswith("_")}


def test_the_stock_arm_has_the_controllers_whole_public_api(tiny_model_dir, model):
    stock = load(tiny_model_dir, strategy="none")
    missing = public_names(FreqCacheController, model.freqcache) - public_names(StockController, stock.freqcache)
    assert not missing, f"StockController lacks {sorted(missing)}"
    for name in ("configure", "generate", "generate_latents", "reset", "session", "settings", "detach"):
        # A call that FreqCache's method takes binds to the stock arm's too.
        ours = inspect.signature(getattr(model.freqcache, name))
        args = [p.name for p in ours.parameters.values() if p.kind == p.POSITIONAL_OR_KEYWORD]
        keywords = {p.name: None for p in ours.parameters.values() if p.kind == p.KEYWORD_ONLY}
        inspect.signature(getattr(stock.freqcache, name)).bind(
            *args,
            **keywords,
            **({"alpha_max": 0.5} if any(p.kind == p.VAR_KEYWORD for p in ours.parameters.values()) else {}),
        )


def test_an_ab_loop_that_sets_the_store_runs_on_both_arms(tiny_model_dir, processor, frames):
    arms = {name: load(tiny_model_dir, strategy=name) for name in ("none", "freqcache")}
    inputs = inputs_of(processor, frames.image(0))
    outputs = {}
    for name, arm in arms.items():
        assert arm.freqcache.configure(max_depth=2).max_depth == 2
        arm.freqcache.reuse_history = False
        with arm.freqcache.session("robot"):
            outputs[name] = arm.generate(**inputs, max_new_tokens=2, do_sample=False)
        with pytest.raises(FreqCacheError, match="max_depth must be at least 0"):
            arm.freqcache.configure(max_depth=-1)  # refused on the stock arm too
    assert torch.equal(outputs["none"], outputs["freqcache"])  # step 0: nothing to reuse


def test_every_cache_setting_is_an_attribute_that_goes_through_configure(model):
    from freqcache_hf.kv.config import setting_names
    from freqcache_hf.models.settings import CacheSettings

    assert {name for name, value in vars(CacheSettings).items() if isinstance(value, property)} == set(setting_names())


def test_a_latent_pass_the_model_lacks_is_named(model, tiny_model_dir):
    for controller in (model.freqcache, load(tiny_model_dir, strategy="none").freqcache):
        with pytest.raises(FreqCacheError, match="has no latent pass"):
            controller.generate_latents(torch.zeros(1, 3, dtype=torch.long), None, None)


# --- settings checked where they are given ----------------------------------------------------


@pytest.mark.parametrize(
    ("settings", "fragment"),
    [({"reuse_history": "False"}, "reuse_history must be true or false"),
     ({"max_text_edit": -5}, "max_text_edit must be at least 0"),
     ({"max_vision_frames": 0}, "max_vision_frames must be at least 1"),
     ({"max_bytes": "1GB"}, "max_bytes must be an integer"),
     ({"budget": 1}, "unknown setting 'budget' for strategy 'freqcache'")],
)  # fmt: skip
def test_engine_settings_are_checked_as_attributes_and_through_configure(model, settings, fragment):
    before = model.freqcache.config
    with pytest.raises(FreqCacheError, match=fragment):
        model.freqcache.configure(**settings)
    name, value = next(iter(settings.items()))
    if name != "budget":
        with pytest.raises(FreqCacheError, match=fragment):
            setattr(model.freqcache, name, value)
    assert model.freqcache.config == before  # a refused setting changes nothing


@pytest.mark.parametrize(
    ("strategy", "settings", "fragment"),
    [("visual", {"threshold": 1.5}, "would reuse nothing"), ("naive-freq", {"threshold": 2}, "would reuse nothing"),
     ("visual", {"alpha_max": 0.5}, "unknown setting 'alpha_max'"), ("freqcache", {"tau_mig": 1.2}, "tau_mig"),
     ("freqcache", {"token_change_max": -0.1}, "token_change_max"),
     ("freqcache-fixed-budget", {"alpha_max": 0.95}, "does not read alpha_max: fixed_alpha is set"),
     ("freqcache-paper", {"token_change_max": 0.1}, "does not read token_change_max: token_gate is off"),
     ("freqcache-no-edge", {"edge_lambda": 1.0}, "does not read edge_lambda: edge_refresh is off")],
)  # fmt: skip
def test_a_setting_that_can_never_act_is_refused_before_loading(tiny_model_dir, strategy, settings, fragment):
    with pytest.raises(FreqCacheError, match=fragment):
        make_strategy(strategy, settings)
    with pytest.raises(FreqCacheError, match=fragment):
        load("/nonexistent/checkpoint", strategy=strategy, config=settings)  # refused before any file is read


# --- records say why tokens were recomputed ---------------------------------------------------


def test_records_say_why_tokens_were_not_reused(tiny_model_dir, frames):
    model = load(tiny_model_dir)
    processor = AutoProcessor.from_pretrained(tiny_model_dir)
    model.generate(**inputs_of(processor, frames.image(0), text=INSTRUCTION), max_new_tokens=1)
    step = model.freqcache.last_step
    assert step.recomputed == {"first step": step.n_tokens}
    model.generate(**inputs_of(processor, frames.image(3, size=(336, 392)), text=INSTRUCTION), max_new_tokens=1)
    step = model.freqcache.last_step
    assert step.n_reused == 0 and step.recomputed == {"size changed": step.n_tokens}
    assert step.to_dict()["recomputed"] == {"size changed": step.n_tokens}
    other = "Turn around, " + INSTRUCTION + " Then wait there for the others to come."  # far from the image
    model.generate(**inputs_of(processor, frames.image(3, size=(336, 392)), text=other), max_new_tokens=1)
    assert model.freqcache.last_step.recomputed == {"text changed": model.freqcache.last_step.n_tokens}


def test_a_flush_and_the_strategys_choice_are_told_apart(tiny_model_dir, frames):
    model = load(tiny_model_dir)
    processor = AutoProcessor.from_pretrained(tiny_model_dir)
    model.generate(**inputs_of(processor, frames.image(0)), max_new_tokens=1)
    model.generate(**inputs_of(processor, frames.image(3)), max_new_tokens=1)
    step = model.freqcache.last_step
    reasons = step.recomputed
    assert sum(reasons.values()) == step.n_tokens - step.n_reused
    assert set(reasons) <= {"strategy", "flushed", "feature changed"} and ("flushed" in reasons) == step.flushed
    model.generate(**inputs_of(processor, Image_grey(frames)), max_new_tokens=1)
    step = model.freqcache.last_step
    assert step.flushed and step.recomputed == {"flushed": step.n_tokens}


def Image_grey(frames):
    from PIL import Image

    return Image.new("RGB", frames.image(0).size, (128, 128, 128))


def test_history_images_say_store_miss_history_off_and_depth_bound(tiny_model_dir, frames):
    processor = AutoProcessor.from_pretrained(tiny_model_dir)
    steps = internnav_inputs(processor, frames, steps=4, num_history=3)
    reasons = {}
    for name, settings in (("store off", {"max_bytes": 0}), ("history off", {"reuse_history": False}),
                           ("depth 0", {"max_depth": 0})):  # fmt: skip
        model = load(tiny_model_dir)
        model.freqcache.configure(**settings)
        for inputs in steps:
            model.generate(**inputs, max_new_tokens=1)
        history = [image for image in model.freqcache.last_step.images if image.role == "history"]
        reasons[name] = {reason for image in history for reason in image.recomputed}
    assert "history off" in reasons["history off"]
    assert "depth bound" in reasons["depth 0"]
    assert reasons["store off"] <= {"store miss"}


# --- one config for every setting that decides reuse -------------------------------------------


def test_one_mapping_configures_strategy_and_cache_and_serialises(tiny_model_dir):
    import json

    model = load(tiny_model_dir, config={"alpha_max": 0.7, "max_depth": 2})
    assert model.freqcache.strategy.config.alpha_max == 0.7 and model.freqcache.config.max_depth == 2
    model.freqcache.configure(alpha_min=0.1, max_bytes=0)
    assert model.freqcache.strategy.config.alpha_min == 0.1 and model.freqcache.strategy.config.alpha_max == 0.7
    settings = json.loads(json.dumps(model.freqcache.settings()))
    given = {"alpha_max": 0.7, "alpha_min": 0.1, "min_answer_margin": None}  # None (load's) goes through JSON too
    assert settings["strategy"] == given and settings["cache"]["max_bytes"] == 0
    again = load(
        tiny_model_dir, strategy=settings["cache_strategy"], config={**settings["strategy"], **settings["cache"]}
    )
    assert again.freqcache.settings() == settings
    with pytest.raises(FreqCacheError, match="tau_mig"):
        model.freqcache.configure(tau_mig=2.0, max_depth=5)
    assert model.freqcache.config.max_depth == 2  # a refused call changes nothing
    with pytest.raises(FreqCacheError, match="max_depth must be at least 0"):
        model.freqcache.configure(alpha_max=0.3, max_depth=-1)
    assert model.freqcache.strategy.config.alpha_max == 0.7


def test_the_stock_arm_takes_a_strategy_setting_by_name_and_ignores_it(tiny_model_dir):
    stock = load(tiny_model_dir, strategy="none")
    stock.freqcache.configure(alpha_max=0.7, threshold=0.5, max_depth=3)
    assert stock.freqcache.config.max_depth == 3
    with pytest.raises(FreqCacheError, match="unknown setting 'speed': no cache strategy reads it"):
        stock.freqcache.configure(speed=2)


def test_a_smaller_vision_budget_evicts_at_once(tiny_model_dir, processor, frames):
    model = load(tiny_model_dir)
    for index in (0, 3, 6):
        model.generate(**inputs_of(processor, frames.image(index, size=(336, 392))), max_new_tokens=1)
    assert len(model.freqcache.sessions["default"].vision) == 3  # each frame had tokens recomputed
    model.freqcache.max_vision_frames = 1
    assert len(model.freqcache.sessions["default"].vision) == 1


# --- the stock arm checks values; reset names a session that ran ------------------------------


@pytest.mark.parametrize("strategy", ["none", "freqcache"])
def test_a_strategy_setting_no_strategy_takes_is_refused_on_both_arms(tiny_model_dir, strategy):
    arm = load(tiny_model_dir, strategy=strategy)
    with pytest.raises(FreqCacheError, match="alpha_max 5"):
        arm.freqcache.configure(alpha_max=5)


@pytest.mark.parametrize("strategy", ["none", "freqcache"])
def test_reset_of_a_session_that_never_ran_is_refused_on_both_arms(tiny_model_dir, processor, frames, strategy):
    arm = load(tiny_model_dir, strategy=strategy)
    with pytest.raises(FreqCacheError, match=r"reset\('nosuch'\): no session of that name has run"):
        arm.freqcache.reset("nosuch")
    arm.freqcache.reset("default")  # the implicit session is always known
    with arm.freqcache.session("robot-1"):
        arm.generate(**inputs_of(processor, frames.image(0)), max_new_tokens=1)
    arm.freqcache.reset("robot-1")
    arm.freqcache.reset()  # every session, then one of them again: it has run, so it is known
    arm.freqcache.reset("robot-1")
    with pytest.raises(FreqCacheError, match=r"sessions: .*'robot-1'"):
        arm.freqcache.reset("robot-2")


# --- random weights: the margin check off, and said once ----------------------------------------


def test_a_random_weight_checkpoint_loads_with_the_margin_check_off_and_says_so(tiny_model_dir):
    from freqcache_hf import FreqCacheWarning

    with pytest.warns(FreqCacheWarning, match="the margin check is off: this checkpoint has random weights"):
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache")
    assert model.freqcache.checks.min_answer_margin is None
    assert model.freqcache.settings()["strategy"] == {"min_answer_margin": None}
    given = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config={"min_answer_margin": 0.2}
    )
    assert given.freqcache.checks.min_answer_margin == 0.2  # a margin setting given is kept


def test_a_margin_check_that_fires_on_nearly_every_step_is_said_once(tiny_model_dir, processor, frames):
    import warnings

    from freqcache_hf import FreqCacheWarning

    model = load(tiny_model_dir, config={"min_answer_margin": 1e9})  # no answer is that sure
    steps = internnav_inputs(processor, frames, steps=10, num_history=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for inputs in steps:  # from step 1 on, history frames reuse K/V from another context
            model.generate(**inputs, max_new_tokens=1)
    said = [str(w.message) for w in caught if issubclass(w.category, FreqCacheWarning)]
    assert len(said) == 1 and "computed 8 of 8 reusing steps again" in said[0]
    assert "min_answer_margin=None turns the check off" in said[0]


# --- subclasses load their checkpoint as the stock class does, or are refused -------------------


class FineTune(Qwen2_5_VLForConditionalGeneration):
    """A user's subclass, defined outside Transformers (as InternVLA-N1's is)."""


@pytest.mark.parametrize("strategy", ["none", "freqcache"])
def test_a_subclass_loads_every_weight_of_the_checkpoint(tiny_model_dir, stock_model, strategy):
    model = FineTune.from_pretrained(tiny_model_dir, cache_strategy=strategy)
    ours, stock = model.state_dict(), stock_model.state_dict()
    assert ours.keys() == stock.keys() and all(torch.equal(ours[k], stock[k]) for k in stock)


def test_a_checkpoint_that_leaves_the_language_model_random_is_refused(tiny_model_dir, tmp_path):
    import shutil

    from safetensors.torch import load_file, save_file

    copy = tmp_path / "renamed"
    shutil.copytree(tiny_model_dir, copy)
    weights = load_file(copy / "model.safetensors")
    save_file({k.replace("layers.1.", "blocks.1."): v for k, v in weights.items()}, copy / "model.safetensors")
    for strategy in ("freqcache", "none"):
        with pytest.raises(FreqCacheError, match=r"loaded without \d+ weights of its language model"):
            Qwen2_5_VLForConditionalGeneration.from_pretrained(copy, cache_strategy=strategy)
    model, info = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="none",
                                                                     output_loading_info=True)  # fmt: skip
    assert isinstance(model.freqcache, StockController) and not list(info["missing_keys"])  # asked for: given
