"""Tokens per second of PPO for the RLHF model: jitted generation and the whole PPO iteration,
next to a naive sampler (a Python loop, one un-cached forward `jit` call per token) in the same run.

    python -m experiments.bench.rlhf_speed --size large --batch 256

Reports, with the device: generated tokens/s of `agents.transformer.generate` (one `lax.scan` with
the KV cache) and of `generate_uncached`, their ratio, and tokens/s of the full PPO iteration
(generation, scoring with a reward model, reference log-probs, GAE and the minibatch epochs).
"""
from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from agents import rlhf
from agents.transformer import Transformer, TransformerConfig, generate, generate_uncached, init_params
from envs import number_lists as task
from rl_core.logging import write_json
from experiments.rlhf.pipeline import SIZES


def best_time(fn, repeats=3):
    jax.block_until_ready(fn())
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--size", default="small", choices=list(SIZES))
    p.add_argument("--batch", type=int, default=None, help="prompts per batch (default: the size's PPO batch)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    s = SIZES[args.size]
    b = args.batch or s["batch"]
    tc = task.TaskConfig()
    cfg = TransformerConfig(vocab_size=task.VOCAB_SIZE, context=tc.context, layers=s["layers"], width=s["width"],
                            heads=s["heads"])
    m = Transformer(cfg)
    params = init_params(m, jax.random.PRNGKey(0))
    prefix = jnp.concatenate([jnp.ones((b, 1), jnp.int32), task.sample_prompts(jax.random.PRNGKey(1), b)], 1)
    new = tc.max_response
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    gen = jax.jit(lambda k: generate(m, params, k, prefix, new))
    t_scan = best_time(lambda: gen(jax.random.PRNGKey(2)))
    t_naive = best_time(lambda: generate_uncached(m, params, jax.random.PRNGKey(2), prefix, new), repeats=2)

    def reward(rm_params, seqs):
        return rlhf.reward_scores(m, rm_params, seqs)
    init, iteration = rlhf.make_ppo(m, reward, lambda k, n: prefix, prefix.shape[1],
                                    rlhf.PPOConfig(batch_size=b, max_new=new))
    state = init(jax.random.PRNGKey(3), params, rlhf.PPOHparams(), params)
    it = jax.jit(iteration)
    holder = [state]

    def one():
        holder[0], met, _ = it(holder[0])
        return met["kl"]
    t_ppo = best_time(one)
    tokens = b * new
    row = {"size": args.size, "batch": b, "layers": s["layers"], "width": s["width"], "tokens_per_iteration": tokens,
           "generate_scan_tokens_per_s": tokens / t_scan, "generate_naive_tokens_per_s": tokens / t_naive,
           "scan_vs_naive": t_naive / t_scan, "ppo_iteration_tokens_per_s": tokens / t_ppo,
           "device": device, "jax": jax.__version__}
    print(f"[{device}] {args.size} (L={s['layers']}, d={s['width']}), batch {b}: generation {row['generate_scan_tokens_per_s']:,.0f} "
          f"tok/s (scan + KV cache) vs {row['generate_naive_tokens_per_s']:,.0f} tok/s (Python loop, no cache): "
          f"x{row['scan_vs_naive']:.1f}; whole PPO iteration {row['ppo_iteration_tokens_per_s']:,.0f} tok/s", flush=True)
    if args.out:
        write_json(args.out, row)
    return row


if __name__ == "__main__":
    main()
