"""The one exception type users see from freqcache-hf: a clear, one-line reason."""


class FreqCacheError(ValueError):
    """Bad input or an unsupported setup (model, attention implementation, Transformers version)."""
