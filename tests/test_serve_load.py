"""``benchmarks/serve_load.py`` on a small load: it runs a real server per phase, finds every robot
equal to its solo run and the soak's memory within the budget, and prints what the note quotes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from script_helpers import BENCHMARKS

pytest.importorskip("fastapi")


@pytest.mark.slow
def test_serve_load_small(tmp_path):
    args = ["--robots", "2", "--steps", "3", "--soak", "8", "--budget", "1MiB", "--size", "tiny"]
    done = subprocess.run(
        [sys.executable, str(BENCHMARKS / "serve_load.py"), *args], capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)
    assert result["robots_equal_to_solo"] == "2 of 2"
    assert result["freqcache"]["steps"] == result["none"]["steps"] == 6
    assert result["soak"]["steps"] == 8 and result["soak"]["max_bytes_held"] <= 2**20
    assert result["soak"]["evictions"] > 0
