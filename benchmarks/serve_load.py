"""``freqcache serve`` under load, on a real server process on loopback, and its memory over a soak.

    python benchmarks/serve_load.py [--robots 8] [--steps 50] [--soak 1000] [--size tiny]

1. Load: ``--robots`` simulated robots, each replaying its own stretch of the office walk (frames
   every 3rd, resized to 224x224, InternNav's prompt with 8 history frames, its own phrase seed),
   ``--steps`` steps each, all at once, against a FreqCache server and then a stock one
   (``--strategy none``) under the same load: client-side p50/p95 latency and throughput side by
   side, as ratios. Then every robot's answers and step records (timings aside) are compared with
   its solo run in this process (the server stopped first, so nothing shares the cores).
2. Soak: ``--soak`` steps in all over the robots against a server whose memory budget is smaller
   than what they would hold (``--budget``), reading ``/metrics`` after every step: the bytes held
   never above the budget, the evictions counted.

Prints one JSON object. Measure with the machine to itself (two cores: nothing else running).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # the loopback client and server process the tests use

from serve_helpers import chat_body, running  # noqa: E402

from freqcache_hf.prompts import InternNavPrompts  # noqa: E402
from freqcache_hf.testing import OfficeWalk, find_office_dir  # noqa: E402

INSTRUCTION = "Walk along the corridor and stop at the second door on the left."
MAX_TOKENS = 8


def robot_steps(walk: OfficeWalk, robot: int, steps: int) -> list[tuple[list, list]]:
    prompts = InternNavPrompts(INSTRUCTION, num_history=8, seed=robot)
    start = robot * (len(walk) // 8)
    return [prompts.step(walk.image((start + 3 * t) % len(walk)).resize((224, 224))) for t in range(steps)]


def drive(server, steps: list[tuple[list, list]], watch: list | None = None) -> list[tuple]:
    """One robot's steps in its own session: (answer, record, seconds) each."""
    session, out = server.new_session(), []
    for messages, images in steps:
        body = chat_body(messages, images, max_tokens=MAX_TOKENS, user=session)
        start = time.perf_counter()
        reply = server.post_json("/v1/chat/completions", body, timeout=600)
        seconds = time.perf_counter() - start
        assert reply.status == 200, reply.body
        data = reply.json()
        out.append((data["choices"][0]["message"]["content"], data["freqcache"]["record"], seconds))
        if watch is not None:
            watch.append(server.metrics()["freqcache_bytes_held"])
    return out


def load(model_dir: Path, log: Path, episodes: list, strategy: str) -> dict:
    with running(model_dir, log, "--strategy", strategy, "--queue-size", str(2 * len(episodes))) as server:
        drive(server, episodes[0][:1])  # warm: one untimed step
        start = time.perf_counter()
        with ThreadPoolExecutor(len(episodes)) as pool:
            runs = list(pool.map(lambda steps: drive(server, steps), episodes))
        wall = time.perf_counter() - start
    seconds = sorted(s for run in runs for _, _, s in run)
    return {
        "runs": runs,
        "steps": len(seconds),
        "wall_s": wall,
        "throughput": len(seconds) / wall,
        "p50_ms": 1000 * statistics.median(seconds),
        "p95_ms": 1000 * seconds[int(0.95 * (len(seconds) - 1))],
    }


def solo_matches(model_dir: Path, episodes: list, runs: list) -> int:
    """Robots whose every answer and record equals its solo in-process run."""
    from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(model_dir, cache_strategy="freqcache").eval()
    processor = AutoProcessor.from_pretrained(model_dir)
    same = 0
    for robot, (steps, run) in enumerate(zip(episodes, runs, strict=True)):
        ok = True
        with model.freqcache.session(f"solo-{robot}"):
            for (messages, images), (answer, record, _) in zip(steps, run, strict=True):
                text = processor.apply_chat_template(messages, add_generation_prompt=True)
                inputs = processor(text=[text], images=images, return_tensors="pt")
                ids = model.generate(**inputs, max_new_tokens=MAX_TOKENS, do_sample=False)
                solo = processor.tokenizer.decode(ids[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)
                mine = json.loads(json.dumps(model.freqcache.last_step.to_dict()))
                ok &= solo == answer and strip(mine) == strip(record)
        same += ok
    return same


def strip(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in ("latency_ms", "session")}


def soak(model_dir: Path, log: Path, episodes: list, budget: str) -> dict:
    held: list[float] = []
    with running(model_dir, log, "--memory-budget", budget, "--queue-size", str(2 * len(episodes))) as server:
        with ThreadPoolExecutor(len(episodes)) as pool:
            list(pool.map(lambda steps: drive(server, steps, held), episodes))
        evictions = server.metrics()["freqcache_evictions_total"]
    return {"steps": len(held), "max_bytes_held": max(held), "evictions": evictions}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--soak", type=int, default=1000)
    parser.add_argument("--budget", default="24MiB")
    parser.add_argument("--size", default="tiny", choices=("tiny", "mini"))
    args = parser.parse_args()
    from freqcache_hf.checkpoints import save_tiny_model

    work = Path(tempfile.mkdtemp())
    model_dir = save_tiny_model(work / "model", size=args.size, seed=0)
    walk = OfficeWalk() if find_office_dir() else OfficeWalk(ROOT / "freqcache_hf" / "data" / "frames")
    episodes = [robot_steps(walk, robot, args.steps) for robot in range(args.robots)]
    cached, stock = (load(model_dir, work / f"{s}.log", episodes, s) for s in ("freqcache", "none"))
    result = {"robots": args.robots, "steps_each": args.steps, "model": args.size}
    for name, arm in (("freqcache", cached), ("none", stock)):
        result[name] = {k: round(v, 2) for k, v in arm.items() if k != "runs"}
    result["ratio"] = {
        "p50": round(stock["p50_ms"] / cached["p50_ms"], 2),
        "p95": round(stock["p95_ms"] / cached["p95_ms"], 2),
        "throughput": round(cached["throughput"] / stock["throughput"], 2),
    }
    result["robots_equal_to_solo"] = f"{solo_matches(model_dir, episodes, cached['runs'])} of {args.robots}"
    soak_steps = max(1, args.soak // args.robots)
    soak_episodes = [robot_steps(walk, robot, soak_steps) for robot in range(args.robots)]
    result["soak"] = {"budget": args.budget, **soak(model_dir, work / "soak.log", soak_episodes, args.budget)}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
