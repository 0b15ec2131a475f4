"""Environment throughput: raw Brax `env.step` under `lax.scan` against our wrapper with a policy.

    python -m experiments.bench.env_throughput --envs hopper ant --num-envs 1 256 4096 --backend mjx

Variants, each one `lax.scan` of `--steps` vector steps under one `jit`:
- `raw_zero`: Brax's own `env.step`, vmapped, constant zero action, no auto-reset (the simulator's
  ceiling as most benchmarks quote it).
- `raw`: the same with uniform random actions read from a pre-sampled array. Random actions make
  the contact solver work like it does under a policy (a zero-action hopper lies still on the
  floor and the solver converges at once), so this is the fair baseline for the ratio.
- `brax_wrapped`: Brax's own training wrappers (`brax.envs.wrappers.training.wrap`: episode
  limit, auto-reset from the first state, vmap) with the same actions: what Brax's trainers pay.
- `ours_actions`: `envs.make(...)` (auto-reset, episode statistics, time limit) with the same
  pre-sampled actions: the wrapper's own cost.
- `ours_policy`: our wrapper with a SAC-sized tanh-Gaussian actor (2x256) sampling every action
  inside the scan. The target (issue #2): `ours_policy / raw >= 0.90` on the GPU.
- `ours_policy_full`: the same with `autoreset="full"` (a fresh reset draw for every finished env).

Every program is compiled first, in parallel threads (XLA compiles outside the GIL), then timed one
after the other (best of `--repeats` after a warm-up), so the timings do not overlap. Prints one
line per setting with the device and writes JSON rows to `--out` as they are measured.

Tracing MJX holds the GIL, so on a many-core GPU host it is faster to run one process per setting
and let them compile side by side. `--barrier DIR --barrier-count K` makes such processes wait until
all K have compiled, then time one at a time under an exclusive lock on `DIR/lock`, so no timing
overlaps another process's compilation (which autotunes on the GPU) or timing:

    for n in 1 256 4096; do python -m experiments.bench.env_throughput --envs hopper --num-envs $n \
        --barrier /tmp/bar --barrier-count 3 --out hopper_$n.json & done; wait
"""
from __future__ import annotations

import argparse
import contextlib
import fcntl
import os
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp

import envs
import envs.registry
from envs.brax_env import brax_env
from agents.sac import SACConfig, make_sac
from rl_core.logging import write_json

VARIANTS = ("raw_zero", "raw", "brax_wrapped", "ours_actions", "ours_policy", "ours_policy_full")


def build(variant: str, name: str, backend: str, n: int, steps: int):
    """(jitted fn, args) for one variant; the fn returns the per-step rewards [steps, n]."""
    key = jax.random.PRNGKey(0)
    if variant.startswith("raw"):
        if name in envs.registry.BRAX_ENVS:
            env = brax_env(name, backend)
            reset, raw_step, action_size = env.reset, lambda s, a: (lambda s2: (s2, s2.reward))(env.step(s, a)), \
                env.action_size
        else:  # a task defined here: its own single-env functions, vmapped, without our wrapper
            fns = envs.registry.make_fns(name, backend)
            reset = lambda k: fns.reset(k)[0]  # noqa: E731
            raw_step = lambda s, a: (lambda out: (out[0], out[2]))(fns.step(s, a))  # noqa: E731
            action_size = fns.spec.action_size
        state = jax.jit(jax.vmap(reset))(jax.random.split(key, n))
        if variant == "raw_zero":
            actions = jnp.zeros((steps, n, action_size))
        else:
            actions = jax.random.uniform(jax.random.PRNGKey(3), (steps, n, action_size), minval=-1.0, maxval=1.0)

        def roll(s, acts):
            return jax.lax.scan(lambda s, a: jax.vmap(raw_step)(s, a), s, acts)[1]
        return jax.jit(roll), (state, actions)

    if variant == "brax_wrapped":
        from brax.envs.wrappers import training as brax_training
        env = brax_training.wrap(brax_env(name, backend), episode_length=1000)
        state = jax.jit(env.reset)(jax.random.split(key, n))
        actions = jax.random.uniform(jax.random.PRNGKey(3), (steps, n, env.action_size), minval=-1.0, maxval=1.0)

        def roll(s, acts):
            return jax.lax.scan(lambda s, a: (lambda s2: (s2, s2.reward))(env.step(s, a)), s, acts)[1]
        return jax.jit(roll), (state, actions)

    autoreset = "full" if variant == "ours_policy_full" else "cached"
    env = envs.make(name, n, backend=backend, autoreset=autoreset)
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))
    if variant == "ours_actions":
        actions = jax.random.uniform(jax.random.PRNGKey(3), (steps, n, env.spec.action_size), minval=-1.0, maxval=1.0)

        def roll(s, acts):
            def body(s, a):
                s, tr, _ = env.step(s, a)
                return s, tr.reward
            return jax.lax.scan(body, s, acts)[1]
        return jax.jit(roll), (state, actions)

    agent = make_sac(SACConfig(hidden_sizes=(256, 256)))
    agent_state = agent.init(jax.random.PRNGKey(0), env.spec)

    def roll(s, agent_state, key):
        def body(s, k):
            s, tr, _ = env.step(s, agent.act(agent_state, s.obs, k))
            return s, tr.reward
        return jax.lax.scan(body, s, jax.random.split(key, steps))[1]
    return jax.jit(roll), (state, agent_state, jax.random.PRNGKey(2))


def time_compiled(compiled, args, repeats: int) -> float:
    jax.block_until_ready(compiled(*args))  # warm-up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        best = min(best, time.perf_counter() - t)
    return best


def _time_all(args, device, settings, built, rows, by):
    for (name, n, v), (compiled, fargs, compile_s) in zip(settings, built):
        sps = n * args.steps / time_compiled(compiled, fargs, args.repeats)
        by[(name, n, v)] = sps
        row = {"env": name, "backend": args.backend, "num_envs": n, "steps": args.steps, "variant": v,
               "steps_per_s": sps, "compile_s": compile_s, "device": device, "jax": jax.__version__}
        if (name, n, "raw") in by:
            row["vs_raw"] = sps / by[(name, n, "raw")]
        rows.append(row)
        print(f"[{device}] {name:10s} N={n:5d} {v:17s} {sps:12.0f} steps/s"
              + (f"   x{row['vs_raw']:.3f} of raw" if "vs_raw" in row else ""), flush=True)
        if args.out:  # after every row, so a run cut short keeps what it measured
            write_json(args.out, rows)


@contextlib.contextmanager
def barrier_then_lock(directory: str | None, count: int, timeout: float):
    """Wait until `count` processes have reached this point (or `timeout` s), then hold an exclusive
    lock on `directory/lock` for the body. A no-op without a directory."""
    if not directory:
        yield
        return
    os.makedirs(directory, exist_ok=True)
    open(os.path.join(directory, f"ready.{os.getpid()}"), "w").close()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if sum(f.startswith("ready.") for f in os.listdir(directory)) >= count:
            break
        time.sleep(0.5)
    else:
        print(f"barrier: fewer than {count} processes ready after {timeout:.0f}s; timing anyway", flush=True)
    with open(os.path.join(directory, "lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="+", default=["hopper", "ant"])
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 256, 4096])
    p.add_argument("--backend", default="mjx")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--steps", type=int, default=200, help="vector steps per timed scan")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--compile-threads", type=int, default=8)
    p.add_argument("--out", default=None, help="JSON file for the results")
    p.add_argument("--barrier", default=None, help="directory shared by processes that compile together")
    p.add_argument("--barrier-count", type=int, default=1, help="processes to wait for before timing")
    p.add_argument("--barrier-timeout", type=float, default=600.0)
    args = p.parse_args(argv)
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    settings = [(name, n, v) for name in args.envs for n in args.num_envs for v in args.variants]

    def compile_one(setting):
        name, n, v = setting
        t = time.perf_counter()
        fn, fargs = build(v, name, args.backend, n, args.steps)
        compiled = fn.lower(*fargs).compile()
        return compiled, fargs, time.perf_counter() - t

    t0 = time.perf_counter()
    with ThreadPoolExecutor(args.compile_threads) as pool:
        built = list(pool.map(compile_one, settings))
    print(f"[{device}] compiled {len(settings)} programs in {time.perf_counter() - t0:.0f}s", flush=True)

    rows, by = [], {}
    with barrier_then_lock(args.barrier, args.barrier_count, args.barrier_timeout):
        _time_all(args, device, settings, built, rows, by)
    for name in args.envs:
        for n in args.num_envs:
            if (name, n, "raw") in by and (name, n, "ours_policy") in by:
                r = by[(name, n, "ours_policy")] / by[(name, n, "raw")]
                print(f"[{device}] {name} N={n}: ours+policy / raw = {r:.3f} "
                      f"({'meets' if r >= 0.9 else 'below'} the 0.90 target)", flush=True)
    return rows


if __name__ == "__main__":
    main()
