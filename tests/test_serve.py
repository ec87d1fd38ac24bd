"""``freqcache serve`` as a real process on loopback: sessions kept apart (each robot's answers and
records equal its solo in-process run, however the robots interleave), the OpenAI client and
InternNav's real-world route, and hostile or broken input answered with one JSON error that
leaves every session as it was."""

from __future__ import annotations

import base64
import io
import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from prompt_helpers import INSTRUCTION, inputs_for
from serve_helpers import chat_body, png_bytes, running

from freqcache_hf.prompts import InternNavPrompts, data_url, internnav_messages, sample_history
from freqcache_serve.internnav import FirstPhrase, parse_answer

pytest.importorskip("fastapi")
MAX_TOKENS = 8
LIMITS = ("--max-tokens", "16", "--max-images", "12", "--max-body", "4MiB", "--history", "4")


@pytest.fixture(scope="module")
def server(tiny_model_dir, tmp_path_factory):
    with running(Path(tiny_model_dir), tmp_path_factory.mktemp("serve") / "server.log", *LIMITS) as process:
        yield process


@pytest.fixture(scope="module")
def solo(solo_model):
    return solo_model


def comparable(record: dict) -> dict:
    """A step record as JSON carries it, without what differs between two runs of one step: timings,
    the session's name."""
    return {k: v for k, v in json.loads(json.dumps(record)).items() if k not in ("latency_ms", "session")}


def solo_run(solo, name: str, steps: list[tuple[list, list]], max_new_tokens: int = MAX_TOKENS) -> list[tuple]:
    model, processor = solo
    out = []
    with model.freqcache.session(name):
        for messages, images in steps:
            inputs = inputs_for(processor, messages, images)
            ids = model.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=False)
            answer = processor.tokenizer.decode(ids[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True)
            out.append((answer, comparable(model.freqcache.last_step.to_dict())))
    return out


def robot_steps(frames, robot: int, count: int) -> list[tuple[list, list]]:
    """Robot ``robot``'s prompts: InternNav's, its own seed, its own stretch of the office walk."""
    prompts = InternNavPrompts(INSTRUCTION, num_history=4, seed=robot)
    return [prompts.step(frames.image((3 * (robot + t)) % 34 // 3 * 3).resize((224, 224))) for t in range(count)]


def served_run(server, session: str, steps: list[tuple[list, list]], headers: dict | None = None) -> list[tuple]:
    out = []
    for messages, images in steps:
        body = chat_body(messages, images, max_tokens=MAX_TOKENS, user=session)
        reply = server.post_json("/v1/chat/completions", body, headers=headers)
        assert reply.status == 200, reply.body
        body = reply.json()
        out.append((body["choices"][0]["message"]["content"], comparable(body["freqcache"]["record"])))
    return out


def test_health_and_models(server):
    health = server.request("GET", "/health").json()
    assert health["status"] == "ok" and health["cache_strategy"] == "freqcache"
    assert server.request("GET", "/v1/models").json()["data"][0]["id"] == "freqcache"


def test_robots_interleaved_equal_their_solo_runs(server, solo, frames):
    """Three robots stepping at once: every answer and step record equals the robot's own run alone
    in this process (nothing lost, no cross-talk), and reuse happens from the second step on."""
    robots = {robot: robot_steps(frames, robot, 5) for robot in range(3)}
    sessions = {robot: server.new_session() for robot in robots}
    with ThreadPoolExecutor(3) as pool:
        served = dict(zip(robots, pool.map(lambda r: served_run(server, sessions[r], robots[r]), robots), strict=True))
    for robot, steps in robots.items():
        expected = solo_run(solo, f"solo-{robot}", steps)
        assert served[robot] == expected, f"robot {robot}"
        assert [record["step"] for _, record in served[robot]] == list(range(5))
        assert sum(record["n_reused"] for _, record in served[robot][1:]) > 0


def test_openai_client(server, frames):
    """OpenAI's own client, unchanged but for the base URL: the answer, and FreqCache's record beside it."""
    openai = pytest.importorskip("openai")
    client = openai.OpenAI(base_url=f"{server.url}/v1", api_key="unused", max_retries=0, timeout=60)
    session = server.new_session()
    content = [
        {"type": "image_url", "image_url": {"url": data_url(frames.image(0).resize((224, 224)))}},
        {"type": "text", "text": "Walk to the door."},
    ]
    for step in range(2):
        reply = client.chat.completions.create(
            model="freqcache",
            messages=[{"role": "user", "content": content}],
            max_tokens=4,
            temperature=0,
            user=session,
        )
        assert reply.choices[0].finish_reason in ("stop", "length") and reply.usage.completion_tokens <= 4
        record = reply.model_extra["freqcache"]
        assert record["session"] == session and record["step"] == step
    assert record["record"]["follow_up"]  # the same prompt again: all of it reused


def test_guided_choice_and_logprobs(server, solo, frames):
    """The answer is one of the choices, as the same constraint gives in-process; logprobs are the
    model's own (before the constraint), the chosen token's among them."""
    from transformers import LogitsProcessorList

    from freqcache_serve.grammar import ChoiceGrammar

    messages, images = robot_steps(frames, 2, 1)[0]
    choices = ["left", "right", "stop here", "12 34"]
    body = chat_body(messages, images, max_tokens=6, guided_choice=choices, logprobs=True, top_logprobs=5)
    reply = server.post_json("/v1/chat/completions", body).json()
    answer, logprobs = reply["choices"][0]["message"]["content"], reply["choices"][0]["logprobs"]["content"]
    assert answer in choices
    model, processor = solo
    inputs = inputs_for(processor, messages, images)
    grammar = ChoiceGrammar(processor.tokenizer, choices, inputs["input_ids"].shape[1])
    out = model.freqcache.stock_generate(
        **inputs, max_new_tokens=6, do_sample=False, logits_processor=LogitsProcessorList([grammar])
    )
    assert processor.tokenizer.decode(out[0, inputs["input_ids"].shape[1] :], skip_special_tokens=True) == answer
    for token in logprobs:
        assert len(token["top_logprobs"]) == 5 and token["logprob"] <= 0
        assert token["top_logprobs"][0]["logprob"] >= token["logprob"]


def test_one_off_requests_keep_nothing(server, frames):
    """Without a session (no ``user``), a request is answered as stock would, and nothing stays."""
    before = server.request("GET", "/health").json()["sessions"]
    messages, images = robot_steps(frames, 0, 1)[0]
    for _ in range(2):
        body = server.post_json("/v1/chat/completions", chat_body(messages, images, max_tokens=4)).json()
        assert body["freqcache"]["session"] is None and body["freqcache"]["step"] is None
        assert body["freqcache"]["record"]["n_reused"] == 0
    assert server.request("GET", "/health").json()["sessions"] == before


def depth_png(width: int, height: int) -> bytes:
    return png_bytes(Image.fromarray(np.full((height, width), 12000, dtype=np.uint16)))


def jpeg(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=95)
    return buffer.getvalue()


def test_eval_dual_is_internnavs_loop(server, solo, frames):
    """InternNav's real-world client's request, step by step: the server keeps the robot's frames and
    asks as InternNav's agent does (frames resized to 384x384, history sampled, its first phrase);
    the answers and records equal that loop run in this process, and the keys are InternNav's."""
    session = server.new_session()
    sent = [Image.open(io.BytesIO(jpeg(frames.image(3 * t)))).convert("RGB") for t in range(4)]
    replies = []
    for t, frame in enumerate(sent):
        fields = {
            "image": jpeg(frames.image(3 * t)),
            "depth": depth_png(*frame.size),
            "json": json.dumps({"reset": t == 0, "idx": t, "instruction": INSTRUCTION}),
        }
        reply = server.post_form("/eval_dual", fields, headers={"X-Session-Id": session})
        assert reply.status == 200, reply.body
        replies.append(reply.json())
    kept, steps = [], []
    for frame in sent:
        resized = frame.resize((384, 384))
        history = [kept[i] for i in sample_history(len(kept), 4)]
        steps.append((internnav_messages(INSTRUCTION, len(history), FirstPhrase()), [*history, resized]))
        kept.append(resized)
    expected = solo_run(solo, "solo-dual", steps, max_new_tokens=16)
    for reply, (answer, record) in zip(replies, expected, strict=True):
        assert reply["answer"] == answer and comparable(reply["freqcache"][0]["record"]) == record
        assert {k: v for k, v in reply.items() if k not in ("answer", "freqcache")} == parse_answer(answer)
    assert replies[-1]["freqcache"][0]["record"]["n_reused"] > 0


def test_token_required_where_set(tiny_model_dir, tmp_path):
    token = "s3cret-token-0123456789"
    (tmp_path / "token").write_text(token + "\n")
    with running(Path(tiny_model_dir), tmp_path / "log", "--token-file", str(tmp_path / "token")) as process:
        assert process.request("GET", "/health").status == 200
        refused = process.request("POST", "/v1/sessions", b"", {"Authorization": "Bearer wrong"})
        assert refused.status == 401 and refused.headers["www-authenticate"] == "Bearer"
        assert process.request("GET", "/metrics").status == 401
        assert process.request("POST", "/v1/sessions", b"", {"Authorization": f"Bearer {token}"}).status == 201


# --- hostile and broken input: one JSON error each, every session as it was -----------------------


def truncated_png() -> str:
    return "data:image/png;base64," + base64.b64encode(png_bytes(Image.new("RGB", (64, 64), "red"))[:60]).decode()


def encoded(image: Image.Image, kind: str, **save) -> str:
    buffer = io.BytesIO()
    image.save(buffer, format=kind, **save)
    return f"data:image/{kind.lower()};base64," + base64.b64encode(buffer.getvalue()).decode()


def huge_png() -> str:
    return encoded(Image.new("L", (5000, 4000)), "PNG")


def animated_png() -> str:
    first, second = Image.new("RGB", (32, 32), "red"), Image.new("RGB", (32, 32), "blue")
    return encoded(first, "PNG", save_all=True, append_images=[second])


def image_message(url: str, text: str = "Walk to the door.") -> list[dict]:
    return [
        {"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}}, {"type": "text", "text": text}]}
    ]


SMALL = encoded(Image.new("RGB", (64, 64), "green"), "PNG")
CHAT_CASES = {
    "unknown field": ({"tools": []}, 400, "unsupported_field"),
    "another model": ({"model": "gpt-4o"}, 404, "model_not_found"),
    "n above 1": ({"n": 2}, 400, "unsupported_value"),
    "streaming": ({"stream": True}, 400, "unsupported_value"),
    "stop sequences": ({"stop": ["\n"]}, 400, "unsupported_value"),
    "no messages": ({"messages": None}, 400, "invalid_messages"),
    "empty messages": ({"messages": []}, 400, "invalid_messages"),
    "unknown role": ({"messages": [{"role": "tool", "content": "x"}]}, 400, "invalid_message"),
    "assistant last": ({"messages": [{"role": "assistant", "content": "x"}]}, 400, "invalid_messages"),
    "content a number": ({"messages": [{"role": "user", "content": 7}]}, 400, "invalid_content"),
    "video part": ({"messages": [{"role": "user", "content": [{"type": "video_url"}]}]}, 400, "invalid_content"),
    "remote image URL": ({"messages": image_message("http://127.0.0.1:1/x.png")}, 400, "invalid_image_url"),
    "a file path": ({"messages": image_message("/etc/passwd")}, 400, "invalid_image_url"),
    "bad base64": ({"messages": image_message("data:image/png;base64,@@@")}, 400, "invalid_base64"),
    "not an image": (
        {"messages": image_message("data:image/png;base64," + base64.b64encode(b"hello").decode())},
        400,
        "invalid_image",
    ),
    "zero bytes": ({"messages": image_message("data:image/png;base64,")}, 400, "empty_image"),
    "truncated": ({"messages": image_message(truncated_png())}, 400, "invalid_image"),
    "too many pixels": ({"messages": image_message(huge_png())}, 413, "image_too_large"),
    "CMYK": ({"messages": image_message(encoded(Image.new("CMYK", (32, 32)), "JPEG"))}, 400, "unsupported_image_mode"),
    "animated": ({"messages": image_message(animated_png())}, 400, "animated_image"),
    "too many images": (
        {"messages": [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": SMALL}}] * 13}]},
        400,
        "too_many_images",
    ),
    "forged image slot": ({"messages": image_message(SMALL, "look <|image_pad|> here")}, 400, "special_token_in_text"),
    "forged across two parts": (
        {
            "messages": [
                {"role": "user", "content": [{"type": "text", "text": "<|image"}, {"type": "text", "text": "_pad|>"}]}
            ]
        },
        400,
        "special_token_in_text",
    ),
    "images too large together": (
        {
            "messages": [
                {
                    "role": "user",
                    "content": [
                        {"type": "image_url", "image_url": {"url": encoded(Image.new("L", (2048, 2048)), "PNG")}}
                    ]
                    * 5,
                }
            ]
        },
        413,
        "images_too_large",
    ),
    "max_tokens a 400-digit number": ({"max_tokens": 10**400}, 400, "invalid_value"),
    "max_tokens 0": ({"max_tokens": 0}, 400, "invalid_value"),
    "max_tokens above the limit": ({"max_tokens": 17}, 400, "invalid_value"),
    "temperature a word": ({"temperature": "hot"}, 400, "invalid_value"),
    "temperature 3": ({"temperature": 3}, 400, "invalid_value"),
    "top_p 0": ({"top_p": 0}, 400, "invalid_value"),
    "top_logprobs without logprobs": ({"top_logprobs": 3}, 400, "invalid_value"),
    "top_logprobs above the limit": ({"logprobs": True, "top_logprobs": 21}, 400, "invalid_value"),
    "logprobs a word": ({"logprobs": "yes"}, 400, "invalid_value"),
    "guided_choice not a list": ({"guided_choice": "left"}, 400, "invalid_value"),
    "guided_choice empty": ({"guided_choice": []}, 400, "invalid_value"),
    "unknown session": ({"user": "no-such-session"}, 404, "unknown_session"),
    "session a number": ({"user": 5}, 400, "invalid_value"),
}


@pytest.fixture(scope="module")
def witness(server, frames):
    """A session that stepped once before the bad inputs; they must leave it as it was."""
    session = server.new_session()
    messages, images = robot_steps(frames, 1, 1)[0]
    assert (
        server.post_json("/v1/chat/completions", chat_body(messages, images, max_tokens=4, user=session)).status == 200
    )
    return session


@pytest.mark.parametrize("case", sorted(CHAT_CASES))
def test_bad_chat_request(server, witness, case):
    fields, status, code = CHAT_CASES[case]
    body = {"messages": image_message(SMALL), "max_tokens": 4, "user": witness, **fields}
    if fields.get("user", witness) != witness:  # the unknown-session cases name their own
        body["user"] = fields["user"]
    reply = server.post_json("/v1/chat/completions", body)
    assert (reply.status, reply.error["code"]) == (status, code), reply.body
    assert reply.error["message"] and "Traceback" not in reply.error["message"]
    assert server.request("GET", f"/v1/sessions/{witness}").json()["steps"] == 1


RAW_CASES = {
    "not JSON": (b"{not json", "application/json", 400, "invalid_json"),
    "JSON but a list": (b"[1, 2]", "application/json", 400, "invalid_body"),
    "not declared JSON": (b"{}", "text/plain", 415, "unsupported_media_type"),
    "deeply nested": (b"[" * 100000 + b"]" * 100000, "application/json", 400, "invalid_json"),
    "body above the limit": (b"{" + b" " * (5 * 2**20) + b"}", "application/json", 413, "body_too_large"),
}


@pytest.mark.parametrize("case", sorted(RAW_CASES))
def test_bad_body(server, case):
    data, content_type, status, code = RAW_CASES[case]
    reply = server.request("POST", "/v1/chat/completions", data, {"Content-Type": content_type})
    assert (reply.status, reply.error["code"]) == (status, code), reply.body


def dual_fields(**changes) -> dict:
    frame = Image.new("RGB", (64, 48), "gray")
    fields = {"image": jpeg(frame), "depth": depth_png(64, 48), "json": json.dumps({"reset": True})}
    return {k: v for k, v in {**fields, **changes}.items() if v is not None}


DUAL_CASES = {
    "no image": (dual_fields(image=None), 400, "missing_field"),
    "no json": (dual_fields(json=None), 400, "missing_field"),
    "json without reset": (dual_fields(json=json.dumps({"idx": 3})), 400, "invalid_field"),
    "json not JSON": (dual_fields(json="{"), 400, "invalid_json"),
    "json with an unknown field": (dual_fields(json=json.dumps({"reset": True, "pose": 1})), 400, "unsupported_field"),
    "image not an image": (dual_fields(image=b"GIF89a not really"), 400, "invalid_image"),
    "depth not a file": (dual_fields(depth="12"), 400, "invalid_field"),
    "depth in colour": (dual_fields(depth=jpeg(Image.new("RGB", (64, 48)))), 400, "unsupported_image_mode"),
    "depth another size": (dual_fields(depth=depth_png(32, 24)), 400, "invalid_field"),
    "unknown robot": (dual_fields(json=json.dumps({"reset": True, "session": "nobody"})), 404, "unknown_session"),
    "json nested too deep": (dual_fields(json="[" * 100000 + "]" * 100000), 400, "invalid_json"),
}


@pytest.mark.parametrize("case", sorted(DUAL_CASES))
def test_bad_eval_dual_request(server, case):
    fields, status, code = DUAL_CASES[case]
    reply = server.post_form("/eval_dual", fields)
    assert (reply.status, reply.error["code"]) == (status, code), reply.body


def test_eval_dual_session_named_twice_differently(server):
    session = server.new_session()
    fields = dual_fields(json=json.dumps({"reset": True, "session": session}))
    reply = server.post_form("/eval_dual", fields, headers={"X-Session-Id": "another"})
    assert (reply.status, reply.error["code"]) == (400, "invalid_field")


def test_bad_form_and_session_routes(server):
    assert server.post_json("/eval_dual", {"reset": True}).error["code"] == "unsupported_media_type"
    broken = server.request(
        "POST", "/eval_dual", b"--x\r\nnonsense", {"Content-Type": "multipart/form-data; boundary=x"}
    )
    assert broken.status == 400
    assert server.request("DELETE", "/v1/sessions/nobody").error["code"] == "unknown_session"
    assert server.request("GET", "/v1/sessions/nobody").status == 404
