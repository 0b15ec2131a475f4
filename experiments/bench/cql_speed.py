"""CQL update throughput: our compiled loop (1, 8, 32 vmapped seeds) against a host-loop baseline.

    python -m experiments.bench.cql_speed --updates 1000 --seeds 1 8 32 --precision default bf16-critic --unroll 1 4

The standard continuous configuration: batch 256, twin Q, 10 sampled actions of each kind, 3x256
networks, obs 17 / action 6 (halfcheetah-sized), a 1M-transition dataset resident on the device.
- "compiled": `lax.scan` over updates under one `jit`, batches sampled on the device.
- "vmap-S": the same with S seeds vmapped (total updates/s over all seeds).
- "host loop": a per-update `jax.jit(update)` call with batches sampled by NumPy on the host and
  copied in, which is how most JAX CQL code runs.
- `--variant fused` is the default agent (one backward pass per update, one packed gather per
  batch); `sequential` is the older order (actor after the critic step, a gather per field);
  `fused-flat` is `fused` with Adam over one concatenated vector per parameter tree
  (`CQLConfig.flat_optimizer`, optax.flatten), which trades the per-leaf optimiser kernels for a
  concatenation and a split; `fused-merged` is `fused` with the actor's Q(s, π(s)) scored in the
  critic loss's pass (`CQLConfig.merged_actor_pass`), one critic call fewer per update.
- `--profile DIR` traces one more call of each loop and prints kernels per update, kernel time and
  how busy the GPU was (`experiments/bench/gpu_profile.py`).
- `--weight-grad-split 1 8 16` times each critic layer's weight gradient computed as that many partial
  GEMMs and a sum (`CQLConfig.critic_weight_grad_split`, `rl_core.networks.weight_grad`): the one-seed
  update's weight gradients contract over 7,936 rows into a [256, 256] output of few tiles.
- `--hlo-dir DIR` writes each compiled loop's optimised HLO there (gzipped) and, with `--profile`, prints
  which dot (shapes, contracting dimensions), source op (forward or backward) and tiling each of the
  profile's busiest GEMM kernels is (`experiments.bench.gpu_profile.gemm_table`).
- `--barrier DIR --barrier-count K` lets K processes (e.g. one per precision or per `XLA_FLAGS`)
  compile side by side and then time one at a time.
Also prints FLOPs per update (the matrix products counted from the jaxpr, the TFLOP/s basis, and XLA's cost
analysis, which misses dots that became cuBLAS calls) and the achieved TFLOP/s. Every number in one run
on one device, so ratios are meaningful; the device is printed.
"""
from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from agents.cql import CQLConfig, CQLHparams, make_cql
from rl_core.buffer import sample_from_arrays
from rl_core.logging import write_json
from rl_core.types import EnvSpec, Transition

OBS, ACT = 17, 6


def synthetic_dataset(n: int, key) -> Transition:
    k = jax.random.split(key, 4)
    return Transition(obs=jax.random.normal(k[0], (n, OBS)), action=jax.random.uniform(k[1], (n, ACT), minval=-1, maxval=1),
                      reward=jax.random.normal(k[2], (n,)), next_obs=jax.random.normal(k[3], (n, OBS)),
                      terminated=jnp.zeros(n, bool), truncated=jnp.zeros(n, bool))


def flops_of(compiled) -> float:
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0]
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def matmul_flops(fn, *args) -> float:
    """FLOPs of the matrix products (`dot_general`: 2 x output size x contracted size) in `fn`'s jaxpr,
    nested jaxprs included (a scan's body times its length, a cond's costliest branch, a while loop's
    body once). Unlike XLA's cost analysis it does not depend on the backend: with
    `--xla_gpu_enable_triton_gemm=false` the dots become cuBLAS custom calls that XLA's count leaves
    out (0.14 against 13.58 GFLOP per update on an H100, 2026-12-25). Elementwise work is not counted."""
    from jax.extend import core as jex_core

    def of(jaxpr) -> float:
        total = 0.0
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                (lhs_contract, _), _ = eqn.params["dimension_numbers"]
                lhs = eqn.invars[0].aval.shape
                total += 2.0 * np.prod(eqn.outvars[0].aval.shape, dtype=np.float64) * np.prod(
                    [lhs[d] for d in lhs_contract], dtype=np.float64)
                continue
            subs = []
            for v in eqn.params.values():
                for x in (v if isinstance(v, (list, tuple)) else [v]):
                    if isinstance(x, jex_core.ClosedJaxpr):
                        subs.append(x.jaxpr)
                    elif isinstance(x, jex_core.Jaxpr):
                        subs.append(x)
            if not subs:
                continue
            counts = [of(j) for j in subs]
            if eqn.primitive.name == "cond":
                total += max(counts)
            else:
                total += sum(counts) * eqn.params.get("length", 1)  # a scan's length; 1 otherwise
        return total
    return of(jax.make_jaxpr(fn)(*args).jaxpr)


# Dense peak TFLOP/s from NVIDIA's data sheets (without sparsity): (FP32, TF32, BF16). H200 has the
# H100 SXM's compute. jax's "default" precision on these cards is TF32 for float32 matmuls.
PEAK_TFLOPS = {"H100 80GB HBM3": (67.0, 494.7, 989.4), "H200": (67.0, 494.7, 989.4),
               "H100 PCIe": (51.2, 378.0, 756.0)}


def peak_tflops(device_kind: str, precision: str) -> float | None:
    col = 0 if precision in ("highest", "float32") else 2 if precision in ("bf16-critic", "bfloat16") else 1
    for name, peaks in PEAK_TFLOPS.items():
        if name in device_kind:
            return peaks[col]
    return None


def report(r: dict, device: str, out: str | None, rows: list[dict]) -> None:
    """Print one measured row and rewrite the JSON file, so a run cut short keeps what it measured."""
    r["device"], r["jax"] = device, jax.__version__
    peak = peak_tflops(device, r["precision"])
    r["peak_tflops"] = peak
    frac = f" ({100 * r['tflops'] / peak:.1f}% of the {peak:g} TFLOP/s peak)" if peak else ""
    print(f"[{device}] {r.get('label', '')} {r['precision']:11s} {r.get('variant', ''):10s} {r['mode']:14s} "
          f"{r['updates_per_s']:10.0f} updates/s  "
          f"{r['flops_per_update'] / 1e9:.2f} GFLOP/update in matmuls (XLA counts {r['xla_flops_per_update'] / 1e9:.2f})  "
          f"{r['tflops']:.1f} TFLOP/s{frac}", flush=True)
    rows.append(r)
    if out:
        write_json(out, rows)


def _agent(precision: str, variant: str, split: int = 1):
    critic_dtype = "bfloat16" if precision == "bf16-critic" else None
    return make_cql(CQLConfig(critic_dtype=critic_dtype, fused_update=variant.startswith("fused"),
                              flat_optimizer=variant == "fused-flat", merged_actor_pass=variant == "fused-merged",
                              critic_weight_grad_split=split))


def update_flops(precision: str, variant: str, batch: int, data: Transition) -> tuple[float, float]:
    """One update's FLOPs two ways: (matrix products counted from the jaxpr, XLA's cost analysis of the
    compiled update). The first is the TFLOP/s basis: it is the same under every GEMM backend."""
    agent = _agent(precision, variant)
    with jax.default_matmul_precision("default" if precision == "bf16-critic" else precision):
        state = agent.init(jax.random.PRNGKey(0), EnvSpec("synthetic", OBS, ACT), CQLHparams())
        batch0 = sample_from_arrays(data, jax.random.PRNGKey(1), batch)
        return (matmul_flops(agent.update, state, batch0),
                flops_of(jax.jit(agent.update).lower(state, batch0).compile()))


def host_loop(precision: str, variant: str, updates: int, batch: int,
              data: Transition) -> tuple[float, tuple[float, float]]:
    """The baseline: NumPy batches on the host, one jitted update call each. Returns (updates/s, (matmul FLOPs,
    XLA's FLOPs))."""
    spec = EnvSpec("synthetic", OBS, ACT)
    agent = _agent(precision, variant)
    with jax.default_matmul_precision("default" if precision == "bf16-critic" else precision):
        one_update = jax.jit(agent.update)
        state = agent.init(jax.random.PRNGKey(0), spec, CQLHparams())
        flops = update_flops(precision, variant, batch, data)
        host = jax.device_get(data)
        rng = np.random.default_rng(0)

        def host_batch():
            idx = rng.integers(0, host.obs.shape[0], batch)
            return jax.tree.map(lambda x: x[idx], host)

        s, m = one_update(state, host_batch())
        jax.block_until_ready(m)
        n_host = max(50, updates // 10)
        t = time.perf_counter()
        for _ in range(n_host):
            s, m = one_update(s, host_batch())
        jax.block_until_ready(m)
        return n_host / (time.perf_counter() - t), flops


def compile_loop(precision: str, variant: str, seeds: int, unroll: int, updates: int, batch: int, data: Transition,
                 sample_packed, split: int = 1):
    """AOT-compile `updates` scanned updates for `seeds` vmapped seeds; returns (compiled, carry, compile_s).

    "fused" (and "fused-flat") samples its batches with one packed gather; "sequential" with one
    gather per field, as the implementation measured on 2026-12-12/13 did."""
    spec = EnvSpec("synthetic", OBS, ACT)
    agent = _agent(precision, variant, split)
    sample = sample_packed if variant.startswith("fused") else (lambda k, b: sample_from_arrays(data, k, b))

    def run(carry):
        def body(c, _):
            state, key = c
            key, k = jax.random.split(key)
            state, m = agent.update(state, sample(k, batch))
            return (state, key), m["critic_loss"]
        return jax.lax.scan(body, carry, None, length=updates, unroll=unroll)

    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    states = jax.vmap(agent.init, (0, None, None))(keys, spec, CQLHparams())
    carry = (states, jax.random.split(jax.random.PRNGKey(2), seeds))
    t = time.perf_counter()
    with jax.default_matmul_precision("default" if precision == "bf16-critic" else precision):
        if seeds == 1:  # no vmap at all, so the single-seed program is the plain one
            carry = jax.tree.map(lambda x: x[0], carry)
        fn = jax.jit(run if seeds == 1 else jax.vmap(run), donate_argnums=0)
        compiled = fn.lower(carry).compile()
    return compiled, carry, time.perf_counter() - t


def write_hlo(compiled, path: str) -> str:
    """Write the compiled program's optimised HLO text, gzipped (atomically), and return the text."""
    import gzip
    from rl_core.logging import atomic_path
    text = compiled.as_text()
    with atomic_path(path) as tmp, gzip.open(tmp, "wt") as f:
        f.write(text)
    return text


def time_loop(compiled, carry, seeds: int, updates: int, profile_dir: str | None = None):
    carry, loss = compiled(carry)  # warm-up call
    jax.block_until_ready(loss)
    t = time.perf_counter()
    carry, loss = compiled(carry)
    jax.block_until_ready(loss)
    dt = time.perf_counter() - t
    summary = None
    if profile_dir:
        from experiments.bench.gpu_profile import kernel_summary
        with jax.profiler.trace(profile_dir):
            carry, loss = compiled(carry)
            jax.block_until_ready(loss)
        summary = kernel_summary(profile_dir, units=updates)
    return seeds * updates / dt, bool(np.isfinite(np.asarray(loss)).all()), summary


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--updates", type=int, default=2000, help="updates per timed call (per seed)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--dataset-size", type=int, default=1_000_000)
    p.add_argument("--precision", nargs="+", default=["default", "bf16-critic"],
                   help="jax matmul precision(s) (default, high, highest, bfloat16, tensorfloat32, float32), or "
                        "bf16-critic: default precision with the critics computed in bfloat16 (their Q output in float32)")
    p.add_argument("--variant", nargs="+", default=["fused", "sequential"],
                   choices=["fused", "sequential", "fused-flat", "fused-merged"],
                   help="fused: one backward pass per update and one packed batch gather (the default agent); "
                        "sequential: actor after the critic step and a gather per field; fused-flat: fused with "
                        "Adam over one vector per parameter tree; fused-merged: fused with the actor's critic call "
                        "merged into the critic loss's")
    p.add_argument("--unroll", type=int, nargs="+", default=[1],
                   help="lax.scan unroll factor(s) of the compiled loop (fewer loop iterations per update on the GPU)")
    p.add_argument("--host-loop", action=argparse.BooleanOptionalAction, default=True,
                   help="also time the host-loop baseline for each precision and variant")
    p.add_argument("--profile", default=None, help="directory: trace one more call of each loop and print its kernels")
    p.add_argument("--weight-grad-split", type=int, nargs="+", default=[1],
                   help="CQLConfig.critic_weight_grad_split value(s): each critic layer's weight gradient as that many "
                        "partial GEMMs and a sum (1: one GEMM, the default)")
    p.add_argument("--hlo-dir", default=None,
                   help="directory: write each compiled loop's optimised HLO (gzipped) and, with --profile, print "
                        "which dot, source op and tiling each of the profile's busiest GEMM kernels is")
    p.add_argument("--prng", default="threefry2x32", choices=["threefry2x32", "rbg", "unsafe_rbg"],
                   help="jax's default PRNG implementation for the whole run (jax_default_prng_impl): the update "
                        "draws 3N+1 action samples per state, and rbg/unsafe_rbg generate them with XLA's "
                        "RngBitGenerator instead of threefry arithmetic")
    p.add_argument("--label", default="", help="free text stored with every row (e.g. which XLA_FLAGS were set)")
    p.add_argument("--barrier", default=None, help="directory shared by processes that compile side by side")
    p.add_argument("--barrier-count", type=int, default=1, help="processes to wait for before timing")
    p.add_argument("--barrier-timeout", type=float, default=600.0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    from experiments.bench.env_throughput import barrier_then_lock
    from experiments.bench.gpu_profile import gemm_table, print_gemms, print_summary
    from rl_core.buffer import make_packed_sampler

    jax.config.update("jax_default_prng_impl", args.prng)
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    data = synthetic_dataset(args.dataset_size, jax.random.PRNGKey(0))
    sample_packed = make_packed_sampler(data)
    rows: list[dict] = []
    extra = {"label": args.label, "xla_flags": os.environ.get("XLA_FLAGS", ""), "prng": args.prng}
    programs = []
    for prec in args.precision:
        for variant in args.variant:
            for unroll in args.unroll:
                for split in args.weight_grad_split:
                    for seeds in args.seeds:
                        compiled, carry, c_s = compile_loop(prec, variant, seeds, unroll, args.updates, args.batch_size,
                                                            data, sample_packed, split)
                        print(f"compiled {prec} {variant} seeds={seeds} unroll={unroll} split={split} in {c_s:.1f}s",
                              flush=True)
                        programs.append((prec, variant, unroll, split, seeds, compiled, carry, c_s))
    flops = {}
    with barrier_then_lock(args.barrier, args.barrier_count, args.barrier_timeout):
        for prec in args.precision:
            for variant in args.variant:
                if args.host_loop:
                    ups, (fl, xla_fl) = host_loop(prec, variant, args.updates, args.batch_size, data)
                    flops[prec, variant] = fl, xla_fl
                    report({"mode": "host loop", "precision": prec, "variant": variant, "seeds": 1, "updates_per_s": ups,
                            "flops_per_update": fl, "xla_flops_per_update": xla_fl, "tflops": ups * fl / 1e12, **extra},
                           device, args.out, rows)
        for prec, variant, unroll, split, seeds, compiled, carry, c_s in programs:
            # XLA counts a loop body once, so count one update on its own. A split weight gradient is the same
            # products, so its rows take the unsplit count (the jaxpr of a custom_vjp also holds the weight
            # gradients of the actor's pass through the critic, which XLA then drops as unused)
            if (prec, variant) not in flops:
                flops[prec, variant] = update_flops(prec, variant, args.batch_size, data)
            fl, xla_fl = flops[prec, variant]
            tag = f"{prec}_{variant}_{seeds}_{unroll}" + (f"_split{split}" if split > 1 else "")
            pdir = os.path.join(args.profile, tag) if args.profile else None
            ups, finite, summary = time_loop(compiled, carry, seeds, args.updates, pdir)
            mode = (("compiled" if seeds == 1 else f"vmap-{seeds}") + (f"/unroll{unroll}" if unroll > 1 else "")
                    + (f"/split{split}" if split > 1 else ""))
            report({"mode": mode, "precision": prec, "variant": variant, "seeds": seeds, "unroll": unroll,
                    "weight_grad_split": split,
                    "updates_per_s": ups, "compile_s": c_s, "flops_per_update": fl, "xla_flops_per_update": xla_fl,
                    "tflops": ups * fl / 1e12,
                    "finite": finite, "profile": summary, **extra}, device, args.out, rows)
            if summary is not None:
                print_summary(f"{prec} {variant} {mode}", summary)
            if args.hlo_dir:
                hlo = write_hlo(compiled, os.path.join(args.hlo_dir, tag + ".hlo.txt.gz"))
                if summary is not None and "error" not in summary:
                    print_gemms(f"{prec} {variant} {mode}", summary, gemm_table(hlo))
    for r in rows:
        base = [b["updates_per_s"] for b in rows if b["mode"] == "host loop" and b["precision"] == r["precision"]
                and b["variant"] == r["variant"]]
        if base:
            r["vs_host_loop"] = r["updates_per_s"] / base[0]
            print(f"[{device}] {r['precision']:11s} {r['variant']:10s} {r['mode']:14s} x{r['vs_host_loop']:.2f} vs host loop",
                  flush=True)
    return rows


if __name__ == "__main__":
    main()
