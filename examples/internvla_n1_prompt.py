"""An InternVLA-N1-style System-2 step with FreqCache: instruction, current observation, question.

    python examples/internvla_n1_prompt.py [MODEL_DIR]

InternVLA-N1's model class subclasses `Qwen2_5_VLForConditionalGeneration`, so loading it with
`cache_strategy="freqcache"` works the same way. Frames are resized to 384x384 first, as
InternVLA-N1 does (the processor then makes them 392x392: 14x14 = 196 visual tokens). Without an
argument the embedded tiny random checkpoint stands in for the real one, so answers are noise.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from PIL import Image
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401  (installs cache_strategy on from_pretrained)
from freqcache_hf.bundled import DEMO_FRAMES
from freqcache_hf.checkpoints import save_tiny_model
from freqcache_hf.prompts import navigation_messages

FRAMES = DEMO_FRAMES


def main() -> None:
    model_dir = sys.argv[1] if len(sys.argv) > 1 else save_tiny_model(Path(tempfile.mkdtemp()) / "tiny")
    processor = AutoProcessor.from_pretrained(model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, cache_strategy="freqcache").eval()

    instruction = "Walk along the corridor, pass the open door and stop at the second door on your left."
    text = processor.apply_chat_template(navigation_messages(instruction, "internvla-n1"), add_generation_prompt=True)
    print(text)
    with model.freqcache.session("episode-1"):
        for path in sorted(FRAMES.glob("*.jpg")):
            image = Image.open(path).convert("RGB").resize((384, 384), Image.Resampling.BICUBIC)
            inputs = processor(text=[text], images=[image], return_tensors="pt")
            output = model.generate(**inputs, max_new_tokens=6, do_sample=False)
            answer = processor.decode(output[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)
            step = model.freqcache.last_step
            print(f"{path.name}: reused {step.n_reused}/{step.n_tokens}, prefix reused {step.n_prefix_reused}, "
                  f"recomputed {step.n_recomputed}/{step.n_prompt - 1}, answer {answer!r}")  # fmt: skip


if __name__ == "__main__":
    main()
