"""The HoloLens office walk of ``data/hololens-office`` (DeepVideoMVS sample, MIT licence).

373 real first-person frames (540x360) with camera-to-world poses and intrinsics. Frames are
served resized as a model sees them, and the yaw-induced horizontal image shift between two
frames is derived from the poses, to judge phase correlation against ground truth.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from PIL import Image

ENV_VAR = "FREQCACHE_OFFICE_DIR"


def find_office_dir() -> Path | None:
    """The office-walk folder: ``$FREQCACHE_OFFICE_DIR``, else ``data/hololens-office`` of this
    checkout (or ``shared/data/hololens-office`` beside or above it); ``None`` when absent."""
    if os.environ.get(ENV_VAR):
        path = Path(os.environ[ENV_VAR])
        return path if (path / "frames").is_dir() else None
    here = Path(__file__).resolve()
    for parent in here.parents:
        for candidate in (parent / "data" / "hololens-office", parent / "shared" / "data" / "hololens-office"):
            if (candidate / "frames").is_dir():
                return candidate
    return None


class OfficeWalk:
    """Frames and poses of the office walk.

    Args:
        root: the dataset folder (``find_office_dir()`` when omitted), or a folder of frames
            alone, such as the bundled ``freqcache_hf/data/frames`` (frames 0, 3, ..., 33 under their
            numbers, no poses). Frames are addressed by their number, the file name's stem.
    """

    def __init__(self, root: Path | str | None = None) -> None:
        root = Path(root) if root is not None else find_office_dir()
        if root is None or not root.is_dir():
            raise FileNotFoundError(f"office walk not found; set {ENV_VAR} to the hololens-office folder")
        frames = root / "frames" if (root / "frames").is_dir() else root
        self.root = root
        self.paths = {int(path.stem): path for path in frames.glob("*.jpg") if path.stem.isdigit()}
        if not self.paths:
            raise FileNotFoundError(f"no numbered .jpg frames in {frames}")
        poses = root / "poses.txt"
        self.poses = np.loadtxt(poses).reshape(-1, 4, 4) if poses.is_file() else None
        self.intrinsics = np.loadtxt(root / "K.txt") if (root / "K.txt").is_file() else None
        self.native_size = Image.open(next(iter(self.paths.values()))).size  # (width, height)

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def indices(self) -> list[int]:
        """The frame numbers present, in order."""
        return sorted(self.paths)

    def image(self, index: int, size: tuple[int, int] | None = (392, 392)) -> Image.Image:
        """Frame ``index`` as RGB, resized (bicubic, as the Qwen2.5-VL processor does) to
        ``size`` = (width, height), or native when ``size`` is None."""
        if index not in self.paths:
            raise KeyError(f"frame {index} is not in {self.root} (it has {self.indices[0]}..{self.indices[-1]})")
        return _load(str(self.paths[index]), size)

    def frame(self, index: int, size: tuple[int, int] | None = (392, 392)) -> torch.Tensor:
        """Frame ``index`` as a float32 ``(3, H, W)`` tensor in [0, 1]."""
        array = np.asarray(self.image(index, size), dtype=np.float32) / 255.0
        return torch.from_numpy(array).permute(2, 0, 1).contiguous()

    def yaw_shift_px(self, a: int, b: int, width: int = 392) -> float:
        """Horizontal image shift of content from frame ``a`` to frame ``b`` caused by the camera's
        rotation, at the image centre, in pixels of a frame resized to ``width``.

        The centre ray of ``b`` points, in ``a``'s camera frame, along R_a^T R_b e_z; it was
        imaged in ``a`` at x = fx * r[0] / r[2] from the centre, so content moved by minus that.
        Translation (parallax) is ignored, as in a yaw-only estimate.
        """
        if self.poses is None or self.intrinsics is None:
            raise ValueError(f"{self.root} has no camera poses (poses.txt, K.txt)")
        relative = self.poses[a, :3, :3].T @ self.poses[b, :3, :3]
        ray = relative[:, 2]
        fx = self.intrinsics[0, 0]
        return float(-fx * ray[0] / ray[2] * width / self.native_size[0])


@lru_cache(maxsize=2048)
def _load(path: str, size: tuple[int, int] | None) -> Image.Image:
    with Image.open(path) as image:
        image = image.convert("RGB")
        return image if size is None else image.resize(size, Image.Resampling.BICUBIC)
