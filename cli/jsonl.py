"""``--json FILE`` of ``freqcache run`` and ``freqcache eval``: JSON lines, one record per line
(``--json -``: on standard output, as each record comes).

The file is locked (an exclusive advisory ``flock``) while a command writes it, so a second
freqcache process on the same file is refused with one line instead of interleaving its lines.
It is opened without truncating and emptied only when the first record is written, so a command
that fails before that leaves an existing file alone (and a new one is not left behind). Each
record is one unbuffered write, so nothing is held back to fail when the file closes; a write
that fails (a full disk) is a ``RunError``: one line, exit code 2.
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
from pathlib import Path
from typing import Any

from freqcache_cli.checks import RunError, busy_message, try_lock

STDOUT = Path("-")


class JsonSink:
    """Writes records to ``path`` (nothing when ``path`` is None, standard output when it is ``-``)."""

    def __init__(self, path: Path | None, option: str = "--json") -> None:
        self.path, self.option = path, option
        self.handle: Any = None
        self.created = self.written = False

    def _error(self, error: OSError) -> RunError:
        return RunError(f"cannot write {self.option} {self.path}: {error.strerror or error}")

    def acquire(self) -> None:
        """Open and lock the file (created if missing, not truncated); RunError if another
        process holds it."""
        if self.path is None or self.path == STDOUT or self.handle is not None:
            return
        self.created = not self.path.exists()
        try:
            handle = self.path.open("ab", buffering=0)
        except OSError as error:
            raise self._error(error) from error
        if not try_lock(handle):
            handle.close()
            raise RunError(busy_message(self.option, self.path))
        self.handle = handle

    def write(self, record: dict[str, Any]) -> None:
        if self.path is None:
            return
        if self.path == STDOUT:
            print(json.dumps(record), flush=True)
            return
        self.acquire()
        data = (json.dumps(record) + "\n").encode()
        try:
            if not self.written:
                if stat.S_ISREG(os.fstat(self.handle.fileno()).st_mode):  # not /dev/stdout, a pipe, ...
                    self.handle.truncate(0)
                self.written = True
            while data:
                data = data[self.handle.write(data) :]
        except OSError as error:
            self.close()
            raise self._error(error) from error

    def close(self) -> None:
        """Release the file; a file this sink created and never wrote is removed. Never raises."""
        if self.handle is None:
            return
        handle, self.handle = self.handle, None
        with contextlib.suppress(OSError):
            handle.close()
        if self.created and not self.written and self.path is not None:
            with contextlib.suppress(OSError):
                self.path.unlink()
