"""How well System 2 sees: its answer on held-out val views, and where its false sightings come from.

    .venv/bin/python benchmarks/system2_probe.py [--model DIR] [--demos FILE.npz] [--samples 1200]
        [--history N]

The views are the noisy expert's on val episodes (training's collection, ``--episodes`` of them,
kept in ``--demos`` when given), each asked about every object of its room. For every sampled
(view, name) the answer's first token (a row or ``none``) is read under the answer's grammar, the
column under teacher forcing on the true row; so "exact" is what greedy decoding would answer.
Printed: for views that show the named object, exact and row accuracy; for views that do not,
the share answered ``none``, split by what else the view shows (nothing, only unrelated objects,
an object of the goal's colour, of its kind, of both), with the AUC of "a cell" against ``none``
(the first token's log-odds) between views that show the goal and each kind of view that does
not, which says how well it tells them apart whatever its leaning to ``none``; the map head's
precision and recall at 0.5; and how much of an object's colour and kind a linear probe reads
from the vision tower's merged tokens (the language model's input at the image; tokens showing
exactly one object; fitted on even val episodes, scored on odd ones, beside the majority class's
share). The prompt is the one the policy was trained on (``policy_prompt``), with ``--history``
history views before the current one (default: the most it was trained with), sampled as
InternNav samples them.
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import numpy as np
import torch
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

from freqcache_nav.policy import answer_token_ids, load_map_head, policy_prompt
from freqcache_nav.sighting import NONE_WORD, sighting_from_map
from freqcache_nav.task import colour_and_kind
from freqcache_nav.training import (
    Batches,
    Demonstrations,
    TrainSettings,
    collect,
    load_demonstrations,
    save_demonstrations,
    view_maps,
)
from freqcache_nav.world import TOKEN_GRID

SHIPPED = Path(__file__).resolve().parents[1] / "freqcache_nav" / "data" / "policy"
UNSEEN_KINDS = ("nothing", "unrelated only", "same colour", "same kind", "same colour and kind")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--model", type=Path, default=SHIPPED)
    parser.add_argument("--demos", type=Path, default=None, help="Keep (or reuse) the val views in this .npz.")
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--samples", type=int, default=1200)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--history", type=int, default=None, help="History views (default: the most trained).")
    args = parser.parse_args()
    prompt, most = policy_prompt(args.model)
    history = most if args.history is None else args.history
    if not 0 <= history <= most:
        parser.error(f"--history {history}: the policy at {args.model} was trained with 0 to {most}")
    torch.set_num_threads(1)
    demos = val_views(args.demos, args.episodes)
    processor = AutoProcessor.from_pretrained(args.model)
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(args.model).eval()
    head = load_map_head(args.model, model.config.get_text_config().hidden_size)
    chosen = np.random.default_rng(args.seed).choice(len(demos.samples), args.samples, replace=False).tolist()
    batches = Batches(demos, processor, prompt)
    counts = probe(model, head, batches, chosen, history)
    report(counts)
    print(f"(prompt {prompt}, {history} history views)")
    for attribute, (accuracy, majority) in token_decodability(model, batches, chosen).items():
        print(f"{attribute} from one vision token: linear probe {accuracy:.2f} (majority class {majority:.2f})")


def val_views(path: Path | None, episodes: int) -> Demonstrations:
    if path is not None and path.is_file():
        return load_demonstrations(path)
    demos = collect(TrainSettings(episodes=episodes), split="val")
    if path is not None:
        save_demonstrations(demos, path)
    return demos


def relation(name: str, others: set[str]) -> str:
    """What the view shows beside (not) the named object, as ``UNSEEN_KINDS`` names it."""
    colour, kind = colour_and_kind(name)
    same_colour = any(colour_and_kind(other)[0] == colour for other in others)
    same_kind = any(colour_and_kind(other)[1] == kind for other in others)
    if not others:
        return "nothing"
    if same_colour and same_kind:
        return "same colour and kind"
    return "same colour" if same_colour else "same kind" if same_kind else "unrelated only"


@torch.no_grad()
def probe(model, head, batches: Batches, chosen: list[int], history: int) -> collections.Counter:
    demos = batches.demos
    ids = answer_token_ids(batches.tokenizer, TOKEN_GRID)
    first_ids = [ids[str(r)] for r in range(TOKEN_GRID[0])] + [ids[NONE_WORD]]
    column_ids = [ids[str(c)] for c in range(TOKEN_GRID[1])]
    in_view = {
        view: {name for name, goal_map in maps.items() if goal_map.any()} for view, maps in view_maps(demos).items()
    }
    counts, scores_by = collections.Counter(), collections.defaultdict(list)
    for start in range(0, len(chosen), 32):
        part = chosen[start : start + 32]
        batch = batches.make(part, [False] * len(part), [(history, start + i) for i in range(len(part))])
        outputs = model(**batches.model_inputs(batch), output_hidden_states=True)
        for i, k in enumerate(part):
            answer = (batch["targets"][i] != -100).nonzero()[:, 0]
            logits = outputs.logits[i, answer[0], first_ids]
            first = int(logits.argmax())
            truth = sighting_from_map(demos.goal_maps[k])
            log_odds = float(torch.logsumexp(logits[:-1], 0) - logits[-1])  # a cell against none
            if truth is None:
                episode, view, name = demos.samples[k]
                kind = relation(name, in_view[(episode, view)] - {name})
                counts[kind] += 1
                counts[kind, "none"] += first == TOKEN_GRID[0]
                scores_by[kind].append(log_odds)
            else:
                scores_by["seen"].append(log_odds)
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
    for kind in UNSEEN_KINDS:
        counts[kind, "auc"] = auc(scores_by["seen"], scores_by[kind])
    return counts


def auc(positives: list[float], negatives: list[float]) -> float:
    """P(a positive scores above a negative), ties counting half."""
    if not positives or not negatives:
        return float("nan")
    pos, neg = np.array(positives)[:, None], np.array(negatives)[None, :]
    return float((pos > neg).mean() + 0.5 * (pos == neg).mean())


@torch.no_grad()
def vision_tokens(model, batches: Batches, chosen: list[int]) -> tuple[torch.Tensor, list[str], list[int]]:
    """The merged vision token of every cell that shows exactly one object, its name and episode
    (the language model's input at the image: the same under any prompt)."""
    demos = batches.demos
    maps = view_maps(demos)
    features, names, episodes = [], [], []
    views = sorted({demos.samples[k][:2] for k in chosen})
    first = {}
    for k, sample in enumerate(demos.samples):
        first.setdefault(sample[:2], k)
    for start in range(0, len(views), 32):
        part = views[start : start + 32]
        batch = batches.make([first[v] for v in part], [False] * len(part))
        embeddings = model(**batches.model_inputs(batch), output_hidden_states=True).hidden_states[0]
        for i, view in enumerate(part):
            owners, stack = list(maps[view]), np.stack([m.reshape(-1) for m in maps[view].values()])
            for cell in np.flatnonzero(stack.sum(0) == 1):
                features.append(embeddings[i, batch["cell_positions"][i, cell]])
                names.append(owners[int(stack[:, cell].argmax())])
                episodes.append(view[0])
    return torch.stack(features), names, episodes


def token_decodability(model, batches: Batches, chosen: list[int]) -> dict[str, tuple[float, float]]:
    """Held-out accuracy of a linear probe for colour and kind, and the majority class's share."""
    features, names, episodes = vision_tokens(model, batches, chosen)
    fit = torch.tensor([e % 2 == 0 for e in episodes])
    features = (features - features[fit].mean(0)) / (features[fit].std(0) + 1e-6)
    out = {}
    for attribute, part in (("colour", 0), ("kind", 1)):
        values = [colour_and_kind(name)[part] for name in names]
        classes = sorted(set(values))
        labels = torch.tensor([classes.index(v) for v in values])
        torch.manual_seed(0)
        linear = torch.nn.Linear(features.shape[1], len(classes))
        optimiser = torch.optim.Adam(linear.parameters(), lr=1e-2, weight_decay=1e-4)
        with torch.enable_grad():
            for _ in range(500):
                optimiser.zero_grad()
                torch.nn.functional.cross_entropy(linear(features[fit]), labels[fit]).backward()
                optimiser.step()
        held = labels[~fit]
        accuracy = float((linear(features[~fit]).argmax(-1) == held).float().mean())
        out[attribute] = accuracy, float(torch.bincount(held).max()) / len(held)
    return out


def report(counts: collections.Counter) -> None:
    seen = counts["seen"]
    print(f"views showing the goal: {seen:5d}  exact {counts['seen', 'exact'] / seen:.2f}  "
          f"row {counts['seen', 'row'] / seen:.2f}")  # fmt: skip
    unseen = sum(counts[kind] for kind in UNSEEN_KINDS)
    print(f"views not showing it:   {unseen:5d}  'none' {sum(counts[k, 'none'] for k in UNSEEN_KINDS) / unseen:.2f}")
    for kind in UNSEEN_KINDS:
        if counts[kind]:
            print(f"  beside {kind:22s} {counts[kind]:5d}  'none' {counts[kind, 'none'] / counts[kind]:.2f}  "
                  f"AUC against the views showing it {counts[kind, 'auc']:.2f}")  # fmt: skip
    precision = counts["tp"] / max(1, counts["tp"] + counts["fp"])
    recall = counts["tp"] / max(1, counts["tp"] + counts["fn"])
    print(f"map head at 0.5: precision {precision:.2f} recall {recall:.2f}")


if __name__ == "__main__":
    main()
