#!/usr/bin/env bash
# Create (or update) the project's virtual environment with the whole stack.
# Usage: scripts/setup.sh [VENV]   (default: .venv)
#   EXTRAS: the package's extras (default all,dev; the serving image: model,serve,client, no simulator)
#   TORCH_INDEX: an index for torch and torchvision (the serving image: PyTorch's CPU builds)
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${1:-${VENV:-.venv}}
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
stamp="$VENV/.cbfocus-installed"
EXTRAS=${EXTRAS:-all,dev}
want=$( (cat pyproject.toml scripts/setup.sh; echo "$EXTRAS ${TORCH_INDEX:-}") | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
PIP="$VENV/bin/pip"
"$PIP" install -q --upgrade pip
# torch + torchvision first: open_clip_torch needs torchvision, and these two builds match.
"$PIP" install -q ${TORCH_INDEX:+--index-url "$TORCH_INDEX"} "torch==2.14.1" "torchvision==0.29.1"
# numpy<2: mplib 0.1.1 (mani-skill) segfaults under numpy 2; opencv<4.12 keeps numpy 1 wheels.
# opencv-python (pulled by sapien, so only with the simulator) and -headless share the cv2 folder:
# keep the same version.
pins=("numpy<2" "opencv-python-headless<4.12")
case ",$EXTRAS," in *,all,*|*,sim,*) pins+=("opencv-python<4.12") ;; esac
"$PIP" install -q -e ".[$EXTRAS]" "${pins[@]}"
echo "$want" > "$stamp"
