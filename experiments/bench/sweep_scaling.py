"""Scaling of a sharded CQL sweep over devices: total updates/s on 1, 2, 4, ... devices.

    python -m experiments.bench.sweep_scaling --runs 64 --devices 1 2 4 8 --updates 500

The standard continuous configuration of `cql_speed` (batch 256, twin Q, 10 sampled actions of
each kind, 3x256 networks, a 1M-transition synthetic dataset), with `--runs` runs (configurations
x seeds: `cql_alpha` over 8 values x runs/8 seeds). For each device count D it lays the runs out with
`rl_core.sweep.shard_runs` on the first D devices, runs `--updates` updates of every run under
`sharded_step` in one `lax.scan` (after a compile-and-warm-up call), and reports total updates/s
and the scaling efficiency `(updates/s at D) / (D x updates/s at 1)`. The target (issue #8) is at
least 0.90. Prints the device kind; JSON rows go to `--out`. On a CPU with
`XLA_FLAGS=--xla_force_host_platform_device_count=8` it runs as a smoke test; its timings there
mean nothing, because the virtual devices share the same cores.
"""
from __future__ import annotations

import argparse
import time

import jax

from agents.cql import CQLConfig, CQLHparams, make_cql
from experiments.bench.cql_speed import ACT, OBS, synthetic_dataset
from rl_core import sweep
from rl_core.logging import write_json
from rl_core.offline import make_offline_step
from rl_core.types import EnvSpec


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", type=int, default=64)
    p.add_argument("--devices", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--updates", type=int, default=500, help="updates of every run per timed call")
    p.add_argument("--dataset-size", type=int, default=1_000_000)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    available = len(jax.devices())
    counts = [d for d in args.devices if d <= available]
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    spec = EnvSpec("synthetic", OBS, ACT)
    data = synthetic_dataset(args.dataset_size, jax.random.PRNGKey(0))
    agent = make_cql(CQLConfig(hidden_sizes=tuple(args.hidden)))
    init, step = make_offline_step(agent, data, args.batch_size)
    alphas = [0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 0.1, 0.0]
    configs = sweep.grid(cql_alpha=alphas[:min(8, args.runs)])
    hp, keys, _ = sweep.batch(CQLHparams(), configs, seeds=max(1, args.runs // len(configs)))
    carry0 = jax.jit(jax.vmap(init, in_axes=(0, None, 0)), static_argnums=1)(keys, spec, hp)
    runs = jax.tree.leaves(carry0)[0].shape[0]
    rows, base = [], None
    for d in counts:
        mesh = sweep.run_mesh(jax.devices()[:d])
        carry = sweep.shard_runs(sweep.pad_runs(carry0, sweep.padded_runs(runs, mesh)), mesh)
        fn = sweep.sharded_step(jax.vmap(step), mesh, carry)
        chunk = jax.jit(lambda c: jax.lax.scan(lambda c, _: fn(c), c, None, length=args.updates)[0])
        t0 = time.perf_counter()
        carry = jax.block_until_ready(chunk(carry))
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        carry = jax.block_until_ready(chunk(carry))
        ups = runs * args.updates / (time.perf_counter() - t0)
        base = base or (ups if d == 1 else None)
        row = {"devices": d, "runs": runs, "updates_per_s_total": ups, "first_call_s": first, "device": device,
               "jax": jax.__version__, "efficiency_vs_1": (ups / (d * base)) if base else None}
        rows.append(row)
        eff = f", efficiency {row['efficiency_vs_1']:.2f} of linear" if base else ""
        print(f"[{device}] {runs} CQL runs on {d} device(s): {ups:,.0f} updates/s in total{eff}", flush=True)
        if args.out:
            write_json(args.out, rows)
    return rows


if __name__ == "__main__":
    main()
