"""Compare `experiments.cql` runs across seeds: pooled per-seed scores and permutation tests.

    python -m experiments.compare_seeds oracle=runs/oracle-s0,runs/oracle-s3 mistake=runs/mistake-s0 --last 2

Each argument is `label=DIR[,DIR...]`: the log directories of `experiments.cql` runs whose seeds are
pooled into one group (e.g. the same configuration run with `--seed 0` and `--seed 3`). A seed's value
is its `--metric` at the last evaluation, or averaged over its last `--last` evaluations (read from
`results.json`'s `per_seed_curve`; runs written before that field existed support `--last 1` only,
from `final_per_seed`). For every group but the reference (`--reference`; default the first), the
difference of its mean from the reference's is tested with a two-sided permutation test: exact over
every split of the pooled seeds when there are at most `--max-splits` of them, else over that many
random permutations (seeded, so the p value repeats). Seeds are treated as independent draws;
nothing is pooled across evaluations of one seed. Runs of one group that trained a seed in common
(their reports' `seed_list`) are refused.
With more than one group tested, each p value also gets Holm's step-down adjustment over the family of
tests, for reading a sweep's several configurations against one reference.
The table goes to stdout, with `--out` to a JSON file, and with `--plot` each group's mean curve ± its
standard error to a PNG (both written atomically).

    python -m experiments.compare_seeds runs/sweep-cql-hopper-medium-replay --last 3 --reference cql_alpha=5

An `experiments.sweep` log directory given alone becomes one group per configuration, labelled by its
grid values; `label=DIR@i` names configuration i of a sweep inside a group (to pool it with other runs).
Sweeps written before sweep.json kept `per_seed_curve` support `--last 1` only (from `per_seed`).
"""
from __future__ import annotations

import argparse
import itertools
import json
import math
import os

import numpy as np

from rl_core.logging import plot_mean_se, save_figure, write_json


class RunError(ValueError):
    """A log directory that cannot be compared: missing, unfinished, or unlike the others."""


def load_summary(path: str) -> tuple[dict, str]:
    """(summary, kind) of a log directory: an `experiments.cql` run's results.json ("run") or an
    `experiments.sweep` program's sweep.json ("sweep")."""
    if not os.path.isdir(path):
        raise RunError(f"{path}: no such run directory")
    found = [(name, kind) for name, kind in (("results.json", "run"), ("sweep.json", "sweep"))
             if os.path.exists(os.path.join(path, name))]
    if not found:
        raise RunError(f"{path}: no results.json or sweep.json (the run has not finished; "
                       "`experiments.cql --resume` or `experiments.sweep --resume` finishes it)")
    if len(found) > 1:
        raise RunError(f"{path}: holds both results.json and sweep.json (two runs shared a --log-dir); "
                       "compare copies that hold one each")
    report = os.path.join(path, found[0][0])
    with open(report) as f:
        try:
            summary = json.load(f)
        except json.JSONDecodeError as e:
            raise RunError(f"{report}: not valid JSON ({e})") from None
    if not isinstance(summary, dict) or (found[0][1] == "sweep" and not isinstance(summary.get("configs"), list)):
        raise RunError(f"{report}: not a {found[0][1]} report (no {'configs' if found[0][1] == 'sweep' else 'fields'})")
    return summary, found[0][1]


def seed_values(where: str, curve: dict, final: dict, metric: str, last: int) -> tuple[np.ndarray, list]:
    """(values [seeds], updates averaged) from a per-seed curve {"updates": [U], metric: [U][seeds]} or,
    for --last 1, the last evaluation's per-seed values `final` {metric: [seeds]}."""
    if metric in curve and curve["updates"]:
        values = np.asarray(curve[metric], np.float64)  # [evaluations, seeds]
        if last > len(values):
            raise RunError(f"{where}: --last {last} but the run has {len(values)} evaluations")
        return values[-last:].mean(0), list(curve["updates"][-last:])
    if metric not in final and metric not in curve:
        known = sorted(set(final) | {k for k in curve if k != "updates"})
        raise RunError(f"{where}: no per-seed {metric!r} in its report (it has {known})")
    if last != 1:
        has = [k for k in curve if k != "updates"]
        why = (f"its per_seed_curve holds {has} only" if has else "this run predates its report's per_seed_curve")
        raise RunError(f"{where}: --last {last} needs a per-seed curve of {metric!r}, but {why}; use --last 1")
    return np.asarray(final[metric], np.float64), None


def config_label(summary: dict, i: int) -> str:
    """"cql_alpha=5" for configuration i of a sweep (its grid's values, after its dataset in a --datasets
    sweep: "dataset=medium,cql_alpha=5"; sweeps written before sweep.json named its grid are labelled by
    every field that is not a reported value)."""
    cfg = summary["configs"][i]
    names = summary.get("grid") or [k for k, v in cfg.items() if isinstance(v, (int, float))
                                    and not k.endswith(("_mean", "_std")) and k not in ("q_s0", "mc_discounted_return")]
    dataset = [f"dataset={cfg['dataset']}"] if isinstance(cfg.get("dataset"), str) else []  # a --datasets sweep's
    parts = dataset + [f"{n}={cfg[n]:g}" for n in names if n in cfg]
    return ",".join(parts) or f"cfg{i}"


def read_run(path: str, metric: str, last: int) -> tuple[np.ndarray, dict, tuple | None]:
    """(values [seeds], info, curve) of one run: `DIR` (an `experiments.cql` run) or `DIR@i` (configuration
    i of an `experiments.sweep` program): each seed's `metric` averaged over its last `last` evaluations;
    the run's env, dataset, updates and the evaluations averaged; and its whole per-seed curve of `metric`,
    (updates [U], values [U, seeds]), or None where its report has none."""
    directory, at, index = path.rpartition("@") if "@" in path and not os.path.isdir(path) else (path, "", "")
    summary, kind = load_summary(directory)
    info = {"dir": path, "env": summary.get("env"), "dataset": summary.get("dataset"),
            "updates": summary.get("updates"), "seed_list": summary.get("seed_list")}  # None before it was written
    if kind == "run":
        if at:
            raise RunError(f"{path}: {directory} is an experiments.cql run, not a sweep: drop @{index}")
        curve = summary.get("per_seed_curve") or {}
        values, evals = seed_values(path, curve, summary.get("final_per_seed") or {}, metric, last)
    else:
        n = len(summary["configs"])
        if not at:
            raise RunError(f"{path}: a sweep of {n} configurations; name one as {path}@i (i from 0 to {n - 1}), "
                           f"or pass {path} alone for one group per configuration")
        if not index.isdigit() or int(index) >= n:
            raise RunError(f"{path}: the sweep has configurations 0 to {n - 1}, not {index!r}")
        cfg = summary["configs"][int(index)]
        info["config"] = config_label(summary, int(index))
        curve = cfg.get("per_seed_curve") or {}
        values, evals = seed_values(f"{path} ({info['config']})", curve, cfg.get("per_seed") or {}, metric, last)
    info["evaluations"] = evals if evals is not None else [summary.get("updates")]
    whole = ((list(curve["updates"]), np.asarray(curve[metric], np.float64))
             if metric in curve and curve.get("updates") else None)
    return values, info, whole


def shared_seeds(label: str, runs: list[dict]) -> None:
    """RunError when two runs pooled into one group trained a seed in common (the same PRNGKey: `--seed 0
    --seeds 4` and `--seed 2` share seeds 2 and 3), whose values are not independent draws. Reports
    written before `seed_list` was recorded cannot be checked; a note says which."""
    seen: dict[int, str] = {}
    unknown = [r["dir"] for r in runs if r.get("seed_list") is None]
    for r in runs:
        for s in r.get("seed_list") or []:
            if s in seen and seen[s] != r["dir"]:
                raise RunError(f"group {label!r} pools {seen[s]} and {r['dir']}, which both trained seed {s}: "
                               "a seed counted twice is not an independent draw; rerun one with another --seed")
            seen[s] = r["dir"]
    if unknown and len(runs) > 1:
        print(f"note: group {label!r}: {', '.join(unknown)} do not record their seeds (reports written before "
              "seed_list), so shared seeds cannot be ruled out", flush=True)


def _split_differences(x: np.ndarray, y: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """mean(group) - mean(rest) for each row of `idx`, the indices into concat(x, y) of one split's first group."""
    both = np.concatenate([x, y])
    sums = both[idx].sum(1)
    return sums / len(x) - (both.sum() - sums) / len(y)


def _all_splits(n: int, k: int) -> np.ndarray:
    return np.array(list(itertools.combinations(range(n), k)), np.int64)


def _two_sided_p(diffs: np.ndarray, observed: float) -> float:
    # a tolerance so that splits tying the observed difference count despite rounding
    return float(np.mean(np.abs(diffs) >= abs(observed) - 1e-9 * max(1.0, abs(observed))))


def permutation_test(x: np.ndarray, y: np.ndarray, max_splits: int = 200_000, seed: int = 0) -> dict:
    """Two-sided permutation test of mean(x) - mean(y): the share of splits of the pooled values into
    groups of len(x) and len(y) whose difference of means is at least as large in magnitude. Exact when
    C(n, len(x)) <= max_splits, else over max_splits random permutations (plus the observed split)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if len(x) < 1 or len(y) < 1:
        raise ValueError("permutation_test needs at least one value in each group")
    n, k = len(x) + len(y), len(x)
    observed = x.mean() - y.mean()
    splits = math.comb(n, k)
    if splits <= max_splits:
        diffs = _split_differences(x, y, _all_splits(n, k))
        kind = "exact"
    else:
        rng = np.random.default_rng(seed)
        idx = np.argsort(rng.random((max_splits, n)), axis=1)[:, :k]
        diffs = np.concatenate([_split_differences(x, y, idx), [observed]])
        kind = "monte-carlo"
        splits = max_splits + 1
    return {"difference": float(observed), "p": _two_sided_p(diffs, observed), "splits": int(splits), "kind": kind}


def stratified_permutation_test(groups: list[tuple[np.ndarray, np.ndarray]], max_splits: int = 200_000,
                                seed: int = 0) -> dict:
    """Two-sided permutation test of the mean over strata of mean(x) - mean(y), with the values permuted
    only within each stratum (x and y of one dataset, say), so that strata of other scales or other seeds'
    spreads each keep their own. Exact when the product of the strata's split counts is at most
    max_splits, else over max_splits random draws of one split per stratum (plus the observed one)."""
    if not groups:
        raise ValueError("stratified_permutation_test needs at least one stratum")
    per = []  # each stratum's differences of means over its splits, and its observed difference
    for x, y in groups:
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if len(x) < 1 or len(y) < 1:
            raise ValueError("stratified_permutation_test needs at least one value in each group of every stratum")
        per.append((_split_differences(x, y, _all_splits(len(x) + len(y), len(x))), x.mean() - y.mean()))
    observed = float(np.mean([o for _, o in per]))
    splits = math.prod(len(d) for d, _ in per)
    if splits <= max_splits:
        total = np.zeros(1)
        for d, _ in per:  # every combination of one split per stratum
            total = (total[:, None] + d[None, :]).ravel()
        kind = "exact"
    else:
        rng = np.random.default_rng(seed)
        total = sum(d[rng.integers(len(d), size=max_splits)] for d, _ in per)
        total = np.concatenate([total, [sum(o for _, o in per)]])
        kind = "monte-carlo"
        splits = max_splits + 1
    return {"difference": observed, "p": _two_sided_p(total / len(per), observed), "splits": int(splits),
            "kind": kind, "strata": len(per)}


def parse_group(text: str) -> list[tuple[str, list[str]]]:
    """`label=DIR[,DIR...]` -> one group; a bare run directory -> a group labelled by its name; a bare sweep
    directory -> one group per configuration, labelled by its grid values (e.g. "cql_alpha=5")."""
    if os.path.isdir(text):
        summary, kind = load_summary(text)
        if kind == "run":
            return [(os.path.basename(os.path.normpath(text)), [text])]
        return [(config_label(summary, i), [f"{text}@{i}"]) for i in range(len(summary["configs"]))]
    label, sep, dirs = text.partition("=")
    if not sep or not label or not dirs:
        raise argparse.ArgumentTypeError(f"a group is label=DIR[,DIR...] or a run or sweep directory, got {text!r} "
                                         "(no such directory)")
    return [(label, [d for d in dirs.split(",") if d])]


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment of m p values: each is compared as if with a family-wise error rate."""
    order = np.argsort(p_values, kind="stable")
    m, running, out = len(p_values), 0.0, [0.0] * len(p_values)
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p_values[i]))
        out[i] = running
    return out


def plot_curves(groups: list[dict], metric: str, path: str) -> None:
    """Each group's mean per-seed curve ± its standard error, its seeds pooled across its runs, to a PNG at
    `path` (written atomically). Every run needs a per-seed curve at the same updates."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    updates = None
    for g in groups:
        for info, curve in zip(g["runs"], g["curves"]):
            if curve is None:
                raise RunError(f"{info['dir']}: --plot needs a per-seed curve of {metric!r}, which its report lacks")
            if updates is None:
                updates = curve[0]
            elif curve[0] != updates:
                raise RunError(f"{info['dir']}: --plot needs every run evaluated at the same updates; its "
                               f"{curve[0]} differ from {updates}")
    fig, ax = plt.subplots(figsize=(6, 4))
    for g in groups:
        values = np.concatenate([c[1] for c in g["curves"]], axis=1)  # [evaluations, pooled seeds]
        plot_mean_se(ax, updates, values, f"{g['label']} ({values.shape[1]} seeds)")
    ax.set(xlabel="gradient updates", ylabel=metric, title="mean over seeds ± standard error")
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("groups", nargs="+",
                   help="label=DIR[,DIR...] (DIR an experiments.cql run, or DIR@i configuration i of an "
                        "experiments.sweep), or a bare run or sweep directory; the first group is the reference")
    p.add_argument("--metric", default="normalized_score",
                   help="the per-seed value compared: normalized_score (default), return, q_s0 or "
                        "mc_discounted_return (the last two from final_per_seed, --last 1 only)")
    p.add_argument("--last", type=int, default=1, help="average each seed over its last N evaluations")
    p.add_argument("--max-splits", type=int, default=200_000,
                   help="exact test up to this many splits, else this many random permutations")
    p.add_argument("--seed", type=int, default=0, help="the random permutations' seed (beyond --max-splits)")
    p.add_argument("--reference", default=None, help="the group the others are tested against (default: the first)")
    p.add_argument("--plot", default=None, help="also draw each group's mean curve over training to this PNG")
    p.add_argument("--out", default=None, help="also write the comparison as JSON here")
    args = p.parse_args(argv)
    if args.last < 1:
        p.error(f"--last must be at least 1, got {args.last}")
    if args.max_splits < 1:
        p.error(f"--max-splits must be at least 1, got {args.max_splits}")
    try:
        specs = [g for text in args.groups for g in parse_group(text)]
    except argparse.ArgumentTypeError as e:
        p.error(str(e))
    if args.reference is not None:
        if args.reference not in [g[0] for g in specs]:
            p.error(f"--reference {args.reference!r} names no group (the groups are {[g[0] for g in specs]})")
        specs.sort(key=lambda g: g[0] != args.reference)  # stable: the others keep their order
    labels = [g[0] for g in specs]
    if len(set(labels)) != len(labels):
        p.error(f"group labels must differ, got {labels}")

    every = [d for _, dirs in specs for d in dirs]
    twice = sorted({d for d in every if every.count(d) > 1})
    if twice:
        p.error(f"{', '.join(twice)} named more than once: its seeds would be counted twice")
    groups = []
    for label, dirs in specs:
        values, infos, curves = [], [], []
        for d in dirs:
            v, info, curve = read_run(d, args.metric, args.last)
            values.append(v)
            infos.append(info)
            curves.append(curve)
        shared_seeds(label, infos)
        groups.append({"label": label, "values": np.concatenate(values), "runs": infos, "curves": curves})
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
    if args.plot:
        plot_curves(groups, args.metric, args.plot)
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
    if len(tests) > 1:  # several groups against one reference: Holm's adjustment for the family of tests
        for t, adjusted in zip(tests, holm([t["p"] for t in tests])):
            t["p_holm"] = adjusted
    for t in tests:
        lines.append(f"{t['group']} minus {ref['label']}: {t['difference']:+.1f}, two-sided permutation p = "
                     f"{t['p']:.3f} ({t['kind']}, {t['splits']} splits)"
                     + (f", Holm-adjusted p = {t['p_holm']:.3f} over {len(tests)} tests" if "p_holm" in t else ""))
    print("\n".join(lines))
    result = {"metric": args.metric, "last": args.last, "evaluations": list(next(iter(evals))), "groups": rows,
              "tests": tests}
    if args.out:
        write_json(args.out, result)
    return result


if __name__ == "__main__":
    main()
