"""The device check (``benchmarks/device_check.py``) on a tiny config: it runs on a CPU, its
figures are consistent, and in float32 drafting returns the undrafted answer at every step."""

import json

import pytest
from script_helpers import load_benchmark

ARMS = ("stock", "freqcache", "drafting")


@pytest.fixture(scope="module")
def device_check():
    return load_benchmark("device_check")


def test_the_device_check_runs_on_a_tiny_config(device_check, tmp_path, capsys):
    args = ["--shape", "tiny", "--steps", "3", "--history", "2", "--max-new-tokens", "6", "--device", "cpu",
            "--out", str(tmp_path)]  # fmt: skip
    result = device_check.main(args)
    assert json.loads((tmp_path / "device_check.json").read_text())["summary"] == result["summary"]
    rows, summary = result["rows"], result["summary"]
    assert len(rows) == 3 and summary["steps"] == 2  # step 0 computes everything: left out
    assert rows[0]["freqcache_equals_stock"]  # nothing to reuse yet: stock's own computation
    assert all(row["drafted_equals_undrafted"] for row in rows)  # float32: token for token
    assert all(0 < row["reuse"]["freqcache"] == row["reuse"]["drafting"] for row in rows[1:])
    assert all(row["passes"]["drafting"] <= row["decoded"] == row["passes"]["freqcache"] for row in rows)
    assert all(row["accepted"] <= row["drafted"] for row in rows)
    assert all(row["passes"]["stock"] == row["decoded"] - 1 for row in rows)  # its prefill gives the first token
    # Timings are the benchmark's to report, not this test's to judge: only that each arm has them.
    assert all({"total_ms", "before_decode_ms", "decode_ms", "ms_per_pass"} <= set(summary[arm]) for arm in ARMS)
    assert summary["drafting"]["tokens_per_pass"] >= 1.0
    assert result["machine"]["dtype"] == "torch.float32" and result["machine"]["attention"] == "sdpa"
    assert "over steps 1.." in capsys.readouterr().out


def test_the_published_shapes_are_qwens(device_check):
    seven, three = device_check.SHAPES["7b"]["text"], device_check.SHAPES["3b"]["text"]
    assert (seven["hidden_size"], seven["num_hidden_layers"], seven["num_key_value_heads"]) == (3584, 28, 4)
    assert (three["hidden_size"], three["num_hidden_layers"], three["num_key_value_heads"]) == (2048, 36, 2)
