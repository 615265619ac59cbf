#!/usr/bin/env bash
# Outside-looking data, as a new user would make it: madg's own simulator at settings
# the defaults were never tuned on, the controls dropped (and for some sets the
# velocities too), then `madg train-game` and `madg evaluate` with every default.
# Usage: bash benchmarks/outside_data.sh OUT_DIR [SEED [NAME ...]]   (one table per data set;
# NAME: only those of the sets below). TRAIN_ARGS: extra train-game flags (for example
# "--anchored False"); RUN: the run folder's name in each set's folder (default run).
set -euo pipefail
out=${1:?usage: outside_data.sh OUT_DIR [SEED]}
seed=${2:-11}
shift $(( $# < 2 ? $# : 2 ))
only=" $* "
madg=${MADG:-.venv/bin/madg}
py=${PYTHON:-.venv/bin/python}
run=${RUN:-run}
read -r -a train_args <<<"${TRAIN_ARGS:-}"
mkdir -p "$out"

# name | generate flags | kept: states (controls dropped) or positions (velocities derived)
sets=(
  "circle3_dt005|--scenario circle --agents 3 --dt 0.05 --horizon 80 --episodes 200|positions"
  "unicycle3|--scenario maxent-madg --agents 3 --random-initial --episodes 200|states"
  "crossing_dt02|--scenario crossing --dt 0.2 --horizon 30 --episodes 300|positions"
  "circle5|--scenario circle --agents 5 --episodes 150|states"
  "noisy_crossing|--scenario crossing --process-noise 0.02 --temperature 0.5 --episodes 300|positions"
  "unicycle2_pos|--scenario maxent-madg --agents 2 --random-initial --episodes 200|positions"
  "crossing4_dt015|--scenario crossing --agents 4 --dt 0.15 --horizon 40 --episodes 200|positions"
)
for entry in "${sets[@]}"; do
  IFS='|' read -r name flags keep <<<"$entry"
  if [ "$only" != "  " ] && [[ "$only" != *" $name "* ]]; then continue; fi
  d="$out/$name"
  mkdir -p "$d"
  echo "== $name: madg generate $flags --seed $seed; kept: $keep"
  # shellcheck disable=SC2086
  $madg generate $flags --seed "$seed" --out "$d/full.h5" --overwrite > "$d/generate.log"
  $madg export "$d/full.h5" --out "$d/full.npz" --overwrite > /dev/null
  $py - "$d/full.npz" "$d/user.npz" "$keep" <<'PY'
import sys
import numpy as np
src, dst, keep = sys.argv[1:]
z = np.load(src)
x = z["states"]
arrays = {"positions": x[..., :2]} if keep == "positions" else {"states": x}
arrays.update({k: z[k] for k in ("dt", "split") if k in z.files})
np.savez(dst, **arrays)
PY
  $madg import "$d/user.npz" --out "$d/user.h5" --overwrite > /dev/null
  r="$d/$run"
  /usr/bin/time -f "%e s wall" $madg train-game "$d/user.h5" --out "$r" --seed 0 \
    --overwrite "${train_args[@]}" > "$r.train.log" 2> "$r.train.time" \
    || { echo "train-game failed: $r.train.log"; continue; }
  $madg evaluate "$r" "$d/user.h5" --methods learned_game constant_velocity \
    cv_least_squares recurrent_bc forecaster --out "$r.evaluate.json" --overwrite \
    > "$r.evaluate.txt" 2>&1 || { echo "evaluate failed: $r.evaluate.txt"; continue; }
  echo "train-game: $(tail -1 "$r.train.time")"
  grep "^kept" "$r.train.log" || true
  cat "$r.evaluate.txt"
done
