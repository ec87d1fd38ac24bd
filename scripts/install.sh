#!/usr/bin/env bash
# Set up freqcache-hf from nothing: torch (the wheel pair that lies on the project's machines for
# Python 3.11; elsewhere pip fetches it), then the package with its dev, sim and serve extras, in ./.venv.
#   TRANSFORMERS=4.51 bash scripts/install.sh   builds ./.venv-tf451 instead, with Transformers
#   4.51 (InternNav's pin) and the versions it needs (datasets < 5, huggingface-hub < 1).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
case "${TRANSFORMERS:-5.27}" in
    5.27) VENV=.venv; PINS=("transformers==5.27.*") ;;
    4.51) VENV=.venv-tf451; PINS=("transformers==4.51.0" "datasets<5" "huggingface-hub<1") ;;
    *) echo "error: TRANSFORMERS must be 5.27 or 4.51, got ${TRANSFORMERS}" >&2; exit 2 ;;
esac
# MiniWorld (the sim extra) renders through EGL: Debian's Mesa packages, installed here when this
# runs as root on Debian; elsewhere see the README ("The navigation task").
EGL_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libgles2)
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null && ! dpkg -s "${EGL_PACKAGES[@]}" >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${EGL_PACKAGES[@]}" >/dev/null
fi
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip
# torchvision is needed by Transformers' Qwen2.5-VL video processor.
"$VENV/bin/python" -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
"$VENV/bin/python" -m pip install -q -e ".[dev,sim,serve]" "${PINS[@]}"
