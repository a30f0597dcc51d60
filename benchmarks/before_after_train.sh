#!/usr/bin/env bash
# CPU training throughput and quality of two checkouts, same seed, one run at a time, alternated:
# ngp-occ and ppo-nerf on the shared lego (400x400) for SECONDS each. Prints, per run:
# checkout preset steps steps/s rays/s val-PSNR val-samples/ray.
#   REF=/path/to/old/checkout NEW=/path/to/this/checkout benchmarks/before_after_train.sh
# (each checkout's src/ goes first on PYTHONPATH; both use this venv's torch).
set -u
REF=${REF:?the old checkout}; NEW=${NEW:-$(cd "$(dirname "$0")/.." && pwd)}
DATA=${DATA:-$NEW/../shared/data/lego}; SECONDS_EACH=${SECONDS_EACH:-120}; OUT=${OUT:-$(mktemp -d)}
PY=${PY:-python}
for preset in ngp-occ ppo-nerf; do
  for side in REF NEW; do
    src=${!side}/src; run=$OUT/$side-$preset
    rm -rf "$run"
    PYTHONPATH=$src $PY -m ppo_nerf train --data "$DATA" --preset $preset --max-time "$SECONDS_EACH" --seed 0 \
      --output "$run" --device cpu > "$run.log" 2>&1 || { echo "$side $preset failed: $run.log"; continue; }
    echo "$side $preset $($PY -c "import json;s=json.load(open('$run/train_summary.json'));print(s['steps'], round(s['steps_per_second'],3), round(s['rays_per_second']), round(s['final_val_psnr'],2), round(s['final_val_samples_per_ray'],1))")"
  done
done
