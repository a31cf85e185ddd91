#!/usr/bin/env bash
# Makes a reference folder in the layout of ../shared/reference from the published ManyDepth
# package (manydepth 1.0.0, PyTorch on the CPU) with random weights from a seed:
#   scripts/make_reference.sh OUT_PARENT [SEED] [VENV]
# writes OUT_PARENT/reference; then run the parity suite against it with
#   MANYDEPTH_SHARED=OUT_PARENT cargo test --workspace -- parity
# The environment (VENV, default ~/.cache/manydepth-reference) gets torch, torchvision, pillow
# and numpy from PyPI, and the published package's source without its pinned dependencies.
set -euo pipefail
out=${1:?usage: make_reference.sh OUT_PARENT [SEED] [VENV]}
seed=${2:-0}
venv=${3:-${XDG_CACHE_HOME:-$HOME/.cache}/manydepth-reference}
here=$(cd "$(dirname "$0")" && pwd)
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q torch torchvision pillow numpy six matplotlib tensorboardX
fi
if [ ! -d "$venv/manydepth-src/manydepth" ]; then
  tmp=$(mktemp -d)
  "$venv/bin/pip" download -q --no-deps manydepth==1.0.0 -d "$tmp"
  "$venv/bin/python" -m zipfile -e "$tmp"/manydepth-1.0.0-py3-none-any.whl "$venv/manydepth-src"
  rm -rf "$tmp"
fi
mkdir -p "$out"
PYTHONPATH="$venv/manydepth-src" "$venv/bin/python" "$here/make_reference.py" "$out/reference" --seed "$seed"
# The parity tests read the sample data beside the reference where they need it.
echo "reference in $out/reference; parity: MANYDEPTH_SHARED=$out cargo test --workspace -- parity"
