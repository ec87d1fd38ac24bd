"""The device check (not a test): stock vs FreqCache vs FreqCache with answer drafting, on a GPU.

    python benchmarks/device_check.py [--shape 7b|3b|tiny] [--steps 20] [--history 8]
                                      [--max-new-tokens 128] [--out DIR]

A random model of the published Qwen2.5-VL-7B-Instruct (or 3B) sizes, in bf16 on CUDA
(FlashAttention-2 where Transformers finds it usable, else SDPA; float32 on a CPU), on InternNav's
loop: its System-2 prompt (``freqcache_hf.prompts.InternNavPrompts``) with up to ``--history``
history frames, the office walk at 384x384, greedy answers of ``--max-new-tokens`` tokens
(random weights seldom stop early). The first ``--history`` frames fill the history untimed
(no model call), so every timed prompt holds the full history. Three arms run one after the
other on each prompt, on the same weights: stock ``generate``, FreqCache undrafted
(``draft_tokens=0``) and FreqCache with drafting (``draft_tokens`` as given); the margin check is
off (random weights tie on nearly every token). Each arm's time splits in two: before its decode
and its decode. Stock's first part is ``generate`` of one token (vision tower, prefill and the
first token: the prefill gives it), its decode the rest (one pass a further token). FreqCache's
first part is all but its recorded decode (analysis, the vision tower on new images, checks, the
prefill of what it recomputes), its decode a pass per token from the last prompt token's on
(undrafted), fewer drafting; so ms per decode pass compare between the arms.

Prints one line per step and, over steps 1.. (step 0 computes everything in every arm), the
median ms before the decode and of the decode per arm, the decode's ms per pass, mean reuse,
tokens per decode pass and the share of
draft tokens kept, the median speed-up against stock, and how often the drafted answer equals
the undrafted one (exact in float32; in bf16 a verify pass of several tokens may round
differently from one token at a time). With ``--out DIR`` it writes ``device_check.json``.
``--shape tiny`` is the CPU test's (``tests/test_device_check.py``).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import transformers
from transformers import AutoProcessor, Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from transformers.utils import is_flash_attn_2_available

from freqcache_hf import Settings, make_controller
from freqcache_hf.checkpoints import save_tiny_model
from freqcache_hf.models.backends import backend
from freqcache_hf.prompts import InternNavPrompts
from freqcache_hf.testing import OfficeWalk
from freqcache_hf.timing import timed_call

INSTRUCTION = "Walk along the corridor, pass the sofa on your left and stop at the coffee machine in the kitchen."
_VISION = {"depth": 32, "hidden_size": 1280, "intermediate_size": 3420, "num_heads": 16,
           "fullatt_block_indexes": [7, 15, 23, 31], "window_size": 112}  # fmt: skip
_TEXT = {"rope_theta": 1000000.0, "max_position_embeddings": 128000}
# The published configs' sizes (Qwen/Qwen2.5-VL-7B-Instruct, -3B-Instruct); "tiny" for the CPU test.
SHAPES: dict[str, dict[str, Any]] = {
    "7b": {"text": {"hidden_size": 3584, "intermediate_size": 18944, "num_hidden_layers": 28,
                    "num_attention_heads": 28, "num_key_value_heads": 4, "vocab_size": 152064,
                    "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]}, **_TEXT},
           "vision": _VISION},
    "3b": {"text": {"hidden_size": 2048, "intermediate_size": 11008, "num_hidden_layers": 36,
                    "num_attention_heads": 16, "num_key_value_heads": 2, "vocab_size": 151936,
                    "rope_scaling": {"type": "mrope", "mrope_section": [16, 24, 24]}, **_TEXT,
                    "tie_word_embeddings": True},
           "vision": _VISION},
    "tiny": {"text": {}, "vision": {}},
}  # fmt: skip
ARMS = ("stock", "freqcache", "drafting")


@dataclass
class Row:
    """One timed prompt: each arm's wall-clock, ms before its decode and of it, its decode
    passes, and FreqCache's counts (``drafted``, ``accepted``, ``decoded``: the drafting arm's)."""

    step: int
    total_ms: dict[str, float]
    before_decode_ms: dict[str, float]
    decode_ms: dict[str, float]
    reuse: dict[str, float]
    drafted: int
    accepted: int
    passes: dict[str, int]
    decoded: int
    drafted_equals_undrafted: bool
    freqcache_equals_stock: bool


def build_model(shape: str, device: torch.device, dtype: torch.dtype) -> tuple[Any, Path, str]:
    """A random model of ``shape`` on ``device`` (weights initialised there), the folder of its
    processor and config (a tiny checkpoint with Qwen's own token ids, its config resized), and
    the attention implementation."""
    folder = save_tiny_model(Path(tempfile.mkdtemp()) / "shape", size="tiny", qwen_ids=True)
    (folder / "model.safetensors").unlink(missing_ok=True)  # the tiny weights are not used
    config_path = folder / "config.json"
    config = json.loads(config_path.read_text())
    config.update(SHAPES[shape]["text"])
    config["vision_config"].update(SHAPES[shape]["vision"], out_hidden_size=config["hidden_size"])
    config_path.write_text(json.dumps(config, indent=2))
    flash = device.type == "cuda" and is_flash_attn_2_available()
    attention = "flash_attention_2" if flash else "sdpa"
    torch.manual_seed(0)
    with torch.device(device):
        model = Qwen2_5_VLForConditionalGeneration._from_config(
            Qwen2_5_VLConfig.from_pretrained(folder), attn_implementation=attention, **{backend().dtype_keyword: dtype}
        )
    return model.eval(), folder, attention


def run_prompt(arms: dict[str, Any], inputs: Any, generation: dict[str, Any], device: torch.device) -> dict:
    """Stock (whole call, then one token for its prefill), FreqCache undrafted and drafted on one
    prompt: their outputs and timings."""
    model, undrafted, drafting = arms["stock"], arms["freqcache"], arms["drafting"]
    one_token = {**generation, "max_new_tokens": 1}
    stock, stock_ms = timed_call(lambda: model.generate(**inputs, **generation), device)
    _, stock_prefill_ms = timed_call(lambda: model.generate(**inputs, **one_token), device)
    plain, plain_ms = timed_call(lambda: undrafted.generate(**inputs, **generation), device)
    drafted, drafted_ms = timed_call(lambda: drafting.generate(**inputs, **generation), device)
    return {"outputs": (stock, plain, drafted), "total": (stock_ms, plain_ms, drafted_ms),
            "stock_prefill": stock_prefill_ms, "records": (undrafted.last_step, drafting.last_step)}  # fmt: skip


def row_of(step: int, ran: dict, prompt_length: int) -> Row:
    """The figures of one prompt's three calls (``run_prompt``'s result)."""
    stock, plain, drafted = (out[0, prompt_length:] for out in ran["outputs"])
    records = dict(zip(ARMS[1:], ran["records"], strict=True))
    total = dict(zip(ARMS, ran["total"], strict=True))
    decode = {"stock": total["stock"] - ran["stock_prefill"],
              **{arm: record.latency_ms["decode"] for arm, record in records.items()}}  # fmt: skip
    before = {arm: total[arm] - decode[arm] for arm in ARMS}
    passes = {"stock": max(0, len(stock) - 1), **{arm: record.decode_passes for arm, record in records.items()}}
    drafting = records["drafting"]
    return Row(step, total, before, decode, {arm: record.reuse_ratio for arm, record in records.items()},
               drafting.n_drafted, drafting.n_accepted, passes, drafting.n_decoded, torch.equal(plain, drafted),
               plain.shape == stock.shape and torch.equal(plain, stock))  # fmt: skip


def summarise(rows: list[Row]) -> dict[str, Any]:
    """Over the rows: medians of each arm's ms, means of reuse, the decode's counts, agreement."""
    median = statistics.median
    summary: dict[str, Any] = {"steps": len(rows)}
    for arm in ARMS:
        passes = sum(r.passes[arm] for r in rows)
        summary[arm] = {"total_ms": median(r.total_ms[arm] for r in rows),
                        "before_decode_ms": median(r.before_decode_ms[arm] for r in rows),
                        "decode_ms": median(r.decode_ms[arm] for r in rows),
                        "ms_per_pass": sum(r.decode_ms[arm] for r in rows) / passes if passes else None}  # fmt: skip
        if arm != "stock":
            summary[arm]["reuse"] = statistics.mean(r.reuse[arm] for r in rows)
            summary[arm]["speedup"] = median(r.total_ms["stock"] / r.total_ms[arm] for r in rows)
    drafted = sum(r.drafted for r in rows)
    summary["drafting"].update(
        tokens_per_pass=sum(r.decoded for r in rows) / max(1, sum(r.passes["drafting"] for r in rows)),
        accepted_share=sum(r.accepted for r in rows) / drafted if drafted else None,
    )
    summary["drafted_equals_undrafted"] = sum(r.drafted_equals_undrafted for r in rows) / len(rows)
    summary["freqcache_equals_stock"] = sum(r.freqcache_equals_stock for r in rows) / len(rows)
    return summary


def print_summary(summary: dict[str, Any]) -> None:
    """The summary's table (medians over the prompts) and the drafting line."""
    print(f"\nover steps 1.. ({summary['steps']} prompts), medians; ms/pass: decode ms over the decode's passes:")
    columns = (("total ms", 9), ("before decode", 13), ("decode", 8), ("ms/pass", 8), ("reuse", 6), ("speed-up", 8))
    print(f"  {'arm':<10} " + " ".join(f"{name:>{width}}" for name, width in columns))
    for arm in ARMS:
        figures = summary[arm]
        reuse = "-" if arm == "stock" else f"{figures['reuse']:.3f}"
        speedup = "-" if arm == "stock" else f"{figures['speedup']:.2f}x"
        per_pass = "-" if figures["ms_per_pass"] is None else f"{figures['ms_per_pass']:.1f}"
        print(f"  {arm:<10} {figures['total_ms']:9.1f} {figures['before_decode_ms']:13.1f} {figures['decode_ms']:8.1f} "
              f"{per_pass:>8} {reuse:>6} {speedup:>8}")  # fmt: skip
    drafting = summary["drafting"]
    share = drafting["accepted_share"]
    print(f"  drafting: {drafting['tokens_per_pass']:.2f} tokens decoded per pass, "
          f"{'no drafts' if share is None else f'{share:.2f} of draft tokens kept'}; drafted answer = undrafted "
          f"on {summary['drafted_equals_undrafted']:.2f} of prompts; FreqCache = stock on "
          f"{summary['freqcache_equals_stock']:.2f}")  # fmt: skip


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line's options (``--help``)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--shape", choices=sorted(SHAPES), default="7b")
    parser.add_argument("--steps", type=int, default=20, help="timed prompts, each with the full history")
    parser.add_argument("--history", type=int, default=8)
    parser.add_argument("--stride", type=int, default=3, help="every stride-th frame of the office walk")
    parser.add_argument("--max-new-tokens", type=int, default=128)
    parser.add_argument("--draft-tokens", type=int, default=8, help="the drafting arm's longest draft")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", type=Path, default=None)
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Build the model, run the three arms on every prompt, print and return the figures."""
    args = parse_args(argv)
    device = torch.device(args.device)
    dtype = torch.bfloat16 if device.type == "cuda" else torch.float32
    model, folder, attention = build_model(args.shape, device, dtype)
    processor = AutoProcessor.from_pretrained(folder)
    off = {"min_answer_margin": None}  # random weights tie on nearly every token
    arms = {"stock": model,
            "freqcache": make_controller(model, Settings.parse("freqcache", {**off, "draft_tokens": 0}), folder),
            "drafting": make_controller(model, Settings.parse("freqcache", {**off, "draft_tokens": args.draft_tokens}),
                                        folder)}  # fmt: skip
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or platform.machine()
    machine = {"device": name,
               "shape": args.shape, "dtype": str(dtype), "attention": attention, "torch": torch.__version__,
               "transformers": transformers.__version__,
               "parameters": sum(p.numel() for p in model.parameters())}  # fmt: skip
    print(" ".join(f"{k}={v}" for k, v in machine.items()))
    walk = OfficeWalk()
    prompts = InternNavPrompts(INSTRUCTION, num_history=args.history, seed=0)
    frames = [walk.image(i * args.stride % len(walk), size=(384, 384)) for i in range(args.history + args.steps)]
    for frame in frames[: args.history]:
        prompts.step(frame)  # fills the history; no call
    generation = {"max_new_tokens": args.max_new_tokens, "do_sample": False}
    rows = timed_steps(arms, processor, prompts, frames[args.history :], (generation, device))
    summary = summarise(rows[1:] or rows)
    print_summary(summary)
    result = {"machine": machine, "args": {k: str(v) for k, v in vars(args).items()}, "summary": summary,
              "rows": [asdict(r) for r in rows]}  # fmt: skip
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "device_check.json").write_text(json.dumps(result, indent=2))
    return result


def timed_steps(arms: dict[str, Any], processor: Any, prompts: InternNavPrompts, frames: list,
                call: tuple[dict[str, Any], torch.device]) -> list[Row]:  # fmt: skip
    """Every arm on each frame's prompt, one line printed per step."""
    generation, device = call
    rows = []
    print(f"{'step':>4} {'reused':>6} {'stock ms':>9} {'fc ms':>8} {'draft ms':>8} {'kept/drafted':>12} {'passes':>6}")
    for step, frame in enumerate(frames):
        messages, images = prompts.step(frame)
        text = processor.apply_chat_template(messages, add_generation_prompt=True)
        inputs = processor(text=[text], images=images, return_tensors="pt").to(device)
        row = row_of(step, run_prompt(arms, inputs, generation, device), inputs["input_ids"].shape[1])
        rows.append(row)
        kept = f"{row.accepted}/{row.drafted}"
        print(f"{step:>4} {row.reuse['freqcache']:6.3f} {row.total_ms['stock']:9.1f} {row.total_ms['freqcache']:8.1f} "
              f"{row.total_ms['drafting']:8.1f} {kept:>12} {row.passes['drafting']:>6}", flush=True)  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
