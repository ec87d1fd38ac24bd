"""``freqcache serve``'s settings and command line: bad settings are one ``error:`` line and exit 2
before the model loads, the address is taken before it loads, and the server's pure parts
(sizes, InternNav's answer keys, the settings' rules) do what they say."""

from __future__ import annotations

import socket

import pytest
from cli_helpers import one_line_error

from freqcache_cli.app import app
from freqcache_hf.errors import FreqCacheError
from freqcache_serve.internnav import parse_answer
from freqcache_serve.settings import ServeSettings, is_loopback

pytest.importorskip("fastapi")


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--host", "0.0.0.0"], "reachable from other machines"),
        (["--memory-budget", "lots"], "--memory-budget expects a size"),
        (["--max-body", "12XB"], "--max-body expects a size"),
        (["--timeout", "0"], "timeout_s must be above 0"),
        (["--strategy", "nonesuch"], "nonesuch"),
        (["--set", "alpha_max=5"], "alpha_max"),
        (["--token-file", "/nonexistent/token"], "--token-file /nonexistent/token: cannot read it"),
        (["/nonexistent/model"], "/nonexistent/model"),
    ],
)
def test_bad_settings_are_one_line_before_the_model_loads(runner, no_model_loading, args, message):
    one_line_error(runner.invoke(app, ["serve", *args]), message)


def test_a_short_token_is_refused(runner, tmp_path):
    (tmp_path / "token").write_text("short\n")
    result = runner.invoke(app, ["serve", "--token-file", str(tmp_path / "token")])
    assert result.exit_code == 2 and "at least 16 characters" in result.stderr


def test_a_busy_port_is_one_line_before_the_model_loads(runner, no_model_loading):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        one_line_error(
            runner.invoke(app, ["serve", "--port", str(taken.getsockname()[1])]), "cannot listen on 127.0.0.1"
        )


def test_settings_rules():
    assert is_loopback("127.0.0.5") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.2") and not is_loopback("example.org")
    ServeSettings(host="0.0.0.0", insecure=True)
    ServeSettings(host="0.0.0.0", token="x" * 16)
    with pytest.raises(FreqCacheError, match="queue_size must be at least 1"):
        ServeSettings(queue_size=0)
    with pytest.raises(FreqCacheError, match="serve setting port must be an integer"):
        ServeSettings(port="80")


def test_internnavs_answer_keys():
    assert parse_answer("212 97") == {"pixel_goal": [97, 212]}
    assert parse_answer("←←↑") == {"discrete_action": [2, 2, 1]}
    assert parse_answer("STOP") == {"discrete_action": [0]}
    assert parse_answer("↓") == {"discrete_action": [5]}
    assert parse_answer("go 3") == {"discrete_action": []}
