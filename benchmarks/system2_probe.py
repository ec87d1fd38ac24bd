"""How well System 2 sees: its answer on held-out val views, and where its false sightings come from.

    .venv/bin/python benchmarks/system2_probe.py [--model DIR] [--demos FILE.npz] [--samples 1200]

The views are the noisy expert's on val episodes (training's collection, ``--episodes`` of them,
kept in ``--demos`` when given), each asked about every object of its room. For every sampled
(view, name) the answer's first token (a row or ``none``) is read under the answer's grammar, the
column under teacher forcing on the true row; so "exact" is what greedy decoding would answer.
Printed: for views that show the named object, exact and row accuracy; for views that do not,
the share answered ``none``, split by what else the view shows (nothing, only unrelated objects,
an object of the goal's colour, of its kind, of both); the map head's precision and recall at 0.5.
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np
import torch
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

from freqcache_hf.navsim.policy import answer_token_ids, load_map_head
from freqcache_hf.navsim.sighting import NONE_WORD, sighting_from_map
from freqcache_hf.navsim.training import (
    Batches,
    Demonstrations,
    TrainSettings,
    collect,
    load_demonstrations,
    save_demonstrations,
)
from freqcache_hf.navsim.world import TOKEN_GRID

SHIPPED = Path(__file__).resolve().parents[1] / "freqcache_hf" / "data" / "navsim-policy"
UNSEEN_KINDS = ("nothing", "unrelated only", "same colour", "same kind", "same colour and kind")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=SHIPPED)
    parser.add_argument("--demos", type=Path, default=None, help="Keep (or reuse) the val views in this .npz.")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--samples", type=int, default=1200)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(1)
    demos = val_views(args.demos, args.episodes)
    processor = AutoProcessor.from_pretrained(args.model)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(args.model).eval()
    head = load_map_head(args.model, model.config.get_text_config().hidden_size)
    chosen = np.random.default_rng(args.seed).choice(len(demos.samples), args.samples, replace=False).tolist()
    counts = probe(model, processor, head, demos, chosen)
    report(counts)


def val_views(path: Path | None, episodes: int) -> Demonstrations:
    if path is not None and path.is_file():
        return load_demonstrations(path)
    demos = collect(TrainSettings(episodes=episodes), split="val")
    if path is not None:
        save_demonstrations(demos, path)
    return demos


def relation(name: str, others: set[str]) -> str:
    """What the view shows beside (not) the named object, as ``UNSEEN_KINDS`` names it."""
    colour, kind = name.split()
    same_colour = any(other.split()[0] == colour for other in others)
    same_kind = any(other.split()[1] == kind for other in others)
    if not others:
        return "nothing"
    if same_colour and same_kind:
        return "same colour and kind"
    return "same colour" if same_colour else "same kind" if same_kind else "unrelated only"


@torch.no_grad()
def probe(model, processor, head, demos: Demonstrations, chosen: list[int]) -> collections.Counter:
    ids = answer_token_ids(processor.tokenizer, TOKEN_GRID)
    first_ids = [ids[str(r)] for r in range(TOKEN_GRID[0])] + [ids[NONE_WORD]]
    column_ids = [ids[str(c)] for c in range(TOKEN_GRID[1])]
    in_view = collections.defaultdict(set)  # (episode, view) -> names of the objects it shows
    for k, (episode, view, name) in enumerate(demos.samples):
        if demos.goal_maps[k].any():
            in_view[(episode, view)].add(name)
    batches, counts = Batches(demos, processor), collections.Counter()
    for start in range(0, len(chosen), 32):
        part = chosen[start : start + 32]
        batch = batches.make(part, [False] * len(part))
        outputs = model(**batches.model_inputs(batch), output_hidden_states=True)
        for i, k in enumerate(part):
            answer = (batch["targets"][i] != -100).nonzero()[:, 0]
            first = int(outputs.logits[i, answer[0], first_ids].argmax())
            truth = sighting_from_map(demos.goal_maps[k])
            if truth is None:
                episode, view, name = demos.samples[k]
                kind = relation(name, in_view[(episode, view)] - {name})
                counts[kind] += 1
                counts[kind, "none"] += first == TOKEN_GRID[0]
            else:
                column = int(outputs.logits[i, answer[1], column_ids].argmax())
                counts["seen"] += 1
                counts["seen", "row"] += first == truth[0]
                counts["seen", "exact"] += (first, column) == truth
        rows = torch.arange(len(part))[:, None]
        scores = head(outputs.hidden_states[-1][rows, batch["cell_positions"]]).squeeze(-1) > 0  # sigmoid > 0.5
        goal = batch["goal_maps"].bool()
        counts["tp"] += int((scores & goal).sum())
        counts["fp"] += int((scores & ~goal).sum())
        counts["fn"] += int((~scores & goal).sum())
    return counts


def report(counts: collections.Counter) -> None:
    seen = counts["seen"]
    print(f"views showing the goal: {seen:5d}  exact {counts['seen', 'exact'] / seen:.2f}  "
          f"row {counts['seen', 'row'] / seen:.2f}")  # fmt: skip
    unseen = sum(counts[kind] for kind in UNSEEN_KINDS)
    print(f"views not showing it:   {unseen:5d}  'none' {sum(counts[k, 'none'] for k in UNSEEN_KINDS) / unseen:.2f}")
    for kind in UNSEEN_KINDS:
        if counts[kind]:
            print(f"  beside {kind:22s} {counts[kind]:5d}  'none' {counts[kind, 'none'] / counts[kind]:.2f}")
    precision = counts["tp"] / max(1, counts["tp"] + counts["fp"])
    recall = counts["tp"] / max(1, counts["tp"] + counts["fn"])
    print(f"map head at 0.5: precision {precision:.2f} recall {recall:.2f}")


if __name__ == "__main__":
    main()
