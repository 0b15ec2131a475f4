"""Preference-learning benchmarks (GPU): return vs query budget, teacher ablation, query selection.

    python -m experiments.bench.preference_bench --envs hopper halfcheetah walker2d --steps 1000000 --seeds 3

Every entry is one run of the compiled loop of `experiments/preferences.py` with its seeds vmapped:
- "true-reward": SAC on the environment's reward in the same loop and step budget (the baseline);
- budgets: oracle teacher, disagreement selection, `--budgets` queries (default 100, 500, 1000);
- teachers at the largest budget: stochastic, myopic, mistake, skip, equal (B-Pref presets), and
  "ai" (RLAIF: the queries are answered by a reward model that the same loop first trained on
  `--ai-labels` oracle labels; the row gives how often its answers agree with the oracle);
- selection at the largest budget: uniform and entropy (disagreement is the budget run).
Learned-reward entries also take `--reward-shift` (default: +1 on tasks that end only on failure,
`experiments.preferences.default_reward_shift`), `--reward-output`, `--reward-updates` and
`--feedback-span`; each combination is its own entry (the labels in the table name the settings
that differ from the old defaults). Finished entries are appended to `--results` as they complete
and skipped on a rerun. The table gives the final true return (mean ± std over seeds), its ratio
to the true-reward baseline, the reward model's held-out accuracy, queries used and wall-clock;
the target line checks ≥ 70% of the baseline with 1000 oracle queries on at least two
environments. Each entry records the wall
clock and env steps/s of the whole loop; for rows of at least 1M env steps the SPEED line checks
the speed target (1M steps with 1000 queries < 10 min) against the true-reward run's wall clock.
With `--vmap-ablations` an environment's synthetic teachers run as one program (teachers x seeds
vmapped, each run's TeacherParams in its carry), and its query selections as another (each run's
selection index in its carry), instead of one program each; the rows are the same entries, with
the wall clock and throughput of the shared program and `program` naming it.
"""
from __future__ import annotations

import argparse
import time
from types import SimpleNamespace

import jax
import numpy as np

from agents.preference import SELECTIONS, PreferenceHparams
from agents.sac import SACHparams
from experiments.compare_seeds import permutation_test
from experiments.preferences import (PrefLoopConfig, default_reward_shift, make_preference_rl, make_teacher,
                                     train_ai_labeller)
from rl_core import driver, sweep
from rl_core.logging import merge_results, process_age_s, read_json, write_json


def run_entries(env: str, kind: str, values: list, args, on_partial=None, startup_s: float | None = None) -> list[dict]:
    """Entries of one kind that differ only in traced values, vmapped together in one program (values
    x seeds runs): synthetic teachers (their TeacherParams ride in each run's carry), query selections
    (their index likewise), or one entry of any kind. One row per value; `on_partial(rows)` after
    every chunk. `startup_s`: the process's start-up before this entry's clock, kept in its rows (the
    first entry of a process only: a later one's process age holds the entries before it)."""
    if len(values) > 1 and not (kind == "selection" or kind == "teacher" and "ai" not in values):
        raise ValueError(f"only synthetic teachers or query selections vmap together in one program, not "
                         f"{kind}={values}")
    value = values[0]
    iterations = max(10, args.steps // args.num_envs // 10 * 10)  # ten whole chunks, so exactly this many run
    warmup = max(1, 5000 // args.num_envs)
    budget = value if kind == "budget" else max(args.budgets)
    rounds = -(-budget // args.queries_per_round)
    learned = kind != "true-reward"
    knobs = settings(env, args) if learned else {}
    span = knobs.get("feedback_span", 0.5)
    cfg = PrefLoopConfig(env=env, backend=args.backend, num_envs=args.num_envs, buffer_rows=iterations,
                         warmup_steps=warmup, updates_per_step=args.updates_per_step,
                         segment_length=args.segment_length, queries_per_round=min(args.queries_per_round, budget),
                         budget=budget, feedback_every=max(1, (int(iterations * span) - warmup) // rounds),
                         selection=value if kind == "selection" else "disagreement",
                         true_reward=kind == "true-reward", reward_updates=knobs.get("reward_updates", 50),
                         reward_output=knobs.get("reward_output", "tanh"))
    labeller, ai = None, None
    t0 = time.perf_counter()
    if kind == "teacher" and value == "ai":  # the labeller's own training run is part of this entry's wall-clock
        cfg = cfg._replace(teacher="ai")
        labeller, ai = train_ai_labeller(cfg, SimpleNamespace(ai_labels=args.ai_labels, seed=0, no_progress=True))
        teacher = None
    else:
        teacher = make_teacher(value if kind == "teacher" else "oracle")
    init, step, _, _ = make_preference_rl(cfg, teacher, labeller)
    n, seeds = len(values), args.seeds
    keys = jax.numpy.stack([jax.random.PRNGKey(i) for i in range(seeds)] * n)  # run j * seeds + i: value j, seed i
    rm_hp = PreferenceHparams(reward_shift=knobs.get("reward_shift", 0.0))

    def rows_of(run_history, partial):
        wall = time.perf_counter() - t0
        steps = int(run_history[-1]["iteration"]) * args.num_envs
        out = []
        for j, v in enumerate(values):
            def mean(r, k):
                return float(np.mean(np.asarray(r[k])[j * seeds:(j + 1) * seeds]))
            last, ret = run_history[-1], np.asarray(run_history[-1]["true_return"])[j * seeds:(j + 1) * seeds]
            out.append({"env": env, "kind": kind, "value": v, **{k: knobs.get(k) for k in KNOBS},
                        "seeds": seeds, "env_steps": steps,
                        "true_return_mean": float(ret.mean()), "true_return_std": float(ret.std()),
                        "true_return_per_seed": ret.tolist(),  # for a permutation test against the control
                        "true_return_curve": [mean(r, "true_return") for r in run_history],
                        "heldout_accuracy": mean(last, "heldout_accuracy"),
                        # the learned per-step reward against the true one on a buffer sample (as of the last
                        # feedback round) and the learned reward's episode return: where a run with an
                        # accurate ranking still trails the true-reward run, these say whether the reward's
                        # shape (its scale, a bounded output) or the RL is behind it
                        "reward_correlation": mean(last, "reward_correlation"),
                        "reward_correlation_curve": [mean(r, "reward_correlation") for r in run_history],
                        "learned_return_curve": [mean(r, "learned_return") for r in run_history],
                        "queries_used": mean(last, "queries_used_total"),
                        "labels_stored": mean(last, "labels_stored_total"), "wall_s": wall, "startup_s": startup_s,
                        "labeller_agreement": mean(last, "labeller_agreement"), "ai_labeller": ai,
                        # the whole program's throughput; `program` names the entries it ran together
                        "env_steps_per_s": steps * seeds * n / wall, "device": jax.devices()[0].device_kind,
                        "partial": partial, **({"program": f"{kind}={'+'.join(map(str, values))}"} if n > 1 else {})})
        return out

    if n > 1 and kind == "teacher":
        params = jax.tree.map(lambda *x: jax.numpy.stack([jax.numpy.asarray(y, jax.numpy.float32) for y in x]),
                              *[make_teacher(v) for v in values for _ in range(seeds)])
        carry = jax.jit(jax.vmap(lambda k, t: init(k, SACHparams(), rm_hp, teacher_params=t)))(keys, params)
    elif n > 1:
        index = jax.numpy.asarray([SELECTIONS.index(v) for v in values for _ in range(seeds)], jax.numpy.int32)
        carry = jax.jit(jax.vmap(lambda k, i: init(k, SACHparams(), rm_hp, selection=i)))(keys, index)
    else:
        carry = jax.jit(jax.vmap(lambda k: init(k, SACHparams(), rm_hp)))(keys)
    carry = sweep.share(carry)
    hook = None if on_partial is None else (lambda h, rh: on_partial(rows_of(rh, True)))
    res = driver.run(sweep.vmap_runs(step), carry, driver.DriverConfig(num_iterations=iterations,
                                                                chunk_size=max(1, iterations // 10), progress=False),
                     on_chunk=hook)
    return rows_of(res.run_history, False)


# settings of the learned-reward entries, with the values rows written before they existed had; the
# true-reward baseline has none of them (None), so it is one entry whatever they are
KNOBS = {"reward_shift": 0.0, "feedback_span": 0.5, "reward_output": "tanh", "reward_updates": 50}
SHORT = {"reward_shift": "shift", "feedback_span": "span", "reward_output": "output", "reward_updates": "rm-updates"}


def settings(env: str, args) -> dict:
    shift = default_reward_shift(env) if args.reward_shift is None else args.reward_shift
    return {"reward_shift": shift, "feedback_span": args.feedback_span, "reward_output": args.reward_output,
            "reward_updates": args.reward_updates}


def entry_key(r: dict) -> tuple:
    """What makes two rows the same run."""
    learned = r["kind"] != "true-reward"
    return (r["env"], r["kind"], r["value"]) + tuple(r.get(k, d) if learned else None for k, d in KNOBS.items())


def label(r: dict) -> str:
    """KIND=VALUE and the settings that differ from the defaults (a shift other than 0 is always shown)."""
    values = dict(zip(KNOBS, entry_key(r)[3:]))
    shown = [f"{SHORT[k]}={v:g}" if isinstance(v, float) else f"{SHORT[k]}={v}" for k, v in values.items()
             if v is not None and v != KNOBS[k]]
    return " ".join([f"{r['kind']}={r['value']}"] + shown)


def queries(r: dict) -> str:
    """Queries shown, and in brackets those answered where a teacher skipped some (older rows lack it)."""
    shown, kept = r["queries_used"], r.get("labels_stored")
    return f"{shown:.0f}" if kept is None or kept >= shown else f"{shown:.0f} ({kept:.0f} answered)"


CONTROLS = {"teacher": "oracle", "selection": "disagreement"}  # the budget entries' teacher and selection


def table(rows: list, top_budget: int) -> str:
    baselines = {r["env"]: r for r in rows if r["kind"] == "true-reward"}
    base = {env: r["true_return_mean"] for env, r in baselines.items()}
    # the control of an ablation program that ran one (teacher=oracle, selection=disagreement): same seeds, same program
    control = {(r["env"], r["program"]): r for r in rows
               if "program" in r and r["value"] == CONTROLS.get(r["kind"])}
    lines = ["| env | run | true return | vs true reward | vs the program's control (p) | held-out acc. "
             "| labels agree with oracle | queries | env steps | wall (s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        # a ratio of returns means "fraction of the baseline" only when the baseline return is positive; with
        # both rows' per-seed returns, the permutation test's p beside it (as against a program's control)
        ratio = vs_control(r, baselines[r["env"]]) if base.get(r["env"], 0.0) > 0 else "nan"
        lines.append(f"| {r['env']} | {label(r)}{' (partial: killed before the end)' if r.get('partial') else ''} "
                     f"| {r['true_return_mean']:.1f} ± {r['true_return_std']:.1f} | {ratio} "
                     f"| {vs_control(r, control.get((r['env'], r.get('program'))))} | {accuracies(r)} | {queries(r)} "
                     f"| {r['env_steps']} | {r['wall_s']:.0f} |")
    return "\n".join(lines + cards_line(rows) + speed_lines(rows) + ["", target_line(rows, base, top_budget)])


def cards_line(rows: list) -> list[str]:
    """Where a merged table's rows ran on more than one card: which rows ran where (returns compare
    across cards as learning outcomes; wall times do not). Nothing when every row names the same card."""
    by_card = {}
    for r in rows:
        if "device" in r:
            by_card.setdefault(r["device"], []).append(f"{r['env']} {label(r)}")
    if len(by_card) < 2:
        return []
    return ["", "Rows from " + str(len(by_card)) + " cards (wall times compare only within one): "
            + "; ".join(f"{card}: {', '.join(names)}" for card, names in sorted(by_card.items()))]


SPEED_STEPS, SPEED_QUERIES, SPEED_LIMIT_S = 1_000_000, 1000, 600.0  # issue #5: 1M env steps, 1000 queries, < 10 min


def speed_lines(rows: list) -> list[str]:
    """Issue #5's speed target (1M env steps with 1000 queries in under 10 minutes on one H100), for each
    finished learned-reward row of its own program (not a vmapped ablation's shared one) with at least 1M env
    steps a seed and 1000 queries: its recorded wall clock (compilation included; a process that shared the
    card records more; plus the process's start-up before the entry's clock where the row records it), the card, and the ratio to the true-reward run of the same environment, steps, seeds
    and card in the same results (the baseline: SAC alone in the same loop). Nothing when no row is that long."""
    long = [r for r in rows if not r.get("partial") and r["env_steps"] >= SPEED_STEPS]
    timed = [r for r in long if r["kind"] != "true-reward" and "program" not in r
             and r.get("queries_used", 0) >= SPEED_QUERIES]
    if not long:
        return []
    what = f"{SPEED_STEPS:,} env steps with {SPEED_QUERIES} queries in under {SPEED_LIMIT_S:.0f} s"
    if not timed:
        return ["", f"SPEED NOT CHECKED ({what}): no finished learned-reward row of its own program has that many "
                    "env steps and queries"]
    out = [""]
    for r in timed:
        card = r.get("device", "an unnamed card")
        base = [b for b in rows if b["kind"] == "true-reward" and not b.get("partial") and b["env"] == r["env"]
                and b["env_steps"] == r["env_steps"] and b.get("seeds") == r.get("seeds") and b.get("device") == card]
        vs = f"; {r['wall_s'] / base[0]['wall_s']:.2f}x the true-reward run's {base[0]['wall_s']:.0f} s" if base else ""
        h100 = "" if "H100" in card else " (the target names one H100)"
        startup = r.get("startup_s")  # the process's start-up before the entry's clock (rows since 2026-12-25)
        total = r["wall_s"] + (startup or 0.0)
        with_startup = (f" ({total:.0f} s with the process's {startup:.0f} s of start-up before the entry's clock)"
                        if startup is not None else "")
        out.append(f"SPEED {'PASS' if total < SPEED_LIMIT_S else 'FAIL'} ({what}) on {card}{h100}: "
                   f"{r['env']} {label(r)}, {r['env_steps']:,} env steps x {r.get('seeds', 1)} seed(s), "
                   f"{r['queries_used']:.0f} queries, {r['wall_s']:.0f} s{with_startup}{vs}")
    return out


def accuracies(r: dict) -> str:
    """Held-out accuracy and agreement with the oracle; the true-reward run has no reward model and asks no
    teacher, so both are empty."""
    if r["kind"] == "true-reward":
        return " | "
    return f"{r['heldout_accuracy']:.3f} | {r.get('labeller_agreement', float('nan')):.2f}"


def vs_control(r: dict, c: dict | None) -> str:
    """The ratio of a row's return to its program's control (or to the true-reward run), and the two-sided
    permutation test's p over the seeds where both rows kept their per-seed returns (rows written before they
    did: the ratio alone)."""
    if c is None or c["true_return_mean"] <= 0:
        return ""
    out = f"{r['true_return_mean'] / c['true_return_mean']:.2f}"
    if r is not c and "true_return_per_seed" in r and "true_return_per_seed" in c:
        test = permutation_test(np.asarray(r["true_return_per_seed"]), np.asarray(c["true_return_per_seed"]))
        out += f" (p {test['p']:.2f})"
    return out


def target_line(rows: list, base: dict, top_budget: int) -> str:
    """>= 70% of the true-reward return with the largest budget of oracle queries, on at least two
    environments. An environment counts only with a true-reward run of positive return (a ratio of negative
    returns says nothing) and a finished budget run at that budget; none such: not checked, rather than failed.
    With one such environment the target cannot pass: NOT CHECKED, saying how that environment did."""
    finished = [r for r in rows if r["kind"] == "budget" and r["value"] == top_budget and not r.get("partial")]
    checkable = sorted({r["env"] for r in finished if base.get(r["env"], 0.0) > 0})
    what = f">= 70% of the true-reward return with {top_budget} oracle queries"
    if not checkable:
        return (f"NOT CHECKED {what}: no environment has both a true-reward entry of positive return and a "
                f"finished budget={top_budget} entry")
    ratios = [(r, r["true_return_mean"] / base[r["env"]]) for r in finished if r["env"] in checkable]
    shown = ", ".join(f"{r['env']} ({label(r)}) {ratio:.2f} {'passes' if ratio >= 0.7 else 'fails'}"
                      for r, ratio in ratios)
    envs_hit = {r["env"] for r, ratio in ratios if ratio >= 0.7}
    if len(checkable) < 2:
        return f"NOT CHECKED {what} on two environments: only {checkable[0]} has both entries; {shown}"
    return (f"{'PASS' if len(envs_hit) >= 2 else 'FAIL'} {what} on {len(envs_hit)} environment(s) of "
            f"{len(checkable)} checked: {shown}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="+", default=["hopper", "halfcheetah", "walker2d"])
    p.add_argument("--backend", default="mjx")
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--num-envs", type=int, default=32)
    p.add_argument("--updates-per-step", type=int, default=8)
    p.add_argument("--segment-length", type=int, default=25,
                   help="hopper/walker2d episodes under early policies are short: longer windows are often invalid")
    p.add_argument("--queries-per-round", type=int, default=50)
    p.add_argument("--budgets", type=int, nargs="+", default=[100, 500, 1000])
    p.add_argument("--teachers", nargs="+", default=["stochastic", "myopic", "mistake", "skip", "equal", "ai"])
    p.add_argument("--vmap-ablations", action="store_true",
                   help="run an environment's synthetic teachers (all of --teachers but 'ai') as one program, "
                        "teachers x seeds vmapped, and its --selections as another, instead of one program each "
                        "(the rows are the same entries)")
    p.add_argument("--ai-labels", type=int, default=5000, help="oracle labels the 'ai' teacher's labeller learns from")
    p.add_argument("--selections", nargs="+", default=["uniform", "entropy"])
    p.add_argument("--reward-shift", type=float, default=None,
                   help="PreferenceHparams.reward_shift of every learned-reward entry; default: "
                        "experiments.preferences.default_reward_shift (1 on hopper and walker2d, 0 on halfcheetah)")
    p.add_argument("--reward-output", default="tanh", choices=("tanh", "linear"),
                   help="the reward model's per-step output: tanh-bounded (PEBBLE) or unbounded")
    p.add_argument("--reward-updates", type=int, default=50, help="reward-model minibatch updates per round")
    p.add_argument("--feedback-span", type=float, default=0.5,
                   help="the budget's feedback rounds are spread over this fraction of the run")
    p.add_argument("--results", default="runs/preference_bench/results.json")
    p.add_argument("--only", nargs="+", metavar="KIND=VALUE",
                   help="run only these entries, e.g. true-reward budget=1000 teacher=mistake (one process each "
                        "can then share a GPU; merge their results files with --merge); teacher=oracle and "
                        "selection=disagreement (the budget entries' settings) are entries too, so with "
                        "--vmap-ablations the ablation's program holds its own control")
    p.add_argument("--merge", nargs="+", metavar="RESULTS_JSON",
                   help="train nothing: merge these results files into --results and print the table")
    args = p.parse_args(argv)
    if not 0.0 < args.feedback_span <= 1.0:
        p.error(f"--feedback-span must lie in (0, 1], got {args.feedback_span}")
    if args.merge:
        found, complete = [], {}
        for f in args.merge:
            for r in read_json(f):
                if not r.get("partial"):  # finished rows of one entry must be of one budget: one is kept
                    f0, r0 = complete.setdefault(entry_key(r), (f, r))
                    for k in ("env_steps", "seeds"):
                        if r0.get(k) != r.get(k):
                            raise ValueError(f"--merge: the finished entry {r['env']} {label(r)} has {k}={r0.get(k)} "
                                             f"in {f0} and {k}={r.get(k)} in {f}; the merge keeps one row per entry, "
                                             "so merge rows of one budget at a time")
                found.append((entry_key(r), r))
        rows = list(merge_results(found).values())
        write_json(args.results, rows)
        print(table(rows, max(args.budgets)))
        return rows
    rows = read_json(args.results, [])
    # the budget entries' teacher (oracle) and selection (disagreement) are also teacher and selection
    # entries when --only names them, so an ablation program can hold its own control
    teachers, selections = list(args.teachers), list(args.selections)
    for kind, values in (("teacher", teachers), ("selection", selections)):
        if f"{kind}={CONTROLS[kind]}" in (args.only or []) and CONTROLS[kind] not in values:
            values.insert(0, CONTROLS[kind])
    plan = [(e, "true-reward", "sac") for e in args.envs] + [(e, "budget", b) for e in args.envs for b in args.budgets] \
        + [(e, "teacher", t) for e in args.envs for t in teachers] \
        + [(e, "selection", s) for e in args.envs for s in selections]
    if args.only:
        wanted = {tuple(o.split("=", 1)) if "=" in o else (o, "sac") for o in args.only}
        unknown = wanted - {(k, str(v)) for _, k, v in plan}
        if unknown:
            p.error(f"--only: no such entry {sorted(unknown)}; entries are KIND=VALUE from the plan "
                    f"(true-reward, budget=<--budgets>, teacher=<--teachers>, selection=<--selections>)")
        plan = [e for e in plan if (e[1], str(e[2])) in wanted]
    def finished(env, kind, value):
        learned = kind != "true-reward"
        key = entry_key({"env": env, "kind": kind, "value": value, **(settings(env, args) if learned else {})})
        return any(entry_key(r) == key and not r.get("partial") for r in rows)

    # jobs: (env, kind, values, together), one program each; with --vmap-ablations an environment's
    # synthetic teachers are one job, vmapped together, and its selections another
    jobs = []
    for env, kind, value in plan:
        if finished(env, kind, value):
            continue
        together = args.vmap_ablations and (kind == "teacher" and value != "ai" or kind == "selection")
        if together and jobs and jobs[-1][0] == env and jobs[-1][1] == kind and jobs[-1][3]:
            jobs[-1][2].append(value)
        else:
            jobs.append((env, kind, [value], together))
    for i, (env, kind, values, _) in enumerate(jobs):
        def save(new):
            keys = {entry_key(r) for r in new}
            rows[:] = [r for r in rows if entry_key(r) not in keys] + list(new)
            write_json(args.results, rows)

        def save_partial(new):
            save(new)
            for row in new:
                corr = "" if kind == "true-reward" else f", reward correlation {row['reward_correlation']:.2f}"
                print(f"  {env} {kind}={row['value']}: {row['env_steps']} steps, true return "
                      f"{row['true_return_mean']:.1f}{corr}, {row['wall_s']:.0f}s", flush=True)

        new = run_entries(env, kind, values, args, on_partial=save_partial,
                          startup_s=process_age_s() if i == 0 else None)
        save(new)
        for row in new:
            print(f"[{row['device']}] {env} {kind}={row['value']}: true return {row['true_return_mean']:.1f} ± "
                  f"{row['true_return_std']:.1f}, {row['wall_s']:.0f}s", flush=True)
    print(table(rows, max(args.budgets)))
    return rows


if __name__ == "__main__":
    main()
