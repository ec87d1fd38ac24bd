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


class Controller:
    """Stands in for ``model.freqcache``: sessions of a given size, closed on eviction."""

    def __init__(self, sizes: dict[str, int]) -> None:
        self.sizes, self.closed = sizes, []
        self.sessions = {name: self.Held(size) for name, size in sizes.items()}

    class Held:
        def __init__(self, size: int) -> None:
            self.size = size

        def nbytes(self) -> int:
            return self.size

    def close(self, name: str) -> None:
        self.closed.append(name)
        self.sessions.pop(name, None)


def test_the_budget_evicts_idle_sessions_least_recently_used_first():
    from freqcache_serve.sessions import SessionTable

    table = SessionTable(max_sessions=8, memory_budget=250)
    old, queued, recent, current = (table.create() for _ in range(4))
    for age, session in enumerate((old, queued, recent, current)):
        session.last_used, session.steps = age, 1
    queued.busy = current.busy = True  # a step of queued waits; current's just ran
    controller = Controller({s.id: 100 for s in (old, queued, recent, current)})
    assert table.account(controller, current.id) == [old.id, recent.id]  # the queued one is left alone
    assert table.bytes_held == 200 and old.evicted and recent.evicted and not queued.evicted
    assert table.account(Controller({current.id: 300}), current.id) == [current.id]  # alone above it: last


def test_a_full_table_reclaims_a_session_that_holds_nothing():
    from freqcache_serve.errors import ApiError
    from freqcache_serve.sessions import SessionTable

    table = SessionTable(max_sessions=3, memory_budget=10**9, replica="gpu0")
    first, second = table.create(), table.create()
    assert first.id.startswith("gpu0.") and len(first.id) > 20
    first.last_used, second.last_used = 0, 1
    third = table.create()  # first never stepped: it makes room
    assert first.id not in table.sessions and {second.id, third.id} <= set(table.sessions)
    second.steps = third.steps = 1
    with pytest.raises(ApiError, match="delete one first"):
        table.create()
