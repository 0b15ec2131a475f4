#!/usr/bin/env bash
# GPU benchmark parts, one device call each (<= 10 min); logs and JSON go to $OUT.
# Usage on the device, after installing the wheels (README, "GPU"):
#   bash experiments/bench/gpu_foundation.sh env|envsolver|speed|cql|cqlxla|cqlsplit|sac|goal|quality|pref|determinism|scaling
set -u
export PYTHONUNBUFFERED=1
OUT=${OUT:-runs/gpu}
mkdir -p "$OUT"
source "$(dirname "${BASH_SOURCE[0]}")/gpu_lib.sh"  # filter, pack, unpack
part=${1:-env}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
case $part in
  env)
    # one process per (env, N), all compiling side by side (tracing MJX holds the GIL, so threads in
    # one process serialise), then timing one at a time behind a barrier and a lock
    rm -rf /tmp/env_barrier
    for env in hopper ant; do
      for n in 1 256 4096; do
        XLA_PYTHON_CLIENT_PREALLOCATE=false timeout ${ENV_LIMIT:-330} python -m experiments.bench.env_throughput \
          --envs $env --num-envs $n --compile-threads 6 --barrier /tmp/env_barrier --barrier-count 6 \
          --barrier-timeout 240 --out "$OUT/env_throughput_${env}_$n.json" > "$OUT/env_${env}_$n.raw.log" 2>&1 &
      done
    done
    wait
    for f in "$OUT"/env_*.raw.log; do filter < "$f"; rm -f "$f"; done | tee "$OUT/env_throughput.log" ;;
  envsolver)
    unpack envsolver
    # hopper's and halfcheetah's MJX vector step three ways, one process each (XLA_FLAGS is per process),
    # at 30 envs (one evaluation of 3 seeds x 10 episodes, sequential steps) and 256: MJX as it is (hopper
    # 11.2 ms a step at 256 envs on an H200, 2026-12-14, against ant's 1.4 ms); MJX with its while loops
    # (the constraint solver's) in CUDA graphs, so no pass reports its condition to the host; and
    # mjx-fast (1 solver iteration, 4 line-search ones: another physics, envs/brax_env.py)
    rm -rf /tmp/env_barrier; mkdir -p "$OUT/envsolver"
    solver_run() {
      XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_FLAGS="${3:-}" timeout ${ENV_LIMIT:-240} python -m experiments.bench.env_throughput \
        --envs hopper halfcheetah --num-envs 30 256 --backend $2 --variants raw --compile-threads 4 --barrier /tmp/env_barrier \
        --barrier-count 3 --barrier-timeout 200 --out "$OUT/envsolver/$1.json" > "$OUT/envsolver_$1.raw.log" 2>&1
    }
    solver_run mjx mjx &
    solver_run mjx_while_in_graphs mjx "--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL --xla_gpu_graph_min_graph_size=1" &
    solver_run mjx-fast mjx-fast &
    wait
    for f in "$OUT"/envsolver_*.raw.log; do echo "== $f"; filter < "$f"; rm -f "$f"; done | tee -a "$OUT/envsolver.log"
    pack envsolver ;;  # so that a call running envsolver then quality returns at most 8 files (fifty-ninth session lost quality's archive)
  speed)  # RLHF tokens/s and the goal-example loop's env steps/s, each next to its baseline
    for size in small large; do
      timeout 100 python -m experiments.bench.rlhf_speed --size $size --out "$OUT/rlhf_speed_$size.json" 2>&1 \
        | filter | tee -a "$OUT/rlhf_speed.log"
    done
    timeout 150 python -m experiments.bench.goal_speed --task reacher --num-envs 1024 4096 \
      --out "$OUT/goal_speed.json" 2>&1 | filter | tee "$OUT/goal_speed.log" ;;
  cql)
    # one process per setting, compiling side by side, timing one at a time. (A process with the
    # whole while loop in CUDA graphs was tried on 2026-12-14 and gained nothing: NOTES.md.) The
    # third process is the fastest precision with jax's RngBitGenerator PRNG instead of threefry.
    # fused only: fused-flat and fused-merged gained nothing over it on an H100 at default precision
    # (2026-12-21, results/2026-12-21f_h100_cql_speed_variants.json).
    rm -rf /tmp/cql_barrier
    common="--updates 1000 --seeds 1 32 --unroll 4 --barrier /tmp/cql_barrier --barrier-count 3 --barrier-timeout 240"
    L=${CQL_LIMIT:-540}
    for setting in default:threefry2x32 bf16-critic:threefry2x32 bf16-critic:unsafe_rbg; do
      IFS=: read -r prec prng <<< "$setting"
      XLA_PYTHON_CLIENT_MEM_FRACTION=0.3 timeout $L python -m experiments.bench.cql_speed $common --precision $prec \
        --prng $prng --label prng=$prng --variant fused --profile /tmp/cql_prof_${prec}_$prng \
        --out "$OUT/cql_speed_${prec}_$prng.json" > "$OUT/cql_${prec}_$prng.raw.log" 2>&1 &
    done
    wait
    for f in "$OUT"/cql_*.raw.log; do filter < "$f" > "${f%.raw.log}.log"; rm -f "$f"; done
    grep -h "updates/s\|vs host\|kernels" "$OUT"/cql_*.log ;;
  cqlxla)
    # the bf16 CQL update under XLA settings, one process each (XLA_FLAGS is per process), compiling side by
    # side and timing one at a time. CQLXLA_SETTINGS is a space-separated list of name:flags (flags joined by
    # commas). Its default, run on an H100 on 2026-12-25, is Triton GEMM fusions (XLA's default on Hopper) against
    # cuBLASLt for every dot: cuBLASLt was 10 to 14% slower, and unroll 8 equal to unroll 4. The one-seed
    # profile's largest kernels are gemm_fusion_dot_*, 10 to 15 us per call for about 1 GFLOP (2026-12-22), which
    # is 70 to 100 TFLOP/s, so the GEMM tiling is the next thing to try, e.g.
    #   CQLXLA_SETTINGS="default: exhaustive:--xla_gpu_exhaustive_tiling_search=true any:--xla_gpu_triton_gemm_any=true"
    # An unknown flag makes XLA abort its process at start; the others then time after the barrier's timeout.
    # On an H200 (2026-12-25) triton_gemm_any equalled the default and the exhaustive search did not compile in
    # 380 s (the default: 41 s); CQLXLA_SEEDS=1 times the one-seed program alone, to give that search a whole call.
    rm -rf /tmp/cql_barrier
    settings=${CQLXLA_SETTINGS:-"default: cublas:--xla_gpu_enable_triton_gemm=false"}
    n=$(wc -w <<< "$settings")
    frac=$(python -c "print(round(0.8 / $n, 2))")
    common="--updates 1000 --seeds ${CQLXLA_SEEDS:-1 32} --unroll ${CQLXLA_UNROLL:-4 8} --precision bf16-critic --variant fused --no-host-loop --barrier /tmp/cql_barrier --barrier-count $n --barrier-timeout 200"
    L=${CQL_LIMIT:-540}
    for setting in $settings; do
      name=${setting%%:*}; flags=${setting#*:}; flags=${flags//,/ }
      XLA_FLAGS="$flags" XLA_PYTHON_CLIENT_MEM_FRACTION=$frac timeout $L python -m experiments.bench.cql_speed $common \
        --label "xla=$name" --out "$OUT/cql_speed_xla_$name.json" > "$OUT/cqlxla_$name.raw.log" 2>&1 &
    done
    wait
    for f in "$OUT"/cqlxla_*.raw.log; do filter < "$f" > "${f%.raw.log}.log"; rm -f "$f"; done
    grep -h "updates/s\|Unknown\|rror" "$OUT"/cqlxla_*.log ;;
  cqlsplit)
    # the bf16 fused update with each critic layer's weight gradient split into CQLSPLIT partial GEMMs and a sum
    # (CQLConfig.critic_weight_grad_split; 1 = XLA's own GEMM), one seed and 32 in two processes compiling side
    # by side, timing one at a time; the one-seed profiles name each busy GEMM kernel's dot and tiling, read from
    # the optimised HLO, which is kept (gzipped) in $OUT/cql_hlo
    rm -rf /tmp/cql_barrier
    common="--updates 1000 --unroll 4 --precision bf16-critic --variant fused --no-host-loop --barrier /tmp/cql_barrier --barrier-count 2 --barrier-timeout 300"
    L=${CQL_LIMIT:-540}
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 timeout $L python -m experiments.bench.cql_speed $common --seeds 1 \
      --weight-grad-split ${CQLSPLIT:-1 4 8 16} --profile /tmp/cql_prof_split --hlo-dir "$OUT/cql_hlo" \
      --out "$OUT/cql_speed_split_1seed.json" > "$OUT/cqlsplit_1.raw.log" 2>&1 &
    XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 timeout $L python -m experiments.bench.cql_speed $common --seeds 32 \
      --weight-grad-split ${CQLSPLIT32:-1 8} --out "$OUT/cql_speed_split_32seeds.json" > "$OUT/cqlsplit_32.raw.log" 2>&1 &
    wait
    for f in "$OUT"/cqlsplit_*.raw.log; do filter < "$f" > "${f%.raw.log}.log"; rm -f "$f"; done
    grep -h "updates/s\|kernels\|\[gemm\]\|rror" "$OUT"/cqlsplit_*.log
    pack cql_hlo ;;
  sac)  # hopper and halfcheetah side by side on the one GPU (each wall-clock is with the other running)
    for env in hopper halfcheetah; do
      XLA_PYTHON_CLIENT_MEM_FRACTION=0.45 timeout ${SAC_LIMIT:-540} python -m experiments.bench.sac_learning --envs $env \
        --steps ${SAC_STEPS:-1000000} --out /tmp/sac_$env > "$OUT/sac_$env.raw.log" 2>&1 &
    done
    wait
    for env in hopper halfcheetah; do
      filter < "$OUT/sac_$env.raw.log" > "$OUT/sac_$env.log"; rm -f "$OUT/sac_$env.raw.log"; tail -3 "$OUT/sac_$env.log"
      cp /tmp/sac_$env/$env/metrics.csv "$OUT/sac_${env}_metrics.csv" 2>/dev/null
      cp /tmp/sac_$env/sac_learning.json "$OUT/sac_$env.json" 2>/dev/null
      cp /tmp/sac_$env/sac_$env.msgpack "$OUT/" 2>/dev/null  # for a Gymnasium check on the CPU, and a critic labeller
    done ;;
  scaling)  # needs a kind with several GPUs (issue #8); NCCL's NVLink multicast stays off
    NCCL_NVLS_ENABLE=0 timeout 570 python -m experiments.bench.sweep_scaling --runs 64 --devices 1 2 4 8 \
      --out "$OUT/sweep_scaling.json" 2>&1 | filter | tee "$OUT/sweep_scaling.log" ;;
  goal)
    # one process per variant, compiling side by side; each saves its curves after every chunk, so a
    # variant cut by the limit still reports its finished chunks (marked partial); merged at the end.
    # GOAL_SWEEP="grad_penalty=0,1e-4" vmaps classifier settings with the seeds (the oracle runs once);
    # GOAL_FLAGS="--classifier-dropout 0.1" passes other goal_compare flags to every variant; no checkpoints:
    # the device keeps nothing between calls, and one would not fit in what $OUT brings back.
    # Variants joined by + run in one process as one vmapped program (--vmap-variants), e.g.
    # GOAL_VARIANTS="oracle+naive+adversarial+no-balance+no-regularisation+raq"
    task=${GOAL_TASK:-reacher}
    unpack "goal_$task"
    for v in ${GOAL_VARIANTS:-oracle adversarial naive no-balance no-regularisation raq}; do
      vmap=""; [[ $v == *+* ]] && vmap="--vmap-variants"
      XLA_PYTHON_CLIENT_PREALLOCATE=false timeout ${GOAL_LIMIT:-520} python -m experiments.goal_compare --task $task \
        --seeds ${GOAL_SEEDS:-3} --num-envs ${GOAL_ENVS:-256} --steps ${GOAL_STEPS:-1024000} --updates-per-step ${GOAL_UPDATES:-16} \
        --variants ${v//+/ } $vmap ${GOAL_SWEEP:+--sweep $GOAL_SWEEP} ${GOAL_FLAGS:-} --no-checkpoints --out "$OUT/goal_$task/$v" > "$OUT/goal_${task}_$v.raw.log" 2>&1 &
    done
    wait
    for f in "$OUT"/goal_${task}_*.raw.log; do echo "== $f"; filter < "$f"; rm -f "$f"; done >> "$OUT/goal_$task.log"
    grep -E "^\[|^== " "$OUT/goal_$task.log"
    python -m experiments.goal_compare --task $task --out "$OUT/goal_$task" --merge "$OUT"/goal_$task/*/$task-results.json \
      2>&1 | filter | tee "$OUT/goal_$task.md"
    pack "goal_$task" ;;
  quality)
    # issue #3's quality benchmark at reduced scale, one env per call: the datasets are generated first
    # (nothing persists between calls), then one process per (dataset, algo[, label]) entry, compiling
    # side by side (the GPU time-slices between them); each writes its own results file as it finishes,
    # so a call cut by its limit keeps the finished entries; merged at the end.
    # QUALITY_RUNS="medium:cql medium:cql:bf16:--critic-dtype,bfloat16" names the entries (dataset:algo[:label[:flags]],
    # flags comma-separated); default: every dataset x cql bc sac iql, in the priority order below. Datasets joined
    # by + are one program (cql_quality --vmap-datasets): "medium+medium-replay+medium-expert:cql" trains the three
    # sets' seeds side by side and evaluates them in one rollout (sixtieth session, H200: 7 and 5 rows a call against
    # 4 to 6 with one set an entry). A fifth field adds a grid to that program: "medium+medium-expert:cql:alpha::cql_alpha=1,5,10".
    # QUALITY_DATA=.quality_data/hopper (a carried folder): its datasets are used and nothing is collected
    # (the collection's time on the GPU is unmeasured: 200k SAC steps did not finish in 200 s on an H200,
    # fifty-seventh session); medium-expert, the largest, may be left out: it is rebuilt from medium and expert.
    env=${QUALITY_ENV:-hopper}
    unpack "quality_$env"
    T0=$(date +%s)
    if [[ -n ${QUALITY_DATA:-} ]]; then
      mkdir -p data && cp "$QUALITY_DATA"/$env-*.h5 "$QUALITY_DATA"/$env-summary.json data/
      # (only where medium and expert came: walker2d's three files do not fit one carry, so a call may bring some)
      [[ -f data/$env-medium-expert.h5 || ! -f data/$env-medium.h5 || ! -f data/$env-expert.h5 ]] \
        || python -m experiments.collect --env $env --out data --rebuild-medium-expert 2>&1 | filter
      cp data/$env-summary.json "$OUT/quality_collect_$env.log"
    else
      XLA_PYTHON_CLIENT_PREALLOCATE=false timeout ${QUALITY_COLLECT_LIMIT:-300} python -m experiments.collect --env $env \
        --backend ${QUALITY_BACKEND:-mjx} --sac-steps ${QUALITY_SAC_STEPS:-300000} --size ${QUALITY_SIZE:-200000} --num-envs ${QUALITY_COLLECT_ENVS:-128} \
        --updates-per-step ${QUALITY_COLLECT_UPDATES:-32} --out data 2>&1 | tr '\r' '\n' | grep -v -i -E "warp|ncon|warn" | awk '!/it\/s/ || ++n % 100 == 1' > "$OUT/quality_collect_$env.log"  # every 100th progress line: a cut collection says how far it got
    fi
    echo "datasets: $(( $(date +%s) - T0 )) s"; tail -4 "$OUT/quality_collect_$env.log"
    # default order = priority (medium-replay is where CQL must beat BC by 10): at most QUALITY_PARALLEL
    # processes at once, each started with what is left of QUALITY_LIMIT, so a call cut by its limit still
    # holds the first entries finished rather than every entry cut at the same fraction
    runs=${QUALITY_RUNS:-$(for d in medium-replay medium medium-expert; do for a in cql bc sac iql; do echo "$d:$a"; done; done)}
    needed=$(for run in $runs; do d=${run%%:*}; echo "${d//+/ }"; done | tr ' ' '\n' | sort -u)
    for d in $needed; do  # else every entry's process would generate its own
      [[ -f data/$env-$d.h5 ]] || { echo "no data/$env-$d.h5: the collection did not finish${QUALITY_DATA:+, or $QUALITY_DATA lacks it}"; exit 1; }
    done
    # the entries evaluate in the datasets' physics (cql refuses another): a carried folder's is read from its data
    first=$(echo "$needed" | head -1)
    backend=${QUALITY_BACKEND:-$(python -c "import sys; from rl_core import datasets; print(datasets.load(sys.argv[1]).metadata.get('backend', 'mjx'))" data/$env-$first.h5 2>/dev/null || echo mjx)}
    echo "backend: $backend"
    running=0; tags=()
    for run in $runs; do
      IFS=: read -r d algo label flags grid <<< "$run"
      tag="${d//+/_}_${algo}${label:+_$label}"; tags+=("$tag")
      vmap=""; [[ $d == *+* || -n $grid ]] && vmap="--vmap-datasets"  # medium+medium-replay+medium-expert:cql, one program
      # a fifth field is a grid in the same program, its axes split by ':' (commas stay commas):
      # "medium+medium-expert:cql:alpha::cql_alpha=1,5,10" labels its rows "alpha cql_alpha=1" and so on
      gridargs=""; [[ -n $grid ]] && gridargs="--grid ${grid//:/ }"
      left=$(( ${QUALITY_LIMIT:-570} - ($(date +%s) - T0) ))
      (( left > 60 )) || { echo "entry $tag: not started, ${left} s left"; continue; }
      XLA_PYTHON_CLIENT_PREALLOCATE=false timeout $left python -m experiments.bench.cql_quality --envs $env --datasets ${d//+/ } $vmap \
        --backend $backend --algos $algo --seeds ${QUALITY_SEEDS:-3} --steps ${QUALITY_STEPS:-100000} --eval-every ${QUALITY_EVAL_EVERY:-10000} \
        --data-dir data ${label:+--label $label} $gridargs --results "$OUT/quality_$env/$tag.json" \
        --extra --eval-episodes 10 ${flags//,/ } > "$OUT/quality_${env}_$tag.raw.log" 2>&1 &
      running=$(( running + 1 ))
      # 2 at once: on an H200 (fifty-eighth session) six hopper entries side by side finished none in
      # 561 s (CQL at 40k of 100k updates), two finished CQL and BC in about 330 s
      if (( running >= ${QUALITY_PARALLEL:-2} )); then wait -n; running=$(( running - 1 )); fi
    done
    wait
    for tag in "${tags[@]}"; do  # the table shows only finished entries: name the others
      [[ -s "$OUT/quality_$env/$tag.json" ]] || echo "entry $tag: no result (cut by the limit or failed: quality_$env.log)"
    done
    echo "all entries: $(( $(date +%s) - T0 )) s"
    for f in "$OUT"/quality_${env}_*.raw.log; do echo "== $f"; filter < "$f"; rm -f "$f"; done >> "$OUT/quality_$env.log"
    python -m experiments.bench.cql_quality --merge "$OUT"/quality_$env/*.json --results "$OUT/quality_$env/all.json" \
      2>&1 | filter | tee "$OUT/quality_$env.md"
    find "$OUT/quality_$env" -name checkpoints -type d -prune -exec rm -rf {} +  # ~20 MB an entry; the device keeps nothing
    pack "quality_$env" ;;
  pref)
    # issue #5: one process per (env, entry), side by side (the GPU time-slices between processes, so
    # the total is about the sum of the runs' GPU time; compilation overlaps)
    # PREF_RUNS="halfcheetah:budget=1000:--feedback-span=0.9 walker2d:true-reward" names each run (env:entry[:flags],
    # flags comma-separated) instead of every PREF_ENVS x PREF_ENTRIES pair; entries joined by + run in one process,
    # e.g. "hopper:teacher=stochastic+teacher=mistake:--vmap-ablations" (the synthetic teachers vmapped in one program)
    unpack pref
    common="--steps ${PREF_STEPS:-500000} --seeds ${PREF_SEEDS:-2} --num-envs 128 --updates-per-step 32"
    runs=${PREF_RUNS:-$(for env in ${PREF_ENVS:-hopper halfcheetah}; do
      for e in ${PREF_ENTRIES:-true-reward budget=1000}; do echo "$env:$e"; done; done)}
    for run in $runs; do
      IFS=: read -r env e flags <<< "$run"
      tag=$(echo "${env}_${e}_${flags}" | tr -c 'A-Za-z0-9_.=\n-' '_' | sed 's/_*$//')
      XLA_PYTHON_CLIENT_PREALLOCATE=false timeout ${PREF_LIMIT:-520} python -m experiments.bench.preference_bench \
        --envs $env $common ${flags//,/ } --only ${e//+/ } --results "$OUT/pref/$tag.json" > "$OUT/pref_$tag.raw.log" 2>&1 &
    done
    wait
    for f in "$OUT"/pref_*.raw.log; do echo "== $f"; filter < "$f"; rm -f "$f"; done >> "$OUT/pref.log"
    grep -E "^\[|^== " "$OUT/pref.log"
    python -m experiments.bench.preference_bench --merge "$OUT"/pref/*.json --results "$OUT/pref/all.json" \
      2>&1 | filter | tee "$OUT/pref.md"
    pack pref ;;
  determinism)
    # does a rerun of the same seeds repeat? one preference-loop entry twice in one process
    # (experiments/bench/gpu_determinism.py), with XLA's defaults and then with deterministic ops, one
    # process at a time so that their wall clocks compare; each process's second run reads the first's
    # compiled program from a persistent cache (the flags are part of its key)
    mkdir -p "$OUT/determinism"
    for mode in default deterministic; do
      flags=""; [[ $mode == deterministic ]] && flags="--xla_gpu_deterministic_ops=true"
      XLA_PYTHON_CLIENT_PREALLOCATE=false XLA_FLAGS="$flags" JAX_COMPILATION_CACHE_DIR=/tmp/jax_det_cache \
        timeout ${DET_LIMIT:-280} python -m experiments.bench.gpu_determinism --env ${DET_ENV:-walker2d} \
        --entry ${DET_ENTRY:-true-reward} --steps ${DET_STEPS:-200000} --seeds ${DET_SEEDS:-2} \
        --results "$OUT/determinism/$mode.json" 2>&1 | filter | tee -a "$OUT/determinism.log"
    done
    pack determinism ;;
esac
true
