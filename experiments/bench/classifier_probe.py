"""Which observation features the adversarial success classifier relies on, after a real loop run.

    python -m experiments.bench.classifier_probe --task reacher --steps 100000 --num-envs 32

Trains the adversarial goal-example loop (`experiments.goal_classifier`, one seed), then probes
its classifier with feature swaps. For each observation dimension j:
- `positives_kept`: the fraction of held-out success examples still classified as successes when
  their dimension j is replaced by the values of states the policy visited (the last buffer rows).
- `policy_flipped`: the fraction of those policy states, none of them true successes, classified
  as successes when their dimension j is replaced by the success examples' values.

A dimension whose swap alone moves either fraction a lot is one the classifier uses to tell the two
apart. On a goal task the useful dimensions are the ones that say where the fingertip (or mass)
is relative to the goal; a large effect from a velocity dimension is a shortcut: the success
examples are nearly at rest, so "slow" alone can look like success.
"""
from __future__ import annotations

import argparse

import jax
import jax.numpy as jnp
import numpy as np

from agents.goal_classifier import ClassifierHparams
from agents.sac import SACHparams
from experiments.goal_classifier import GoalConfig, ignore_arg, loop_classifier, make_goal_rl
from rl_core import driver
from rl_core.logging import write_json


def probe(clf_logits, positives: jax.Array, policy: jax.Array, key) -> dict:
    """Swap each dimension between the two sets (each row takes a random row of the other set)."""
    n, dim = positives.shape
    k_p, k_n = jax.random.split(key)
    donors_for_pos = policy[jax.random.randint(k_p, (n,), 0, policy.shape[0])]
    donors_for_pol = positives[jax.random.randint(k_n, (policy.shape[0],), 0, n)]
    base_pos = float((clf_logits(positives) > 0).mean())
    base_pol = float((clf_logits(policy) > 0).mean())
    kept, flipped = [], []
    for j in range(dim):
        kept.append(float((clf_logits(positives.at[:, j].set(donors_for_pos[:, j])) > 0).mean()))
        flipped.append(float((clf_logits(policy.at[:, j].set(donors_for_pol[:, j])) > 0).mean()))
    return {"positives_classified_success": base_pos, "policy_classified_success": base_pol,
            "positives_kept": kept, "policy_flipped": flipped,
            "positive_mean": np.asarray(positives.mean(0)).tolist(), "positive_std": np.asarray(positives.std(0)).tolist(),
            "policy_mean": np.asarray(policy.mean(0)).tolist(), "policy_std": np.asarray(policy.std(0)).tolist()}


def run(task: str, steps: int, num_envs: int, updates_per_step: int, seed: int = 0, backend: str = "mjx",
        policy_rows: int = 50, chunk: int = 500, classifier_ignore: tuple = (), classifier_dropout: float = 0.0) -> dict:
    iterations = max(steps // num_envs, 1)
    if policy_rows > iterations:
        raise ValueError(f"policy_rows ({policy_rows}) is more than the run's {iterations} vector steps")
    config = GoalConfig(task=task, backend=backend, mode="adversarial", num_envs=num_envs,
                        buffer_rows=iterations, updates_per_step=updates_per_step,
                        classifier_ignore=tuple(classifier_ignore), classifier_dropout=classifier_dropout)
    init, step, _, task_ = make_goal_rl(config)
    carry = jax.jit(init)(jax.random.PRNGKey(seed), SACHparams(), ClassifierHparams())
    res = driver.run(step, carry, driver.DriverConfig(num_iterations=iterations, chunk_size=min(chunk, iterations),
                                                      progress=True))  # tqdm bar on stderr, moved after each chunk
    c = res.carry
    # the last `policy_rows` vector steps of the buffer (rows are written in order, no wrap: the
    # buffer holds every iteration), minus any true successes
    obs = c.buffer.data.next_obs  # [rows, num_envs, obs_dim]
    last = (int(c.buffer.insert_row) - policy_rows + np.arange(policy_rows)) % obs.shape[0]
    policy = jnp.asarray(obs)[last].reshape(-1, obs.shape[-1])
    policy = policy[~np.asarray(task_.success(policy))]
    held_out = task_.sample_success_examples(jax.random.PRNGKey(12345), 500)
    clf = loop_classifier(config, obs_dim=obs.shape[-1])
    logits = jax.jit(lambda o: clf.logits(c.clf, o))
    out = probe(logits, held_out, policy, jax.random.PRNGKey(seed + 1))
    out.update(task=task, steps=iterations * num_envs, num_envs=num_envs, updates_per_step=updates_per_step,
               seed=seed, classifier_ignore=list(config.classifier_ignore), classifier_dropout=classifier_dropout,
               final=res.history[-1], device=jax.devices()[0].device_kind)
    return out


def table(result: dict) -> str:
    lines = [f"classified as success: held-out positives {result['positives_classified_success']:.2f}, "
             f"policy states {result['policy_classified_success']:.2f}", "",
             "| dim | positives mean ± std | policy mean ± std | positives kept after swap | policy flipped after swap |",
             "| --- | --- | --- | --- | --- |"]
    for j, (k, f) in enumerate(zip(result["positives_kept"], result["policy_flipped"])):
        lines.append(f"| {j} | {result['positive_mean'][j]:+.3f} ± {result['positive_std'][j]:.3f} | "
                     f"{result['policy_mean'][j]:+.3f} ± {result['policy_std'][j]:.3f} | {k:.2f} | {f:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="reacher")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--steps", type=int, default=100_000, help="environment steps in total (all envs)")
    p.add_argument("--num-envs", type=int, default=32)
    p.add_argument("--updates-per-step", type=int, default=8)
    p.add_argument("--policy-rows", type=int, default=50, help="probe on the last this many vector steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--classifier-ignore", nargs="+", default=[], metavar="DIM",
                   help="observation dimensions hidden from the classifier, or 'velocity' (as goal_classifier's flag); "
                        "their swaps then change nothing")
    p.add_argument("--classifier-dropout", type=float, default=0.0)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    for f in ("steps", "num_envs", "updates_per_step", "policy_rows"):
        if getattr(args, f) <= 0:
            p.error(f"--{f.replace('_', '-')} must be positive, got {getattr(args, f)}")
    result = run(args.task, args.steps, args.num_envs, args.updates_per_step, args.seed, args.backend, args.policy_rows,
                 classifier_ignore=ignore_arg(p, args.classifier_ignore, args.task), classifier_dropout=args.classifier_dropout)
    print(f"[{result['device']}] {args.task}, adversarial, {result['steps']} env steps: "
          f"true success {result['final']['true_success_rate']:.2f}")
    print(table(result))
    if args.out:
        write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
