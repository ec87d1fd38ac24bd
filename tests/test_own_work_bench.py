"""``benchmarks/own_work.py`` on an untrained policy: its replay does the loop's work (the same
step records), every timed function ran, and the timers are taken off after."""

from __future__ import annotations

import importlib.util

import pytest
import torch
from script_helpers import load_benchmark

pytestmark = pytest.mark.skipif(importlib.util.find_spec("miniworld") is None, reason="needs the sim extra")


def test_the_replay_is_the_loops_work_function_by_function(policy_model_dir, rendering, capsys):
    from freqcache_hf.step import planner

    own_work = load_benchmark("own_work")
    keys, threads = planner.image_keys, torch.get_num_threads()
    args = ["--model", policy_model_dir, "--episodes", "2", "--max-steps", "4", "--history", "0", "--repeats", "1"]
    (result,) = own_work.main(args)
    assert result["same"] == 1.0  # the replay's step records equal the loop's, timings aside
    assert all(result[label] > 0 for *_, label in own_work.TIMED if label != "margin verdict")
    assert 0 < result["own"] < result["total"]
    assert planner.image_keys is keys and torch.get_num_threads() == threads  # the timers are off again
    assert "records equal the loop's: yes" in capsys.readouterr().out
