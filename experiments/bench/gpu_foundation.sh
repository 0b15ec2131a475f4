#!/usr/bin/env bash
# One GPU session's worth of foundation + CQL-speed benchmarks; writes logs and JSON to $OUT.
# Usage on the device: source ../shared/gpu/device_setup.sh && bash experiments/bench/gpu_foundation.sh [part]
set -u
export PYTHONUNBUFFERED=1
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT"
filter() { grep -v -i -E "warp|ncon|warn|it/s\]|it/s,"; }
part=${1:-1}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
if [[ $part == 1 ]]; then
  timeout 200 python -m experiments.bench.env_throughput --envs hopper ant --num-envs 1 256 4096 \
    --out "$OUT/env_throughput.json" 2>&1 | filter | tee "$OUT/env_throughput.log"
  timeout 110 python -m experiments.bench.cql_speed --updates 2000 --seeds 1 8 32 --precision default highest \
    --out "$OUT/cql_speed.json" 2>&1 | filter | tee "$OUT/cql_speed.log"
  timeout 260 python -m experiments.bench.sac_learning --envs hopper --steps 1000000 --out /tmp/sac 2>&1 | filter \
    | tee "$OUT/sac_hopper.log"
  cp /tmp/sac/hopper/metrics.csv "$OUT/sac_hopper_metrics.csv" 2>/dev/null
  cp /tmp/sac/sac_learning.json "$OUT/sac_hopper.json" 2>/dev/null
else
  timeout 280 python -m experiments.bench.sac_learning --envs halfcheetah --steps 1000000 --out /tmp/sac 2>&1 \
    | filter | tee "$OUT/sac_halfcheetah.log"
  cp /tmp/sac/halfcheetah/metrics.csv "$OUT/sac_halfcheetah_metrics.csv" 2>/dev/null
  cp /tmp/sac/sac_learning.json "$OUT/sac_halfcheetah.json" 2>/dev/null
fi
true
