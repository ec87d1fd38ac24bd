"""The System-2 cost model (not a test): expected speed-up per device, with and without drafting.

    python benchmarks/cost_model.py [--eval FILE.jsonl --strategy freqcache] [--own-ms 9.1]

    System-2 time = prefill of the recomputed positions + decode passes x a pass's time
                    + FreqCache's own work  (+ the margin check's second step where it fires)

Stock prefills every prompt position, which gives the first answer token, and decodes one
pass for each further token. FreqCache prefills only the positions it recomputes (``N - reuse
x V``: prompt positions less the reused visual tokens) but the last, whose pass gives the first
token: ``n`` passes for ``n`` tokens undrafted (one more than stock), fewer drafting; a verify pass over a few tokens
is costed as one decode token (batch 1 on a GPU is memory-bound: each pass reads the weights
once; ``benchmarks/device_check.py`` measures it). Where the margin check fires (a share of the
decisions) the step is computed again: a second prefill, costed as the whole prompt's (an
upper bound: its exact prefix is reused), and a second decode, drafted from the first answer
(one pass) or undrafted.

Device figures are per-token prefill and decode times published for a device (the Jetson Thor
figures: TensorRT-Edge-LLM's InternVLA-N1 recipe, its PR #193: FP8 1,024 tokens in 90.6 ms,
32.8 ms a token; NVFP4 75.4 ms, 20.3 ms). The loop's inputs default to InternNav's loop at 8
history frames (1,870 prompt positions, 1,764 of them visual at 384x384) and to the judged run's
measurements; ``--eval`` reads reuse, the margin check's share and how often an answer repeats
the previous one from an ``freqcache eval --json`` file. Passes
for an ``--answer-tokens`` answer are estimated from that repeat rate: a repeated answer in one
pass, another in ``1 + n/2`` (its first half drafted right, the rest one at a time). Every
figure it prints is an estimate.
"""

from __future__ import annotations

import argparse
import itertools
import json
from dataclasses import dataclass, replace
from pathlib import Path

# Published per-device figures: (label, ms per prefill token, ms per decode token, source).
DEVICES = (
    ("Jetson Thor, FP8", 90.6 / 1024, 32.8, "TensorRT-Edge-LLM PR #193, InternVLA-N1 recipe"),
    ("Jetson Thor, NVFP4", 75.4 / 1024, 20.3, "TensorRT-Edge-LLM PR #193, InternVLA-N1 recipe"),
)


@dataclass(frozen=True)
class Loop:
    """What one System-2 call holds and what FreqCache measured on it (the defaults: InternNav's
    loop at 8 history frames; reuse, the margin check, repeats and own work of the judged run,
    docs/cost-model.md).

    Attributes:
        positions, visual: prompt positions; of them visual tokens.
        reuse: the share of visual tokens reused.
        fired: the share of decisions the margin check computes again.
        repeat: the share of answers equal to the previous decision's.
        answer_tokens: tokens per answer, the end token included.
        own_ms: FreqCache's own work per call (analysis, checks, bookkeeping).
    """

    positions: int = 1870
    visual: int = 1764
    reuse: float = 0.819
    fired: float = 0.114
    repeat: float = 0.68
    answer_tokens: int = 8
    own_ms: float = 8.6

    def drafted_passes(self) -> float:
        """Expected decode passes for a drafted answer (an estimate, see the module's docstring)."""
        return self.repeat + (1 - self.repeat) * (1 + self.answer_tokens / 2)


def system2_ms(loop: Loop, prefill_ms: float, decode_ms: float, drafting: bool) -> dict[str, float]:
    """Stock's and FreqCache's expected ms per call on one device."""
    stock = loop.positions * prefill_ms + (loop.answer_tokens - 1) * decode_ms  # the prefill gives the first token
    recomputed = loop.positions - loop.reuse * loop.visual
    passes = loop.drafted_passes() if drafting else loop.answer_tokens
    again = loop.positions * prefill_ms + (1 if drafting else loop.answer_tokens - 1) * decode_ms
    ours = recomputed * prefill_ms + passes * decode_ms + loop.own_ms + loop.fired * again
    return {"stock": stock, "freqcache": ours, "speedup": stock / ours, "passes": passes}


def from_eval(path: Path, strategy: str, loop: Loop) -> Loop:
    """``loop`` with reuse, the margin check's share and the repeat rate of ``strategy``'s
    episodes in an eval JSON-lines file."""
    episodes = [r for r in map(json.loads, path.read_text().splitlines()) if r.get("type") == "episode"]
    mine = [r for r in episodes if r["strategy"] == strategy]
    if not mine:
        raise SystemExit(f"error: no episode of strategy {strategy!r} in {path}")
    decisions = sum(r["decisions"] for r in mine)
    answers = [r.get("answers") or [] for r in mine]  # records before the field: the default stays
    repeats = sum(a == b for each in answers for a, b in itertools.pairwise(each))
    pairs = sum(max(0, len(each) - 1) for each in answers)
    return replace(
        loop,
        reuse=sum(r["mean_reuse"] * r["decisions"] for r in mine) / decisions,
        fired=sum(r["margin_fired"] * r["decisions"] for r in mine) / decisions,
        repeat=repeats / pairs if pairs else loop.repeat,
    )


def main(argv: list[str] | None = None) -> None:
    """Print the inputs and each device's expected ms and speed-up, undrafted and drafted."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--eval", type=Path, default=None, help="an `freqcache eval --json` file to read inputs from")
    parser.add_argument("--strategy", default="freqcache")
    parser.add_argument("--answer-tokens", type=int, default=Loop.answer_tokens)
    parser.add_argument("--own-ms", type=float, default=Loop.own_ms)
    parser.add_argument("--fired", type=float, default=None, help="the margin check's share (0: the check off)")
    args = parser.parse_args(argv)
    loop = Loop(answer_tokens=args.answer_tokens, own_ms=args.own_ms)
    if args.eval is not None:
        loop = from_eval(args.eval, args.strategy, loop)
    if args.fired is not None:
        loop = replace(loop, fired=args.fired)
    print(f"inputs: {loop.positions} prompt positions, {loop.visual} visual; reuse {loop.reuse:.3f}; margin check "
          f"fires on {loop.fired:.3f}; answers repeat on {loop.repeat:.2f}; {loop.answer_tokens} answer tokens, "
          f"{loop.drafted_passes():.2f} drafted passes each (estimated); own work {loop.own_ms:.1f} ms")  # fmt: skip
    print("expected ms per System-2 call (estimates):")
    print(f"{'device':<20} {'stock ms':>9} {'no draft ms':>12} {'speed-up':>9} {'drafting ms':>12} {'speed-up':>9}")
    for label, prefill_ms, decode_ms, _ in DEVICES:
        plain, drafted = (system2_ms(loop, prefill_ms, decode_ms, drafting) for drafting in (False, True))
        print(f"{label:<20} {plain['stock']:9.1f} {plain['freqcache']:12.1f} {plain['speedup']:8.2f}x "
              f"{drafted['freqcache']:12.1f} {drafted['speedup']:8.2f}x")  # fmt: skip


if __name__ == "__main__":
    main()
