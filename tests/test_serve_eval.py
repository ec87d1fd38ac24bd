"""``freqcache eval --server URL``: the closed-loop harness drives the policy's FreqCache arm through
a real ``freqcache serve`` process on loopback, and every record (answers, paths, reuse,
agreement, decode counts; timings aside) equals the in-process run's on the same episodes."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import pytest
from cli_helpers import one_line_error
from serve_helpers import running
from typer.testing import CliRunner

from freqcache_cli.app import app

pytestmark = [
    pytest.mark.skipif(importlib.util.find_spec("miniworld") is None, reason="needs the sim extra"),
    pytest.mark.skipif(importlib.util.find_spec("fastapi") is None, reason="needs the serve extra"),
]
# Random weights tie on nearly every answer token: the margin check off on both sides, so reuse shows.
COMMON = ["--episodes", "2", "--max-steps", "6", "--split", "val", "--seed", "5", "--set", "min_answer_margin=null"]
TIMINGS = {"step_ms", "stock_ms", "stage_ms", "speedup"}


def records(path: Path) -> list[dict]:
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    return [{k: v for k, v in row.items() if k not in TIMINGS} for row in rows]


@pytest.fixture()
def internnav_policy(policy_model_dir, tmp_path) -> str:
    """The untrained policy, as if trained on InternNav's prompt with 2 history frames: each step
    draws its phrase at random, so a prompt built twice a step would show."""
    copy = tmp_path / "policy"
    shutil.copytree(policy_model_dir, copy)
    (copy / "training.json").write_text(json.dumps({"settings": {"prompt": "internnav", "max_history": 2}}))
    return str(copy)


def test_eval_through_the_server_equals_in_process(internnav_policy, tmp_path, rendering):
    local = CliRunner().invoke(app, ["eval", "--model", internnav_policy, *COMMON, "--json", str(tmp_path / "local")])
    assert local.exit_code == 0, local.stderr
    args = ("--max-logprobs", "1000", "--set", "min_answer_margin=null")
    command = ["eval", "--model", internnav_policy, *COMMON, "--json", str(tmp_path / "remote")]
    with running(Path(internnav_policy), tmp_path / "server.log", *args) as server:
        remote = CliRunner().invoke(app, [*command, "--server", server.url])
        assert remote.exit_code == 0, remote.stderr
        assert server.metrics()['freqcache_steps_total{route="chat"}'] > 0
    served, expected = records(tmp_path / "remote"), records(tmp_path / "local")
    assert served == expected
    assert all(row["history"] == 2 for row in served if row["type"] == "episode")
    assert any(row.get("mean_reuse", 0) > 0 for row in served if row["strategy"] == "freqcache")


def test_a_server_whose_settings_no_arm_has_is_refused(policy_model_dir, tmp_path, rendering):
    args = ("--max-logprobs", "1000", "--set", "max_depth=3")  # an arm of --strategies freqcache has no depth bound
    with running(Path(policy_model_dir), tmp_path / "server.log", *args) as server:
        result = CliRunner().invoke(app, ["eval", "--model", policy_model_dir, *COMMON, "--server", server.url])
    one_line_error(result, "has them")


def test_a_bad_server_url_is_one_line(policy_model_dir):
    one_line_error(CliRunner().invoke(app, ["eval", "--model", policy_model_dir, "--server", "ftp://x"]), "http://")
