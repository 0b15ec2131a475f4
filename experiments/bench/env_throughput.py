"""Environment throughput: raw Brax `env.step` under `lax.scan` against our wrapper with a policy.

    python -m experiments.bench.env_throughput --envs hopper ant --num-envs 1 256 4096 --backend mjx

"raw" vmaps Brax's own `env.step` with a constant action and no auto-reset: the simulator's ceiling.
"ours" runs `envs.make(...)` (auto-reset, episode statistics, time limits) with a SAC-sized
tanh-Gaussian actor (2x256) sampling every action inside the same scan. Both are timed after a
warm-up call, in the same process, so their ratio is meaningful on any device. Target on the GPU:
ours >= 90% of raw. Prints one line per setting and a JSON summary (also written to --out).
"""
from __future__ import annotations

import argparse
import json
import os
import time
import warnings

import jax
import jax.numpy as jnp

import envs
from agents.sac import SACConfig, make_sac


def _time(fn, *args, repeats: int = 3) -> float:
    jax.block_until_ready(fn(*args))  # compile + warm up
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t)
    return best


def raw_brax(name: str, backend: str, n: int, steps: int) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from brax import envs as brax_envs
        env = brax_envs.get_environment(name, backend=backend)
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(0), n))
    action = jnp.zeros((n, env.action_size))

    @jax.jit
    def roll(s):
        s, r = jax.lax.scan(lambda s, _: (lambda s2: (s2, s2.reward))(jax.vmap(env.step)(s, action)), s, None,
                            length=steps)
        return r
    return n * steps / _time(roll, state)


def ours_with_policy(name: str, backend: str, n: int, steps: int) -> float:
    env = envs.make(name, n, backend=backend)
    agent = make_sac(SACConfig(hidden_sizes=(256, 256)))
    agent_state = agent.init(jax.random.PRNGKey(0), env.spec)
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))

    @jax.jit
    def roll(s, key):
        def body(s, k):
            s, tr, _ = env.step(s, agent.act(agent_state, s.obs, k))
            return s, tr.reward
        return jax.lax.scan(body, s, jax.random.split(key, steps))[1]
    return n * steps / _time(roll, state, jax.random.PRNGKey(2))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="+", default=["hopper", "ant"])
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 256, 4096])
    p.add_argument("--backend", default="mjx")
    p.add_argument("--steps", type=int, default=None, help="scan length (default: 1000 for N=1, else 200)")
    p.add_argument("--out", default=None, help="JSON file for the results")
    args = p.parse_args(argv)
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    rows = []
    for name in args.envs:
        for n in args.num_envs:
            steps = args.steps or (1000 if n == 1 else 200)
            raw = raw_brax(name, args.backend, n, steps)
            ours = ours_with_policy(name, args.backend, n, steps)
            row = {"env": name, "backend": args.backend, "num_envs": n, "steps": steps, "raw_sps": raw,
                   "ours_with_policy_sps": ours, "ratio": ours / raw, "device": device, "jax": jax.__version__}
            rows.append(row)
            print(f"[{device}] {name:12s} N={n:5d}  raw {raw:12.0f} steps/s   ours+policy {ours:12.0f} steps/s   "
                  f"ratio {ours / raw:.3f}", flush=True)
            if args.out:  # after every row, so a run cut short keeps what it measured
                os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
                with open(args.out, "w") as f:
                    json.dump(rows, f, indent=2)
    return rows


if __name__ == "__main__":
    main()
