"""How the command line answers: one ``error:`` line and exit code 2 for bad input, exit code 130
for Ctrl-C, the library's notes as ``note:`` lines, everything else on stderr but the data."""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Iterator
from typing import Any

import typer

from freqcache_cli.checks import RunError
from freqcache_hf.errors import FreqCacheError, FreqCacheWarning
from freqcache_nav.errors import NavError

USAGE_ERROR = 2
INTERRUPTED = 130  # the shell's code for a run ended by Ctrl-C (SIGINT)


def fail(message: str) -> None:
    """One line on stderr, exit code 2."""
    print(f"error: {message}", file=sys.stderr)
    raise typer.Exit(USAGE_ERROR)


def log(message: str) -> None:
    """A line for the person at the terminal (stderr): progress, notes, warnings."""
    print(message, file=sys.stderr)


@contextlib.contextmanager
def one_line_errors(os_error: str = "") -> Iterator[None]:
    """Bad input and failed I/O in the block as one ``error:`` line, exit code 2: a ``RunError``, a
    ``FreqCacheError`` or a ``NavError`` in its own words, an ``OSError`` as its reason and file after
    ``os_error`` (what was being done, e.g. ``"cannot write: "``)."""
    try:
        yield
    except (RunError, FreqCacheError, NavError) as error:
        fail(str(error))
    except OSError as error:
        fail(f"{os_error}{error.strerror or error} ({error.filename or ''})")


_NOTES_SAID: set[str] = set()  # the library's notes (FreqCacheWarning) printed by this command
_OTHER_WARNINGS: list[Any] = [warnings.showwarning]  # how the other warnings are shown


def print_note(message: Any, category: type, filename: str, lineno: int, file: Any = None, line: Any = None) -> None:
    """``warnings.showwarning`` for the command line: the library's notes as one ``note:`` line on
    stderr, each once per command; any other warning as Python prints it."""
    if not issubclass(category, FreqCacheWarning):
        _OTHER_WARNINGS[0](message, category, filename, lineno, file, line)
        return
    if str(message) not in _NOTES_SAID:
        _NOTES_SAID.add(str(message))
        log(f"note: {message}")


def say_notes_once() -> None:
    """From now on, each of the library's notes is one ``note:`` line, once (per command)."""
    _NOTES_SAID.clear()
    warnings.simplefilter("always", FreqCacheWarning)  # the command says each once, whatever said it before
    if warnings.showwarning is not print_note:
        _OTHER_WARNINGS[0], warnings.showwarning = warnings.showwarning, print_note
