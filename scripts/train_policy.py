"""Train System 2, the policy shipped in freqcache_nav/data/policy, from random weights.

    .venv/bin/python scripts/train_policy.py [--out DIR] [--demos FILE.npz] [--resume] [--batches 3000]
        [--init POLICY_DIR]

Reproducible: the random initial weights, the train episodes, the noise, the batch order and the
mirroring are seeded (``--seed``, default 0; the same Transformers line and torch build give the
same policy). The model, map head, optimiser and schedule are kept in ``DIR-state`` every
``--save-every`` batches (accelerate's ``save_state``); ``--resume`` goes on from there, so a run
may be stopped and continued. ``--demos`` keeps the collected data (or reuses it). One torch
thread (``--threads``): on the project's 2-core CPU that ran 3-5x faster than the default.
``--init`` starts from a saved policy's weights and map head instead of random ones (a further
stage; its ``training.json`` is kept in the new one's, under ``init``).
The shipped policy is four stages: 4,000 batches from random weights with the kind loss (about
7 minutes of collection and 76 minutes on that CPU, beside a second run on the other core), then
three ``--init`` stages (docs/navigation.md, "Training", has the commands). CI never trains.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

import torch
from transformers import AutoProcessor, Qwen2_5_VLForConditionalGeneration

from freqcache_hf.errors import FreqCacheError
from freqcache_nav.checkpoint import save_untrained_policy
from freqcache_nav.policy import MAP_HEAD_FILE, load_map_head
from freqcache_nav.training import (
    TrainOptions,
    TrainSettings,
    check_collected,
    collect,
    load_demonstrations,
    save_demonstrations,
    save_policy,
    train,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=Path("freqcache_nav/data/policy"))
    parser.add_argument("--demos", type=Path, default=None, help="Keep (or reuse) the collected data in this .npz.")
    parser.add_argument("--resume", action="store_true", help="Go on from the state kept in OUT-state.")
    parser.add_argument("--device", default="cpu", help="Train there: cpu, cuda, cuda:1 (MiniWorld renders on CPU).")
    parser.add_argument("--threads", type=int, default=1, help="torch threads on a CPU.")
    parser.add_argument("--init", type=Path, default=None, help="Start from this saved policy, not random weights.")
    for item in dataclasses.fields(TrainSettings):
        flag = f"--{item.name.replace('_', '-')}"
        if isinstance(item.default, bool):  # argparse's type=bool would read "False" as true
            parser.add_argument(flag, action=argparse.BooleanOptionalAction, default=item.default)
        else:
            parser.add_argument(flag, type=type(item.default), default=item.default)
    args = parser.parse_args()
    try:
        settings = TrainSettings(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainSettings)})
    except FreqCacheError as error:
        parser.error(str(error))
    try:
        device = torch.device(args.device)
    except RuntimeError:
        parser.error(f"--device {args.device!r} is no torch device (cpu, cuda, cuda:1)")
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: this torch sees no CUDA device")
    state_dir = args.out.with_name(f"{args.out.name}-state")
    if args.resume and not state_dir.is_dir():
        parser.error(f"--resume: {state_dir} holds no training state")
    if args.init is not None:
        for needed in ("training.json", MAP_HEAD_FILE):
            if not (args.init / needed).is_file():
                parser.error(f"--init: {args.init} is no policy saved by this script (no {needed})")
    torch.set_num_threads(args.threads)

    def log(message: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)

    log(f"settings: {settings}")
    demos = None
    if args.demos is not None and args.demos.is_file():  # checked before anything is built
        try:
            demos = load_demonstrations(args.demos)
            check_collected(demos, settings)
        except FreqCacheError as error:
            parser.error(f"{args.demos}: {error}; give the same settings or another --demos")
        log(f"demonstrations from {args.demos}")
    head, init_record = None, None
    with tempfile.TemporaryDirectory() as tmp:
        init = args.init or save_untrained_policy(Path(tmp) / "init", seed=settings.seed)
        processor = AutoProcessor.from_pretrained(init)
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(init).to(device).eval()
    if args.init is not None:
        head = load_map_head(args.init, model.config.get_text_config().hidden_size).to(device)
        init_record = json.loads((args.init / "training.json").read_text())
        log(f"starting from {args.init}")
    if demos is None:
        demos = collect(settings, log)
        if args.demos is not None:
            save_demonstrations(demos, args.demos)
    log(f"{len(demos.samples)} samples from {settings.episodes} episodes")
    head, history = train(model, processor, demos, settings, TrainOptions(state_dir, args.resume, head=head), log)
    save_policy(model, head, args.out, settings, history, init_record)
    log(f"saved {args.out}: {json.dumps(history[-1])}")


if __name__ == "__main__":
    sys.exit(main())
