"""``--json FILE``: one writer at a time (an advisory lock), and no file left by a run that wrote nothing."""

from __future__ import annotations

import pytest
from cli_helpers import json_records, one_line_error

from freqcache_cli.app import app
from freqcache_hf.bundled import DEMO_FRAMES


def test_a_json_file_takes_one_writer(tmp_path):
    from freqcache_cli.checks import RunError
    from freqcache_cli.jsonl import JsonSink

    path = tmp_path / "run.jsonl"
    first, second = JsonSink(path), JsonSink(path)
    first.write({"step": 0})
    with pytest.raises(RunError, match="is being written by another freqcache process"):
        second.write({"step": 99})
    first.write({"step": 1})
    first.close()
    assert json_records(path.read_text()) == [{"step": 0}, {"step": 1}]
    second.write({"step": 0})  # free again: a new run starts the file afresh
    second.close()
    assert json_records(path.read_text()) == [{"step": 0}]


def test_a_sink_that_never_wrote_leaves_no_file(tmp_path):
    from freqcache_cli.jsonl import JsonSink

    sink = JsonSink(tmp_path / "new.jsonl")
    sink.acquire()
    sink.close()
    assert not (tmp_path / "new.jsonl").exists()


def test_run_refuses_a_json_file_another_run_holds(runner, tmp_path, no_model_loading):
    import fcntl

    path = tmp_path / "run.jsonl"
    path.write_text('{"step": 0}\n')
    with path.open("a") as holder:
        fcntl.flock(holder.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        result = runner.invoke(app, ["run", str(DEMO_FRAMES), "-i", "Go.", "--json", str(path)])
    one_line_error(result, f"--json {path} is being written by another freqcache process")
    assert path.read_text() == '{"step": 0}\n'
