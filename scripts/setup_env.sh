#!/usr/bin/env bash
# Create .venv (Python 3.11) and install contactdp with its test extras. Safe to rerun.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# torch/torchvision are pinned (torch==2.14.1, torchvision==0.29.1) in pyproject.toml; on this
# workplace's machines pip takes them from local wheel files.
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[dev]'
