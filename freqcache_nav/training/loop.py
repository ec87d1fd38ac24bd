"""The loop: AdamW with linear warm-up and cosine decay, resumable state, the policy saved."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from freqcache_nav.errors import NavError
from freqcache_nav.policy import MAP_HEAD_FILE
from freqcache_nav.training.batches import Batches
from freqcache_nav.training.demonstrations import Demonstrations
from freqcache_nav.training.heads import Heads
from freqcache_nav.training.losses import TERMS, losses
from freqcache_nav.training.sampling import batch_histories, batch_plan, epoch_samples
from freqcache_nav.training.settings import TrainSettings


class Progress:
    """The batches done and the history, saved and loaded with accelerate's state; a state saved
    under other settings is refused (the batches and schedule would not be the ones resumed),
    except ``batches``: a run may be resumed with its schedule shortened or lengthened (past the
    batches done), the cosine decay then following the new length; the change is kept in the
    history, so the policy's ``training.json`` says how it was trained."""

    def __init__(self, settings: dict) -> None:
        self.settings, self.done = settings, 0
        self.history: list[dict] = []

    def state_dict(self) -> dict:
        return {"settings": self.settings, "done": self.done, "history": self.history}

    def load_state_dict(self, state: dict) -> None:
        saved = state["settings"]
        differ = [k for k in self.settings if k != "batches" and saved.get(k) != self.settings[k]]
        if differ:
            theirs = ", ".join(f"{k}={saved.get(k)}" for k in differ)
            raise NavError(f"the training state was saved with {theirs}; resume with the same settings")
        self.done, self.history = int(state["done"]), list(state["history"])
        if saved["batches"] != self.settings["batches"]:
            if self.settings["batches"] <= self.done:
                raise NavError(f"the training state has {self.done} batches done: batches must be more")
            self.history.append({"batch": self.done, "schedule_from": saved["batches"],
                                 "schedule_to": self.settings["batches"]})  # fmt: skip


@dataclass(frozen=True)
class TrainOptions:
    """How one run goes, besides what decides the policy (``TrainSettings``): where its state is
    kept every ``save_every`` batches (None: nowhere), whether it resumes from there first, the
    batch (of the whole run) it stops after, as a stopped run would (None: the last), and the map
    head it starts from (a further stage from a saved policy, whose weights the model then holds;
    None: a fresh one)."""

    state_dir: Path | None = None
    resume: bool = False
    until: int | None = None
    head: torch.nn.Linear | None = None


def train(
    model: Any,
    processor: Any,
    demos: Demonstrations,
    settings: TrainSettings,
    options: TrainOptions = TrainOptions(),
    log: Callable[[str], None] = print,
) -> tuple[torch.nn.Linear, list[dict]]:
    """Train ``model`` and its heads (see :mod:`freqcache_nav.training`); AdamW with linear warm-up
    and cosine decay over ``settings.batches``. Returns the map head and the logged history (one
    record per ``save_every`` batches)."""
    from accelerate import Accelerator

    accelerator = Accelerator(cpu=model.device.type == "cpu")
    torch.manual_seed(settings.seed)
    heads = Heads.for_run(settings, model.get_output_embeddings().in_features, options.head)
    optimiser, schedule, parameters = _optimiser(model, heads, settings)
    model, optimiser, schedule, *prepared = accelerator.prepare(model, optimiser, schedule, *heads.modules())
    heads = heads.replaced(prepared)
    progress = Progress(asdict(settings))
    accelerator.register_for_checkpointing(progress)
    if options.resume:
        if options.state_dir is None or not (options.state_dir / "optimizer.bin").is_file():
            raise NavError(f"nothing to resume: {options.state_dir} holds no training state")
        accelerator.load_state(str(options.state_dir))
        log(f"resumed at batch {progress.done} from {options.state_dir}")
    batches, samples = Batches(demos, processor, settings.prompt), epoch_samples(demos, settings)
    model.train()
    tally = Tally()
    while progress.done < min(settings.batches, options.until or settings.batches):
        batch = _batch(batches, samples, settings, progress.done, accelerator.device)
        terms = losses(model, heads, batches, batch, settings.none_weight)
        loss = terms["answer"] + sum(getattr(settings, f"{name}_weight") * terms[name] for name in TERMS[1:])
        optimiser.zero_grad()
        accelerator.backward(loss)
        torch.nn.utils.clip_grad_norm_(parameters, 1.0)
        optimiser.step()
        schedule.step()
        progress.done += 1
        tally.add(terms)
        if progress.done % settings.save_every == 0 or progress.done == settings.batches:
            progress.history.append(tally.record(progress.done))
            log(json.dumps(progress.history[-1]))
            tally = Tally()
            if options.state_dir is not None:
                accelerator.save_state(str(options.state_dir))
    model.eval()
    return accelerator.unwrap_model(heads.map).eval(), progress.history


def _optimiser(model: Any, heads: Heads, settings: TrainSettings) -> tuple[Any, Any, list[torch.nn.Parameter]]:
    """AdamW over what trains (the vision tower left as given with ``freeze_vision``) and the
    heads, its schedule, and the parameters whose gradient is clipped."""
    for name, parameter in model.named_parameters():
        if settings.freeze_vision and "visual." in name:  # model.visual (4.51) or model.model.visual (5)
            parameter.requires_grad_(False)
    parameters = [p for p in model.parameters() if p.requires_grad] + heads.parameters()
    optimiser = torch.optim.AdamW(parameters, lr=settings.lr, weight_decay=settings.weight_decay)
    return optimiser, torch.optim.lr_scheduler.LambdaLR(optimiser, lambda i: _rate(i, settings)), parameters


def _batch(batches: Batches, samples: list[int], settings: TrainSettings, index: int, device: Any) -> dict:
    """Batch ``index`` of the run, on ``device``."""
    chosen, flips = batch_plan(settings, samples, index)
    made = batches.make(chosen, flips, batch_histories(settings, index, len(chosen)))
    return {name: tensor.to(device) for name, tensor in made.items()}


class Tally:
    """The loss's terms and the exact answers, summed over the batches since the last record."""

    def __init__(self) -> None:
        self.sums, self.begin = dict.fromkeys((*TERMS, "exact", "n"), 0.0), time.time()

    def add(self, terms: dict[str, Any]) -> None:
        for name in (*TERMS, "exact"):
            self.sums[name] += torch.as_tensor(terms[name]).item()
        self.sums["n"] += 1

    def record(self, batch: int) -> dict[str, float]:
        """The history's record at ``batch``: each term's mean loss, the exact share, the seconds."""
        n = self.sums["n"]
        record = {"batch": batch, **{f"{name}_loss": self.sums[name] / n for name in TERMS}}
        return record | {"answer_exact": self.sums["exact"] / n, "seconds": time.time() - self.begin}


def _rate(i: int, settings: TrainSettings) -> float:
    """``warmup`` batches of linear warm-up, then cosine decay to 0 at ``settings.batches``."""
    if i < settings.warmup:
        return (i + 1) / settings.warmup
    return 0.5 * (1 + math.cos(math.pi * (i - settings.warmup) / max(1, settings.batches - settings.warmup)))


def save_policy(
    model: Any, head: torch.nn.Linear, out: Path, settings: TrainSettings, history: list[dict], init: dict | None = None
) -> None:
    """The trained policy as an ordinary checkpoint folder, with the map head and
    ``training.json`` beside it; ``init`` (the ``training.json`` record of the policy this run
    started from, if any) is kept in it, so a staged policy records every stage."""
    from safetensors.torch import save_file

    from freqcache_nav.checkpoint import save_policy_checkpoint

    save_policy_checkpoint(model, out)
    save_file({name: tensor.detach().cpu().contiguous() for name, tensor in head.state_dict().items()},
              str(out / MAP_HEAD_FILE))  # fmt: skip
    record = {"settings": asdict(settings), "device": model.device.type, "history": history}
    if init is not None:
        record["init"] = init
    (out / "training.json").write_text(json.dumps(record, indent=2) + "\n")
