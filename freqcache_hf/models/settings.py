"""The KV engine's settings as a controller carries them: ``configure`` and the attributes it backs.

Shared by FreqCache's controller and the stock one, so that a loop which sets them runs on both
arms of an A/B comparison and a bad value is refused on both (on the stock arm they change nothing).
"""

from __future__ import annotations

from typing import Any

from freqcache_hf.errors import FreqCacheError
from freqcache_hf.kv.config import CacheConfig
from freqcache_hf.kv.config import setting_names as cache_setting_names


def _setting(name: str) -> property:
    """``controller.NAME`` reads ``controller.config.NAME``; assigning it calls ``configure``."""
    return property(
        lambda self: getattr(self.config, name),
        lambda self, value: self.configure(**{name: value}),
        doc=f"The cache setting {name} (see CacheConfig); assigning it goes through configure.",
    )


class CacheSettings:
    """``config`` (a :class:`~freqcache_hf.kv.config.CacheConfig`) and the one way to change it."""

    config: CacheConfig

    def configure(self, **settings: Any) -> CacheConfig:
        """Change the KV engine's settings (see :class:`~freqcache_hf.kv.config.CacheConfig`:
        the frame store's ``max_bytes`` and ``location``, ``max_depth``, ``depth_action``,
        ``blend_share``, ``reuse_history``, ``max_text_edit``, ``max_vision_frames``) for every session. An
        unknown name or a bad value raises FreqCacheError and changes nothing."""
        try:
            self.config = self.config.replace(settings)
        except ValueError as error:
            raise FreqCacheError(str(error)) from error
        self._config_changed()
        return self.config

    def _config_changed(self) -> None:
        """Apply a new ``config`` to what is already kept (nothing, unless a controller keeps some)."""


# Every setting reads as an attribute too; assigning one goes through ``configure`` and its checks.
for _name in cache_setting_names():
    setattr(CacheSettings, _name, _setting(_name))
