#!/usr/bin/env bash
# GPU smoke test, about 5 minutes on one GPU: every command once on CUDA, the numbers no GPU has given yet.
#
#   benchmarks/gpu_smoke.sh [RESULTS_DIR]
#
# Trains ngp-occ, ppo-nerf and nerf for STEPS steps on lego; resumes ngp-occ for RESUME_STEPS more; evaluates
# each run on CUDA and on the CPU and fails where their PSNRs are more than 0.1 dB apart
# (benchmarks/eval_parity.py); runs `ppo-nerf samplers`, `render` and `export` (neural and baked);
# times the field (benchmarks/field_throughput.py); counts host syncs per training step
# (benchmarks/sync_count.py); and, where there are two GPUs, trains ngp-occ under 2-GPU torchrun.
# Every step goes on after another one failed; the script exits 1 if any did.
#
# Writes into RESULTS_DIR (default: $OUT where that is set, else docs/results/gpu_smoke/<date>) a
# handful of files: summary.json (every number and each step's status and seconds), smoke.log,
# gpu.txt, field_throughput.txt, syncs.json and artefacts.tar.gz (configs, train summaries, eval
# JSONs, parity verdicts, samplers.json, the render). The runs and bundles themselves go to WORK
# (default: a temporary folder), as they are large.
#
# Settings (environment): DEVICE (cuda), STEPS (300), RESUME_STEPS (50), DOWNSCALE (4), EVAL_VIEWS (2), TOL (0.1 dB),
# DATA (lego: $PPO_NERF_LEGO, else $PPO_NERF_DATA/lego, else ../shared/data/lego; where none exists,
# the procedural scene of `ppo-nerf make-scene` is made and used, and summary.json says so), PYTHON.
#
# A dry check without a GPU: DEVICE=cpu STEPS=3 RESUME_STEPS=1 EVAL_VIEWS=1 benchmarks/gpu_smoke.sh /tmp/smoke
# runs every command on the CPU with a tiny budget (parity then compares the CPU with itself; the
# sync count is null; torchrun runs two CPU processes).
#
# On a lent device machine (the device tool's README in the tool library): it starts bare and sees only this
# checkout, so the shared ../shared/data/lego does not travel. Copy lego into a folder of the
# checkout that .git/info/exclude ignores and name it in `carry` (11 MB), then
#   run(command="DATA=lego_copy benchmarks/gpu_smoke.sh", carry=["lego_copy"], timeout_s=540)
# (or let it make the procedural scene). $OUT is set there, so the results land in $OUT and come
# back (at most 8 files, which is why the runs stay in WORK). The machine's python3 has torch; the
# package runs from src/ (PYTHONPATH), nothing is installed. Device time is scarce (15 minutes in
# all, the start included): run it once, with a timeout that leaves room for one rerun, then give
# the machine back.
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PYTHON:-python3}
DEVICE=${DEVICE:-cuda}
STEPS=${STEPS:-300}
RESUME_STEPS=${RESUME_STEPS:-50}
DOWNSCALE=${DOWNSCALE:-4}
EVAL_VIEWS=${EVAL_VIEWS:-2}
TOL=${TOL:-0.1}
RESULTS=${1:-${OUT:-docs/results/gpu_smoke/$(date +%F)}}
WORK=${WORK:-$(mktemp -d)}
mkdir -p "$RESULTS" "$WORK"
RESULTS=$(cd "$RESULTS" && pwd)
export PYTHONPATH="$ROOT/src${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
LOG="$RESULTS/smoke.log"
STATUS="$WORK/steps.tsv"
: >"$LOG"
: >"$STATUS"
NERF=("$PY" -m ppo_nerf)

# step NAME CMD...: runs CMD, its output to smoke.log, its exit status and milliseconds to steps.tsv.
step() {
  local name=$1
  shift
  echo "== $name: $*" | tee -a "$LOG"
  local t0 rc
  t0=$(date +%s%N)
  "$@" >>"$LOG" 2>&1
  rc=$?
  printf '%s\t%s\t%s\n' "$name" "$rc" "$(( ($(date +%s%N) - t0) / 1000000 ))" >>"$STATUS"
  [ "$rc" -eq 0 ] || echo "   FAILED ($rc): $name" | tee -a "$LOG"
  return 0
}

{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda,
             'gpus', torch.cuda.device_count())"
} >"$RESULTS/gpu.txt" 2>&1
GPUS=$("$PY" -c "import torch; print(torch.cuda.device_count())" 2>/dev/null || echo 0)

LEGO=${DATA:-${PPO_NERF_LEGO:-${PPO_NERF_DATA:-../shared/data}/lego}}
if [ -f "$LEGO/transforms_train.json" ] || [ -f "$LEGO/transforms.json" ]; then
  SCENE="$LEGO"
  PROCEDURAL=()
else
  SCENE="$WORK/scene"
  PROCEDURAL=(--procedural)
  step make-scene "${NERF[@]}" make-scene --output "$SCENE" --views 40 --resolution 100
fi
echo "data: $SCENE" | tee -a "$LOG"

RUNS="$WORK/runs"
EVALS="$WORK/evals"
mkdir -p "$RUNS" "$EVALS"
for p in ngp-occ ppo-nerf nerf; do
  step "train-$p" "${NERF[@]}" train --data "$SCENE" --preset "$p" --downscale "$DOWNSCALE" --max-steps "$STEPS" \
    --device "$DEVICE" --output "$RUNS/$p"
done
step resume-ngp-occ "${NERF[@]}" train --resume "$RUNS/ngp-occ" --max-steps $((STEPS + RESUME_STEPS)) --device "$DEVICE"

for p in ngp-occ ppo-nerf nerf; do
  for d in "$DEVICE" cpu; do
    step "eval-$p-$d" "${NERF[@]}" eval --run "$RUNS/$p" --max-views "$EVAL_VIEWS" --no-images --device "$d" \
      --output "$EVALS/${p}_$d.json"
  done
  step "parity-$p" "$PY" benchmarks/eval_parity.py "$EVALS/${p}_$DEVICE.json" "$EVALS/${p}_cpu.json" --tol "$TOL" \
    --output "$EVALS/${p}_parity.json"
done

step samplers "${NERF[@]}" samplers --run "$RUNS/ppo-nerf" --max-views 1 --device "$DEVICE" --output "$WORK/samplers"
step render "${NERF[@]}" render --run "$RUNS/ngp-occ" --output "$WORK/render.png" --device "$DEVICE"
step export-neural "${NERF[@]}" export --run "$RUNS/ppo-nerf" --output "$WORK/bundle" --device "$DEVICE"
step export-baked "${NERF[@]}" export --run "$RUNS/ngp-occ" --format baked --bake-resolution 64 \
  --output "$WORK/bundle_baked" --device "$DEVICE"

if [ "$DEVICE" = cpu ]; then POINTS=4096; FT_STEPS=2; else POINTS=262144; FT_STEPS=20; fi
step field-throughput bash -c "'$PY' benchmarks/field_throughput.py --device '$DEVICE' --points $POINTS \
  --steps $FT_STEPS --no-reference --no-micro | tee '$RESULTS/field_throughput.txt'"
step syncs "$PY" benchmarks/sync_count.py --data "$SCENE" --downscale "$DOWNSCALE" --device "$DEVICE" \
  --warmup $((STEPS < 20 ? 2 : 20)) --steps $((STEPS < 20 ? 2 : 10)) --output "$RESULTS/syncs.json"

# Two GPUs: one run in two processes (NCCL); on a CPU dry check, two gloo processes.
if [ "$GPUS" -ge 2 ] || [ "$DEVICE" = cpu ]; then
  step torchrun-2 "$PY" -m torch.distributed.run --standalone --nproc_per_node 2 -m ppo_nerf train \
    --data "$SCENE" --preset ngp-occ --downscale "$DOWNSCALE" --max-steps "$STEPS" --device "$DEVICE" \
    --output "$RUNS/ngp-occ-ddp2"
else
  echo "== torchrun-2: skipped ($GPUS GPU here)" | tee -a "$LOG"
  printf 'torchrun-2\tskipped\t0\n' >>"$STATUS"
fi

(cd "$WORK" && tar czf "$RESULTS/artefacts.tar.gz" --ignore-failed-read evals samplers/samplers.json render.png \
  runs/*/config.json runs/*/train_summary.json 2>/dev/null)
"$PY" benchmarks/gpu_smoke_summary.py --work "$WORK" --results "$RESULTS" --device "$DEVICE" --steps "$STEPS" \
  --data "$SCENE" --downscale "$DOWNSCALE" "${PROCEDURAL[@]}"
