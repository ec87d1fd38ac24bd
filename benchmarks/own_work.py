"""FreqCache's own work, function by function (not a test): where a step's analysis, checks and
bookkeeping go.

    python benchmarks/own_work.py [--model DIR] [--episodes 3] [--split val] [--seed 5000]
                                  [--history 8] [--max-steps 120] [--repeats 2]

Two passes, one torch thread. First the policy drives ``--episodes`` episodes through FreqCache's
arm (``freqcache_nav.evaluate``'s loop, the prompts ``freqcache eval`` asks), and every prompt
the arm asks is kept. Then those prompts run again in order (a fresh session per episode)
through a new controller, ``--repeats`` times, with a timer around each of FreqCache's own
functions: ms per step of each beside the step's sections (the records' ``latency_ms``), and
own work (``analysis`` + ``checks`` + ``other``) as a share of the step. The second pass does
the loop's work without the simulator or the stock answer beside each step, so its shares
are the loop's; its milliseconds depend on the machine's state, so compare within one run.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import importlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch

# (module, owner class or None, function, label): FreqCache's own work, in a step's order.
TIMED = (
    ("freqcache_hf.step.planner", None, "image_keys", "image keys"),
    ("freqcache_hf.models.adapter", "ModelAdapter", "rope_index", "M-RoPE positions"),
    ("freqcache_hf.models.adapter", "ModelAdapter", "frame", "current frame"),
    ("freqcache_hf.step.planner", "Planner", "_match", "prompt matching"),
    ("freqcache_hf.step.planner", "Planner", "_plan_current", "the strategy's plan"),
    ("freqcache_hf.selection.freqcache", "FreqCacheStrategy", "prepare", "  of it: prepare"),
    ("freqcache_hf.selection.freqcache", None, "analyze", "  of it: analyze"),
    ("freqcache_hf.step.planner", None, "sourced", "positions' sources"),
    ("freqcache_hf.models.qwen2_5_vl", None, "margin_verdict", "margin verdict"),
    ("freqcache_hf.models.qwen2_5_vl", None, "commit", "commit"),
    ("freqcache_hf.models.qwen2_5_vl", None, "step_record", "step record"),
)
SECTIONS = ("analysis", "vision", "checks", "prefill", "decode")


def comparable(record: Any) -> dict[str, Any]:
    return {k: v for k, v in record.to_dict().items() if k not in ("latency_ms", "session")}


def captured_prompts(args: argparse.Namespace, model_dir: Path) -> tuple[list[list[dict]], list[dict]]:
    """Each episode's prompts as FreqCache's arm asked them in the loop (tensors, cloned), and
    the step records the arm made of them."""
    from freqcache_hf.config import Settings
    from freqcache_nav.evaluate import EvalRun, load, run_strategy_episode
    from freqcache_nav.policy import policy_prompt

    prompt, _ = policy_prompt(model_dir)
    arms = {"none": None, "freqcache": Settings.parse("freqcache", {})}
    run = EvalRun(model_dir, arms, args.split, args.seed, args.episodes, max_steps=args.max_steps, prompt=prompt,
                  history=args.history)  # fmt: skip
    loaded = load(run)
    controller = loaded.controllers["freqcache"]
    generate, asked, records = controller.generate, [], []

    def keeping(**inputs: Any) -> Any:
        asked[-1].append({k: v.clone() for k, v in inputs.items() if isinstance(v, torch.Tensor)})
        output = generate(**inputs)
        records.append(comparable(controller.last_step))
        return output

    controller.generate = keeping
    with torch.no_grad():
        for index in range(args.seed, args.seed + args.episodes):
            asked.append([])
            run_strategy_episode(loaded, "freqcache", index, run)
    return asked, records


@contextlib.contextmanager
def timers(spent: dict[str, float]) -> Iterator[None]:
    """Every function of ``TIMED`` adds its seconds to ``spent[label]`` (put back after)."""
    patched = []
    for module_name, owner_name, name, label in TIMED:
        owner = importlib.import_module(module_name)
        owner = getattr(owner, owner_name) if owner_name else owner
        original = owner.__dict__[name] if owner_name else getattr(owner, name)

        def timed(*args: Any, _original: Any = original, _label: str = label, **kwargs: Any) -> Any:
            begin = time.perf_counter()
            try:
                return _original(*args, **kwargs)
            finally:
                spent[_label] += time.perf_counter() - begin

        setattr(owner, name, timed)
        patched.append((owner, name, original))
    try:
        yield
    finally:
        for owner, name, original in patched:
            setattr(owner, name, original)


def replayed(model_dir: Path, episodes: list[list[dict]], history: int) -> tuple[dict[str, float], list[dict]]:
    """Seconds per section and per timed function over the prompts, in fresh sessions, and the
    step records."""
    from transformers import AutoModelForImageTextToText, AutoProcessor

    from freqcache_hf import Settings, make_controller
    from freqcache_nav.policy import System2, policy_prompt

    model = AutoModelForImageTextToText.from_pretrained(model_dir).eval()
    processor = AutoProcessor.from_pretrained(model_dir)
    controller = make_controller(model, Settings.parse("freqcache", {}), model_dir)
    system2 = System2(model, processor, prompt=policy_prompt(model_dir)[0], history=history)
    spent: dict[str, float] = collections.defaultdict(float)
    records = []
    with timers(spent), torch.no_grad():
        for k, prompts in enumerate(episodes):
            with controller.session(f"episode-{k}"):
                for inputs in prompts:
                    system2.answer(controller.generate, inputs)
                    records.append(comparable(controller.last_step))
                    for name, ms in controller.last_step.latency_ms.items():
                        spent[name] += ms / 1e3
    return spent, records


def report(spent: dict[str, float], steps: int, same: bool) -> dict[str, float]:
    """Print ms per step by section and by timed function; return them (with ``other``, ``own``)."""
    ms = {name: seconds / steps * 1e3 for name, seconds in spent.items()}
    ms["other"] = ms["total"] - sum(ms[name] for name in SECTIONS)
    ms["own"] = ms["analysis"] + ms["checks"] + ms["other"]
    print(f"{steps} steps (records equal the loop's: {'yes' if same else 'NO'}), ms per step: "
          f"step {ms['total']:.2f}, own work {ms['own']:.2f} ({ms['own'] / ms['total']:.1%})")  # fmt: skip
    for name in (*SECTIONS, "other"):
        print(f"  {name:22s} {ms[name]:7.2f}")
    for *_, label in TIMED:
        print(f"    {label:20s} {ms[label]:7.2f}")
    return ms


def main(argv: list[str] | None = None) -> list[dict[str, float]]:
    from freqcache_nav.bundled import DEFAULT_POLICY

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", type=Path, default=None, help="policy checkpoint (default: the shipped one)")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--split", default="val")
    parser.add_argument("--seed", type=int, default=5000)
    parser.add_argument("--history", type=int, default=8)
    parser.add_argument("--max-steps", type=int, default=120)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args(argv)
    model_dir, threads = args.model or DEFAULT_POLICY, torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        episodes, loop_records = captured_prompts(args, model_dir)
        steps = sum(len(prompts) for prompts in episodes)
        results = []
        for _ in range(args.repeats):
            spent, records = replayed(model_dir, episodes, args.history)
            results.append({**report(spent, steps, records == loop_records), "same": float(records == loop_records)})
    finally:
        torch.set_num_threads(threads)
    return results


if __name__ == "__main__":
    main()
