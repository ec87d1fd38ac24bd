"""InternNav's System-2 loop with FreqCache: prompts that change every step, and look-down turns.

    python examples/internnav_loop.py [MODEL_DIR]

The prompt of each step is built the way InternNav's evaluator builds it
(`freqcache_hf.prompts.InternNavPrompts`): the task with the instruction, up to 8 history frames
after "These are your historical observations:", a phrase drawn at random ("you can see", "there
is", ...), then the current frame. Every 4th step the model is asked again after "looking down":
the same conversation, its answer, and a new turn with one more image. The model is loaded and
called with InternNav's own arguments; the only change is `cache_strategy="freqcache"`.

Without an argument the embedded tiny random checkpoint stands in for InternVLA-N1 (answers are
noise); the frames are the bundled office walk (freqcache_hf/data/frames), resized to 384x384 as
InternVLA-N1 does.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import torch
import transformers
from PIL import Image
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401  (installs cache_strategy on from_pretrained)
from freqcache_hf.bundled import DEMO_FRAMES
from freqcache_hf.checkpoints import save_tiny_model
from freqcache_hf.prompts import InternNavPrompts

FRAMES = DEMO_FRAMES
INSTRUCTION = "Walk along the corridor, pass the open door and stop at the second door on your left."


def main() -> None:
    model_dir = sys.argv[1] if len(sys.argv) > 1 else save_tiny_model(Path(tempfile.mkdtemp()) / "tiny")
    device = "cuda" if torch.cuda.is_available() else "cpu"
    processor = AutoProcessor.from_pretrained(model_dir)
    dtype = torch.bfloat16 if device == "cuda" else torch.float32
    dtype_keyword = "torch_dtype" if transformers.__version__.startswith("4.") else "dtype"  # renamed in 5.0
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        model_dir,
        **{dtype_keyword: dtype},
        device_map={"": device},
        cache_strategy="freqcache",
    ).eval()

    def ask(messages: list[dict], images: list[Image.Image]) -> str:
        """One System-2 call, as InternNav makes it; prints what FreqCache reused."""
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        inputs = processor(text=[text], images=images, return_tensors="pt").to(model.device)
        output_ids = model.generate(
            **inputs, max_new_tokens=8, do_sample=False, use_cache=True, past_key_values=None,
            return_dict_in_generate=True,
        ).sequences  # fmt: skip
        record = model.freqcache.last_step
        kind = "look-down" if record.follow_up else "step"
        print(f"{record.step:2d} {kind:9} {len(images)} images: reused {record.n_reused:4d}/{record.n_tokens:<4d} "
              f"visual tokens, recomputed {record.n_recomputed:4d}/{record.n_prompt - 1} positions, "
              f"{record.latency_ms['total']:5.0f} ms")  # fmt: skip
        return processor.decode(output_ids[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)

    frames = [Image.open(path).convert("RGB").resize((384, 384)) for path in sorted(FRAMES.glob("*.jpg"))]
    prompts = InternNavPrompts(INSTRUCTION, num_history=8, seed=0)
    model.freqcache.reset()  # a new episode
    for step, frame in enumerate(frames):
        answer = ask(*prompts.step(frame))
        if step % 4 == 3:
            # InternNav looks down after a "↓" answer and asks again; here every 4th step, with
            # the next frame upside down standing in for the downward view.
            view = frames[(step + 1) % len(frames)].transpose(Image.Transpose.FLIP_TOP_BOTTOM)
            ask(*prompts.follow_up(answer, view))


if __name__ == "__main__":
    main()
