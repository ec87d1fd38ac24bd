"""Quick start: FreqCache in an existing per-step navigation loop.

    python examples/quickstart.py [MODEL_DIR]

Without an argument it builds the embedded `tiny` random Qwen2.5-VL checkpoint (no network) and
walks the 12 bundled frames of a real office walk (freqcache_hf/data/frames, every 3rd frame of it). The
loop is the one a VLN evaluation already has: build the prompt, call `model.generate`, read the
answer. The only change is `cache_strategy="freqcache"` in `from_pretrained`;
`model.freqcache.last_step` tells what was reused.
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

FRAMES = DEMO_FRAMES


def main() -> None:
    model_dir = sys.argv[1] if len(sys.argv) > 1 else save_tiny_model(Path(tempfile.mkdtemp()) / "tiny")
    processor = AutoProcessor.from_pretrained(model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, cache_strategy="freqcache").eval()

    instruction = "Walk along the corridor and stop at the second door on your left."
    for step, path in enumerate(sorted(FRAMES.glob("*.jpg"))):
        # The robot's current camera frame (392x392: 14x14 visual tokens).
        image = Image.open(path).convert("RGB").resize((392, 392), Image.Resampling.BICUBIC)
        messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": instruction}]}]
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        inputs = processor(text=[text], images=[image], return_tensors="pt")
        output = model.generate(**inputs, max_new_tokens=4, do_sample=False)
        answer = processor.decode(output[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)

        record = model.freqcache.last_step
        print(
            f"step {step:2d}: reused {record.n_reused:3d}/{record.n_tokens} visual tokens, "
            f"recomputed {record.n_recomputed:3d} of {record.n_prompt - 1} prompt positions, "
            f"shift {record.shift}, flushed {record.flushed}, {record.latency_ms['total']:.0f} ms, "
            f"answer {answer!r}"
        )


if __name__ == "__main__":
    main()
