#!/bin/bash
# The plan-tags check loop, per seed: simulate the corridor map with a tag map along the
# corridor_low sample's route (5 m laser, the sample's camera settings), replay fused with that
# tag map, evaluate against the log's ground truth. Summarise with plan_tags_summary.py.
#
#   benchmarks/plan_tags_loop.sh OUT_DIR NAME TAGS.yaml SEED...
#
# e.g. (the numbers in the README):
#   tagloc plan-tags maps/corridor.yaml --route sample_logs/corridor_low.bag --out plan/tags.yaml
#   benchmarks/plan_tags_loop.sh /tmp/loop plan plan/tags.yaml 1 2 3 4 5 6 7 8 9 10
#   benchmarks/plan_tags_loop.sh /tmp/loop shipped maps/corridor_tags.yaml 1 2 3 4 5 6 7 8 9 10
#   python benchmarks/plan_tags_summary.py /tmp/loop
set -e
root=$1; name=$2; tags=$3; shift 3
for seed in "$@"; do
  d=$root/$name/s$seed; mkdir -p "$d"
  nice -n 5 tagloc simulate --map maps/corridor.yaml --tags "$tags" --route sample_logs/corridor_low.bag \
      --laser-range 5 --seed "$seed" --set camera.jpeg_quality=60 --out "$d/log.bag" --force > "$d/sim.txt"
  nice -n 5 tagloc replay "$d/log.bag" --map maps/corridor.yaml --mode fused --tags "$tags" \
      --out "$d/run" --force > "$d/replay.txt" 2>&1
  nice -n 5 tagloc evaluate "$d/run" --out "$d/eval" --force > "$d/eval.txt" 2>&1
  rm -f "$d/log.bag"
done
