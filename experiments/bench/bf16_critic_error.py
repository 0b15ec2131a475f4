"""How far a bf16 critic's Q is from the float32 critic with the same parameters, at realistic values.

    python -m experiments.bench.bf16_critic_error --dataset .quality_data/hopper/hopper-medium-replay.h5

`--critic-dtype bfloat16` computes the critics' matmuls and activations in bf16 (parameters float32).
Whether that costs learning depends on how large its error in Q is beside the TD errors training
sees. A freshly initialised critic outputs values near 0, where bf16's spacing is tiny, so this first
fits a float32 critic ensemble (the CQL default, 3x256, two members) by regression onto the dataset's
discounted returns-to-go (within episodes), which puts Q on the scale the offline runs reach (hopper:
about 240). It then evaluates the same parameters three ways on dataset rows, at the dataset's
actions and at uniform random ones (the penalty's proposals):
- float32 (the reference);
- bf16 as `rl_core.networks` computes it now (bf16 hidden layers; the output layer's accumulation,
  bias and result in float32);
- bf16 with its output rounded to bf16, as the output layer did before the sixtieth session:
  emulated by rounding the bf16 network's product to bf16 and adding the bias in bf16.
It prints the error in Q of each against float32 (RMS and mean), and the agreement of dQ/da (the
actor's signal) between bf16 and float32. Then the backward pass: the gradient with respect to the
parameters of two losses on training-sized batches (`--batch-size` rows), in bf16 against float32,
as the cosine of the whole flattened gradient and the relative error of each layer's kernel
gradient, over `--grad-batches` batches: the regression loss (the TD loss's shape, squared error
against the fitted targets plus noise of the TD errors' size, `--td-noise`) and a CQL-style penalty
(logsumexp of Q over 10 uniform actions minus Q at the dataset action). Beside it, the cosine
between float32's gradients on two different batches: the minibatch noise every update already
carries, the scale bf16's error is to be read against. On the CPU XLA accumulates bf16 products in
float32, as the GPU's tensor cores do; the rounding of every stored activation is the same on both.
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optax

from rl_core import datasets
from rl_core.networks import CriticEnsemble
from rl_core.logging import write_json


def returns_to_go(rewards: np.ndarray, ends: np.ndarray, discount: float) -> np.ndarray:
    """Σ_k γ^k r_{t+k} within each episode (an episode ends at a row whose terminal or timeout is set)."""
    out = np.zeros(len(rewards), np.float64)
    acc = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        acc = rewards[t] + (0.0 if ends[t] else discount * acc)
        out[t] = acc
    return out.astype(np.float32)


def parameter_gradients(net32, net16, params, obs, act, rtg, key, args) -> dict:
    """bf16 against float32 parameter gradients of a regression loss and a CQL-style penalty."""
    n = obs.shape[0]

    def losses(net, p, o, a, y, a_unif):
        q = net.apply(p, o, a)  # [members, batch]
        regression = jnp.mean((q - y) ** 2)
        q_unif = jax.vmap(lambda au: net.apply(p, o, au))(a_unif)  # [10, members, batch]
        penalty = jnp.mean(jax.nn.logsumexp(q_unif, axis=0) - q)
        return {"regression (TD-shaped)": regression, "CQL-style penalty": penalty}

    def batch(i):
        kb, kn, ku = jax.random.split(jax.random.fold_in(key, 2 * 10 ** 6 + i), 3)
        idx = jax.random.randint(kb, (args.batch_size,), 0, n)
        y = rtg[idx] + args.td_noise * jax.random.normal(kn, rtg[idx].shape)
        return obs[idx], act[idx], y, jax.random.uniform(ku, (10,) + act[idx].shape, minval=-1.0, maxval=1.0)

    def cosine(x, y):
        return jnp.dot(x, y) / (jnp.linalg.norm(x) * jnp.linalg.norm(y) + 1e-30)

    def one(i):
        o, a, y, a_unif = batch(i)
        other = batch(i + args.grad_batches)  # a second batch: the scale of minibatch noise
        out = {}
        for name in ("regression (TD-shaped)", "CQL-style penalty"):
            g32 = jax.grad(lambda p: losses(net32, p, o, a, y, a_unif)[name])(params)
            g16 = jax.grad(lambda p: losses(net16, p, o, a, y, a_unif)[name])(params)
            g32_other = jax.grad(lambda p: losses(net32, p, *other)[name])(params)
            f32, _ = jax.flatten_util.ravel_pytree(g32)
            f16, _ = jax.flatten_util.ravel_pytree(g16)
            f32_other, _ = jax.flatten_util.ravel_pytree(g32_other)
            mlp32, mlp16 = g32["params"]["VmapQNetwork_0"]["MLP_0"], g16["params"]["VmapQNetwork_0"]["MLP_0"]
            layers = sorted(mlp32, key=lambda name: int(name.split("_")[1]))  # Dense_0, Dense_1, ..., Dense_10
            out[name] = {
                "cosine": cosine(f32, f16), "cosine_float32_other_batch": cosine(f32, f32_other),
                "kernel_relative_error": {
                    layer: jnp.linalg.norm(mlp16[layer]["kernel"] - mlp32[layer]["kernel"])
                    / (jnp.linalg.norm(mlp32[layer]["kernel"]) + 1e-30) for layer in layers}}
        return out

    per = jax.jit(jax.vmap(one))(jnp.arange(args.grad_batches))
    return {name: {"cosine_mean": float(r["cosine"].mean()), "cosine_min": float(r["cosine"].min()),
                   "cosine_float32_other_batch_mean": float(r["cosine_float32_other_batch"].mean()),
                   "kernel_relative_error_mean": {k: float(v.mean()) for k, v in r["kernel_relative_error"].items()}}
            for name, r in per.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", required=True, help="one of our .h5 datasets")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
    p.add_argument("--steps", type=int, default=4000, help="Adam steps of the float32 regression")
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--discount", type=float, default=0.99)
    p.add_argument("--rows", type=int, default=4096, help="dataset rows evaluated")
    p.add_argument("--grad-batches", type=int, default=16, help="batches for the parameter-gradient comparison")
    p.add_argument("--td-noise", type=float, default=4.0,
                   help="std of the noise added to the regression targets in the gradient comparison (TD errors "
                        "are about 4 RMS in hopper's CQL runs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="write the numbers as JSON here")
    args = p.parse_args(argv)
    if args.steps < 1 or args.batch_size < 1 or args.rows < 1 or args.grad_batches < 1:
        p.error("--steps, --batch-size, --rows and --grad-batches must be positive")
    if not args.td_noise >= 0:
        p.error(f"--td-noise must be >= 0, got {args.td_noise}")
    ds = datasets.load(args.dataset)
    obs, act = jnp.asarray(ds.observations), jnp.asarray(ds.actions)
    ends = np.asarray(ds.terminals).astype(bool) | np.asarray(ds.timeouts).astype(bool)
    rtg = jnp.asarray(returns_to_go(np.asarray(ds.rewards, np.float64), ends, args.discount))
    net32 = CriticEnsemble(tuple(args.hidden), num_critics=2)
    net16 = CriticEnsemble(tuple(args.hidden), num_critics=2, dtype=jnp.bfloat16)
    key = jax.random.PRNGKey(args.seed)
    params = net32.init(key, obs[:1], act[:1])
    opt = optax.adam(3e-4)
    opt_state = opt.init(params)

    @jax.jit
    def fit(params, opt_state):
        def step(carry, i):
            params, opt_state = carry
            idx = jax.random.randint(jax.random.fold_in(key, i), (args.batch_size,), 0, ds.size)
            loss, g = jax.value_and_grad(
                lambda p: jnp.mean((net32.apply(p, obs[idx], act[idx]) - rtg[idx]) ** 2))(params)
            upd, opt_state = opt.update(g, opt_state, params)
            return (optax.apply_updates(params, upd), opt_state), loss
        return jax.lax.scan(step, (params, opt_state), jnp.arange(args.steps))

    t0 = time.monotonic()
    (params, opt_state), losses = fit(params, opt_state)
    losses = np.asarray(losses)[-100:]
    fit_seconds = time.monotonic() - t0

    k_rows, k_act = jax.random.split(jax.random.fold_in(key, 10 ** 6))
    rows = jax.random.choice(k_rows, ds.size, (min(args.rows, ds.size),), replace=False)
    o = obs[rows]
    out_bias = params["params"]["VmapQNetwork_0"]["MLP_0"][f"Dense_{len(args.hidden)}"]["bias"][:, 0]  # [members]

    def three_ways(a):
        q32 = net32.apply(params, o, a)
        q16 = net16.apply(params, o, a)
        # the output layer before the sixtieth session: product rounded to bf16, bias added in bf16
        prod = (q16 - out_bias[:, None]).astype(jnp.bfloat16)
        q16_old = (prod + out_bias[:, None].astype(jnp.bfloat16)).astype(jnp.float32)
        return q32, q16, q16_old

    def grad_a(net, a):
        return jax.grad(lambda a: jnp.sum(net.apply(params, o, a)[0]))(a)

    report = {"dataset": args.dataset, "hidden": args.hidden, "steps": args.steps, "device": jax.devices()[0].device_kind,
              "fit_seconds": fit_seconds, "fit_mse_last_100": float(np.mean(losses)),
              "returns_to_go": {"mean": float(rtg.mean()), "std": float(rtg.std()), "max": float(rtg.max())}}
    actions = {"dataset actions": act[rows],
               "uniform actions": jax.random.uniform(k_act, act[rows].shape, minval=-1.0, maxval=1.0)}
    for name, a in actions.items():
        q32, q16, q16_old = three_ways(a)
        g32, g16 = grad_a(net32, a), grad_a(net16, a)
        cos = jnp.sum(g32 * g16, -1) / (jnp.linalg.norm(g32, axis=-1) * jnp.linalg.norm(g16, axis=-1) + 1e-12)
        report[name] = {
            "q32_mean": float(q32.mean()),
            "bf16_now": {"rms": float(jnp.sqrt(jnp.mean((q16 - q32) ** 2))), "mean": float(jnp.mean(q16 - q32))},
            "bf16_output_rounded": {"rms": float(jnp.sqrt(jnp.mean((q16_old - q32) ** 2))),
                                    "mean": float(jnp.mean(q16_old - q32))},
            "dq_da_cosine_mean": float(cos.mean()), "dq_da_cosine_min": float(cos.min()),
            "dq_da_cosine_below_0.9": float(jnp.mean(cos < 0.9)),
            "dq_da_relative_error": float(jnp.linalg.norm(g16 - g32) / jnp.linalg.norm(g32))}
    report["parameter_gradients"] = parameter_gradients(net32, net16, params, obs, act, rtg, key, args)
    print(f"fitted {args.steps} steps in {fit_seconds:.0f} s on {report['device']}: MSE {report['fit_mse_last_100']:.2f} "
          f"(returns-to-go mean {report['returns_to_go']['mean']:.1f}, std {report['returns_to_go']['std']:.1f})")
    print("| actions | Q (float32) | bf16 now: RMS / mean error | bf16 output rounded: RMS / mean | dQ/da cosine "
          "(mean, min, share below 0.9) |")
    print("| --- | --- | --- | --- | --- |")
    for name in actions:
        r = report[name]
        print(f"| {name} | {r['q32_mean']:.1f} | {r['bf16_now']['rms']:.3f} / {r['bf16_now']['mean']:+.3f} | "
              f"{r['bf16_output_rounded']['rms']:.3f} / {r['bf16_output_rounded']['mean']:+.3f} | "
              f"{r['dq_da_cosine_mean']:.4f}, {r['dq_da_cosine_min']:.4f}, {r['dq_da_cosine_below_0.9']:.3f} |")
    print("| loss | bf16 against float32: gradient cosine (mean, min over batches) | kernel gradient relative error, "
          "per layer (mean) | float32, one batch against another: cosine (mean) |")
    print("| --- | --- | --- | --- |")
    for name, r in report["parameter_gradients"].items():
        layers = ", ".join(f"{v:.3f}" for v in r["kernel_relative_error_mean"].values())
        print(f"| {name} | {r['cosine_mean']:.4f}, {r['cosine_min']:.4f} | {layers} | "
              f"{r['cosine_float32_other_batch_mean']:.4f} |")
    if args.out:
        write_json(args.out, report)
    return report


if __name__ == "__main__":
    main()
