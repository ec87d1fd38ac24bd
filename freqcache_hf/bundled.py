"""Files that ship inside the package (``freqcache_hf/data``), so a wheel works on its own."""

from __future__ import annotations

from pathlib import Path

DATA = Path(__file__).resolve().parent / "data"
# 12 frames of a real office walk (DeepVideoMVS sample scene, MIT licence; see its README).
DEMO_FRAMES = DATA / "frames"
