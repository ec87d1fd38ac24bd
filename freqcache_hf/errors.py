"""The one exception type users see from freqcache-hf: a clear, one-line reason."""


class FreqCacheError(ValueError):
    """Bad input or an unsupported setup (model, attention implementation, Transformers version)."""


def checkpoint_error(path: object, error: Exception) -> FreqCacheError:
    """One line for a checkpoint whose files are there but do not load (Transformers' or
    safetensors' own error, first line)."""
    lines = str(error).strip().splitlines() or [""]
    return FreqCacheError(f"cannot load the checkpoint {path}: {type(error).__name__}: {lines[0]}")
