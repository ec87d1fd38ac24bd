"""One paired table from several ``freqcache eval --json`` runs on disjoint episodes (not a test).

    .venv/bin/python benchmarks/merge_eval.py A.jsonl B.jsonl [...] [--strategies none,freqcache]
        [--json OUT] [--out DIR]

A long comparison can run as pieces: ``--seed 0 --episodes 60`` with every arm, then ``--seed 60
--episodes 140`` with fewer. Each arm drives its own episode from the episode's seed alone, so an
episode's record does not depend on which other arms ran beside it, and the pieces' records sum
up as one run's would (``freqcache_nav.evaluate.summarise``: ΔSR's paired interval, McNemar's p,
agreement, reuse, speed-up, stages). The strategies kept are those given (default: the arms
every piece ran); an episode run twice for one arm, pieces from other splits, levels or history
settings, or an arm missing an episode are refused. ``--out DIR`` draws eval.png as eval does.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from freqcache_cli.evaluate import EvalOptions, print_table
from freqcache_nav.evaluate import NO_STRATEGY, summarise
from freqcache_nav.figures import eval_figure


def episodes_of(path: Path) -> list[dict[str, Any]]:
    return [row for line in path.read_text().splitlines() if (row := json.loads(line))["type"] == "episode"]


def merged(pieces: list[list[dict[str, Any]]], names: list[str]) -> list[dict[str, Any]]:
    """The episode records of ``names`` from every piece, each (episode, strategy) once, every
    arm on the same episodes."""
    records = [r for piece in pieces for r in piece if r["strategy"] in names]
    settings = {(r["split"], r["level"], r["history"]) for r in records}
    if len(settings) != 1:
        sys.exit(f"error: the pieces differ in split, level or history: {sorted(settings)}")
    seen = [(r["index"], r["strategy"]) for r in records]
    if len(seen) != len(set(seen)):
        sys.exit("error: an episode appears twice for one strategy: the pieces overlap")
    indices = {name: {r["index"] for r in records if r["strategy"] == name} for name in names}
    if any(indices[name] != indices[NO_STRATEGY] for name in names):
        sys.exit("error: the strategies did not all run the same episodes")
    order = {name: k for k, name in enumerate(names)}
    return sorted(records, key=lambda r: (r["index"], order[r["strategy"]]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("pieces", type=Path, nargs="+")
    parser.add_argument("--strategies", default=None, help="arms to keep, none first (default: those all pieces ran)")
    parser.add_argument("--json", type=Path, default=None, help="write the merged episode and summary records here")
    parser.add_argument("--out", type=Path, default=None, help="folder for eval.png")
    args = parser.parse_args()
    pieces = [episodes_of(path) for path in args.pieces]
    if args.strategies is None:
        ran = [list(dict.fromkeys(r["strategy"] for r in piece)) for piece in pieces]
        names = [name for name in ran[0] if all(name in other for other in ran[1:])]
    else:
        names = [NO_STRATEGY, *(name for name in args.strategies.split(",") if name != NO_STRATEGY)]
    records = merged(pieces, names)
    summaries = summarise(records, names)
    first = records[0]
    indices = sorted({r["index"] for r in records})
    options = EvalOptions(episodes=len(indices), split=first["split"], seed=indices[0], level=first["level"],
                          history=first["history"], strategies=names[1:])  # fmt: skip
    print_table(summaries, options)
    if args.json is not None:
        args.json.write_text("".join(json.dumps(row) + "\n" for row in [*records, *summaries]))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        eval_figure(summaries).save(args.out / "eval.png")


if __name__ == "__main__":
    main()
