#!/bin/bash
# Issue 20's measurement: tune on the first halves of intel + aces (laser only, 3 seeds per trial,
# --cv), hold out their second halves, then 9 seeds of the result on both halves of each and the
# jarvis logs beside tagloc's defaults and nav2's C core (benchmarks/real_logs.py's scoring).
#
#   benchmarks/tune_real_logs.sh [TRIALS] [DATA]     (from the project's root; writes runs/tune20/)
#
# Needs the real logs (../shared/real_logs, see its README) and, for nav2's rows, the separate
# interpreter with the `amcl` Python binding (NAV2_PYTHON, default /work/amcl-venv/bin/python).
set -euo pipefail
TRIALS=${1:-32}
DATA=${2:-../shared/real_logs}
NAV2_PYTHON=${NAV2_PYTHON:-/work/amcl-venv/bin/python}
ROOT=$(pwd)
python benchmarks/split_real_logs.py runs/split --data "$DATA"
mkdir -p runs/tune20
cd runs/tune20
python3 - "$ROOT/runs/split" <<'PY'
import sys
S = sys.argv[1]
def entry(n):
    start = open(f"{S}/{n}/start.txt").read().strip().split(",")
    return (f"  - log: {S}/{n}/{n}.bag\n    map: {S}/{n}/map.yaml\n    ground_truth: {S}/{n}/gt.tum\n"
            f"    initial_pose: [{', '.join(start)}]\n    name: {n}\n")
open("tune.yaml", "w").write("logs:\n" + entry("aces_a") + entry("intel_a") + "params:\n  defaults: {mode: amcl}\n")
open("holdout.yaml", "w").write("logs:\n" + entry("aces_b") + entry("intel_b") + "params:\n  defaults: {mode: amcl}\n")
PY
cat > space.yaml <<'YAML'
laser_model_type: {choices: [beam_tempered, likelihood_field, beam]}
z_hit: {low: 0.3, high: 0.95}
z_rand: {low: 0.02, high: 0.5}
sigma_hit: {low: 0.05, high: 0.3, log: true}
max_beams: {low: 30, high: 120, step: 10}
alpha1: {low: 0.02, high: 0.8, log: true}
alpha2: {low: 0.02, high: 0.8, log: true}
alpha3: {low: 0.02, high: 0.8, log: true}
alpha4: {low: 0.02, high: 0.8, log: true}
update_min_d: {low: 0.15, high: 0.5}
YAML
/usr/bin/time -v nice -n 5 tagloc tune tune.yaml --space space.yaml --trials "$TRIALS" --seeds 3 --cv \
  --holdout-manifest holdout.yaml --jobs 2 --parallel-trials 2 --case-timeout 900 --seed 0 \
  --out out --force > table.txt 2> tune.log
V=$(python3 -c "
import json; p = json.load(open('out/summary.json'))['best']['params']
print('tuned:' + ','.join(f'{k}={v}' for k, v in p.items()))")
cd "$ROOT"
LOGS="intel_a aces_a intel_b aces_b jarvis_complex jarvis_circular"
nice -n 5 python benchmarks/real_logs.py --logs $LOGS --variants default --seeds 3 --jobs 2 \
  --nav2-python "$NAV2_PYTHON" --split runs/split --dump runs/tune20/dump --results runs/tune20/real_logs.jsonl \
  --data "$(cd "$DATA" && pwd)" > /dev/null
nice -n 5 python benchmarks/real_logs.py --logs $LOGS --variants --variant "$V" --seeds 9 --jobs 2 \
  --split runs/split --results runs/tune20/real_logs.jsonl --data "$(cd "$DATA" && pwd)"
