#!/usr/bin/env bash
# Set up freqcache-hf in ./.venv from nothing: torch (the wheel pair that lies on the project's
# machines for Python 3.11; elsewhere pip fetches it), then the package with its dev extra.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
[ -x .venv/bin/python ] || "$PYTHON" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torchvision is needed by Transformers' Qwen2.5-VL video processor.
.venv/bin/python -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
.venv/bin/python -m pip install -q -e ".[dev]"
