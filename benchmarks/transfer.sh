#!/usr/bin/env bash
# Issue 12's transfer target: a learned game trained on 2-agent crossings predicts
# N-agent crossings without retraining; compared on the N-agent test split (k = 10) with
# a learned game trained on the N-agent data itself, constant velocity and the learned
# baselines (fitted on the N-agent data), every train-game default, 95 % intervals over
# the test episodes (the ratio: a paired bootstrap of mean ADEs).
# Usage: bash benchmarks/transfer.sh OUT_DIR [AGENTS [SEED]]   (AGENTS default 3)
set -euo pipefail
out=${1:?usage: transfer.sh OUT_DIR [AGENTS [SEED]]}
agents=${2:-3}
seed=${3:-0}
madg=${MADG:-.venv/bin/madg}
py=${PYTHON:-.venv/bin/python}
mkdir -p "$out"
two="$out/crossing2.h5"
many="$out/crossing$agents.h5"
[ -f "$two" ] || $madg generate --scenario crossing --episodes 500 --seed 0 --out "$two" \
  > "$out/generate2.log"
[ -f "$many" ] || $madg generate --scenario crossing --agents "$agents" --episodes 300 \
  --seed 1 --out "$many" > "$out/generate$agents.log"
for src in 2 "$agents"; do
  r="$out/lg$src-seed$seed"
  [ -f "$r/game_model.pt" ] && continue
  data=$([ "$src" = 2 ] && echo "$two" || echo "$many")
  /usr/bin/time -f "%e s wall" $madg train-game "$data" --out "$r" --seed "$seed" \
    --overwrite > "$r.train.log" 2> "$r.train.time"
  echo "train-game on $src agents: $(tail -1 "$r.train.time")"
done
$madg evaluate "$out/lg2-seed$seed" "$many" --methods learned_game constant_velocity \
  recurrent_bc forecaster --seed "$seed" --out "$out/transfer-seed$seed.json" --overwrite \
  > "$out/transfer-seed$seed.txt" 2>&1
$madg evaluate "$out/lg$agents-seed$seed" "$many" --methods learned_game --seed "$seed" \
  --out "$out/native-seed$seed.json" --overwrite > "$out/native-seed$seed.txt" 2>&1
$py - "$out/transfer-seed$seed.json" "$out/native-seed$seed.json" <<'PY'
import json
import sys

import torch

from madg.evaluate.statistics import paired_difference
from madg.evaluate.study.intervals import ratio_interval

transfer, native = (json.load(open(p)) for p in sys.argv[1:])
lg = "learned game"
a = torch.tensor(transfer["episodes"][lg]["ade"], dtype=torch.float64)
b = torch.tensor(native["episodes"][lg]["ade"], dtype=torch.float64)
r = ratio_interval(a, b)
print(f"{a.numel()} test episodes: ADE of the 2-agent model {a.mean():.3f}, of the model "
      f"trained on this data {b.mean():.3f}; ratio {float(r.estimate):.3f} "
      f"[{float(r.low):.3f}, {float(r.high):.3f}] (target <= 1.5)")
for key, metrics in transfer["episodes"].items():
    if key == lg:
        continue
    c = torch.tensor(metrics["ade"], dtype=torch.float64)
    d = paired_difference(a, c)
    print(f"2-agent model - {key} (ADE {c.mean():.3f}): {float(d.estimate):+.3f} "
          f"[{float(d.low):.3f}, {float(d.high):.3f}]")
PY
