"""Names and constants shared by layers that must not import each other (and must stay light to import)."""

# The ``cache_strategy`` that leaves a model stock: not a strategy, never in the registry.
NO_STRATEGY = "none"

# The session ``generate`` runs in outside a ``session(name)`` block: always known to ``reset``.
DEFAULT_SESSION = "default"

# The Qwen2-VL image processor's own pixel bounds (shortest, longest): 56*56 .. 28*28*1280.
QWEN_PIXELS = (56 * 56, 28 * 28 * 1280)
