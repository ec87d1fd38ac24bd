"""The command line's options, declared once: each is a type of its own that the commands' signatures
name, so that an option the commands share reads the same in every ``--help``."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer


class OutputFormat(str, Enum):
    table = "table"
    json = "json"


class PromptTemplate(str, Enum):
    internnav = "internnav"
    internvla_n1 = "internvla-n1"
    qwen = "qwen"


class DType(str, Enum):
    float32 = "float32"
    bfloat16 = "bfloat16"
    float16 = "float16"


class Split(str, Enum):
    train = "train"
    val = "val"
    test = "test"


class Size(str, Enum):
    tiny = "tiny"
    mini = "mini"
    policy = "policy"


# --- run and bench: frames in, a checkpoint, the prompt ---------------------------------------------

FramesPath = Annotated[
    Path, typer.Argument(metavar="PATH", help="A folder of frames, a video file or a saved dataset.")
]
OptionalFramesPath = Annotated[
    Path | None,
    typer.Argument(
        metavar="PATH", help="A folder of frames, a video file or a dataset saved with `datasets` (or --demo)."
    ),
]
Checkpoint = Annotated[
    Path | None, typer.Option(metavar="DIR", help="Checkpoint folder (default: the embedded mini model).")
]
Instruction = Annotated[str, typer.Option("--instruction", "-i", metavar="TEXT", help="The navigation instruction.")]
Stride = Annotated[int, typer.Option(min=1, metavar="N", help="Use every N-th frame.")]
MaxSteps = Annotated[int | None, typer.Option(min=1, metavar="N", help="Stop after this many steps.")]
Resize = Annotated[str, typer.Option(metavar="WxH", help="Resize frames first (InternVLA-N1: 384x384), or none.")]
Template = Annotated[
    PromptTemplate, typer.Option(help="Prompt built each step (internnav: as InternNav's System 2 does).")
]
History = Annotated[
    int | None, typer.Option(min=0, metavar="N", help="History frames per prompt (default 8; none with qwen).")
]
Device = Annotated[str, typer.Option(metavar="DEVICE", help="auto, cpu, cuda or cuda:N.")]
Sets = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="KEY=VALUE",
        help="A setting of the strategy, its checks or the cache (ARM.KEY=VALUE: one arm's).",
    ),
]
Strategies = Annotated[
    str, typer.Option(metavar="A,B,...", help="Comma-separated strategies (LABEL=STRATEGY for a second arm of one).")
]
Json = Annotated[
    Path | None, typer.Option("--json", metavar="FILE", help="Also write JSON records here, one per line (-: stdout).")
]

# --- run alone -------------------------------------------------------------------------------------

Demo = Annotated[
    bool, typer.Option("--demo", help="Run on the 12 bundled demo frames of an office walk instead of a PATH.")
]
Strategy = Annotated[str, typer.Option(metavar="NAME", help="Cache strategy (see `freqcache strategies`).")]
ListStrategies = Annotated[bool, typer.Option("--list-strategies", help="Print the strategies and exit.")]
AlphaMax = Annotated[float | None, typer.Option(metavar="X", help="Upper bound of the reuse budget α_t.")]
AlphaMin = Annotated[float | None, typer.Option(metavar="X", help="Lower bound of the reuse budget α_t.")]
AnswerLength = Annotated[int, typer.Option(min=1, metavar="N", help="Answer length limit (bench: the fixed length).")]
Dtype = Annotated[DType, typer.Option(help="Model dtype.")]
MinPixels = Annotated[int | None, typer.Option(metavar="N", help="Image processor's lower pixel bound.")]
MaxPixels = Annotated[int | None, typer.Option(metavar="N", help="Image processor's upper pixel bound.")]
Format = Annotated[OutputFormat, typer.Option("--format", help="stdout: a table or JSON lines.")]
Compare = Annotated[bool, typer.Option(help="Also run the stock model each step: speedup and agreement.")]
Masks = Annotated[
    Path | None, typer.Option(metavar="DIR", help="Write one PNG per step: reused, recomputed, edge tokens.")
]

# --- bench alone -----------------------------------------------------------------------------------

Repeat = Annotated[int, typer.Option(min=1, metavar="N", help="Run the episode N times; latency is the median.")]
FlopSteps = Annotated[
    int | None, typer.Option(min=2, metavar="N", help="Steps replayed under the FLOP counter (default: all).")
]
BenchOut = Annotated[
    Path | None,
    typer.Option(metavar="DIR", help="Write bench.json, bench.csv, steps.csv and bench.png here (default: none)."),
]

# --- eval ------------------------------------------------------------------------------------------

Policy = Annotated[Path | None, typer.Option(metavar="DIR", help="Policy checkpoint (default: the shipped policy).")]
Episodes = Annotated[int, typer.Option(min=1, metavar="N", help="Episodes per strategy.")]
EpisodeSplit = Annotated[Split, typer.Option(help="Episode split (disjoint seeds).")]
FirstEpisode = Annotated[int, typer.Option(min=0, metavar="S", help="Index of the first episode in the split.")]
Actions = Annotated[int, typer.Option(min=1, metavar="N", help="Actions per episode before it ends.")]
Blank = Annotated[bool, typer.Option(help="Show the policy grey frames (the control: vision must matter).")]
BlankCurrent = Annotated[
    bool, typer.Option(help="Grey current view, real history frames (the control: history must not answer).")
]
PolicyHistory = Annotated[
    int | None,
    typer.Option(min=0, metavar="N", help="History frames per prompt (default: what the policy was trained with)."),
]
Level = Annotated[
    int, typer.Option(metavar="L", help="0: goal alone; 1: distractors sharing neither colour nor kind; 2: both.")
]
Reader = Annotated[
    str, typer.Option(metavar="READER", help="answer (generated) or map (the map head; --strategies none only).")
]
Pilot = Annotated[
    list[str] | None, typer.Option("--pilot", metavar="KEY=VALUE", help="A setting of System 1 (docs/navigation.md).")
]
Threads = Annotated[int, typer.Option(min=1, metavar="N", help="torch threads per process on a CPU.")]
Processes = Annotated[int, typer.Option(min=1, metavar="K", help="Split episodes across K worker processes.")]
EvalDevice = Annotated[str, typer.Option(metavar="DEVICE", help="cpu (default), auto (cuda if any), cuda or cuda:N.")]
Server = Annotated[
    str | None,
    typer.Option(metavar="URL", help="A `freqcache serve` of the policy: the arm with its settings runs through it."),
]
ServerTokenFile = Annotated[
    Path | None, typer.Option(metavar="FILE", help="The --server's bearer token: the file's first line.")
]
EvalOut = Annotated[Path | None, typer.Option(metavar="DIR", help="Folder for eval.png and trajectory.png.")]

# --- tiny-model ------------------------------------------------------------------------------------

Directory = Annotated[Path, typer.Argument(help="Where to write the checkpoint folder.")]
ModelSize = Annotated[Size, typer.Option(help="tiny (tests), mini (run's model), policy (untrained).")]
Seed = Annotated[int, typer.Option(metavar="S", help="Weight seed.")]
QwenIds = Annotated[
    bool,
    typer.Option(
        "--qwen-ids",
        help="Special tokens at Qwen2.5-VL's own ids (<|image_pad|> 151655, ...) and its 151,936-token "
        "vocabulary, for code that hard-codes them, as InternNav's does (tiny: 78 MB).",
    ),
]

# --- serve -----------------------------------------------------------------------------------------

ServeCheckpoint = Annotated[
    Path | None, typer.Argument(metavar="MODEL", help="Checkpoint folder (default: the embedded mini model).")
]
Host = Annotated[str, typer.Option(metavar="HOST", help="Address to listen on (beyond loopback: --token-file).")]
Port = Annotated[int, typer.Option(min=0, max=65535, metavar="PORT", help="Port (0: any free one, printed).")]
TokenFile = Annotated[
    Path | None, typer.Option(metavar="FILE", help="A file whose first line is the bearer token every route asks for.")
]
Insecure = Annotated[
    bool, typer.Option("--insecure-no-auth", help="Listen beyond loopback without a token (anyone may use it).")
]
MemoryBudget = Annotated[
    str, typer.Option(metavar="SIZE", help="Bytes all sessions may hold together (8GiB, 512MB, ...); LRU past it.")
]
MaxSessions = Annotated[int, typer.Option(min=1, metavar="N", help="Sessions that may exist at once.")]
QueueSize = Annotated[int, typer.Option(min=1, metavar="N", help="Steps waiting or running at once (then 503).")]
Timeout = Annotated[float, typer.Option(metavar="S", help="A step not started S seconds after it arrived is 504.")]
MaxBody = Annotated[str, typer.Option(metavar="SIZE", help="Largest request body (then 413).")]
MaxImages = Annotated[int, typer.Option(min=1, metavar="N", help="Images in one request.")]
MaxTokens = Annotated[int, typer.Option(min=1, metavar="N", help="Most answer tokens a request may ask (its default).")]
MaxLogprobs = Annotated[int, typer.Option(min=0, metavar="N", help="Most top_logprobs a request may ask for.")]
Replica = Annotated[
    str | None, typer.Option(metavar="NAME", help="This server's name behind a balancer: its session ids begin NAME.")
]
ModelName = Annotated[str, typer.Option(metavar="NAME", help="The model name the OpenAI route answers to.")]
ServeInstruction = Annotated[
    str, typer.Option("--instruction", "-i", metavar="TEXT", help="/eval_dual's instruction when a request gives none.")
]
ServeHistory = Annotated[int, typer.Option(min=0, metavar="N", help="/eval_dual's history frames per prompt.")]
