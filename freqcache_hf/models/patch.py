"""``from_pretrained(..., cache_strategy=...)`` for every Transformers model class.

The patch is installed once and only pops two keyword arguments: without ``cache_strategy``
loading is stock; with ``"none"`` (or ``None``) too, and the model gets a do-nothing
``model.freqcache`` (:class:`~freqcache_hf.models.stock.StockController`) so that a loop written
for FreqCache runs unchanged on it. With a strategy it checks the Transformers version and the model
family, then attaches a :class:`~freqcache_hf.models.qwen2_5_vl.FreqCacheController`. With either,
a Qwen2.5-VL class (a subclass too) loads its checkpoint as the stock class does on every line,
and a load that left part of the language model or the vision tower random is refused.

``import freqcache_hf`` calls :func:`enable_on_import`: if Transformers' model code is loaded
already the patch goes in at once, otherwise an import hook puts it in right after
``transformers.modeling_utils`` has run, so that importing the package costs no torch or
Transformers import. :func:`enable` installs it at once. The stock method is kept on the class
and the patch is recognised there (not by a flag here), so installing twice, reloading either
module or installing from two threads leaves one patch. This module imports no Transformers
internals at import time, so importing freqcache_hf works on any version.
"""

from __future__ import annotations

import importlib.abc
import sys
import threading
from typing import Any

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.models.stock import StockController
from freqcache_hf.names import NO_STRATEGY

MODELING_UTILS = "transformers.modeling_utils"
_ABSENT = object()  # no cache_strategy keyword at all: loading is left entirely alone

_ORIGINAL = "_freqcache_stock_from_pretrained"  # where the stock method is kept, on PreTrainedModel
_LOCK = threading.RLock()
_hook_wanted = False  # the import hook patches only while this is set (enable_on_import, not disable)


def _from_pretrained(cls, *args: Any, cache_strategy: Any = _ABSENT, freqcache_config: Any = None, **kwargs: Any):
    stock = getattr(cls, _ORIGINAL)
    if cache_strategy is _ABSENT or cache_strategy is None or cache_strategy == NO_STRATEGY:
        if freqcache_config is not None:
            raise FreqCacheError("freqcache_config was given without a cache_strategy")
        if cache_strategy is _ABSENT:
            return stock(cls, *args, **kwargs)
        loaded = _load(stock, cls, args, kwargs)
        _model_of(loaded).freqcache = StockController(_model_of(loaded))
        return loaded
    from freqcache_hf.config import Settings
    from freqcache_hf.models.backends import check_transformers_version
    from freqcache_hf.selection.registry import strategy_class

    strategy_class(cache_strategy)  # an unknown strategy is named first
    check_transformers_version()
    settings = Settings.parse(cache_strategy, freqcache_config)  # parsed once, before the weights load

    from transformers import Qwen2_5_VLForConditionalGeneration

    if not issubclass(cls, Qwen2_5_VLForConditionalGeneration):
        raise FreqCacheError(
            f"cache_strategy={cache_strategy!r} needs a Qwen2.5-VL model (Qwen2_5_VLForConditionalGeneration "
            f"or a subclass); {cls.__name__} is not one"
        )
    from freqcache_hf.models.qwen2_5_vl import attach

    loaded = _load(stock, cls, args, kwargs)
    source = args[0] if args else kwargs.get("pretrained_model_name_or_path")
    attach(_model_of(loaded), settings, checkpoint=source)
    return loaded


def _model_of(loaded: Any) -> Any:
    """The model of what ``from_pretrained`` returned (a ``(model, loading_info)`` pair when asked)."""
    return loaded[0] if isinstance(loaded, tuple) else loaded


def _load(stock: Any, cls: type, args: tuple, kwargs: dict[str, Any]) -> Any:
    """The stock ``from_pretrained``; for a Qwen2.5-VL class on a supported line, with the line's
    keywords for subclasses (``Backend.load_keywords``) and refused, in one line, where the
    checkpoint left part of the language model or the vision tower randomly initialised."""
    from transformers import Qwen2_5_VLForConditionalGeneration

    from freqcache_hf.models.backends import backend, check_transformers_version

    if not issubclass(cls, Qwen2_5_VLForConditionalGeneration):
        return stock(cls, *args, **kwargs)
    try:
        check_transformers_version()
    except FreqCacheError:  # cache_strategy="none" on another line: loaded as it is
        return stock(cls, *args, **kwargs)
    wants_info = kwargs.pop("output_loading_info", False)
    model, info = stock(cls, *args, **{**backend().load_keywords(cls), **kwargs}, output_loading_info=True)
    check_loaded(model, info["missing_keys"])
    return (model, info) if wants_info else model


def check_loaded(model: Any, missing_keys: Any) -> None:
    """Refuse a model whose checkpoint lacked weights of its language model's or vision tower's
    modules (Transformers initialised them at random and only logged it): its answers would be
    noise. Parameters a subclass adds of its own (InternVLA-N1's ``latent_queries``) are its concern."""
    from freqcache_hf.models.backends import backend

    owned = (backend().text_model(model), backend().vision_tower(model))
    prefixes = [name for name, module in model.named_modules() if any(module is part for part in owned)]
    lacking = [key for key in missing_keys for prefix in prefixes
               if key.startswith(prefix + ".") and "." in key[len(prefix) + 1 :]]  # fmt: skip
    if lacking:
        raise FreqCacheError(
            f"{type(model).__name__} loaded without {len(lacking)} weights of its language model and vision tower "
            f"(e.g. {lacking[0]}), which would be random: the checkpoint's names do not match the class's modules "
            f"under Transformers {backend().line}"
        )


_from_pretrained.freqcache_patch = True


def _is_patched(pretrained_model: type) -> bool:
    return getattr(pretrained_model.__dict__["from_pretrained"].__func__, "freqcache_patch", False)


def enable() -> None:
    """Install the ``cache_strategy`` keyword on ``PreTrainedModel.from_pretrained`` now
    (idempotent; imports Transformers' model code)."""
    from transformers import PreTrainedModel

    _install(PreTrainedModel)


def _install(pretrained_model: type) -> None:
    with _LOCK:
        if _is_patched(pretrained_model):
            return
        setattr(pretrained_model, _ORIGINAL, pretrained_model.__dict__["from_pretrained"].__func__)
        pretrained_model.from_pretrained = classmethod(_from_pretrained)


def enable_on_import() -> None:
    """Install the patch as soon as Transformers' model code is loaded: now if it is, else from an
    import hook (what ``import freqcache_hf`` does)."""
    global _hook_wanted
    module = sys.modules.get(MODELING_UTILS)
    if getattr(module, "PreTrainedModel", None) is not None:
        _install(module.PreTrainedModel)
    elif module is not None:  # being imported (another thread): wait for it, then patch
        enable()
    else:
        with _LOCK:
            _hook_wanted = True
            if not any(isinstance(finder, _PatchOnImport) for finder in sys.meta_path):
                sys.meta_path.insert(0, _PatchOnImport())


class _PatchOnImport(importlib.abc.MetaPathFinder):
    """Finds ``transformers.modeling_utils`` through the finders after it and hands out its spec
    with a loader that installs the patch once the module has run. It stays in ``sys.meta_path``
    (never edited while an import may walk it) and does nothing once the patch is in or
    :func:`disable` was called."""

    def __init__(self) -> None:
        self._busy = threading.local()

    def find_spec(self, name: str, path: Any = None, target: Any = None) -> Any:
        if name != MODELING_UTILS or not _hook_wanted or getattr(self._busy, "on", False):
            return None
        self._busy.on = True  # the finders below may ask the meta path again
        try:
            finders = [f for f in list(sys.meta_path) if f is not self and hasattr(f, "find_spec")]
            spec = next((s for f in finders if (s := f.find_spec(name, path, target)) is not None), None)
        finally:
            self._busy.on = False
        if spec is not None and spec.loader is not None:
            spec.loader = _PatchAfterRun(spec.loader)
        return spec


class _PatchAfterRun(importlib.abc.Loader):
    """Runs a module with its own loader, then installs the patch on the ``PreTrainedModel`` it
    defined. A proxy, so that a loader shared with other modules (a zip archive's) is left alone."""

    def __init__(self, loader: Any) -> None:
        self.loader = loader

    def create_module(self, spec: Any) -> Any:
        return self.loader.create_module(spec)

    def exec_module(self, module: Any) -> None:
        self.loader.exec_module(module)
        if _hook_wanted:
            _install(module.PreTrainedModel)

    def __getattr__(self, name: str) -> Any:  # get_source, get_resource_reader, ...: the loader's own
        return getattr(self.loader, name)


def disable() -> None:
    """Restore the stock ``from_pretrained`` and stop the import hook. Models already loaded keep
    their controller."""
    global _hook_wanted
    with _LOCK:
        _hook_wanted = False
        pretrained_model = getattr(sys.modules.get(MODELING_UTILS), "PreTrainedModel", None)
        if pretrained_model is not None and _is_patched(pretrained_model):
            pretrained_model.from_pretrained = classmethod(getattr(pretrained_model, _ORIGINAL))
