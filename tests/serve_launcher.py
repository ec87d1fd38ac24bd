"""``freqcache`` as the server tests start it: the real command line, with what a test may ask for:
``FREQCACHE_TEST_FAULT=WORD``, every MLP of the model raises during a step whose prompt text holds
WORD (a failure inside the model mid-step: an out-of-memory, a driver error);
``FREQCACHE_TEST_SLOW=WORD:SECONDS``, such a step first sleeps that long on the model's thread (a
step that takes a while, for the queue, time-limit and signal tests)."""

from __future__ import annotations

import os
import sys
import threading
import time


def inject_fault(word: str) -> None:
    import freqcache_serve.app as app_module
    import freqcache_serve.worker as worker_module

    armed = threading.local()
    create_app, generate = app_module.create_app, worker_module.Worker.generate

    def raise_if_armed(module, args):
        if getattr(armed, "on", False):
            raise RuntimeError(f"injected fault in {type(module).__name__}")

    def create_app_with_fault(model, processor, settings):
        for module in model.modules():
            if type(module).__name__.endswith("MLP"):
                module.register_forward_pre_hook(raise_if_armed)
        return create_app(model, processor, settings)

    def armed_generate(self, name, messages, images, sampling):
        armed.on = any(word in part.get("text", "") for message in messages for part in message["content"])
        try:
            return generate(self, name, messages, images, sampling)
        finally:
            armed.on = False

    app_module.create_app, worker_module.Worker.generate = create_app_with_fault, armed_generate


def inject_delay(word: str, seconds: float) -> None:
    import freqcache_serve.worker as worker_module

    generate = worker_module.Worker.generate

    def slow_generate(self, name, messages, images, sampling):
        if any(word in part.get("text", "") for message in messages for part in message["content"]):
            time.sleep(seconds)
        return generate(self, name, messages, images, sampling)

    worker_module.Worker.generate = slow_generate


if __name__ == "__main__":
    if os.environ.get("FREQCACHE_TEST_FAULT"):
        inject_fault(os.environ["FREQCACHE_TEST_FAULT"])
    if os.environ.get("FREQCACHE_TEST_SLOW"):
        word, seconds = os.environ["FREQCACHE_TEST_SLOW"].split(":")
        inject_delay(word, float(seconds))
    from freqcache_cli.app import main

    sys.argv[0] = "freqcache"
    main()
