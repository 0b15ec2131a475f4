"""Compare `experiments.cql` runs across seeds: pooled per-seed scores and permutation tests.

    python -m experiments.compare_seeds oracle=runs/oracle-s0,runs/oracle-s3 mistake=runs/mistake-s0 --last 2

Each argument is `label=DIR[,DIR...]`: the log directories of `experiments.cql` runs whose seeds are
pooled into one group (e.g. the same configuration run with `--seed 0` and `--seed 3`). A seed's value
is its `--metric` at the last evaluation, or averaged over its last `--last` evaluations (read from
`results.json`'s `per_seed_curve`; runs written before that field existed support `--last 1` only,
from `final_per_seed`). For every group after the first, the difference of its mean from the first
group's is tested with a two-sided permutation test: exact over every split of the pooled seeds when
there are at most `--max-splits` of them, else over that many random permutations (seeded, so the p
value repeats). Seeds are treated as independent draws; nothing is pooled across evaluations of one seed.
The table goes to stdout, and with `--out` to a JSON file (written atomically).
Not read yet: `experiments.sweep`'s `sweep.json` (its configurations keep the last evaluation's per-seed
values, `per_seed`, but no per-seed curves).
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import os

import numpy as np

from rl_core.logging import write_json


class RunError(ValueError):
    """A log directory that cannot be compared: missing, unfinished, or unlike the others."""


def read_run(path: str, metric: str, last: int) -> tuple[np.ndarray, dict]:
    """(values [seeds], info) of one run directory: each seed's `metric` averaged over its last `last`
    evaluations, and the run's env, dataset, updates and the evaluations averaged."""
    report = os.path.join(path, "results.json")
    if not os.path.isdir(path):
        raise RunError(f"{path}: no such run directory")
    if not os.path.exists(report):
        raise RunError(f"{path}: no results.json (the run has not finished; `experiments.cql --resume` finishes it)")
    with open(report) as f:
        try:
            summary = json.load(f)
        except json.JSONDecodeError as e:
            raise RunError(f"{report}: not valid JSON ({e})") from None
    info = {"dir": path, "env": summary.get("env"), "dataset": summary.get("dataset"), "updates": summary.get("updates")}
    curve = summary.get("per_seed_curve") or {}
    if metric in curve and curve["updates"]:
        values = np.asarray(curve[metric], np.float64)  # [evaluations, seeds]
        if last > len(values):
            raise RunError(f"{path}: --last {last} but the run has {len(values)} evaluations")
        info["evaluations"] = curve["updates"][-last:]
        return values[-last:].mean(0), info
    final = summary.get("final_per_seed") or {}
    if metric not in final and metric not in curve:
        known = sorted(set(final) | {k for k in curve if k != "updates"})
        raise RunError(f"{path}: no per-seed {metric!r} in results.json (it has {known})")
    if last != 1:
        has = [k for k in curve if k != "updates"]
        why = (f"its per_seed_curve holds {has} only" if has else "this run predates results.json's per_seed_curve")
        raise RunError(f"{path}: --last {last} needs a per-seed curve of {metric!r}, but {why}; use --last 1")
    info["evaluations"] = [summary.get("updates")]
    return np.asarray(final[metric], np.float64), info


def permutation_test(x: np.ndarray, y: np.ndarray, max_splits: int = 200_000, seed: int = 0) -> dict:
    """Two-sided permutation test of mean(x) - mean(y): the share of splits of the pooled values into
    groups of len(x) and len(y) whose difference of means is at least as large in magnitude. Exact when
    C(n, len(x)) <= max_splits, else over max_splits random permutations (plus the observed split)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 1 or len(y) < 1:
        raise ValueError("permutation_test needs at least one value in each group")
    both = np.concatenate([x, y])
    n, k = len(both), len(x)
    observed = x.mean() - y.mean()
    total = both.sum()
    splits = math.comb(n, k)
    if splits <= max_splits:
        idx = np.array(list(itertools.combinations(range(n), k)), np.int64)
        sums = both[idx].sum(1)
        kind = "exact"
    else:
        rng = np.random.default_rng(seed)
        idx = np.argsort(rng.random((max_splits, n)), axis=1)[:, :k]
        sums = np.concatenate([both[idx].sum(1), [x.sum()]])
        kind = "monte-carlo"
        splits = max_splits + 1
    diffs = sums / k - (total - sums) / (n - k)
    # a tolerance so that splits tying the observed difference count despite rounding
    p = float(np.mean(np.abs(diffs) >= abs(observed) - 1e-9 * max(1.0, abs(observed))))
    return {"difference": float(observed), "p": p, "splits": int(splits), "kind": kind}


def parse_group(text: str) -> tuple[str, list[str]]:
    label, sep, dirs = text.partition("=")
    if not sep or not label or not dirs:
        raise argparse.ArgumentTypeError(f"a group is label=DIR[,DIR...], got {text!r}")
    return label, [d for d in dirs.split(",") if d]


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("groups", nargs="+", type=parse_group, help="label=DIR[,DIR...]; the first is the reference")
    p.add_argument("--metric", default="normalized_score",
                   help="the per-seed value compared: normalized_score (default), return, q_s0 or "
                        "mc_discounted_return (the last two from final_per_seed, --last 1 only)")
    p.add_argument("--last", type=int, default=1, help="average each seed over its last N evaluations")
    p.add_argument("--max-splits", type=int, default=200_000,
                   help="exact test up to this many splits, else this many random permutations")
    p.add_argument("--seed", type=int, default=0, help="the random permutations' seed (beyond --max-splits)")
    p.add_argument("--out", default=None, help="also write the comparison as JSON here")
    args = p.parse_args(argv)
    if args.last < 1:
        p.error(f"--last must be at least 1, got {args.last}")
    if args.max_splits < 1:
        p.error(f"--max-splits must be at least 1, got {args.max_splits}")
    labels = [g[0] for g in args.groups]
    if len(set(labels)) != len(labels):
        p.error(f"group labels must differ, got {labels}")

    groups = []
    for label, dirs in args.groups:
        values, infos = [], []
        for d in dirs:
            v, info = read_run(d, args.metric, args.last)
            values.append(v)
            infos.append(info)
        groups.append({"label": label, "values": np.concatenate(values), "runs": infos})
    envs = {info["env"] for g in groups for info in g["runs"]}
    if len(envs) > 1:
        raise RunError(f"the runs are of different envs {sorted(map(str, envs))}: their scores do not compare")
    evals = {tuple(info["evaluations"]) for g in groups for info in g["runs"]}
    if len(evals) > 1:
        raise RunError(f"the runs' last {args.last} evaluations are at different updates {sorted(evals)}: "
                       "compare runs of the same length and --eval-every")

    what = args.metric + ("" if args.last == 1 else f", mean of the last {args.last} evaluations")
    lines = [f"| group ({what}) | seeds | mean ± std | median | standard error | per seed |",
             "| --- | --- | --- | --- | --- | --- |"]
    rows = []
    for g in groups:
        a = g["values"]
        se = float(a.std(ddof=1) / math.sqrt(len(a))) if len(a) > 1 else float("nan")
        lines.append(f"| {g['label']} | {len(a)} | {a.mean():.1f} ± {a.std():.1f} | {np.median(a):.1f} | {se:.1f} | "
                     + ", ".join(f"{x:.1f}" for x in a) + " |")
        rows.append({"label": g["label"], "seeds": len(a), "mean": float(a.mean()), "std": float(a.std()),
                     "median": float(np.median(a)), "standard_error": se, "values": a.tolist(),
                     "runs": g["runs"]})
    ref = groups[0]
    tests = []
    for g in groups[1:]:
        t = permutation_test(g["values"], ref["values"], args.max_splits, args.seed)
        tests.append({"group": g["label"], "reference": ref["label"], **t})
        lines.append(f"{g['label']} minus {ref['label']}: {t['difference']:+.1f}, two-sided permutation p = "
                     f"{t['p']:.3f} ({t['kind']}, {t['splits']} splits)")
    print("\n".join(lines))
    result = {"metric": args.metric, "last": args.last, "evaluations": list(next(iter(evals))), "groups": rows,
              "tests": tests}
    if args.out:
        write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
