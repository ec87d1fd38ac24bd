"""The KV engine's settings as a controller carries them: ``configure`` and the attributes it backs.

Shared by FreqCache's controller and the stock one, so that a loop which sets them runs on both
arms of an A/B comparison and a bad value is refused on both (on the stock arm they change nothing).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from freqcache_hf.errors import FreqCacheError

if TYPE_CHECKING:  # freqcache_hf.kv imports torch; importing the package must not
    from freqcache_hf.kv.config import CacheConfig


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

    def configure_store(self, **settings: Any) -> CacheConfig:
        """The earlier name of :meth:`configure` (the same settings, the same checks)."""
        return self.configure(**settings)

    def _config_changed(self) -> None:
        """Apply a new ``config`` to what is already kept (nothing, unless a controller keeps some)."""

    # Every setting reads as an attribute too; assigning one goes through ``configure`` and its
    # checks (tests/inputs check that these are CacheConfig's fields).
    max_bytes = _setting("max_bytes")
    location = _setting("location")
    max_depth = _setting("max_depth")
    depth_action = _setting("depth_action")
    blend_share = _setting("blend_share")
    reuse_history = _setting("reuse_history")
    max_text_edit = _setting("max_text_edit")
    max_vision_frames = _setting("max_vision_frames")
