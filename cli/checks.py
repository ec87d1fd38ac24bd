"""Checks of the command line's input that need no model, run before anything heavy loads.

Each check raises ``RunError`` with one line; the app prints it as ``error: …`` with exit code 2.
Output paths are checked by writing to them for real (and a missing output folder is created).
Cheap checks (paths, sizes, settings) come first, before any model is built or loaded, and
before torch is imported where they can (a missing path is answered without it).
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from freqcache_hf.names import NO_STRATEGY, QWEN_PIXELS

if TYPE_CHECKING:
    from freqcache_hf.config import Settings

try:
    import fcntl
except ImportError:  # not POSIX: no advisory locks, the check is skipped
    fcntl = None  # type: ignore[assignment]

MAX_SIDE = 4096  # --resize bound per side: 4096x4096 is already 21,000 visual tokens a frame
MIN_PIXELS, MAX_PIXELS = 28 * 28, 28 * 28 * 16384  # the processor's pixel bounds: 1 .. 16,384 tokens
DEFAULT_PIXELS = QWEN_PIXELS  # Qwen2-VL's own, for the bound not given
WEIGHT_FILES = (
    "model.safetensors", "model.safetensors.index.json", "pytorch_model.bin", "pytorch_model.bin.index.json",
)  # fmt: skip
PROCESSOR_FILES = ("preprocessor_config.json", "processor_config.json")
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json")


class RunError(ValueError):
    """Bad input to the command line: reported as one line, exit code 2."""


def try_lock(handle: IO[Any]) -> bool:
    """Take an exclusive advisory lock on an open file without waiting: False when another open
    file (another freqcache process, or another handle in this one) holds it. The lock goes with
    the handle when it is closed."""
    if fcntl is None:
        return True
    try:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    except OSError:  # a filesystem without locks: nothing to check against
        return True
    return True


def busy_message(option: str, path: Path) -> str:
    return f"{option} {path} is being written by another freqcache process"


def parse_size(value: str | None) -> tuple[int, int] | None:
    """``WIDTHxHEIGHT`` (each 28 .. 4096), or ``none`` / absent for no resize."""
    if value is None or value.lower() == "none":
        return None
    width, sep, height = value.lower().partition("x")
    if not sep or not width.isdigit() or not height.isdigit():
        raise RunError(f"--resize expects WIDTHxHEIGHT (or none), got {value!r}")
    size = int(width), int(height)
    if not all(28 <= side <= MAX_SIDE for side in size):
        raise RunError(f"--resize sides must lie in 28..{MAX_SIDE}, got {value!r}")
    return size


def pixel_range(min_pixels: int | None, max_pixels: int | None) -> tuple[int, int]:
    """The processor's (shortest, longest) pixel bounds, a missing one at Qwen2-VL's default;
    out of range or contradicting (also against that default) is an error."""
    for name, value in (("--min-pixels", min_pixels), ("--max-pixels", max_pixels)):
        if value is not None and not MIN_PIXELS <= value <= MAX_PIXELS:
            raise RunError(f"{name} must lie in {MIN_PIXELS}..{MAX_PIXELS} (1 to 16,384 visual tokens), got {value}")
    low = min_pixels if min_pixels is not None else DEFAULT_PIXELS[0]
    high = max_pixels if max_pixels is not None else DEFAULT_PIXELS[1]
    if low > high:
        default = (
            "" if min_pixels is not None and max_pixels is not None else " (the one not given: Qwen2-VL's default)"
        )
        raise RunError(f"--min-pixels {low} is larger than --max-pixels {high}{default}")
    return low, high


def parse_device(device: str) -> str:
    """``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N`` of a device that exists."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu":
        return device
    kind, _, index = device.partition(":")
    if kind != "cuda" or (index and not index.isdigit()):
        raise RunError(f"unknown --device {device!r}; use auto, cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        raise RunError(f"--device {device} was asked for but CUDA is not available")
    if index and int(index) >= torch.cuda.device_count():
        raise RunError(f"--device {device}: only {torch.cuda.device_count()} CUDA device(s) here")
    return device


def parse_settings(values: list[str], option: str = "--set") -> dict[str, Any]:
    """``option key=value`` pairs, values read as JSON where they parse (numbers, true, null),
    else kept as text; their consumer checks names and types."""
    settings: dict[str, Any] = {}
    for item in values:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise RunError(f"{option} expects key=value, got {item!r}")
        try:
            settings[key] = json.loads(raw)
        except json.JSONDecodeError:
            settings[key] = raw
    return settings


def check_output_file(path: Path | None, option: str) -> None:
    """``path`` can be written as a file: not a folder, in a folder that exists and takes a new
    file (tried for real: as root, permission bits say nothing about a read-only filesystem).
    An existing file is opened for appending, never truncated here, and must not be locked by
    another freqcache process writing it."""
    if path is None:
        return
    if path.is_dir():
        raise RunError(f"{option} {path} is a folder, not a file")
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise RunError(f"{option} {path}: the folder {parent} does not exist")
    try:
        with tempfile.TemporaryFile(dir=parent):
            pass
        if path.exists():
            with path.open("a") as handle:
                if not try_lock(handle):
                    raise RunError(busy_message(option, path))
    except OSError as error:
        raise RunError(f"{option} {path} is not writable ({error.strerror or error})") from error


def check_output_dir(path: Path | None, option: str) -> None:
    """``path`` is a folder that takes new files, created if missing (tried for real)."""
    if path is None:
        return
    if path.exists() and not path.is_dir():
        raise RunError(f"{option} {path} exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as error:
        raise RunError(f"{option} {path} is not writable ({error.strerror or error})") from error


def check_checkpoint(path: Path) -> None:
    """A Qwen2.5-VL checkpoint folder: a config of that model type, weights, and the processor
    and tokenizer files."""
    if not path.is_dir():
        raise RunError(f"model folder {path} does not exist")
    if not (path / "config.json").is_file():
        raise RunError(f"{path} is not a model checkpoint (no config.json)")
    try:
        model_type = json.loads((path / "config.json").read_text()).get("model_type")
    except (OSError, ValueError, AttributeError) as error:
        raise RunError(f"cannot read the model config in {path}: {error}") from error
    if model_type != "qwen2_5_vl":
        raise RunError(f"{path} is a {model_type!r} checkpoint, not Qwen2.5-VL")
    for kind, names in (("weights", WEIGHT_FILES), ("processor", PROCESSOR_FILES), ("tokenizer", TOKENIZER_FILES)):
        if not any((path / name).is_file() for name in names):
            raise RunError(f"{path} has no {kind} files (one of {', '.join(names)})")


@dataclass(frozen=True)
class Arm:
    """One arm of a comparison: its label and its parsed settings (None: the stock model)."""

    label: str
    settings: Settings | None

    @property
    def strategy(self) -> str:
        return NO_STRATEGY if self.settings is None else self.settings.name

    def controller(self, model: Any, checkpoint: Path) -> Any:
        """A FreqCache controller of ``model`` for this arm (not for ``none``)."""
        from freqcache_hf import make_controller

        return make_controller(model, self.settings, checkpoint)


def parse_arms(entries: list[str], settings: dict[str, Any]) -> dict[str, Arm]:
    """The arms of ``--strategies`` (``STRATEGY``, or ``LABEL=STRATEGY`` for a second arm of one
    strategy) with ``--set`` shared out: ``KEY=VALUE`` goes to every arm but none,
    ``LABEL.KEY=VALUE`` to that arm alone. A key is one the strategy reads (its own, its checks')
    or the KV engine's (``max_depth``, ``max_bytes``, ...). A setting that no arm would read, or
    that an arm it goes to does not read, is refused (never silently unused); each arm's
    settings are then parsed into one ``Settings``, values checked."""
    from freqcache_hf.config import Settings
    from freqcache_hf.errors import FreqCacheError

    strategies = _arm_strategies(entries)
    given = _shared_out(strategies, settings)
    try:
        return {label: Arm(label, None if strategy == NO_STRATEGY else Settings.parse(strategy, given[label]))
                for label, strategy in strategies.items()}  # fmt: skip
    except FreqCacheError as error:
        raise RunError(str(error)) from error


def _arm_strategies(entries: list[str]) -> dict[str, str]:
    """Each arm's label and strategy, in order, each label once."""
    from freqcache_hf.selection import STRATEGIES, strategy_names

    strategies: dict[str, str] = {}
    for entry in entries:
        label, _, strategy = entry.rpartition("=")
        label = label or strategy
        if strategy != NO_STRATEGY and strategy not in STRATEGIES:
            raise RunError(f"unknown strategy {strategy!r}; valid: {', '.join(strategy_names())}")
        if strategy == NO_STRATEGY and label != NO_STRATEGY:
            raise RunError(f"{entry}: the stock arm takes no label (none is always run, once)")
        if strategies.get(label, strategy) != strategy:
            raise RunError(f"two arms are labelled {label!r}: give one of them another LABEL=STRATEGY")
        strategies[label] = strategy
    return strategies


def _shared_out(strategies: dict[str, str], settings: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """``--set`` given to the arms it names (every arm but none, or ``LABEL.KEY`` to one), each
    name read by every arm it goes to."""
    from freqcache_hf.kv.config import setting_names as cache_names
    from freqcache_hf.selection import strategy_setting_names

    given: dict[str, dict[str, Any]] = {label: {} for label in strategies}
    cached = [label for label, strategy in strategies.items() if strategy != NO_STRATEGY]
    for key, value in settings.items():
        shown = f"--set {key}={value if isinstance(value, str) else json.dumps(value)}"
        scope, dot, setting = key.rpartition(".")
        if dot and scope not in strategies:
            raise RunError(f"{shown}: {scope!r} is not an arm here (arms: {', '.join(strategies)})")
        targets = [scope] if dot else cached
        if not targets or strategies[targets[0]] == NO_STRATEGY:
            raise RunError(f"{shown}: no arm here reads settings (none runs the stock model)")
        for label in targets:
            reads = strategy_setting_names(strategies[label])
            if setting not in reads and setting not in cache_names():
                hint = f"; give it to one arm as LABEL.{setting}=VALUE" if len(targets) > 1 else ""
                raise RunError(
                    f"{shown}: strategy {strategies[label]!r} does not read {setting!r} (it reads: "
                    f"{', '.join(reads) or 'none'}; the cache: {', '.join(cache_names())}){hint}"
                )
            given[label][setting] = value
    return given


def check_answer_length(path: Path, max_new_tokens: int) -> None:
    """``--max-new-tokens`` fits the positions of the checkpoint in ``path`` (read from its
    ``config.json``, before the weights load), with room left for a prompt."""
    config = json.loads((path / "config.json").read_text())
    positions = config.get("text_config", {}).get("max_position_embeddings") or config.get("max_position_embeddings")
    if positions and max_new_tokens >= positions:
        raise RunError(
            f"--max-new-tokens {max_new_tokens} passes the model's {positions} positions (max_position_embeddings), "
            "with none left for the prompt"
        )


def read_token(path: Path, option: str) -> str:
    """The bearer token in the file at ``path`` (its first line, stripped)."""
    try:
        with open(path, encoding="utf-8") as handle:
            token = handle.readline().strip()
    except (OSError, UnicodeDecodeError) as error:
        raise RunError(f"{option} {path}: cannot read it ({error})") from None
    if not token:
        raise RunError(f"{option} {path}: the file's first line is empty")
    return token
