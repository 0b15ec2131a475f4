"""CQL update throughput: our compiled loop (1, 8, 32 vmapped seeds) against a host-loop baseline.

    python -m experiments.bench.cql_speed --updates 2000 --precision default highest

The standard continuous configuration: batch 256, twin Q, 10 sampled actions of each kind, 3x256
networks, obs 17 / action 6 (halfcheetah-sized), a 1M-transition dataset resident on the device.
- "compiled": `lax.scan` over updates under one `jit`, batches sampled on the device.
- "vmap-S": the same with S seeds vmapped (total updates/s over all seeds).
- "host loop": a per-update `jax.jit(update)` call with batches sampled by NumPy on the host and
  copied in, which is how most JAX CQL code runs.
Also prints FLOPs per update (XLA cost analysis) and the achieved TFLOP/s. Every number in one run
on one device, so ratios are meaningful; the device is printed.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from agents.cql import CQLConfig, CQLHparams, make_cql
from rl_core.buffer import sample_from_arrays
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
    print(f"[{device}] {r['precision']:11s} {r['mode']:17s} {r['updates_per_s']:10.0f} updates/s  "
          f"{r['flops_per_update'] / 1e9:.2f} GFLOP/update  {r['tflops']:.1f} TFLOP/s{frac}", flush=True)
    rows.append(r)
    if out:
        os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
        with open(out + ".tmp", "w") as f:
            json.dump(rows, f, indent=2)
        os.replace(out + ".tmp", out)


def bench(precision: str, updates: int, seeds_list, batch: int, data: Transition, emit, unrolls=(1,)) -> None:
    spec = EnvSpec("synthetic", OBS, ACT)
    critic_dtype = "bfloat16" if precision == "bf16-critic" else None
    agent = make_cql(CQLConfig(critic_dtype=critic_dtype))
    precision = "default" if critic_dtype else precision
    label = "bf16-critic" if critic_dtype else precision
    with jax.default_matmul_precision(precision):
        def run(carry, n, unroll=1):
            def body(c, _):
                state, key = c
                key, k = jax.random.split(key)
                state, m = agent.update(state, sample_from_arrays(data, k, batch))
                return (state, key), m["critic_loss"]
            return jax.lax.scan(body, carry, None, length=n, unroll=unroll)

        one_update = jax.jit(agent.update)
        state = agent.init(jax.random.PRNGKey(0), spec, CQLHparams())
        b0 = sample_from_arrays(data, jax.random.PRNGKey(1), batch)
        flops = flops_of(one_update.lower(state, b0).compile())

        # host-loop baseline: NumPy sampling on the host, one jitted call per update
        host = jax.device_get(data)
        rng = np.random.default_rng(0)
        s = state
        n_host = max(50, updates // 10)

        def host_batch():
            idx = rng.integers(0, host.obs.shape[0], batch)
            return jax.tree.map(lambda x: x[idx], host)

        s, m = one_update(s, host_batch())
        jax.block_until_ready(m)
        t = time.perf_counter()
        for _ in range(n_host):
            s, m = one_update(s, host_batch())
        jax.block_until_ready(m)
        ups = n_host / (time.perf_counter() - t)
        emit({"mode": "host loop", "precision": label, "seeds": 1, "updates_per_s": ups,
              "flops_per_update": flops, "tflops": ups * flops / 1e12})

        for unroll, seeds in [(u, s_) for u in unrolls for s_ in seeds_list]:
            if seeds == 1:
                carry = (jax.tree.map(jnp.copy, state), jax.random.PRNGKey(2))
                fn = jax.jit(run, static_argnums=(1, 2), donate_argnums=0)
            else:
                states = jax.vmap(agent.init, (0, None, None))(jax.random.split(jax.random.PRNGKey(0), seeds), spec,
                                                               CQLHparams())
                carry = (states, jax.random.split(jax.random.PRNGKey(2), seeds))
                fn = jax.jit(jax.vmap(run, (0, None, None)), static_argnums=(1, 2), donate_argnums=0)
            t = time.perf_counter()
            carry, loss = fn(carry, updates, unroll)
            jax.block_until_ready(loss)
            compile_and_first = time.perf_counter() - t
            t = time.perf_counter()
            carry, loss = fn(carry, updates, unroll)
            jax.block_until_ready(loss)
            dt = time.perf_counter() - t
            ups = seeds * updates / dt
            mode = "compiled" if seeds == 1 else f"vmap-{seeds}"
            emit({"mode": mode + (f"/unroll{unroll}" if unroll > 1 else ""), "precision": label, "seeds": seeds,
                  "unroll": unroll, "updates_per_s": ups, "first_call_s": compile_and_first, "flops_per_update": flops,
                  "tflops": ups * flops / 1e12, "finite": bool(np.isfinite(np.asarray(loss)).all())})


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--updates", type=int, default=2000, help="updates per timed call (per seed)")
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--dataset-size", type=int, default=1_000_000)
    p.add_argument("--precision", nargs="+", default=["default", "highest"],
                   help="jax matmul precision(s) (default, high, highest, bfloat16, tensorfloat32, float32), or "
                        "bf16-critic: default precision with the critics computed in bfloat16")
    p.add_argument("--unroll", type=int, nargs="+", default=[1],
                   help="lax.scan unroll factor(s) of the compiled loop (fewer loop iterations per update on the GPU)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    data = synthetic_dataset(args.dataset_size, jax.random.PRNGKey(0))
    rows: list[dict] = []
    for prec in args.precision:
        bench(prec, args.updates, args.seeds, args.batch_size, data, lambda r: report(r, device, args.out, rows),
              tuple(args.unroll))
    for prec in args.precision:
        base = [r["updates_per_s"] for r in rows if r["mode"] == "host loop" and r["precision"] == prec]
        for r in rows:
            if base and r["precision"] == prec:
                r["vs_host_loop"] = r["updates_per_s"] / base[0]
                print(f"[{device}] {prec:8s} {r['mode']:10s} x{r['vs_host_loop']:.2f} vs host loop", flush=True)
    return rows


if __name__ == "__main__":
    main()
