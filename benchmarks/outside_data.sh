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
#      [| transform: frame (rotated 0.65 rad, moved by (250, -120) m) or noise=SIGMA (m, on
#         the positions, seeded) | madg import flags]
sets=(
  "circle3_dt005|--scenario circle --agents 3 --dt 0.05 --horizon 80 --episodes 200|positions"
  "unicycle3|--scenario maxent-madg --agents 3 --random-initial --episodes 200|states"
  "crossing_dt02|--scenario crossing --dt 0.2 --horizon 30 --episodes 300|positions"
  "circle5|--scenario circle --agents 5 --episodes 150|states"
  "noisy_crossing|--scenario crossing --process-noise 0.02 --temperature 0.5 --episodes 300|positions"
  "unicycle2_pos|--scenario maxent-madg --agents 2 --random-initial --episodes 200|positions"
  "crossing4_dt015|--scenario crossing --agents 4 --dt 0.15 --horizon 40 --episodes 200|positions"
  "crossing_map_frame|--scenario crossing --episodes 300|positions|frame|"
  "crossing_tracked|--scenario crossing --episodes 300|positions|noise=0.02|--smooth 9"
)
for entry in "${sets[@]}"; do
  IFS='|' read -r name flags keep transform import_flags <<<"$entry"
  if [ "$only" != "  " ] && [[ "$only" != *" $name "* ]]; then continue; fi
  d="$out/$name"
  mkdir -p "$d"
  echo "== $name: madg generate $flags --seed $seed; kept: $keep"
  # shellcheck disable=SC2086
  $madg generate $flags --seed "$seed" --out "$d/full.h5" --overwrite > "$d/generate.log"
  $madg export "$d/full.h5" --out "$d/full.npz" --overwrite > /dev/null
  $py - "$d/full.npz" "$d/user.npz" "$keep" "${transform:-}" "$seed" <<'PY'
import sys
import numpy as np
src, dst, keep, transform, seed = sys.argv[1:]
z = np.load(src)
x = z["states"]
if transform == "frame":  # a map frame: rotated and far from (0, 0)
    th = 0.65
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    x = x.copy()
    x[..., :2] = x[..., :2] @ R.T + np.array([250.0, -120.0])
    if x.shape[-1] >= 4 and keep == "states":
        raise SystemExit("frame: only positions are rotated here; keep positions")
elif transform.startswith("noise="):  # tracking noise on the positions
    rng = np.random.default_rng(int(seed))
    x = x.copy()
    x[..., :2] += rng.normal(0.0, float(transform[6:]), x[..., :2].shape)
elif transform:
    raise SystemExit(f"unknown transform {transform!r}")
arrays = {"positions": x[..., :2]} if keep == "positions" else {"states": x}
arrays.update({k: z[k] for k in ("dt", "split") if k in z.files})
np.savez(dst, **arrays)
PY
  # shellcheck disable=SC2086
  $madg import "$d/user.npz" --out "$d/user.h5" --overwrite ${import_flags:-} > /dev/null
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
