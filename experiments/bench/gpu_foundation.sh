#!/usr/bin/env bash
# GPU benchmark parts, one device call each (<= 10 min); logs and JSON go to $OUT.
# Usage on the device, after installing the wheels (README, "GPU"):
#   bash experiments/bench/gpu_foundation.sh env|cql|sac|goal
set -u
export PYTHONUNBUFFERED=1
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT"
filter() { grep -v -i -E "warp|ncon|warn|it/s\]|it/s,"; }
part=${1:-env}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
case $part in
  env)
    # one invocation per (env, N): MJX compiles on the GPU are slow (18 hopper programs took > 150 s),
    # so each setting gets its own limit and a cut-off run keeps what the others measured
    for env in hopper ant; do
      for n in 256 4096 1; do
        timeout 90 python -m experiments.bench.env_throughput --envs $env --num-envs $n --compile-threads 16 \
          --out "$OUT/env_throughput_${env}_$n.json" 2>&1 | filter | tee -a "$OUT/env_throughput.log"
      done
    done ;;
  cql)
    timeout 560 python -m experiments.bench.cql_speed --updates 2000 --seeds 1 8 32 --unroll 1 4 \
      --precision default bf16-critic --out "$OUT/cql_speed.json" 2>&1 | filter | tee "$OUT/cql_speed.log" ;;
  sac)  # hopper and halfcheetah side by side on the one GPU (each wall-clock is with the other running)
    for env in hopper halfcheetah; do
      XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout 570 python -m experiments.bench.sac_learning --envs $env \
        --steps 1000000 --out /tmp/sac_$env > "$OUT/sac_$env.raw.log" 2>&1 &
    done
    wait
    for env in hopper halfcheetah; do
      filter < "$OUT/sac_$env.raw.log" > "$OUT/sac_$env.log"; rm -f "$OUT/sac_$env.raw.log"; tail -3 "$OUT/sac_$env.log"
      cp /tmp/sac_$env/$env/metrics.csv "$OUT/sac_${env}_metrics.csv" 2>/dev/null
      cp /tmp/sac_$env/sac_learning.json "$OUT/sac_$env.json" 2>/dev/null
    done ;;
  goal)
    timeout 570 python -m experiments.goal_compare --task reacher --seeds 3 --num-envs 256 --steps 1024000 \
      --updates-per-step 16 --variants oracle adversarial naive no-balance no-regularisation raq \
      --out "$OUT/goal_compare" 2>&1 | filter | tee "$OUT/goal_compare.log" ;;
esac
true
