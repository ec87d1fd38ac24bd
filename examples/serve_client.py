"""A robot's System-2 loop against `freqcache serve`, through OpenAI's own client.

    .venv/bin/freqcache serve --port 8000 &      # in another shell, or in the background
    .venv/bin/python examples/serve_client.py [http://127.0.0.1:8000]

The robot asks the server for a session of its own (POST /v1/sessions), then sends each step's
whole prompt (InternNav's System-2 prompt over the bundled office walk, up to 8 history frames)
with the session's id as OpenAI's `user` field; the server's FreqCache session reuses what it
computed for the step before, and says what it reused beside the answer (`freqcache`).
"""

from __future__ import annotations

import json
import sys
import urllib.request

import openai
from PIL import Image

from freqcache_hf.bundled import DEMO_FRAMES
from freqcache_hf.prompts import InternNavPrompts, openai_messages


def main() -> None:
    url = sys.argv[1] if len(sys.argv) > 1 else "http://127.0.0.1:8000"
    client = openai.OpenAI(base_url=f"{url}/v1", api_key="unused")  # a token if the server has one
    with urllib.request.urlopen(urllib.request.Request(f"{url}/v1/sessions", method="POST")) as reply:
        session = json.load(reply)["id"]
    prompts = InternNavPrompts("Walk to the second door on the left.", num_history=8)
    for path in sorted(DEMO_FRAMES.glob("*.jpg")):
        messages, images = prompts.step(Image.open(path).convert("RGB").resize((384, 384)))
        reply = client.chat.completions.create(
            model="freqcache",
            messages=openai_messages(messages, images, "JPEG"),
            max_tokens=8,
            temperature=0,
            user=session,
        )
        record = reply.model_extra["freqcache"]["record"]
        print(
            f"{path.name}: reused {record['n_reused']:4d}/{record['n_tokens']:<4d} visual tokens, "
            f"{record['latency_ms']['total']:6.1f} ms"
        )


if __name__ == "__main__":
    main()
