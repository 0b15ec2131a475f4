"""Speed of the whole goal-example loop (env steps, buffer, classifier and SAC updates) on the GPU.

    python -m experiments.bench.goal_speed --task reacher --num-envs 1024 4096

For each N: environment steps per second of the adversarial loop (`experiments.goal_classifier`,
classifier retrained every 10 iterations, `--updates-per-step` SAC updates per iteration), next to
the raw Brax `env.step` throughput (random actions, no wrapper) measured in the same process, and
their ratio. Both are timed after compilation (best of 3 chunks). Prints the device; JSON to --out.

With `--variants`, it times instead the issue's six variants x `--seeds` as one mixed program
(`goal_compare --vmap-variants`) against the same runs as six programs of `--seeds` runs each, one
after another (what separate processes sharing one GPU add up to), and prints the ratio of the
total env steps/s.
"""
from __future__ import annotations

import argparse
import time

import jax

from agents.goal_classifier import ClassifierHparams
from agents.sac import SACHparams
from experiments.bench.env_throughput import build, time_compiled
from experiments.goal_classifier import GoalConfig, make_goal_rl
from rl_core.logging import write_json


def best_chunk_seconds(step, carry, iterations: int) -> float:
    chunk = jax.jit(lambda c: jax.lax.scan(lambda c, _: step(c), c, None, length=iterations)[0])
    carry = jax.block_until_ready(chunk(carry))  # compile, and get past the warm-up phase
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        carry = jax.block_until_ready(chunk(carry))
        best = min(best, time.perf_counter() - t)
    return best


def loop_sps(task: str, backend: str, n: int, iterations: int, updates: int) -> float:
    config = GoalConfig(task=task, backend=backend, mode="adversarial", num_envs=n, buffer_rows=10 * iterations,
                        updates_per_step=updates)
    init, step, _, _ = make_goal_rl(config)
    carry = jax.jit(init)(jax.random.PRNGKey(0), SACHparams(), ClassifierHparams())
    return n * iterations / best_chunk_seconds(step, carry, iterations)


def variants_sps(task: str, backend: str, n: int, iterations: int, updates: int, seeds: int) -> dict:
    """Total env steps/s of the six variants x `seeds` as one mixed program and as six programs."""
    from experiments import goal_compare as gc
    from rl_core import sweep
    base = GoalConfig(task=task, backend=backend, num_envs=n, buffer_rows=10 * iterations, updates_per_step=updates)
    names = list(gc.DEFAULT_VARIANTS)
    separate = 0.0
    for name in names:
        _, _, start, step = gc.build_program([name], base, seeds)
        separate += best_chunk_seconds(sweep.vmap_runs(step), start(), iterations)
    _, _, start, step = gc.build_program(names, base, seeds)
    mixed = best_chunk_seconds(sweep.vmap_runs(step), start(), iterations)
    work = n * iterations * seeds * len(names)
    return {"mixed_sps": work / mixed, "separate_sps": work / separate, "ratio": separate / mixed}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="reacher")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096])
    p.add_argument("--iterations", type=int, default=100, help="iterations per timed chunk")
    p.add_argument("--updates-per-step", type=int, default=8)
    p.add_argument("--variants", action="store_true",
                   help="time the six variants as one program against six programs (see above)")
    p.add_argument("--seeds", type=int, default=3, help="seeds of each variant, with --variants")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    from envs.goals import make_goal_task
    env_name = make_goal_task(args.task, backend=args.backend).env_name
    rows = []
    for n in args.num_envs:
        if args.variants:
            r = variants_sps(args.task, args.backend, n, args.iterations, args.updates_per_step, args.seeds)
            rows.append({"task": args.task, "num_envs": n, "seeds": args.seeds, **r,
                         "updates_per_step": args.updates_per_step, "device": device, "jax": jax.__version__})
            print(f"[{device}] {args.task} N={n}, 6 variants x {args.seeds} seeds: one program "
                  f"{r['mixed_sps']:,.0f} env steps/s, six programs {r['separate_sps']:,.0f}, ratio {r['ratio']:.2f}",
                  flush=True)
            if args.out:
                write_json(args.out, rows)
            continue
        fn, fargs = build("raw", env_name, args.backend, n, args.iterations)
        raw = n * args.iterations / time_compiled(fn.lower(*fargs).compile(), fargs, 3)
        loop = loop_sps(args.task, args.backend, n, args.iterations, args.updates_per_step)
        row = {"task": args.task, "num_envs": n, "raw_env_sps": raw, "loop_sps": loop, "ratio": loop / raw,
               "updates_per_step": args.updates_per_step, "device": device, "jax": jax.__version__}
        rows.append(row)
        print(f"[{device}] {args.task} N={n}: whole loop {loop:,.0f} env steps/s, raw env {raw:,.0f} steps/s, "
              f"ratio {loop / raw:.3f}", flush=True)
        if args.out:
            write_json(args.out, rows)
    return rows


if __name__ == "__main__":
    main()
