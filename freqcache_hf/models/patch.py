"""``from_pretrained(..., cache_strategy=...)`` for every Transformers model class.

The patch is installed once and only pops two keyword arguments: without ``cache_strategy``
loading is stock; with ``"none"`` (or ``None``) too, and the model gets a do-nothing
``model.freqcache`` (:class:`~freqcache_hf.models.stock.StockController`) so that a loop written
for FreqCache runs unchanged on it. With a strategy it checks the Transformers version and the model
family, then attaches a :class:`~freqcache_hf.models.qwen2_5_vl.FreqCacheController`.

``import freqcache_hf`` calls :func:`enable_on_import`: if Transformers' model code is loaded
already the patch goes in at once, otherwise an import hook puts it in right after
``transformers.modeling_utils`` has loaded, so that importing the package costs no torch or
Transformers import. :func:`enable` installs it at once. This module imports no Transformers
internals at import time, so importing freqcache_hf works on any version.
"""

from __future__ import annotations

import importlib.abc
import importlib.util
import sys
from typing import Any

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.models.stock import StockController
from freqcache_hf.names import NO_STRATEGY

MODELING_UTILS = "transformers.modeling_utils"
_ABSENT = object()  # no cache_strategy keyword at all: loading is left entirely alone

_original_from_pretrained: Any = None


def _from_pretrained(cls, *args: Any, cache_strategy: Any = _ABSENT, freqcache_config: Any = None, **kwargs: Any):
    if cache_strategy is _ABSENT or cache_strategy is None or cache_strategy == NO_STRATEGY:
        if freqcache_config is not None:
            raise FreqCacheError("freqcache_config was given without a cache_strategy")
        model = _original_from_pretrained(cls, *args, **kwargs)
        if cache_strategy is not _ABSENT:
            model.freqcache = StockController(model)
        return model
    from freqcache_hf.models.backends import check_transformers_version
    from freqcache_hf.selection.registry import make_strategy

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
    """Install the ``cache_strategy`` keyword on ``PreTrainedModel.from_pretrained`` now
    (idempotent; imports Transformers' model code)."""
    from transformers import PreTrainedModel

    _install(PreTrainedModel)


def _install(pretrained_model: type) -> None:
    global _original_from_pretrained
    _PatchOnImport.remove()
    if _original_from_pretrained is not None:
        return
    _original_from_pretrained = pretrained_model.__dict__["from_pretrained"].__func__
    pretrained_model.from_pretrained = classmethod(_from_pretrained)


def enable_on_import() -> None:
    """Install the patch as soon as Transformers' model code is loaded: now if it is, else from an
    import hook (what ``import freqcache_hf`` does)."""
    if MODELING_UTILS in sys.modules:
        _install(sys.modules[MODELING_UTILS].PreTrainedModel)
    elif _original_from_pretrained is None and not any(isinstance(f, _PatchOnImport) for f in sys.meta_path):
        sys.meta_path.insert(0, _PatchOnImport())


class _PatchOnImport(importlib.abc.MetaPathFinder):
    """Finds ``transformers.modeling_utils`` through the other finders and wraps its loader so that
    the patch goes in once the module has run; then leaves ``sys.meta_path``."""

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != MODELING_UTILS:
            return None
        self.remove()
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            return spec
        run = spec.loader.exec_module

        def exec_module(module: Any) -> None:
            run(module)
            _install(module.PreTrainedModel)

        spec.loader.exec_module = exec_module
        return spec

    @staticmethod
    def remove() -> None:
        sys.meta_path[:] = [f for f in sys.meta_path if not isinstance(f, _PatchOnImport)]


def disable() -> None:
    """Restore the stock ``from_pretrained`` (or drop the pending import hook). Models already
    loaded keep their controller."""
    global _original_from_pretrained
    _PatchOnImport.remove()
    if _original_from_pretrained is None:
        return
    from transformers import PreTrainedModel

    PreTrainedModel.from_pretrained = classmethod(_original_from_pretrained)
    _original_from_pretrained = None
