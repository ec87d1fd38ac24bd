"""The model's one thread: every step of every session runs here, one at a time, in arrival
order (FreqCache's controller is not thread-safe; its sessions interleave on one model).

``Worker.submit`` is the queue: bounded (one more than ``queue_size`` steps waiting or running
is answered 503 with ``Retry-After``), and a step still waiting ``timeout_s`` after it arrived is
not run (504; its session is as it was). A step that has started runs to its end, whether or
not its client still waits: a session's K/V is never left half-written, and the session's next
record (its ``step`` index) says whether the step happened.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, TypeVar

import torch

from freqcache_hf.errors import FreqCacheError
from freqcache_serve.chat import Sampling
from freqcache_serve.errors import ApiError, bad_request
from freqcache_serve.grammar import ChoiceGrammar
from freqcache_serve.settings import ServeSettings

T = TypeVar("T")


@dataclass
class StepResult:
    """One ``generate`` of one session: the answer and what FreqCache did."""

    text: str
    finish_reason: str
    n_prompt: int
    n_answer: int
    session: str | None
    step: int | None  # within the session; None for a one-off request
    after_eviction: bool
    record: dict | None
    latency_ms: dict[str, float] = field(default_factory=dict)
    logprobs: dict | None = None  # OpenAI's choice logprobs, when asked for
    evicted: bool = False  # the session's cache was evicted right after this step (it alone is above the budget)

    def report(self) -> dict:
        """The step as the response's ``freqcache`` field."""
        return {
            "session": self.session,
            "step": self.step,
            "after_eviction": self.after_eviction,
            "evicted": self.evicted,
            "latency_ms": self.latency_ms,
            "record": self.record,
        }


class Queued:
    """A step in the queue: either the model's thread starts it, or the time limit cancels it
    first, never both (one lock between the two threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._state = "waiting"

    def start(self) -> bool:
        with self._lock:
            if self._state == "waiting":
                self._state = "started"
            return self._state == "started"

    def cancel(self) -> bool:
        with self._lock:
            if self._state == "waiting":
                self._state = "cancelled"
            return self._state == "cancelled"


class Worker:
    """The model and its processor behind one thread."""

    def __init__(self, model: Any, processor: Any, settings: ServeSettings) -> None:
        self.model, self.processor, self.settings = model, processor, settings
        self.controller = model.freqcache
        self.pending = 0  # steps waiting or running; read and written on the event loop only
        self._thread = ThreadPoolExecutor(1, thread_name_prefix="freqcache-model")

    async def submit(self, job: Callable[[], T]) -> T:
        """Run ``job`` on the model's thread after the steps before it; 504 at once when it has
        not started ``timeout_s`` after it arrived (it will not run then)."""
        if self.pending >= self.settings.queue_size:
            raise ApiError(
                503,
                "queue_full",
                f"{self.pending} steps are waiting or running (the queue's limit): try again shortly",
                headers={"Retry-After": "1"},
            )
        queued = Queued()
        self.pending += 1
        future = asyncio.get_running_loop().run_in_executor(self._thread, self._run, job, queued)
        future.add_done_callback(lambda _: self._done())
        done, _ = await asyncio.wait({future}, timeout=self.settings.timeout_s)
        if not done and queued.cancel():
            raise self.timed_out()
        return await asyncio.shield(future)  # started: it runs to its end, whether or not the client waits

    def _done(self) -> None:
        self.pending -= 1

    def _run(self, job: Callable[[], T], queued: Queued) -> T:
        if not queued.start():
            raise self.timed_out()
        return job()

    def timed_out(self) -> ApiError:
        return ApiError(
            504,
            "timeout",
            f"the step waited {self.settings.timeout_s:g} s in the queue and did not run; its session is as it was",
        )

    def shutdown(self) -> None:
        """Wait for the steps in flight, then stop the model's thread."""
        self._thread.shutdown(wait=True)

    # --- on the model's thread ----------------------------------------------------------------

    def generate(self, name: str, messages: list[dict], images: list, sampling: Sampling) -> tuple[str, dict]:
        """One step of FreqCache session ``name``: the answer's text and what it took."""
        inputs = self.inputs(messages, images)
        n_prompt = int(inputs["input_ids"].shape[1])
        if sampling.seed is not None:
            torch.manual_seed(sampling.seed)
        kwargs = {**sampling.generate_kwargs(), **self.extra_kwargs(sampling, n_prompt)}
        start = time.perf_counter()
        try:
            with self.controller.session(name):
                output = self.model.generate(**inputs, **kwargs, return_dict_in_generate=True)
                record = self.controller.last_step
        except FreqCacheError as error:  # a request the library refuses (too long, ...): nothing was kept
            raise bad_request("refused", str(error)) from None
        total_ms = (time.perf_counter() - start) * 1000
        answer = output.sequences[0, n_prompt:]
        finish = "stop" if len(answer) and int(answer[-1]) in self.eos_ids() else "length"
        text = self.processor.tokenizer.decode(answer, skip_special_tokens=True)
        top = sampling.top_logprobs
        facts = {
            "n_prompt": n_prompt,
            "n_answer": len(answer),
            "finish_reason": finish,
            "total_ms": total_ms,
            "record": record.to_dict() if record is not None else None,
            "logprobs": self.logprobs(answer, output.logits, top) if top is not None else None,
        }
        return text, facts

    def extra_kwargs(self, sampling: Sampling, n_prompt: int) -> dict[str, Any]:
        """``generate``'s arguments for guided_choice (a logits processor) and logprobs (the raw logits)."""
        from transformers import LogitsProcessorList

        kwargs: dict[str, Any] = {}
        if sampling.choices is not None:
            grammar = ChoiceGrammar(self.processor.tokenizer, sampling.choices, n_prompt)
            kwargs["logits_processor"] = LogitsProcessorList([grammar])
        if sampling.top_logprobs is not None:
            kwargs["output_logits"] = True
        return kwargs

    def logprobs(self, answer: torch.Tensor, logits: tuple, top: int) -> dict:
        """OpenAI's ``logprobs`` of each answer token, from the model's own logits (before any
        grammar or sampling setting), with its ``top`` most likely alternatives."""
        decode = self.processor.tokenizer.decode
        content = []
        for token, scores in zip(answer.tolist(), logits, strict=True):
            logprobs = torch.log_softmax(scores[0].float(), dim=-1)
            best = torch.topk(logprobs, min(top, logprobs.numel())) if top else None
            alternatives = [] if best is None else list(zip(best.indices.tolist(), best.values.tolist(), strict=True))
            content.append(
                {
                    **entry(decode, token, float(logprobs[token])),
                    "top_logprobs": [entry(decode, t, v) for t, v in alternatives],
                }
            )
        return {"content": content}

    def inputs(self, messages: list[dict], images: list) -> Any:
        """The processor's tensors for the prompt; anything it cannot take is the request's fault (400)."""
        try:
            text = self.processor.apply_chat_template(messages, add_generation_prompt=True)
            inputs = self.processor(text=[text], images=images or None, return_tensors="pt")
        except Exception as error:  # the processor's own word on a prompt it cannot take (an image too small, ...)
            reason = (str(error).strip().splitlines() or [type(error).__name__])[0][:200]
            raise bad_request("invalid_prompt", f"the processor cannot take this prompt: {reason}") from None
        return inputs.to(self.model.device)

    def eos_ids(self) -> set[int]:
        """The checkpoint's end tokens (an answer ending in one stopped; else it hit ``max_tokens``)."""
        eos = self.model.generation_config.eos_token_id
        return set(eos if isinstance(eos, list) else [] if eos is None else [eos])


def entry(decode: Any, token: int, logprob: float) -> dict:
    """One token of OpenAI's ``logprobs``: its text, logprob and UTF-8 bytes."""
    text = decode([token])
    return {"token": text, "logprob": logprob, "bytes": list(text.encode())}
