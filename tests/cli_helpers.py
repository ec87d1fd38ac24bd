"""What the command-line tests share: a folder of the bundled frames, JSON lines read back, and
what they check of a result (one line of error, exit 2, no traceback)."""

from __future__ import annotations

import json
from pathlib import Path

from PIL import Image

from freqcache_hf.bundled import DEMO_FRAMES


def frames_folder(tmp_path: Path, count: int = 3, size=(196, 140), mode: str = "RGB", name: str = "frames") -> Path:
    """``count`` of the bundled office frames (every third), resized, as PNGs in ``tmp_path / name``."""
    folder = tmp_path / name
    folder.mkdir(exist_ok=True)
    for index in range(count):
        with Image.open(DEMO_FRAMES / f"{3 * index:04d}.jpg") as image:
            image.convert(mode).resize(size).save(folder / f"frame{index}.png")
    return folder


def json_records(text: str) -> list[dict]:
    """The JSON lines of ``text``."""
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def one_line_error(result, fragment: str) -> None:
    """``result`` (a CliRunner result) exited 2 with one ``error:`` line holding ``fragment``."""
    assert result.exit_code == 2, (result.exit_code, result.stdout, result.stderr)
    lines = [line for line in result.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and fragment in lines[0], result.stderr
    assert "Traceback" not in result.stderr + result.stdout
