"""Step records and tokens on a fixed set of System-2 loops, written once and compared later: the
check that a change to the step's code (not to what it decides) leaves every step as it was.

    python benchmarks/equal_records.py --out before.json        # on the code before the change
    python benchmarks/equal_records.py --compare before.json    # after it: exit 1 on a difference
    python benchmarks/equal_records.py --compare before.json --new-fields n_drafted,n_accepted
                                        # record fields the change adds: left out of the comparison
    python benchmarks/equal_records.py --compare before.json --set draft_tokens=0   # on every loop

The loops, on the tiny random model built in code and the bundled office frames, each 8 steps of
InternNav's prompt with up to 8 history frames (a look-down follow-up turn after step 3):
``freqcache``, ``freqcache-paper`` and ``visual``; the store on and off at 3 history frames
(some of them then come from the store); the margin check firing on some
steps and not on others (a logits processor sets each answer's margin), with ``now`` and
``next``; the blend; the depth bound restarting the prompt; sampling; InternVLA-N1's latent pass
from the cache. Every record is compared but its latencies (floats to 1e-5 relative), every
answer token exactly, the latent pass's hidden states to 1e-5.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch
from transformers import AutoProcessor, LogitsProcessorList, Qwen2_5_VLForConditionalGeneration

import freqcache_hf  # noqa: F401
from freqcache_hf.bundled import DEMO_FRAMES
from freqcache_hf.prompts import InternNavPrompts
from freqcache_hf.testing import OfficeWalk, SetTheMargin, save_tiny_model
from freqcache_hf.testing.internvla import InternVLAN1Shaped, save_tiny_internvla

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
STEPS, FOLLOW_UP_AFTER = 8, 3
MARGINS = (0.05, 1.0, 1.0, 0.05, 0.05, 1.0, 0.05, 1.0)  # per step: below 0.15 fires the check

# name: (strategy, settings, options)
LOOPS: dict[str, tuple[str, dict[str, Any], dict[str, Any]]] = {
    "freqcache": ("freqcache", {}, {}),
    "freqcache-paper": ("freqcache-paper", {}, {}),
    "visual": ("visual", {}, {}),
    "store-h3": ("freqcache", {}, {"history": 3}),  # 3 of up to 7 earlier frames: some from the store
    "store-off-h3": ("freqcache", {"max_bytes": 0}, {"history": 3}),
    "margin-now": ("freqcache", {"min_answer_margin": 0.15}, {"margins": True}),
    "margin-next": ("freqcache", {"min_answer_margin": 0.15, "margin_action": "next"}, {"margins": True}),
    "blend": ("freqcache", {"blend_share": 0.3}, {}),
    "depth-prompt": ("freqcache", {"max_depth": 2, "depth_action": "prompt"}, {}),
    "sampled": ("freqcache", {}, {"sample": True}),
    "latent-pass": ("freqcache", {}, {"latents": True}),
}


def step_inputs(processor: Any, messages: list[dict], images: list[Any]) -> Any:
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    return processor(text=[text], images=images, return_tensors="pt")


def one_call(model: Any, inputs: Any, options: dict[str, Any], step: int) -> dict[str, Any]:
    """One generate (and latent pass): the step record but its times, the answer's tokens."""
    kwargs: dict[str, Any] = {"max_new_tokens": 3, "do_sample": bool(options.get("sample"))}
    if options.get("margins"):
        kwargs["logits_processor"] = LogitsProcessorList([SetTheMargin(MARGINS[step % len(MARGINS)])])
    if options.get("sample"):
        torch.manual_seed(step)
    output = model.generate(**inputs, **kwargs)
    record = model.freqcache.last_step.to_dict()
    record.pop("latency_ms")
    result = {"record": record, "tokens": output[0, inputs["input_ids"].shape[1] :].tolist()}
    if options.get("latents"):
        latents = model.generate_latents(output, inputs["pixel_values"], inputs["image_grid_thw"])
        result["latents"] = [round(float(v), 6) for v in latents.flatten()]
    return result


def run_loop(model_dir: Path, name: str, extra: dict[str, Any]) -> list[dict[str, Any]]:
    strategy, settings, options = LOOPS[name]
    settings = {**settings, **extra}
    cls = InternVLAN1Shaped if options.get("latents") else Qwen2_5_VLForConditionalGeneration
    model = cls.from_pretrained(model_dir, cache_strategy=strategy, freqcache_config=settings or None).eval()
    processor = AutoProcessor.from_pretrained(model_dir)
    frames = OfficeWalk(DEMO_FRAMES)
    prompts = InternNavPrompts(INSTRUCTION, num_history=options.get("history", 8), seed=0)
    calls = []
    for step in range(STEPS):
        inputs = step_inputs(processor, *prompts.step(frames.image(3 * step)))
        calls.append(one_call(model, inputs, options, step))
        if step == FOLLOW_UP_AFTER:  # a look-down turn: the last prompt, its answer and one more view
            answer = processor.decode(calls[-1]["tokens"], skip_special_tokens=True)
            inputs = step_inputs(processor, *prompts.follow_up(answer, frames.image(3 * step + 3)))
            calls.append(one_call(model, inputs, options, step))
    return calls


def capture(extra: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    torch.set_num_threads(1)  # the same arithmetic in every run
    work = Path(tempfile.mkdtemp())
    plain, internvla = save_tiny_model(work / "tiny"), save_tiny_internvla(work / "internvla")
    with torch.no_grad():
        return {name: run_loop(internvla if LOOPS[name][2].get("latents") else plain, name, extra) for name in LOOPS}


def differences(before: Any, after: Any, where: str = "") -> list[str]:
    """Where two captures differ (floats to 1e-5 relative, everything else exactly)."""
    if isinstance(before, float) and isinstance(after, float | int):
        same = math.isclose(before, after, rel_tol=1e-5, abs_tol=1e-6) or (math.isinf(before) and before == after)
        return [] if same else [f"{where}: {before} -> {after}"]
    if isinstance(before, dict) and isinstance(after, dict):
        if before.keys() != after.keys():
            return [f"{where}: keys {sorted(before.keys() ^ after.keys())}"]
        return [d for key in before for d in differences(before[key], after[key], f"{where}.{key}")]
    if isinstance(before, list) and isinstance(after, list):
        if len(before) != len(after):
            return [f"{where}: {len(before)} -> {len(after)} items"]
        return [
            d for k, (b, a) in enumerate(zip(before, after, strict=True)) for d in differences(b, a, f"{where}[{k}]")
        ]
    return [] if before == after else [f"{where}: {before!r} -> {after!r}"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    group = parser.add_mutually_exclusive_group(required=True)
    group.add_argument("--out", type=Path, help="write the records here")
    group.add_argument("--compare", type=Path, help="compare with records written before")
    parser.add_argument("--new-fields", default="", help="comma-separated record fields the change adds")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=INT", help="a setting for every loop")
    args = parser.parse_args()
    records = capture({key: int(value) for key, value in (item.split("=", 1) for item in args.set)})
    new_fields = [name for name in args.new_fields.split(",") if name]
    if new_fields:
        print(" ".join(f"{name}={sum(c['record'][name] for calls in records.values() for c in calls)}"
                       for name in new_fields), "(summed over the calls; left out of the comparison)")  # fmt: skip
        for calls in records.values():
            for call in calls:
                for name in new_fields:
                    call["record"].pop(name)
    if args.out is not None:
        args.out.write_text(json.dumps(records, indent=1))
        print(f"{sum(map(len, records.values()))} calls in {len(records)} loops written to {args.out}")
        return 0
    found = differences(json.loads(args.compare.read_text()), json.loads(json.dumps(records)))
    for line in found[:40]:
        print(line)
    calls = sum(map(len, records.values()))
    print(f"{calls} calls in {len(records)} loops: " + (f"{len(found)} differences" if found else "all equal"))
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
