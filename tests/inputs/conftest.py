"""Fixtures of the inputs suite: what a new user tried on a fresh clone (issue 34), kept apart
from the behaviour tests so that each case stays fixed."""

from __future__ import annotations

import pytest
from cli_helpers import one_line_error as _one_line_error


@pytest.fixture()
def one_line_error():
    """``check(result, fragment)``: exit 2, one ``error:`` line holding ``fragment``, no traceback."""
    return _one_line_error
