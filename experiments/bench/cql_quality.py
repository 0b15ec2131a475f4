"""Offline-RL quality benchmark: CQL against BC, IQL and offline SAC on our D4RL-style datasets.

    python -m experiments.bench.cql_quality --envs hopper halfcheetah walker2d \\
        --datasets medium medium-replay medium-expert --algos cql bc iql sac --seeds 3 --steps 1000000

For every env the datasets are generated first if absent (`experiments.collect`, in --data-dir).
Every (env, dataset, algo) entry is one `experiments.cql` run with its seeds vmapped. Finished
entries are appended to --results (JSON) as they complete, and entries already there are skipped,
so the benchmark can be spread over several sessions. At the end it prints the table (normalised
score mean ± std, Q(s0, π(s0)) against the discounted MC return) and checks the targets:
- CQL ≥ BC on every dataset, and CQL ≥ BC + 10 points on the medium-replay sets;
- offline SAC's Q estimate exceeds its MC return several times over (× --overestimate-factor) on
  at least two datasets, while CQL's stays at or below its own return.
"""
from __future__ import annotations

import argparse
import os

import jax

from experiments import collect
from experiments import cql as cql_cmd
from rl_core.logging import read_json, write_json


def overestimates(q: float, mc: float, factor: float) -> bool:
    """Q exceeds the Monte-Carlo return "factor times over": q - mc > (factor - 1) |mc|. For a
    positive return that is q > factor * mc; it stays meaningful when returns are negative (a
    Q of +21 against a return of -4 is an overestimate, a Q of -2 against -4 by a factor 3 is not)."""
    return q - mc > (factor - 1.0) * abs(mc)


def check_targets(rows: list[dict], factor: float) -> list[str]:
    """Lines saying which targets hold, from the finished entries."""
    by = {(r["env"], r["dataset"], r["algo"]): r for r in rows}
    lines = []
    pairs = sorted({(e, d) for e, d, _ in by})
    for e, d in pairs:
        c, b = by.get((e, d, "cql")), by.get((e, d, "bc"))
        if c and b:
            margin = 10.0 if d == "medium-replay" else 0.0
            ok = c["score"] >= b["score"] + margin
            lines.append(f"{'PASS' if ok else 'FAIL'} {e}-{d}: CQL {c['score']:.1f} vs BC {b['score']:.1f}"
                         + (" (+10 required)" if margin else ""))
    over = [(e, d) for e, d in pairs if (s := by.get((e, d, "sac"))) and overestimates(s["q_s0"], s["mc"], factor)]
    lines.append(f"{'PASS' if len(over) >= 2 else 'FAIL'} offline SAC overestimates by >{factor:g}x on "
                 f"{len(over)} datasets {over}")
    cql_ok = [(e, d) for e, d in pairs if (c := by.get((e, d, "cql"))) and c["q_s0"] <= c["mc"]]
    n_cql = sum(1 for k in by if k[2] == "cql")
    lines.append(f"{'PASS' if n_cql and len(cql_ok) == n_cql else 'FAIL'} CQL's Q(s0,π) at or below its MC return on "
                 f"{len(cql_ok)}/{n_cql} datasets")
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="+", default=["hopper", "halfcheetah", "walker2d"])
    p.add_argument("--datasets", nargs="+", default=["medium", "medium-replay", "medium-expert"])
    p.add_argument("--algos", nargs="+", default=["cql", "bc", "iql", "sac"], choices=cql_cmd.ALGOS)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--eval-every", type=int, default=100_000)
    p.add_argument("--data-dir", default="data")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--collect-sac-steps", type=int, default=1_000_000)
    p.add_argument("--collect-size", type=int, default=1_000_000)
    p.add_argument("--collect-num-envs", type=int, default=16, help="SAC environments while collecting")
    p.add_argument("--collect-updates-per-step", type=int, default=None,
                   help="SAC updates per vector step while collecting (default: one per env step)")
    p.add_argument("--results", default="runs/cql_quality/results.json")
    p.add_argument("--overestimate-factor", type=float, default=3.0)
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="passed on to experiments.cql")
    args = p.parse_args(argv)
    rows = read_json(args.results, [])
    done = {(r["env"], r["dataset"], r["algo"]) for r in rows}
    for env in args.envs:
        if not all(os.path.exists(os.path.join(args.data_dir, f"{env}-{d}.h5")) for d in args.datasets):
            collect.main(["--env", env, "--backend", args.backend, "--sac-steps", str(args.collect_sac_steps),
                          "--size", str(args.collect_size), "--num-envs", str(args.collect_num_envs),
                          "--out", args.data_dir, "--no-progress", "--resume"]  # a killed generation continues
                         + (["--updates-per-step", str(args.collect_updates_per_step)]
                            if args.collect_updates_per_step else []))
        for d in args.datasets:
            for algo in args.algos:
                if (env, d, algo) in done:
                    continue
                log_dir = os.path.join(os.path.dirname(os.path.abspath(args.results)), f"{algo}-{env}-{d}")
                s = cql_cmd.main(["--env", env, "--dataset", d, "--algo", algo, "--backend", args.backend,
                                  "--data-dir", args.data_dir, "--seeds", str(args.seeds), "--steps", str(args.steps),
                                  "--eval-every", str(args.eval_every), "--log-dir", log_dir, "--no-progress"]
                                 + list(args.extra))
                f = s["final"]
                rows.append({"env": env, "dataset": d, "algo": algo, "seeds": args.seeds, "updates": args.steps,
                             "score": f.get("normalized_score_mean", float("nan")),
                             "score_std": f.get("normalized_score_std", float("nan")),
                             "q_s0": f.get("q_s0", float("nan")), "mc": f["mc_discounted_return"],
                             "per_seed": s.get("final_per_seed", {}),
                             "device": jax.devices()[0].device_kind})
                write_json(args.results, rows)
    lines = ["| env | dataset | algo | normalised score | Q(s0,π(s0)) | MC return |", "| --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {r['env']} | {r['dataset']} | {r['algo']} | {r['score']:.1f} ± {r['score_std']:.1f} | "
              f"{r['q_s0']:.2f} | {r['mc']:.2f} |" for r in rows]
    lines += [""] + check_targets(rows, args.overestimate_factor)
    print("\n".join(lines))
    return rows


if __name__ == "__main__":
    main()
