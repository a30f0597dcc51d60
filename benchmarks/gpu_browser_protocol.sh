#!/usr/bin/env bash
# The browser benchmark on a machine with a GPU: Chromium with hardware ANGLE (EGL, else Vulkan), headless,
# the same measurements and JSON as on SwiftShader (benchmarks/browser_frame_time.py), never mixed with them.
# Given a run, both kinds of bundle in the same rounds: the neural one and the baked one (--with-baked).
#
#   benchmarks/gpu_browser_protocol.sh RUN_OR_BUNDLE [OUT_DIR]
#
# Needs: this repository installed with the browser extra (pip install -e ".[browser]"), a Chromium
# (PPO_NERF_CHROMIUM, /usr/bin/chromium or Playwright's), the GPU's driver with EGL / Vulkan. Writes
# OUT_DIR/browser_gpu_400.json and OUT_DIR/browser_gpu_800.json (default docs/results) and OUT_DIR/gpu.txt
# (the card and driver). Not run by the tests: it would measure SwiftShader there, and refuses to.
set -euo pipefail
cd "$(dirname "$0")/.."
SRC=${1:?usage: benchmarks/gpu_browser_protocol.sh RUN_OR_BUNDLE [OUT_DIR]}
OUT=${2:-docs/results}
PY=${PYTHON:-python}
mkdir -p "$OUT"
if [ -f "$SRC/manifest.json" ]; then FROM=(--bundle "$SRC"); else FROM=(--run "$SRC" --with-baked); fi

{ nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null \
    || lspci 2>/dev/null | grep -iE "vga|3d" || echo "unknown GPU"; } | tee "$OUT/gpu.txt"

# The first ANGLE backend whose WebGL renderer is not a software one.
backend=""
for b in ${PPO_NERF_ANGLE:-gl-egl vulkan}; do
  if renderer=$(PPO_NERF_ANGLE=$b "$PY" benchmarks/browser_frame_time.py --gpu --probe); then
    backend=$b
    echo "ANGLE $b: $renderer" | tee -a "$OUT/gpu.txt"
    break
  fi
  echo "ANGLE $b: $renderer (software: next)"
done
[ -n "$backend" ] || { echo "no hardware WebGL2 in headless Chromium here; nothing measured" >&2; exit 1; }

# 400x400 as on SwiftShader (its table's counterpart), then 800x800, where a GPU has work enough to time.
# More frames and rounds than on SwiftShader: a GPU frame is short and its times are noisier.
for n in 400 800; do
  PPO_NERF_ANGLE=$backend "$PY" benchmarks/browser_frame_time.py "${FROM[@]}" --gpu --size "$n" \
    --frames 10 --rounds 3 --uniform-frames 5 --drag-seconds 10 --output "$OUT/browser_gpu_$n.json"
done
