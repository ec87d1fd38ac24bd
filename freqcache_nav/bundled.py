"""Files that ship inside the harness package, so a wheel's ``freqcache eval`` works on its own."""

from __future__ import annotations

from pathlib import Path

# The System 2 policy `freqcache eval` runs by default (scripts/train_policy.py wrote it).
DEFAULT_POLICY = Path(__file__).resolve().parent / "data" / "policy"
