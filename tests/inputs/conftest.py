"""Fixtures of the inputs suite: what a new user tried on a fresh clone (issue 34), kept apart
from the behaviour tests so that each case stays fixed."""

from __future__ import annotations

import pytest


def _one_line_error(result, fragment: str) -> None:
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert "Traceback" not in result.stderr + result.stdout


@pytest.fixture()
def one_line_error():
    """``check(result, fragment)``: exit 2, one ``error:`` line holding ``fragment``, no traceback."""
    return _one_line_error
