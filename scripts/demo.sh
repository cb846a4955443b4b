#!/usr/bin/env bash
# The main job: set up, then show a working policy. Scripted demos on one in-domain connector, a small
# ContactDP trained on them, closed-loop episodes of it, the report and a Rerun recording, all in runs/demo/.
# The recipe, its departures from the paper and what it measured: docs/demo.md. A rerun skips what is done
# and resumes what was cut short.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh

out=runs/demo
connector=te_umnl_15
demos=200
eval_episodes=20
eval_seed=550000  # development seeds (cdp_sim/seeds.py); the recipe was chosen on 500000..500019
bin=.venv/bin

step() { printf '\n[demo %s] %s\n' "$(date +%T)" "$*"; }

step "1/5 scripted demos: $connector, $demos episodes on training seeds 0..$((demos - 1)), DART-perturbed"
"$bin/cdp-collect" --connector "$connector" --episodes "$demos" --seed 0 --workers 2 \
    --driver scripted:perturbation_std_m=0.0003 --out "$out/demos"

step "2/5 segmenting the demos into training shards"
"$bin/cdp-segment" "$out/demos" --out "$out/dataset"

step "3/5 training ContactDP (vision, force, tactile)"
resume=()
if [ -f "$out/policy/train_config.json" ]; then
  resume=(--resume)  # cdp-train refuses a started run without it; a finished one it leaves as it is
fi
"$bin/cdp-train" --dataset "$out/dataset" --modalities vision,force,tactile --preset cpu \
    --epochs 10 --batch-size 32 --seed 0 \
    --set prediction_type=sample --set lr=3e-4 --set n_action_steps=1 --set tactile_dropout=0.5 \
    --out "$out/policy" "${resume[@]}"

last_eval_seed=$((eval_seed + eval_episodes - 1))
step "4/5 closed-loop evaluation: $eval_episodes episodes on development seeds $eval_seed..$last_eval_seed"
"$bin/cdp-collect" --driver "policy:$out/policy" --connector "$connector" --episodes "$eval_episodes" \
    --seed "$eval_seed" --workers 2 --out "$out/eval"

step "5/5 report and Rerun recordings"
"$bin/cdp-report" "$out/eval" --out "$out/report" --rrd
recording=$("$bin/python" - "$out/report/episodes.csv" <<'EOF'
import csv
import sys

rows = list(csv.DictReader(open(sys.argv[1], newline="")))
recorded = [r for r in rows if r.get("rrd")]
shown = next((r for r in recorded if r["outcome"] == "success"), recorded[0] if recorded else None)
print(shown["rrd"] if shown else "")
EOF
)
if [ -n "$recording" ]; then
  printf '\nOpen an episode in Rerun: %s/rerun %s\n' "$bin" "$recording"
  printf '(on a machine without a display: %s/rerun %s --web-viewer, then open the address it prints)\n' \
      "$bin" "$recording"
fi
