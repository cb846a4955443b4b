#!/usr/bin/env bash
# The main job: set up, then record scripted demos on every shipped connector as MCAP files
# (demo/run/), print their outcomes and save a picture of one episode (demo/strip.png).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
.venv/bin/cdp-collect --connector all --episodes 5 --seed 0 --out demo/run --strip demo/strip.png
