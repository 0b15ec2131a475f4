"""How each classifier regularisation setting shapes the reward with distance to the goal (CPU, seconds).

    python -m experiments.bench.classifier_shape --task reacher --sweep grad_penalty=0,1e-5,1e-4,1e-3

A static stand-in for one adversarial round: the success classifier is trained on the task's
success examples (positives) against states whose distance to the goal is uniform in
[0, --max-distance] (negatives, like a policy hovering near the goal, some of whose states are
true successes). Every setting is one run of a single vmapped program. It then reports, per
distance bin, the mean logit and the fraction of states classified as successes, and the accuracy
on held-out success examples.

A useful reward falls steadily with distance and still separates the success radius from the
states just outside it. A regulariser that is too strong flattens it: on reacher the old default
gradient penalty (1e-3, set on point_mass) gave logits within 1.2 of each other from 1 to 14 cm
and missed 42% of held-out success examples (NOTES.md, 2026-12-14, fifth session).
"""
from __future__ import annotations

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from agents.goal_classifier import ClassifierConfig, ClassifierHparams, make_goal_classifier
from envs.goals import make_goal_task
from rl_core import sweep
from rl_core.hparams import replace
from rl_core.logging import write_json

SHAPE_TASKS = ("point_mass", "reacher")  # the goal tasks with a `state_at_distance`


def measure(task_name: str, settings: list[dict], steps: int = 3000, negatives: int = 4000,
            max_distance: float = 0.15, bins: int = 6, per_bin: int = 500, hidden=(256, 256), seed: int = 0,
            backend: str = "mjx") -> dict:
    if steps <= 0 or negatives <= 0 or bins <= 0 or per_bin <= 0 or not max_distance > 0:
        raise ValueError("steps, negatives, bins, per_bin and max_distance must be positive")
    task = make_goal_task(task_name, backend=backend)
    if task.state_at_distance is None:
        raise ValueError(f"classifier_shape supports tasks {SHAPE_TASKS}, got {task_name!r}")
    at = jax.jit(jax.vmap(task.state_at_distance))
    keys = jax.random.split(jax.random.PRNGKey(seed), 5)
    positives = task.sample_success_examples(keys[0], 200)
    d_neg = jax.random.uniform(keys[1], (negatives,), maxval=max_distance)
    neg = at(jax.random.split(keys[2], negatives), d_neg)
    edges = np.linspace(0.0, max_distance, bins + 1)
    centres = (edges[:-1] + edges[1:]) / 2
    test = at(jax.random.split(keys[3], bins * per_bin), jnp.repeat(jnp.asarray(centres), per_bin))
    held_out = task.sample_success_examples(jax.random.PRNGKey(12345), 200)
    clf = make_goal_classifier(ClassifierConfig(hidden_sizes=tuple(hidden)))
    hps, run_keys, _ = sweep.batch(ClassifierHparams(), settings, seeds=[seed])

    def train(key, hp):
        state = clf.init(key, positives.shape[1], hp)
        state, _ = jax.lax.scan(lambda s, _: clf.update(s, positives, neg), state, None, length=steps)
        return clf.logits(state, test).reshape(bins, per_bin), (clf.logits(state, held_out) > 0).mean()

    logits, held = jax.jit(jax.vmap(train))(run_keys, hps)
    rows = []
    for i, s in enumerate(settings):
        z = np.asarray(logits[i])
        rows.append({"setting": s, "classifier_hparams": dataclasses.asdict(replace(ClassifierHparams(), **s)),
                     "distance_m": centres.tolist(), "mean_logit": z.mean(1).tolist(),
                     "success_fraction": (z > 0).mean(1).tolist(), "heldout_positive_accuracy": float(held[i])})
    return {"task": task_name, "threshold_m": task.threshold, "steps": steps, "max_distance_m": max_distance,
            "device": jax.devices()[0].device_kind, "rows": rows}


def table(result: dict) -> str:
    cm = [f"{100 * d:.1f} cm" for d in result["rows"][0]["distance_m"]]
    lines = ["| setting | " + " | ".join(cm) + " | held-out positives |", "| --- " * (len(cm) + 2) + "|"]
    for r in result["rows"]:
        name = ", ".join(f"{k}={v:g}" for k, v in r["setting"].items()) or "defaults"
        cells = [f"{z:+.1f} ({f:.2f})" for z, f in zip(r["mean_logit"], r["success_fraction"])]
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {r['heldout_positive_accuracy']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    from experiments.goal_compare import parse_sweep
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="reacher", choices=SHAPE_TASKS)
    p.add_argument("--sweep", nargs="+", default=["grad_penalty=0,1e-5,1e-4,1e-3"], metavar="NAME=V1,V2")
    p.add_argument("--steps", type=int, default=3000, help="classifier updates")
    p.add_argument("--max-distance", type=float, default=0.15, help="negatives lie within this distance (m)")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--out", default=None, help="JSON file for the results")
    args = p.parse_args(argv)
    try:
        settings = parse_sweep(args.sweep)
    except ValueError as e:
        p.error(str(e))
    result = measure(args.task, settings, steps=args.steps, max_distance=args.max_distance, hidden=args.hidden)
    print(f"[{result['device']}] {args.task}: mean logit (fraction classified success) by distance to the goal; "
          f"success radius {100 * result['threshold_m']:.0f} cm")
    print(table(result))
    if args.out:
        write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
