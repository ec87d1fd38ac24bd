"""docs/cost-model.md's estimates are what ``benchmarks/cost_model.py`` prints, and its formula
holds its edge cases: nothing reused, nothing drafted and no own work is stock's time and one
pass; every answer repeated is one pass."""

from dataclasses import replace
from pathlib import Path

import pytest
from script_helpers import load_benchmark

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def cost_model():
    return load_benchmark("cost_model")


@pytest.mark.parametrize("argv", [[], ["--fired", "0"]])
def test_the_docs_show_what_the_model_prints(cost_model, argv, capsys):
    cost_model.main(argv)
    page = (ROOT / "docs" / "cost-model.md").read_text()
    for line in capsys.readouterr().out.splitlines():
        assert line in page, line


def test_nothing_saved_is_stocks_time_and_one_pass(cost_model):
    # Nothing reused, nothing drafted: stock's prefill, and a pass more (the last prompt token's).
    loop = replace(cost_model.Loop(), reuse=0.0, fired=0.0, own_ms=0.0)
    plain = cost_model.system2_ms(loop, 0.1, 30.0, drafting=False)
    assert plain["freqcache"] == pytest.approx(plain["stock"] + 30.0)
    always = replace(loop, repeat=1.0)  # every answer repeats: one pass
    assert cost_model.system2_ms(always, 0.1, 30.0, drafting=True)["passes"] == pytest.approx(1.0)
