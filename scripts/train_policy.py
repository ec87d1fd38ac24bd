"""Train the navsim policy shipped in freqcache_hf/data/navsim-policy (behaviour cloning of the expert).

    .venv/bin/python scripts/train_policy.py [--out DIR] [--episodes 600] [--epochs 3] [--init DIR]

Reproducible: the random initial weights (seed 0), the train episodes, the noise, the mirroring
and the batch order are all seeded (the same Transformers line and torch build give the same
policy). A checkpoint is kept after every epoch (``DIR-epochN``); ``--init`` goes on from one,
and ``training.json`` then records the run it went on from. The shipped policy is two runs:

    .venv/bin/python scripts/train_policy.py --episodes 600 --epochs 3 --demos demos.npz --out run8
        (stopped after its second epoch: run8-epoch1)
    .venv/bin/python scripts/train_policy.py --init run8-epoch1 --episodes 600 --epochs 1 --warmup 50 \
        --lr 2.5e-4 --demos demos.npz --out freqcache_hf/data/navsim-policy

On the project's 2-core CPU an epoch of 600 episodes takes about 20 minutes. CI never trains.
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

from freqcache_hf.checkpoints import save_tiny_model
from freqcache_hf.errors import FreqCacheError
from freqcache_hf.navsim.policy import PolicyDriver
from freqcache_hf.navsim.training import (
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
    parser.add_argument("--out", type=Path, default=Path("freqcache_hf/data/navsim-policy"))
    parser.add_argument("--demos", type=Path, default=None, help="Keep (or reuse) the collected data in this .npz.")
    parser.add_argument("--init", type=Path, default=None, help="Go on from this policy instead of random weights.")
    parser.add_argument("--device", default="cpu", help="Train there: cpu, cuda, cuda:1 (MiniWorld renders on CPU).")
    for field in dataclasses.fields(TrainSettings):
        parser.add_argument(f"--{field.name.replace('_', '-')}", type=type(field.default), default=field.default)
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
    if settings.dagger > 0 and args.init is None:
        parser.error("--dagger rolls out the policy training goes on from: give it with --init")
    torch.manual_seed(settings.seed)

    def log(message: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)

    log(f"settings: {settings}")
    demos = None
    if args.demos is not None and args.demos.is_file():  # checked before anything is built
        try:
            demos = load_demonstrations(args.demos)
        except FreqCacheError as error:
            parser.error(str(error))
        try:
            check_collected(demos, settings)
        except FreqCacheError as error:
            parser.error(f"{args.demos}: {error}; give the same settings or another --demos")
        log(f"demonstrations from {args.demos}")
    with tempfile.TemporaryDirectory() as tmp:
        init = args.init or save_tiny_model(Path(tmp) / "init", size="policy", seed=settings.seed)
        processor = AutoProcessor.from_pretrained(init)
        model = Qwen2_5_VLForConditionalGeneration.from_pretrained(init).to(device).eval()
    earlier = json.loads((args.init / "training.json").read_text()) if args.init else None
    if demos is None:
        learner = PolicyDriver(model, processor, settings.num_history) if settings.dagger > 0 else None
        demos = collect(settings, log, learner=learner)
        if args.demos is not None:
            save_demonstrations(demos, args.demos)
    log(f"{len(demos.samples)} samples from {settings.episodes} episodes")

    def keep(history: list[dict]) -> None:  # a checkpoint per epoch, to evaluate while training goes on
        if len(history) < settings.epochs:  # the last epoch's is DIR itself
            out = args.out.with_name(f"{args.out.name}-epoch{len(history) - 1}")
            save_policy(model, out, settings, history, earlier)

    history = train(model, processor, demos, settings, log, after_epoch=keep)
    save_policy(model, args.out, settings, history, earlier)
    log(f"saved {args.out}")


if __name__ == "__main__":
    sys.exit(main())
