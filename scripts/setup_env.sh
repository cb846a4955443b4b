#!/usr/bin/env bash
# Create .venv (Python 3.11) and install contactdp with everything: the train extra (torch) and the test extras.
# Safe to rerun. A user who only simulates and processes data installs `pip install contactdp`, without torch.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3.11}
command -v "$PYTHON" >/dev/null 2>&1 || PYTHON=python3
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
# The train extra pins torch/torchvision exactly (torch==2.14.1, torchvision==0.29.1, pyproject.toml); on this
# workplace's machines pip takes them from local wheel files.
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[dev,train]'
