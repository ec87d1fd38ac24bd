"""Everything that differs between the supported Transformers lines, behind one small interface.

The engine (``freqcache_hf.kv``), the planner and the controller import no Transformers
internals: whatever they need from the model goes through a :class:`Backend`, chosen once from
the installed version. Supported: 4.51.x (InternNav's pin) and 5.27.x.
"""

from __future__ import annotations

import functools

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.models.backends.base import KV, Backend

SUPPORTED_LINES = ("4.51", "5.27")

__all__ = ["KV", "SUPPORTED_LINES", "Backend", "backend", "check_transformers_version"]


def _line(version: str) -> str:
    try:
        major, minor = (int(part) for part in version.split(".")[:2])
    except ValueError as error:
        raise FreqCacheError(f"cannot read the Transformers version {version!r}") from error
    return f"{major}.{minor}"


def check_transformers_version(version: str | None = None) -> str:
    """The supported line of ``version`` (default: the installed one), or a clear error."""
    import transformers

    version = version or transformers.__version__
    line = _line(version)
    if line not in SUPPORTED_LINES:
        raise FreqCacheError(
            f"freqcache-hf supports transformers 4.51.x and 5.27.x (tested: 4.51.0, 5.27.1); found {version}"
        )
    return line


@functools.cache
def backend() -> Backend:
    """The back-end of the installed Transformers line."""
    if check_transformers_version() == "4.51":
        from freqcache_hf.models.backends.v4_51 import Transformers451

        return Transformers451()
    from freqcache_hf.models.backends.v5_27 import Transformers527

    return Transformers527()
