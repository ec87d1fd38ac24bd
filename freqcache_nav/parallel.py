"""``freqcache eval --processes K``: the episodes split across K worker processes on this machine.

Each worker (a fresh interpreter: MiniWorld allows one live environment per process) loads the
policy, drives its share of the episodes with every arm and sends each finished episode's
records to the parent at once, so the parent writes them as they come and keeps them when the
run is cut short. The workers ignore Ctrl-C: the parent alone answers it, by ending them.
A worker's failure ends the run with its one-line reason. Every record is the same as in one
process (each arm drives an episode from the episode's own seed); only the order they arrive in
differs, which the caller sorts.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import signal
from collections.abc import Callable
from typing import Any

from freqcache_hf.errors import FreqCacheError
from freqcache_nav.errors import NavError
from freqcache_nav.evaluate import EvalRun, run_episodes


def run_in_processes(run: EvalRun, processes: int, on_episode: Callable[[list[dict[str, Any]]], None]) -> None:
    """Run ``run``'s episodes in ``processes`` workers, handing each finished episode's records
    (one per arm) to ``on_episode`` in the parent as they arrive. A KeyboardInterrupt in the
    parent ends the workers and propagates; what arrived before it has been handed over."""
    context = multiprocessing.get_context("spawn")
    indices = list(range(run.seed, run.seed + run.episodes))
    shares = [share for rank in range(processes) if (share := indices[rank::processes])]
    pipes = [context.Pipe(duplex=False) for _ in shares]  # one each: a worker that dies shows as its pipe's end
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # the workers start with Ctrl-C ignored
    try:
        workers = [context.Process(target=_work, args=(_share_of(run, rank, processes), share, sender), daemon=True)
                   for rank, (share, (_, sender)) in enumerate(zip(shares, pipes, strict=True))]  # fmt: skip
        for worker in workers:
            worker.start()
    finally:
        signal.signal(signal.SIGINT, previous)
    for _, sender in pipes:
        sender.close()  # the workers hold theirs: the parent sees the end when they are gone
    try:
        _collect([receiver for receiver, _ in pipes], on_episode)
    finally:
        for worker in workers:
            if worker.is_alive():
                worker.terminate()
            worker.join()
        for receiver, _ in pipes:
            receiver.close()


def _share_of(run: EvalRun, rank: int, processes: int) -> EvalRun:
    """Worker ``rank``'s run: on a machine with several accelerators, one each."""
    if processes == 1 or not run.device.startswith("cuda"):
        return run
    import torch

    return dataclasses.replace(run, device=f"cuda:{rank % max(1, torch.cuda.device_count())}")


def _collect(receivers: list[Any], on_episode: Callable[[list[dict[str, Any]]], None]) -> None:
    """Hand over each episode as it arrives, until every worker said it is done."""
    from multiprocessing.connection import wait

    open_ = list(receivers)
    while open_:
        for receiver in wait(open_):
            try:
                kind, payload = receiver.recv()
            except EOFError:  # gone without saying it was done: killed, or crashed
                raise NavError("an episode worker ended before its episodes were done") from None
            if kind == "error":
                raise NavError(payload)
            if kind == "episode":
                on_episode(payload)
            else:
                open_.remove(receiver)


def _work(run: EvalRun, indices: list[int], sender: Any) -> None:
    """A worker: its episodes, each episode's records sent as soon as it is done."""
    from transformers.utils import logging

    # No loading bars from K processes at once, and none of the multiprocessing lock tqdm makes for
    # them, which a worker leaves behind for the resource tracker to complain of.
    logging.disable_progress_bar()
    try:
        run_episodes(run, lambda records: sender.send(("episode", records)), indices)
    except Exception as error:  # one line for the parent, whatever failed here
        lines = str(error).strip().splitlines() or [""]
        reason = lines[0] if isinstance(error, FreqCacheError | NavError) else f"{type(error).__name__}: {lines[0]}"
        sender.send(("error", reason))
    else:
        sender.send(("done", None))
