"""What freqcache-hf tells a user: one exception type with a clear, one-line reason, and one
warning type for what is said once."""

from __future__ import annotations

from collections.abc import Iterable

from freqcache_hf.names import DEFAULT_SESSION


class FreqCacheError(ValueError):
    """Bad input or an unsupported setup (model, attention implementation, Transformers version)."""


def checkpoint_error(path: object, error: Exception) -> FreqCacheError:
    """One line for a checkpoint whose files are there but do not load (Transformers' or
    safetensors' own error, first line)."""
    lines = str(error).strip().splitlines() or [""]
    return FreqCacheError(f"cannot load the checkpoint {path}: {type(error).__name__}: {lines[0]}")


def check_session_known(name: str | None, known: Iterable[str]) -> None:
    """``reset(name)`` is for a session that has run (or the implicit ``default`` one, or every
    session with None): a typo would leave a robot's history in place. Both arms of an A/B loop
    check it alike."""
    known = set(known)
    if name is None or name == DEFAULT_SESSION or name in known:
        return
    names = ", ".join(repr(n) for n in sorted(known)) or "none yet"
    raise FreqCacheError(
        f"reset({name!r}): no session of that name has run (sessions: {names}); a new session starts empty"
    )


class FreqCacheWarning(UserWarning):
    """Something a user should hear once: a setting FreqCache changed for this checkpoint, or a
    check that keeps undoing the reuse. The command line prints it as one ``note:`` line."""
