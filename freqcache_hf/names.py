"""Names shared by layers that must not import each other (and must stay light to import)."""

# The ``cache_strategy`` that leaves a model stock: not a strategy, never in the registry.
NO_STRATEGY = "none"

# The session ``generate`` runs in outside a ``session(name)`` block: always known to ``reset``.
DEFAULT_SESSION = "default"
