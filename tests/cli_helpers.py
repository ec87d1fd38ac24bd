"""What the command-line tests check of a result: one line of error, exit 2, no traceback."""

from __future__ import annotations


def one_line_error(result, fragment: str) -> None:
    """``result`` (a CliRunner result) exited 2 with one ``error:`` line holding ``fragment``."""
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert "Traceback" not in result.stderr + result.stdout
