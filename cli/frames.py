"""Frame sources for ``freqcache run``: a folder of images, a video file, or a saved dataset.

Every source yields ``(name, image)`` with ``image`` a PIL RGB image. Policy for bad content:
files in a folder without an image extension are ignored (counted in a note); an image file that
cannot be decoded is skipped with a warning; a source that yields no frame at all is an error.
RGBA, palette, grayscale and 16-bit frames are converted to RGB (see ``to_rgb``).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from freqcache_cli.checks import RunError
from freqcache_cli.table import plural
from freqcache_hf.bundled import DEMO_FRAMES

if TYPE_CHECKING:  # PIL and numpy load when frames are read, not when the CLI starts
    from PIL import Image

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp", ".bmp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".webm", ".mkv")


class FrameSourceError(RunError):
    """The frame source cannot be read at all (a ``RunError``: one line, exit code 2)."""


@dataclass
class FrameSource:
    """An opened source: its kind, a description, and the frames (lazily)."""

    kind: str
    description: str
    frames: Callable[[], Iterator[tuple[str, Image.Image]]]


def natural_key(name: str) -> list[object]:
    """Sort key putting frame2 before frame10."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def open_source(path: Path, warn: Callable[[str], None]) -> FrameSource:
    """Open a folder of frames, a video file or a dataset saved with ``datasets``."""
    if not path.exists():
        raise FrameSourceError(f"{path} does not exist")
    if path.is_dir():
        if (path / "dataset_info.json").is_file() or (path / "dataset_dict.json").is_file():
            return _dataset_source(path)
        return _folder_source(path, warn)
    if path.suffix.lower() in VIDEO_EXTENSIONS:
        return _video_source(path)
    raise FrameSourceError(
        f"{path} is neither a folder of frames, a video ({', '.join(VIDEO_EXTENSIONS)}) nor a saved dataset"
    )


def _folder_source(path: Path, warn: Callable[[str], None]) -> FrameSource:
    # A symlink that dangles or loops is neither a file nor a folder; it is kept, so that it gets
    # the broken image's warning instead of vanishing.
    entries = (p for p in path.iterdir() if p.is_file() or (p.is_symlink() and not p.is_dir()))
    files = sorted(entries, key=lambda p: natural_key(p.name))
    images = [p for p in files if p.suffix.lower() in IMAGE_EXTENSIONS]
    ignored = len(files) - len(images)
    if not images:
        raise FrameSourceError(f"{path} holds no image files ({', '.join(IMAGE_EXTENSIONS)})")
    if ignored and path.resolve() != DEMO_FRAMES:  # the bundled frames' licence and readme are not the user's
        warn(f"note: ignoring {plural(ignored, 'file')} in {path} without an image extension")

    def frames() -> Iterator[tuple[str, Image.Image]]:
        from PIL import Image, UnidentifiedImageError

        for file in images:
            if not file.exists():  # follows the link: False for one that dangles or loops
                warn(f"warning: skipping {file.name}: not a readable image (broken symlink)")
                continue
            try:
                with Image.open(file) as image:
                    image.load()
                    yield file.name, to_rgb(image)
            except (UnidentifiedImageError, OSError) as error:
                warn(f"warning: skipping {file.name}: not a readable image ({type(error).__name__})")

    return FrameSource("folder", f"{plural(len(images), 'image file')} in {path}", frames)


def _video_source(path: Path) -> FrameSource:
    # PyAV: maintained bindings to FFmpeg's libraries, with FFmpeg inside its wheels (no system
    # install), decoding every common container and codec frame by frame without loading the file.
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise FrameSourceError(f"{path} has no video stream")
            stream = container.streams.video[0]
            description = f"video {path.name} ({stream.codec_context.name}, {stream.frames or '?'} frames)"
    except (av.FFmpegError, OSError) as error:
        raise FrameSourceError(f"cannot decode video {path}: {error}") from error

    def frames() -> Iterator[tuple[str, Image.Image]]:
        try:
            with av.open(str(path)) as container:
                for index, frame in enumerate(container.decode(video=0)):
                    yield f"{path.name}#{index}", frame.to_image().convert("RGB")
        except av.FFmpegError as error:
            raise FrameSourceError(f"cannot decode video {path}: {error}") from error

    return FrameSource("video", description, frames)


def _dataset_source(path: Path) -> FrameSource:
    import datasets

    try:
        state = path / "state.json"
        if state.is_file() and json.loads(state.read_text()).get("_data_files") == []:
            raise FrameSourceError(f"the dataset in {path} is empty")  # datasets itself fails on it deep inside
        dataset = datasets.load_from_disk(str(path))
    except FrameSourceError:
        raise
    except Exception as error:  # datasets raises many types for a damaged folder
        raise FrameSourceError(f"cannot load the dataset in {path}: {error}") from error
    if isinstance(dataset, datasets.DatasetDict):
        split = next(iter(dataset))
        dataset = dataset[split]
    columns = [name for name, feature in dataset.features.items() if isinstance(feature, datasets.Image)]
    if not columns:
        raise FrameSourceError(f"the dataset in {path} has no image column (features: {', '.join(dataset.features)})")
    column = columns[0]
    if len(dataset) == 0:
        raise FrameSourceError(f"the dataset in {path} is empty")

    def frames() -> Iterator[tuple[str, Image.Image]]:
        for index, row in enumerate(dataset):
            yield f"{column}[{index}]", to_rgb(row[column])

    return FrameSource("dataset", f"dataset {path} ({len(dataset)} rows, column {column!r})", frames)


def to_rgb(image: Image.Image) -> Image.Image:
    """RGB copy of any PIL image: RGBA composited on black, grayscale and palettes expanded, and
    high-bit-depth grayscale scaled to 8 bits — 16-bit (``I;16``) by its full range, 32-bit
    integer (``I``) as 16-bit when a value exceeds 255, float (``F``) as [0, 1] when no value
    exceeds 1, else as [0, 255]."""
    import numpy as np
    from PIL import Image

    if image.mode == "RGB":
        return image.copy()
    if image.mode.startswith("I") or image.mode == "F":
        values = np.asarray(image, dtype=np.float64)
        peak = float(values.max()) if values.size else 0.0
        if image.mode.startswith("I;16") or (image.mode == "I" and peak > 255):
            values = values / 257.0
        elif image.mode == "F" and peak <= 1.0:
            values = values * 255.0
        gray = Image.fromarray(np.clip(np.round(values), 0, 255).astype(np.uint8))  # 2-D uint8: mode L
        return gray.convert("RGB")
    if image.mode in ("RGBA", "LA") or (image.mode == "P" and "transparency" in image.info):
        image = image.convert("RGBA")
        background = Image.new("RGB", image.size)
        background.paste(image, mask=image.getchannel("A"))
        return background
    return image.convert("RGB")
