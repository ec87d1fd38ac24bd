"""``from_pretrained(..., cache_strategy=...)`` for every Transformers model class.

The patch is installed once (``enable()``, done on ``import freqcache_hf``) and only pops two
keyword arguments: without ``cache_strategy`` (or with ``"none"``) loading is stock. With a
strategy it checks the Transformers version and the model family, then attaches a
:class:`~freqcache_hf.models.qwen2_5_vl.FreqCacheController`.
This module imports no Transformers internals, so importing freqcache_hf works on any version.
"""

from __future__ import annotations

from typing import Any

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.models.backends import check_transformers_version
from freqcache_hf.selection.registry import NO_STRATEGY, make_strategy

_original_from_pretrained: Any = None


def _from_pretrained(cls, *args: Any, cache_strategy: str | None = None, freqcache_config: Any = None, **kwargs: Any):
    if cache_strategy is None or cache_strategy == NO_STRATEGY:
        if freqcache_config is not None:
            raise FreqCacheError("freqcache_config was given without a cache_strategy")
        return _original_from_pretrained(cls, *args, **kwargs)
    make_strategy(cache_strategy, freqcache_config)  # a bad name or setting fails here, before the weights load
    check_transformers_version()

    from transformers import Qwen2_5_VLForConditionalGeneration

    if not issubclass(cls, Qwen2_5_VLForConditionalGeneration):
        raise FreqCacheError(
            f"cache_strategy={cache_strategy!r} needs a Qwen2.5-VL model (Qwen2_5_VLForConditionalGeneration "
            f"or a subclass); {cls.__name__} is not one"
        )
    from freqcache_hf.models.qwen2_5_vl import attach

    model = _original_from_pretrained(cls, *args, **kwargs)
    source = args[0] if args else kwargs.get("pretrained_model_name_or_path")
    attach(model, cache_strategy, freqcache_config, checkpoint=source)
    return model


def enable() -> None:
    """Install the ``cache_strategy`` keyword on ``PreTrainedModel.from_pretrained`` (idempotent)."""
    global _original_from_pretrained
    from transformers import PreTrainedModel

    if _original_from_pretrained is not None:
        return
    _original_from_pretrained = PreTrainedModel.__dict__["from_pretrained"].__func__
    PreTrainedModel.from_pretrained = classmethod(_from_pretrained)


def disable() -> None:
    """Restore the stock ``from_pretrained``. Models already loaded keep their controller."""
    global _original_from_pretrained
    from transformers import PreTrainedModel

    if _original_from_pretrained is None:
        return
    PreTrainedModel.from_pretrained = classmethod(_original_from_pretrained)
    _original_from_pretrained = None
