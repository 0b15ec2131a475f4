"""How well an expert's critic labels preferences: agreement with the oracle, per score and dataset.

    python -m experiments.bench.critic_labeller --env hopper --data-dir data --datasets medium-replay medium

For the SAC agent `experiments.collect` saved beside the datasets (`<env>-expert-sac.msgpack`), on
`--queries` pairs of `--segment-length` segments of each dataset (the pairs
`experiments.offline_preferences` would draw with the same seed), it reports the agreement of
`envs.teachers.critic_labeller` with the oracle for the implied-reward score, the same without the
datasets' termination flags (as the online loop uses it), and the advantage score; and, per step,
the correlation of the implied reward Q(s,a) - γ (1 - d) V(s') with the true reward, and both stds.
No learning happens here; it is seconds on a CPU. Results go to `<out>` as JSON.
"""
from __future__ import annotations

import argparse
import os

import jax
import numpy as np

import envs
from agents import sac as sac_agent
from envs import teachers as teachers_lib
from experiments.offline_preferences import labeller_agreement, synthesise_preferences
from rl_core import datasets
from rl_core.logging import write_json


def per_step_fit(q_fn, v_fn, discount: float, ds: datasets.OfflineDataset, stride: int = 7) -> dict:
    """Correlation of the critic's implied per-step reward with the true reward (every `stride`-th step)."""
    idx = np.arange(0, ds.size, stride)
    r_hat = np.asarray(teachers_lib.implied_reward(q_fn, v_fn, ds.observations[idx], ds.actions[idx],
                                                   ds.next_observations[idx], discount, ds.terminals[idx]))
    r = ds.rewards[idx]
    return {"steps": int(idx.size), "correlation": float(np.corrcoef(r_hat, r)[0, 1]), "true_std": float(r.std()),
            "implied_std": float(r_hat.std()), "true_mean": float(r.mean()), "implied_mean": float(r_hat.mean())}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="hopper", choices=envs.available())
    p.add_argument("--backend", default="positional")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--datasets", nargs="+", default=["medium-replay", "medium"])
    p.add_argument("--critic-path", default=None, help="default: <data-dir>/<env>-expert-sac.msgpack")
    p.add_argument("--queries", type=int, default=2000)
    p.add_argument("--segment-length", type=int, default=25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/bench_critic_labeller")
    args = p.parse_args(argv)
    spec = envs.make(args.env, 1, backend=args.backend).spec
    path = args.critic_path or os.path.join(args.data_dir, f"{args.env}-expert-sac.msgpack")
    key = jax.random.PRNGKey(args.seed)
    k_critic = jax.random.fold_in(key, 23)  # as experiments.offline_preferences draws the value samples
    q_fn, v_fn, info = sac_agent.load_critic(path, spec, args.env, k_critic)  # loaded once for every dataset
    rows = {}
    for name in args.datasets:
        ds = datasets.load(os.path.join(args.data_dir, f"{args.env}-{name}.h5"), spec)
        row = {}
        for score in ("reward", "advantage"):
            labeller = teachers_lib.critic_labeller(q_fn, v_fn, discount=info["discount"], score=score)
            prefs = synthesise_preferences(ds, args.queries, args.segment_length, None, key, labeller)
            row[score] = labeller_agreement(prefs, jax.random.fold_in(key, 19))
            if score == "reward":
                blind = labeller._replace(label=lambda k, a, b, ta=None, tb=None, f=labeller.label: f(k, a, b))
                prefs = synthesise_preferences(ds, args.queries, args.segment_length, None, key, blind)
                row["reward_without_terminations"] = labeller_agreement(prefs, jax.random.fold_in(key, 19))
        row["per_step"] = per_step_fit(q_fn, v_fn, info["discount"], ds)
        rows[name] = row
        print(name, row, flush=True)
    result = {"env": args.env, "critic": path, "queries": args.queries, "segment_length": args.segment_length,
              "datasets": rows, "device": jax.devices()[0].device_kind}
    write_json(os.path.join(args.out, "critic_labeller.json"), result)
    return result


if __name__ == "__main__":
    main()
