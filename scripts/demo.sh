#!/usr/bin/env bash
# The main job: set up, then the quick study — collect scripted demos, segment them into shards,
# train the three policies, evaluate them closed-loop, report (runs/study_quick/results/).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
.venv/bin/cdp-study quick
cat runs/study_quick/results/tables.md
