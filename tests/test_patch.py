"""The from_pretrained(cache_strategy=...) patch: what loads, what is stock, and clear errors."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from transformers import AutoModelForImageTextToText, LlamaConfig, LlamaForCausalLM, Qwen2_5_VLForConditionalGeneration
from transformers.models.qwen2_5_vl.modeling_qwen2_5_vl import Qwen2_5_VLModel

import freqcache_hf
from freqcache_hf import FreqCacheError, FrequencyConfig
from freqcache_hf.models.qwen2_5_vl import FreqCacheController
from freqcache_hf.models.stock import StockController


class NavigationModel(Qwen2_5_VLForConditionalGeneration):
    """A subclass as InternVLA-N1 defines one."""


def test_without_the_keyword_loading_is_untouched(tiny_model_dir):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir)
    assert not hasattr(model, "freqcache")
    assert "generate" not in vars(model)


@pytest.mark.parametrize("strategy", [None, "none"])
def test_no_strategy_leaves_the_model_stock_with_a_do_nothing_controller(
    tiny_model_dir, processor, frames, stock_model, strategy
):
    # An A/B loop written for FreqCache (reset per episode, sessions, last_step) runs on the stock arm.
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy=strategy)
    assert "generate" not in vars(model)
    assert isinstance(model.freqcache, StockController) and model.freqcache.strategy_name == "none"
    model.freqcache.reset()
    inputs = image_inputs(processor, frames.image(0))
    with model.freqcache.session("robot-1"):
        got = model.generate(**inputs, max_new_tokens=3, do_sample=False)
    assert torch.equal(got, stock_model.generate(**inputs, max_new_tokens=3, do_sample=False))
    assert model.freqcache.last_step is None


def image_inputs(processor, frame, text="Walk to the door."):
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": text}]}]
    prompt = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[prompt], images=[frame], return_tensors="pt")


def test_a_text_only_generate_leaves_no_stale_record(tiny_model_dir, processor, frames):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache")
    model.generate(**image_inputs(processor, frames.image(0)), max_new_tokens=2)
    assert model.freqcache.last_step is not None
    messages = [{"role": "user", "content": [{"type": "text", "text": "Where now?"}]}]
    text = processor(text=[processor.apply_chat_template(messages, add_generation_prompt=True)], return_tensors="pt")
    model.generate(**text, max_new_tokens=2)
    assert model.freqcache.last_step is None and model.freqcache.last_plan is None
    model.generate(**image_inputs(processor, frames.image(3)), max_new_tokens=2)
    assert model.freqcache.last_step.step == 1  # the session's history stayed for the next image step


@pytest.mark.parametrize(
    "before",
    ["", "import transformers", "import transformers.modeling_utils",
     "import importlib.util; importlib.util.find_spec('transformers.modeling_utils')"],
)  # fmt: skip
def test_the_patch_goes_in_whatever_was_imported_first(before):
    code = (
        f"{before}\n"
        "import importlib, freqcache_hf, freqcache_hf.models.patch as patch\n"
        "from transformers import PreTrainedModel\n"
        "assert PreTrainedModel.from_pretrained.__func__.freqcache_patch\n"
        "importlib.reload(patch); patch.enable()  # a second install leaves one patch\n"
        "patch.disable()\n"
        "assert not hasattr(PreTrainedModel.from_pretrained.__func__, 'freqcache_patch')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]


def test_importing_the_package_is_light_and_still_patches_loading(tiny_model_dir):
    code = (
        "import sys, freqcache_hf\n"
        "assert 'torch' not in sys.modules and 'transformers' not in sys.modules, 'heavy import'\n"
        "from transformers import Qwen2_5_VLForConditionalGeneration as M\n"
        f"model = M.from_pretrained({tiny_model_dir!r}, cache_strategy='freqcache')\n"
        "print(type(model.freqcache).__name__)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "FreqCacheController"


@pytest.mark.parametrize("loader", [Qwen2_5_VLForConditionalGeneration, AutoModelForImageTextToText, NavigationModel])
def test_freqcache_attaches_through_every_loader(tiny_model_dir, loader):
    model = loader.from_pretrained(tiny_model_dir, cache_strategy="freqcache")
    assert isinstance(model, Qwen2_5_VLForConditionalGeneration)
    assert isinstance(model.freqcache, FreqCacheController)
    assert model.generate == model.freqcache.generate


def test_config_is_passed_to_the_strategy(tiny_model_dir):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config=FrequencyConfig.default(alpha_max=0.7)
    )
    assert model.freqcache.strategy.config.alpha_max == 0.7
    paper = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache-paper", freqcache_config={"edge_lambda": 0.5}
    )
    assert paper.freqcache.strategy.config == FrequencyConfig.paper(edge_lambda=0.5)


def test_a_config_of_another_preset_is_refused_before_loading(tiny_model_dir, monkeypatch):
    def no_loading(*args, **kwargs):
        raise AssertionError("the weights were loaded")

    from transformers import PreTrainedModel

    monkeypatch.setattr(PreTrainedModel, freqcache_hf.models.patch._ORIGINAL, no_loading)
    with pytest.raises(FreqCacheError, match="strategy 'freqcache-paper' uses the 'paper' preset"):
        Qwen2_5_VLForConditionalGeneration.from_pretrained(
            tiny_model_dir, cache_strategy="freqcache-paper", freqcache_config=FrequencyConfig.default(alpha_max=0.7)
        )
    with pytest.raises(FreqCacheError, match="FreqCache setting tau_mig must be a finite number, got 'abc'"):
        Qwen2_5_VLForConditionalGeneration.from_pretrained(
            tiny_model_dir, cache_strategy="freqcache", freqcache_config={"tau_mig": "abc"}
        )


def test_unknown_strategy_lists_the_valid_ones(tiny_model_dir):
    with pytest.raises(
        FreqCacheError,
        match=r"unknown cache_strategy 'fast'; valid: none, freqcache, freqcache-paper, freqcache-no-migration",
    ):
        Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="fast")


def test_a_model_outside_the_family_is_refused(tmp_path):
    config = LlamaConfig(vocab_size=64, hidden_size=16, intermediate_size=32, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=1)  # fmt: skip
    LlamaForCausalLM(config).save_pretrained(tmp_path)
    with pytest.raises(FreqCacheError, match=r"needs a Qwen2\.5-VL model.*LlamaForCausalLM is not one"):
        LlamaForCausalLM.from_pretrained(tmp_path, cache_strategy="freqcache")
    assert isinstance(LlamaForCausalLM.from_pretrained(tmp_path), LlamaForCausalLM)  # stock loading unaffected


def test_eager_attention_works(tiny_model_dir, processor, frames, stock_model):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", attn_implementation="eager",
        freqcache_config={"alpha_min": 1.0, "alpha_max": 1.0, "edge_lambda": 1e9},
    )  # fmt: skip
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Go."}]}]
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    inputs = processor(text=[text], images=[frames.image(30)], return_tensors="pt")
    gen = {"max_new_tokens": 3, "do_sample": False, "output_logits": True, "return_dict_in_generate": True}
    expected = stock_model.generate(**inputs, **gen)
    for _ in range(2):
        got = model.generate(**inputs, **gen)
        assert max((a - b).abs().max().item() for a, b in zip(got.logits, expected.logits, strict=True)) < 1e-5
    assert model.freqcache.last_step.n_reused == 196


@pytest.mark.parametrize("version", ["4.50.3", "4.52.0", "5.26.0", "5.28.0", "6.0.0"])
def test_untested_transformers_version_is_refused(tiny_model_dir, monkeypatch, version):
    # sys.modules' entry: Transformers 4.51's lazy module can be another object than the one imported here.
    monkeypatch.setattr(sys.modules["transformers"], "__version__", version)
    with pytest.raises(FreqCacheError, match=f"supports transformers 4.51.x and 5.27.x .*; found {version}"):
        Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache")


@pytest.mark.parametrize(("version", "line"), [("4.51.0", "4.51"), ("4.51.3", "4.51"), ("5.27.1", "5.27")])
def test_the_supported_lines(version, line):
    from freqcache_hf.models.backends import check_transformers_version

    assert check_transformers_version(version) == line


def test_bad_generate_inputs_are_clear_errors(tiny_model_dir, processor, frames):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache")
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Go."}]}]
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    batch = processor(text=[text, text], images=[frames.image(0), frames.image(3)], return_tensors="pt")
    with pytest.raises(FreqCacheError, match="batch size 1"):
        model.generate(**batch, max_new_tokens=2)
    single = processor(text=[text], images=[frames.image(0)], return_tensors="pt")
    with pytest.raises(FreqCacheError, match="inputs_embeds"):
        model.generate(inputs_embeds=torch.zeros(1, 4, 64), input_ids=single["input_ids"])


def test_freqcache_config_without_strategy_is_an_error(tiny_model_dir):
    with pytest.raises(FreqCacheError, match="without a cache_strategy"):
        Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, freqcache_config={"alpha_max": 0.2})


def test_disable_restores_stock_loading(tiny_model_dir):
    freqcache_hf.disable()
    try:
        with pytest.raises(TypeError):
            Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache")
    finally:
        freqcache_hf.enable()
    assert hasattr(Qwen2_5_VLForConditionalGeneration.from_pretrained(tiny_model_dir, cache_strategy="freqcache"),
                   "freqcache")  # fmt: skip


class NavigationCore(Qwen2_5_VLModel):
    """InternNav's shape: its own subclass of Qwen2_5_VLModel (4.51: the text decoder; 5.27: the
    core holding the vision tower and the language model), with extra parameters."""

    def __init__(self, config):
        super().__init__(config)
        hidden = getattr(config, "text_config", config).hidden_size
        self.latent_queries = torch.nn.Parameter(torch.zeros(1, 4, hidden))


class InternNavShapedModel(Qwen2_5_VLForConditionalGeneration):
    """As InternVLAN1ForCausalLM: replaces self.model with its own core and adds heads."""

    def __init__(self, config):
        Qwen2_5_VLForConditionalGeneration.__init__(self, config)
        text = getattr(config, "text_config", config)
        self.model = NavigationCore(config)
        self.rope_deltas = None
        self.lm_head = torch.nn.Linear(text.hidden_size, text.vocab_size, bias=False)
        self.trajectory_head = torch.nn.Linear(text.hidden_size, 8)
        self.post_init()


def test_a_model_in_internnavs_shape_equals_its_own_stock_generate(tiny_model_dir, processor, frames):
    from freqcache_hf.prompts import InternNavPrompts

    # The reference is the same model's own generate: under 5.27 such a subclass loads this
    # 4.51-layout checkpoint with its language model left random (as InternVLA-N1's does), so two
    # loads would not even hold the same weights.
    model = InternNavShapedModel.from_pretrained(
        tiny_model_dir, cache_strategy="freqcache", freqcache_config={"alpha_min": 0.0, "alpha_max": 0.0}
    ).eval()
    model.freqcache.reuse_history = False
    assert isinstance(model.model, NavigationCore)
    gen = {"max_new_tokens": 3, "do_sample": False, "output_logits": True, "return_dict_in_generate": True}
    prompts = InternNavPrompts("Walk to the second door.", num_history=3)
    for index in (0, 3, 6, 9):
        messages, images = prompts.step(frames.image(index))
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        inputs = processor(text=[text], images=images, return_tensors="pt")
        expected, got = model.freqcache.stock_generate(**inputs, **gen), model.generate(**inputs, **gen)
        assert torch.equal(got.sequences, expected.sequences)
        assert max((a - b).abs().max().item() for a, b in zip(got.logits, expected.logits, strict=True)) < 1e-5
    assert model.freqcache.last_step.n_prefix_reused > 0


def test_a_block_size_other_than_the_token_size_is_refused(tiny_model_dir):
    # A 56-pixel block would plan a 7x7 grid for a 14x14-token image: reuse would hit wrong tokens.
    with pytest.raises(FreqCacheError, match="block_size=56: one visual token of this model is 28 pixels wide"):
        Qwen2_5_VLForConditionalGeneration.from_pretrained(
            tiny_model_dir, cache_strategy="freqcache", freqcache_config={"block_size": 56}
        )
