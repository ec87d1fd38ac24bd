"""The per-step table of ``freqcache run``: fixed-width columns, printed a row at a time.

Every numeric column keeps its width; long frame names are shortened from the left, and the
answer text takes what is left of the line (dropped when too little is, and for the embedded
random model, whose answers are noise). Rows are whole lines,
so the table reads the same on a terminal, in a pipe or in a file, and progress on stderr
cannot split a row.
"""

from __future__ import annotations

import functools
import os
import shutil
import sys
import textwrap
from typing import IO, Any

# (header, width, align) of the fixed columns (latencies in ms); the answer text comes last.
COLUMNS = [
    ("step", 4, ">"), ("frame", 12, "<"), ("flush", 7, "<"), ("shift", 5, ">"), ("Sim_freq", 8, ">"),
    ("α_t", 5, ">"), ("reused/N", 9, ">"), ("prefill", 7, ">"), ("decode", 6, ">"), ("draft", 5, ">"),
    ("total", 7, ">"),
]  # fmt: skip
# draft: the answer's draft tokens kept / drafted (the cache setting draft_tokens; 0/0 undrafted).
COMPARE_COLUMNS = [("speedup", 7, ">"), ("agree", 5, ">")]
MIN_OUTPUT = 8
# run --compare, bench and eval print the same quantity under this name.
SPEEDUP_NOTE = "speedup: stock latency ÷ the strategy's, higher is faster"


def plural(count: int, noun: str, many: str | None = None) -> str:
    """``1 step``, ``2 steps``, ``0 steps`` (``many``: the plural where it is not ``noun + s``)."""
    return f"{count} {noun if count == 1 else many or noun + 's'}"


def _number(value: Any, spec: str) -> str:
    return "–" if value is None else format(value, spec)


def short(text: str, width: int) -> str:
    """``text`` cut to ``width`` characters, keeping its end (where frame numbers are)."""
    return text if len(text) <= width else "…" + text[-(width - 1) :]


class StepTable:
    """Writes the header and one line per step record (the CLI's JSON step record) to ``write``."""

    def __init__(self, write: Any, width: int, compare: bool, show_output: bool = True) -> None:
        self.write = write
        self.columns = COLUMNS + (COMPARE_COLUMNS if compare else [])
        fixed = sum(width for _, width, _ in self.columns) + len(self.columns)
        self.output_width = width - fixed if show_output and width - fixed >= MIN_OUTPUT else 0

    def _line(self, cells: list[str], output: str) -> str:
        columns = zip(cells, self.columns, strict=True)
        # Only the frame name is shortened; a number wider than its column widens the line.
        parts = [format(short(cell, width) if name == "frame" else cell, f"{align}{width}")
                 for cell, (name, width, align) in columns]  # fmt: skip
        if self.output_width:
            fits = len(output) <= self.output_width
            parts.append(output if fits else output[: self.output_width - 1] + "…")
        return " ".join(parts).rstrip()

    def header(self) -> None:
        self.write(self._line([name for name, _, _ in self.columns], "output"))

    def row(self, record: dict[str, Any]) -> None:
        latency = record["latency_ms"]
        restart = record["full_recompute"]
        flush = "restart" if restart == "text changed" else "yes" if record["flushed"] else ""
        shift = record["shift"]
        cells = [
            str(record["step"]), record["frame"], flush, "–" if shift is None else f"{shift[0]},{shift[1]}",
            _number(record["sim_freq"], ".3f"), _number(record["alpha"], ".3f"),
            f"{record['n_reused']}/{record['n_tokens']}", _number(latency["prefill"], ".1f"),
            _number(latency.get("decode"), ".1f"), f"{record.get('n_accepted', 0)}/{record.get('n_drafted', 0)}",
            f"{latency['total']:.1f}",
        ]  # fmt: skip
        if "compare" in record:
            compare = record["compare"]
            cells += [f"{compare['speedup']:.2f}x", "yes" if compare["agree"] else "NO"]
        self.write(self._line(cells, printable(record["output"])))


def printable(text: str) -> str:
    """The answer on one line, with undecodable bytes and control characters shown as ``?``."""
    return "".join(ch if ch.isprintable() and ch != "\ufffd" else "?" for ch in " ".join(text.split()))


# --- bench's captions (the table and the figure say which steps their means cover) ---


def means_caption(results: dict[str, Any]) -> str:
    """Which steps the means are over: steps 1..N-1 (step 0, a full recompute for every
    strategy, left out), or step 0 itself when it is the only one."""
    if results["measured_steps"][0] == 0:
        return "step 0 only (a full recompute for every strategy: nothing to reuse, no speedup to expect)"
    return f"means over {step_span(results)} (step 0, a full recompute for every strategy, left out)"


def step_span(results: dict[str, Any]) -> str:
    """``steps 1..N`` or ``step K``: the steps the means are over."""
    first, last = results["measured_steps"]
    return f"steps {first}..{last}" if last > first else f"step {first}"


AGREEMENT_NOTE = (
    "agree: the answer equals the stock model's on the same prompt; with random weights this says whether reuse "
    "flips an untrained network's greedy tokens, not whether a trained robot would still steer right"
)


def line_width() -> int:
    """The terminal's width, or ``$COLUMNS``, or 100 for a pipe or a file."""
    if sys.stdout.isatty():
        return shutil.get_terminal_size((100, 24)).columns
    columns = os.environ.get("COLUMNS", "")
    return int(columns) if columns.isdigit() else 100


def print_summary(summary: dict[str, Any], random_weights: bool, out: IO[str]) -> None:
    write = functools.partial(print, file=out)
    if not summary["steps"]:
        write(f"0 steps, strategy {summary['strategy']}" + (" (interrupted)" if summary.get("interrupted") else ""))
        return
    latency = summary["latency_ms"]
    write(
        f"{plural(summary['steps'], 'step')}, strategy {summary['strategy']}: mean reuse "
        f"{100 * summary['mean_reuse_ratio']:.1f}% of visual tokens, {summary['flushes']} flushes, "
        f"{summary['restarts']} restarts"
    )
    line = f"latency p50 {latency['p50']:.1f} ms, p95 {latency['p95']:.1f} ms"
    if "compare" in summary:
        compare = summary["compare"]
        line += (
            f"; vs stock: median speedup {compare['median_speedup']:.2f}x, "
            f"answers agree on {100 * compare['agreement']:.0f}% of steps"
        )
    write(line)
    decode = summary.get("decode")
    if decode:
        passes = plural(decode["decode_passes"], "pass", "passes")
        write(
            f"decode: {plural(decode['n_decoded'], 'token')} in {passes}; "
            f"{decode['n_accepted']} of {decode['n_drafted']} draft tokens kept"
        )
    if "compare" in summary and random_weights:
        write(textwrap.fill(f"({AGREEMENT_NOTE})", width=min(line_width(), 100)))
