"""Offline-RL quality benchmark: CQL against BC, IQL and offline SAC on our D4RL-style datasets.

    python -m experiments.bench.cql_quality --envs hopper halfcheetah walker2d \\
        --datasets medium medium-replay medium-expert --algos cql bc iql sac --seeds 3 --steps 1000000

For every env the datasets are generated first if absent (`experiments.collect`, in --data-dir).
Every (env, dataset, algo) entry is one `experiments.cql` run with its seeds vmapped. Finished
entries are appended to --results (JSON) as they complete, and entries already there are skipped,
so the benchmark can be spread over several sessions. With --vmap-datasets, each (env, algo) is instead
one `experiments.sweep --datasets ...` program: every dataset's seeds train side by side and are
evaluated in one vectorised rollout (an MJX hopper step at 256 envs costs 1.2x one at 30 on an H200),
and its rows are what separate runs report (to 1e-4 on the CPU: tests/experiments/test_cql_command.py; a
wider program rounds differently, so long runs drift apart like any two samples). `--grid cql_alpha=1,5,10`
adds the sweep's grid to that program; each configuration's rows are labelled by their values and checked as
a labelled setting. At the end it prints the
table (normalised score mean ± std, Q(s0, π(s0)) against the discounted MC return) and checks the targets:
- CQL ≥ BC on every dataset, and CQL ≥ BC + 10 points on the medium-replay sets, on the last
  evaluation and, where both rows have their per-seed curves, also on the mean over the last three
  evaluations (one evaluation of one seed swings by tens of points; both verdicts are printed);
- offline SAC's Q estimate exceeds its MC return several times over (× --overestimate-factor) on
  at least two datasets, while CQL's stays at or below its own return (on the last evaluation, over
  the last three, and, for the datasets where it is above, whether it is above by more than two
  standard errors of the per-seed Q - return: a 10-episode return estimate moves by several percent
  between evaluations, so a small excess can be noise; the strict verdict is the one reported).
"""
from __future__ import annotations

import argparse
import itertools
import os
import time

import jax
import numpy as np

from experiments import collect, compare_seeds
from experiments import cql as cql_cmd
from experiments import sweep as sweep_cmd
from rl_core import driver
from rl_core.logging import read_json, write_json


def overestimates(q: float, mc: float, factor: float) -> bool:
    """Q exceeds the Monte-Carlo return "factor times over": q - mc > (factor - 1) |mc|. For a
    positive return that is q > factor * mc; it stays meaningful when returns are negative (a
    Q of +21 against a return of -4 is an overestimate, a Q of -2 against -4 by a factor 3 is not)."""
    return q - mc > (factor - 1.0) * abs(mc)


def _key(r: dict) -> tuple:
    return r["env"], r["dataset"], r["algo"], r.get("label", "")


def _name(r: dict) -> str:
    return r["algo"] + (f" ({r['label']})" if r.get("label") else "")


def check_targets(rows: list[dict], factor: float) -> list[str]:
    """Lines saying which targets hold, from the finished entries. Each CQL entry (its default and
    every labelled setting, such as bf16 critics) is checked against the unlabelled BC and SAC ones."""
    by = {_key(r): r for r in rows}
    lines = []
    pairs = sorted({(e, d) for e, d, _, _ in by})
    cqls = sorted((k for k in by if k[2] == "cql"), key=lambda k: (k[3], k[0], k[1]))
    for k in cqls:
        c, b = by[k], by.get((k[0], k[1], "bc", ""))
        if b and other_data(c, b):
            lines.append(f"NO VERDICT {k[0]}-{k[1]}: {_name(c).upper()} {c['score']:.1f} vs BC {b['score']:.1f}: "
                         f"{other_data(c, b)}")
        elif b:
            margin = 10.0 if k[1] == "medium-replay" else 0.0
            ok = c["score"] >= b["score"] + margin
            line = (f"{'PASS' if ok else 'FAIL'} {k[0]}-{k[1]}: {_name(c).upper()} {c['score']:.1f} vs BC "
                    f"{b['score']:.1f}" + (" (+10 required)" if margin else ""))
            lc, lb = last_mean(c), last_mean(b)  # the steadier reading, beside the last evaluation's
            if lc is not None and lb is not None:
                line += f"; over the last 3 evaluations {lc:.1f} vs {lb:.1f}: {'PASS' if lc >= lb + margin else 'FAIL'}"
            lines.append(line + unverified(c, b))
    sacs = [(e, d) for e, d in pairs if (e, d, "sac", "") in by]
    over = [(e, d) for e, d in sacs if overestimates(by[e, d, "sac", ""]["q_s0"], by[e, d, "sac", ""]["mc"], factor)]
    if sacs:  # the target is over the whole table: a call that ran SAC on one dataset cannot pass it alone
        lines.append(f"{'PASS' if len(over) >= 2 else 'FAIL'} offline SAC overestimates by >{factor:g}x on "
                     f"{len(over)} datasets {over} (of {len(sacs)} with an offline SAC entry)")
    else:
        lines.append("NOT CHECKED offline SAC's overestimate: no offline SAC entry")
    for label in sorted({k[3] for k in cqls}):
        mine = [by[k] for k in cqls if k[3] == label]
        ok = [(r["env"], r["dataset"]) for r in mine if r["q_s0"] <= r["mc"]]
        line = (f"{'PASS' if len(ok) == len(mine) else 'FAIL'} {_name(mine[0]).upper()}'s Q(s0,π) at or below "
                f"its MC return on {len(ok)}/{len(mine)} datasets")
        last = [last_q(r) for r in mine]
        if all(x is not None for x in last):  # rows written before q_curve existed have only the last reading
            ok3 = sum(q <= mc for q, mc in last)
            line += (f"; over the last 3 evaluations (mean Q against mean return) {ok3}/{len(mine)}: "
                     f"{'PASS' if ok3 == len(mine) else 'FAIL'}")
        above = [r for r in mine if not r["q_s0"] <= r["mc"]]
        excess = [q_excess(r) for r in above]
        if above and all(x is not None for x in excess):  # is each failure more than the seeds' noise?
            clear = [(r["env"], r["dataset"]) for r, (m, se, _) in zip(above, excess) if m > 2 * se]
            line += (f"; of the {len(above)} above it, {len(clear)} by more than 2 standard errors of the per-seed "
                     f"Q - return {clear}")
        lines.append(line)
    if not cqls:
        lines.append("NOT CHECKED CQL's targets: no CQL entry finished")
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
    p.add_argument("--label", default="",
                   help="names a setting passed in --extra (e.g. bf16 for --extra --critic-dtype bfloat16): its "
                        "entries are kept beside the unlabelled ones and checked against the unlabelled BC and SAC")
    p.add_argument("--merge", nargs="+", default=None, metavar="RESULTS",
                   help="only merge these results files (one per process, as gpu_foundation.sh quality writes them) "
                        "into --results and print the table; an entry in two files is refused")
    p.add_argument("--vmap-datasets", action="store_true",
                   help="train each algorithm on all --datasets of an env in one program (experiments.sweep --datasets)")
    p.add_argument("--grid", nargs="+", default=[], metavar="NAME=V1,V2",
                   help="with --vmap-datasets: experiments.sweep's --grid (e.g. cql_alpha=1,5,10) in the same program; "
                        "each row's label is --label followed by its values (e.g. 'alpha cql_alpha=1'), and each "
                        "label is checked against BC and SAC as --label is")
    p.add_argument("--extra", nargs=argparse.REMAINDER, default=[], help="passed on to experiments.cql")
    args = p.parse_args(argv)
    if args.grid and not args.vmap_datasets:
        p.error("--grid needs --vmap-datasets (the grid trains in the datasets' experiments.sweep program)")
    try:
        labels = grid_labels(args.label, args.grid)
    except ValueError as e:
        p.error(str(e))
    if args.merge:
        rows = merge(args.merge)
        write_json(args.results, rows)
        print(table(rows, args.overestimate_factor))
        return rows
    rows = read_json(args.results, [])
    done = {_key(r) for r in rows}
    for env in args.envs:
        if not all(os.path.exists(os.path.join(args.data_dir, f"{env}-{d}.h5")) for d in args.datasets):
            collect.main(["--env", env, "--backend", args.backend, "--sac-steps", str(args.collect_sac_steps),
                          "--size", str(args.collect_size), "--num-envs", str(args.collect_num_envs),
                          "--out", args.data_dir, "--no-progress", "--resume"]  # a killed generation continues
                         + (["--updates-per-step", str(args.collect_updates_per_step)]
                            if args.collect_updates_per_step else []))
        if args.vmap_datasets:
            for algo in args.algos:
                todo = [d for d in args.datasets if any((env, d, algo, lab) not in done for lab in labels)]
                if todo:
                    rows += [r for r in vmapped_entries(args, env, algo, todo) if _key(r) not in done]
                    write_json(args.results, rows)
            continue
        for d in args.datasets:
            for algo in args.algos:
                if (env, d, algo, args.label) in done:
                    continue
                log_dir = os.path.join(os.path.dirname(os.path.abspath(args.results)),
                                       f"{algo}-{env}-{d}" + (f"-{args.label}" if args.label else ""))
                t0 = time.monotonic()
                s = cql_cmd.main(["--env", env, "--dataset", d, "--algo", algo, "--backend", args.backend,
                                  "--data-dir", args.data_dir, "--seeds", str(args.seeds), "--steps", str(args.steps),
                                  "--eval-every", str(args.eval_every), "--log-dir", log_dir, "--no-progress"]
                                 + list(args.extra))
                f = s["final"]
                rows.append({"env": env, "dataset": d, "algo": algo, "label": args.label, "extra": list(args.extra),
                             "seeds": args.seeds, "updates": args.steps,
                             "score": f.get("normalized_score_mean", float("nan")),
                             "score_std": f.get("normalized_score_std", float("nan")),
                             "q_s0": f.get("q_s0", float("nan")), "mc": f["mc_discounted_return"],
                             "per_seed": s.get("final_per_seed", {}), "per_seed_curve": s.get("per_seed_curve"),
                             "q_curve": s.get("q_curve"), "dataset_sha256": dataset_sha256(log_dir, d),
                             "device": jax.devices()[0].device_kind,
                             "seconds": time.monotonic() - t0})  # compilation, training and evaluations
                write_json(args.results, rows)
    print(table(rows, args.overestimate_factor))
    return rows


def dataset_sha256(log_dir: str, dataset: str) -> str:
    """The fingerprint (`OfflineDataset.fingerprint`, over the arrays) of the data a run trained on, as
    `experiments.cql` or `experiments.sweep --datasets` recorded it in the run's `run_settings.json`
    (a list beside `datasets` for the latter). Kept in each row: the same collection command has given
    other datasets on another machine, so rows of different calls compare only where these match."""
    settings = read_json(os.path.join(log_dir, driver.SETTINGS_FILE), {})
    sha = settings.get("dataset_sha256")
    if isinstance(sha, list):
        sha = sha[settings["datasets"].index(dataset)]
    if not sha:
        raise ValueError(f"{log_dir}: its {driver.SETTINGS_FILE} records no dataset_sha256")
    return sha


def other_data(c: dict, b: dict) -> str:
    """Why two rows' scores cannot be compared, when both recorded fingerprints and these differ; else ""
    (rows written before the field existed are taken to share their data, as they did until then)."""
    x, y = c.get("dataset_sha256"), b.get("dataset_sha256")
    return f"different datasets (sha256 {x[:12]} against {y[:12]})" if x and y and x != y else ""


def unverified(c: dict, b: dict) -> str:
    """A note for a verdict between a row that recorded its dataset's fingerprint and one that did not (written
    before the field existed): the two may have trained on other collections of the same command."""
    recorded = [bool(r.get("dataset_sha256")) for r in (c, b)]
    return " (same data unverified: only one row records its dataset's sha256)" if recorded[0] != recorded[1] else ""


def grid_label(label: str, values: dict) -> str:
    """--label followed by one configuration's grid values: ('alpha', {'cql_alpha': 1.0}) -> 'alpha cql_alpha=1'."""
    return " ".join([label] * bool(label) + [f"{k}={float(v):g}" for k, v in values.items()])


def grid_labels(label: str, specs: list[str]) -> list[str]:
    """Every label a --grid gives (its configurations' product), or [label] without one."""
    grid = sweep_cmd.parse_grid(specs)
    return [grid_label(label, dict(zip(grid, combo))) for combo in itertools.product(*grid.values())]


def vmapped_entries(args, env: str, algo: str, todo: list[str]) -> list[dict]:
    """The rows of `algo` on the datasets `todo` of `env`, trained as one vmapped program (with --grid's
    configurations beside them, each row labelled by its values)."""
    log_dir = os.path.join(os.path.dirname(os.path.abspath(args.results)),
                           f"{algo}-{env}-{'+'.join(todo)}" + (f"-{args.label}" if args.label else "")
                           + ("-grid" if args.grid else ""))
    names = list(sweep_cmd.parse_grid(args.grid))
    t0 = time.monotonic()
    s = sweep_cmd.main(["--env", env, "--datasets", ",".join(todo), "--algo", algo, "--backend", args.backend,
                        "--data-dir", args.data_dir, "--seeds", str(args.seeds), "--steps", str(args.steps),
                        "--eval-every", str(args.eval_every), "--log-dir", log_dir, "--no-progress"]
                       + [a for spec in args.grid for a in ("--grid", spec)] + list(args.extra))
    return [{"env": env, "dataset": c["dataset"], "algo": algo,
             "label": grid_label(args.label, {k: c[k] for k in names}), "extra": list(args.extra),
             "seeds": args.seeds, "updates": args.steps, "vmapped_with": todo,
             "score": c.get("normalized_score_mean", float("nan")), "score_std": c.get("normalized_score_std", float("nan")),
             "q_s0": c.get("q_s0", float("nan")), "mc": c["mc_discounted_return"],
             "per_seed": c.get("per_seed", {}), "per_seed_curve": c.get("per_seed_curve"), "q_curve": c.get("q_curve"),
             "dataset_sha256": dataset_sha256(log_dir, c["dataset"]),
             "device": jax.devices()[0].device_kind,
             "seconds": time.monotonic() - t0}  # the whole program's, every dataset's row the same
            for c in s["configs"]]


def table(rows: list[dict], factor: float) -> str:
    """The results table (normalised score mean ± std, Q(s0, π(s0)), MC return) and the target checks."""
    lines = ["| env | dataset | algo | normalised score | last 3 evaluations | Q(s0,π(s0)) | MC return |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    lines += [f"| {r['env']} | {r['dataset']} | {_name(r)} | {r['score']:.1f} ± {r['score_std']:.1f} | {last_evals(r)} | "
              f"{r['q_s0']:.2f} | {r['mc']:.2f} |" for r in rows]
    lines += [""] + check_targets(rows, factor) + grid_lines(rows)
    return "\n".join(lines)


def grid_lines(rows: list[dict]) -> list[str]:
    """For each dataset's --grid settings of one algorithm (rows labelled like 'alpha cql_alpha=10'), each
    setting's score difference from the grid's smallest setting, at the last evaluation and over the last
    3, with the two-sided permutation test's p over the seeds (exact for 3 seeds a side: its smallest p is
    0.1). Rows without per-seed scores are left out."""
    groups: dict[tuple, list[tuple[tuple, dict]]] = {}
    for r in rows:
        words = r.get("label", "").split()
        values = [w for w in words if "=" in w]
        scores = (r.get("per_seed") or {}).get("normalized_score")
        if not values or not scores:
            continue
        try:
            setting = tuple(float(w.split("=", 1)[1]) for w in values)
        except ValueError:
            continue
        key = (r["env"], r["dataset"], r["algo"], " ".join(w for w in words if "=" not in w),
               tuple(w.split("=", 1)[0] for w in values))
        groups.setdefault(key, []).append((setting, r))
    lines = []
    # one grid comparison (algo, label, setting's name, reference's name) -> per dataset (its name, the
    # setting's per-seed scores, the reference's, the pair of last-3 means or None)
    pooled: dict[tuple, list] = {}
    for (env, dataset, algo, base, names), members in groups.items():
        if len(members) < 2:
            continue
        members.sort(key=lambda m: m[0])
        ref = members[0][1]
        ref_name = " ".join(w for w in ref["label"].split() if "=" in w)
        for _, r in members[1:]:
            name = " ".join(w for w in r["label"].split() if "=" in w)
            head = f"GRID {env}-{dataset} {_name({'algo': algo, 'label': base})}: {name} against {ref_name}: "
            if other_data(r, ref):
                lines.append(head + f"NO VERDICT, {other_data(r, ref)}")
                continue
            x, y = np.asarray(r["per_seed"]["normalized_score"]), np.asarray(ref["per_seed"]["normalized_score"])
            test = compare_seeds.permutation_test(x, y)
            line = head + f"{x.mean() - y.mean():+.1f} (p {test['p']:.2f}, {len(x)} and {len(y)} seeds)"
            a, b = _last_values(r, 3), _last_values(ref, 3)
            last3 = None
            if a is not None and b is not None:
                last = compare_seeds.permutation_test(a[0], b[0])
                line += (f"; over the last {min(a[1], b[1])} evaluations {a[0].mean() - b[0].mean():+.1f} "
                         f"(p {last['p']:.2f})")
                last3 = (a[0], b[0])
            lines.append(line + unverified(r, ref))
            pooled.setdefault((algo, base, name, ref_name), []).append(
                (f"{env}-{dataset}", x, y, last3))
    return lines + pooled_lines(pooled)


def pooled_lines(pooled: dict) -> list[str]:
    """One line per grid setting compared on two or more datasets: the mean over datasets of its score
    difference from the reference setting, on how many datasets it scored higher, and the stratified
    permutation test's p (seeds permuted within each dataset only); the same over the last 3 evaluations
    where every dataset's rows keep their curves."""
    lines = []
    for (algo, base, name, ref_name), sets in pooled.items():
        if len(sets) < 2:
            continue
        test = compare_seeds.stratified_permutation_test([(x, y) for _, x, y, _ in sets])
        higher = sum(x.mean() > y.mean() for _, x, y, _ in sets)
        line = (f"GRID over {len(sets)} datasets {_name({'algo': algo, 'label': base})}: {name} against {ref_name}: "
                f"mean {test['difference']:+.1f}, higher on {higher} of {len(sets)} (stratified p {test['p']:.2f})")
        if all(last3 is not None for *_, last3 in sets):
            last = compare_seeds.stratified_permutation_test([last3 for *_, last3 in sets])
            line += f"; over the last 3 evaluations mean {last['difference']:+.1f} (stratified p {last['p']:.2f})"
        lines.append(line + f" [{', '.join(d for d, *_ in sets)}]")
    return lines


def _last_values(row: dict, n: int):
    """(each seed's mean over its last min(n, evaluations) evaluations, that count), or None for a row
    without its per-seed curve."""
    curve = row.get("per_seed_curve") or {}
    metric = next((k for k in curve if k != "updates"), None)  # normalized_score (or return)
    if metric is None or not curve.get("updates"):
        return None
    k = min(n, len(curve["updates"]))
    return compare_seeds.seed_values(_name(row), curve, {}, metric, k)[0], k


def last_mean(row: dict, n: int = 3) -> float | None:
    """The mean over seeds of each seed's mean over its last `n` evaluations; None without a curve."""
    got = _last_values(row, n)
    return None if got is None else float(got[0].mean())


def last_q(row: dict, n: int = 3) -> tuple[float, float] | None:
    """(mean Q(s0, π(s0)), mean MC return) over the row's last min(n, evaluations) evaluations, from its
    `q_curve`; None for a row without one (BC, or a row written before the field existed)."""
    curve = row.get("q_curve") or {}
    if not curve.get("updates"):
        return None
    k = min(n, len(curve["updates"]))
    return float(sum(curve["q_s0"][-k:]) / k), float(sum(curve["mc_discounted_return"][-k:]) / k)


def q_excess(row: dict) -> tuple[float, float, int] | None:
    """(mean, standard error, seeds) of each seed's Q(s0, π(s0)) minus its MC return at the last
    evaluation, from the row's `per_seed` values: a Q above the return by less than about two standard
    errors is within what the seeds' spread (the 10-episode return estimate's noise included) explains.
    None with fewer than 2 seeds or without per-seed values."""
    ps = row.get("per_seed") or {}
    q, mc = ps.get("q_s0"), ps.get("mc_discounted_return")
    if not q or not mc or len(q) != len(mc) or len(q) < 2:
        return None
    d = np.asarray(q, np.float64) - np.asarray(mc, np.float64)
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(len(d))), len(d)


def last_evals(row: dict, n: int = 3) -> str:
    """Mean ± std over seeds of each seed's mean normalised score over its last `n` evaluations (one
    evaluation of one seed swings by tens of points); "" for a row without its curve."""
    got = _last_values(row, n)
    if got is None:
        return ""
    m, k = got
    return f"{m.mean():.1f} ± {m.std():.1f} (n={k})"


def merge(paths: list[str]) -> list[dict]:
    """The rows of several results files, sorted by (env, dataset, algo). A missing or empty file
    (a process cut before its entry finished) is skipped with a note; the same entry in two files
    is refused, since check_targets would silently keep only one of them."""
    rows, seen = [], {}
    for path in paths:
        try:
            got = read_json(path, None)
        except ValueError as e:  # json.JSONDecodeError: a file cut mid-write by hand (write_json is atomic)
            raise ValueError(f"{path}: not valid JSON ({e})") from None
        if not got:
            print(f"no finished entry in {path}: skipped")
            continue
        if not isinstance(got, list) or not all(isinstance(r, dict) and {"env", "dataset", "algo"} <= set(r)
                                                for r in got):
            raise ValueError(f"{path}: not a cql_quality results file (a list of rows with env, dataset and algo)")
        for r in got:
            k = _key(r)
            if k in seen:
                raise ValueError(f"entry {k} is in both {seen[k]} and {path}; merge one of them")
            seen[k] = path
            rows.append(r)
    return sorted(rows, key=_key)


if __name__ == "__main__":
    main()
