"""What the benchmark scripts share: the checkpoint they run and its stock model."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import torch

from freqcache_hf.checkpoints import save_tiny_model


def benchmark_model(model_dir: Path | None, device: torch.device) -> tuple[Path, Any, Any]:
    """The checkpoint folder (``model_dir``, or the ``mini`` random checkpoint built in a temporary
    folder), its processor, and its stock model on ``device`` in eval mode."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    model_dir = model_dir or save_tiny_model(Path(tempfile.mkdtemp()) / "mini", size="mini", seed=0)
    processor = AutoProcessor.from_pretrained(model_dir)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir).to(device).eval()
    return model_dir, processor, model
