"""The goal-example experiment: does an adversarial, balanced, regularised classifier avoid being fooled?

    python -m experiments.goal_compare --task reacher --seeds 4 --steps 2000000 --num-envs 1024

Runs, on one task and with the same environment-step budget, seeds vmapped in one program each:
1. oracle: SAC on the environment's true reward;
2. naive: the classifier trained once (success examples vs initial states), then frozen;
3. adversarial: policy states join the negatives, retrained every K iterations;
4. adversarial without 50/50 balancing;
5. adversarial without regularisation (no weight decay, mixup, label smoothing, gradient penalty);
6. adversarial + active queries (VICE-RAQ);
and, on request, `adversarial-logit`: the adversarial classifier with the logit as SAC's reward
instead of log D (not run by default).
Writes <out>/<task>-results.json (per-chunk mean and std over seeds of the true success rate and
the classifier reward, plus wall-clock), a PNG plot of both curves, and a markdown table, and
checks the issue's targets: adversarial >= 80% of the oracle's final success rate, the naive
run's classifier reward rising while its true success stays below the adversarial run's, and the
speed target (the adversarial run's success first >= 0.8 within 300 s of its start, compilation
included; with several seeds in one program that wall clock is an upper bound on one seed's). When the
oracle was cut short by a time limit, a longer row is taken at the oracle's last step (the same
budget); a row cut before the oracle's end keeps its own final value, and the line says where the
oracle was then. The naive check takes both runs at the shorter one's last step. Rows logged at
different steps get NO VERDICT (and swept rows no ratio).
Finished variants are kept in the JSON and skipped on a rerun, so the comparison can be spread over
several calls. Each variant's program checkpoints under `--checkpoint-dir` (default `<out>/runs`; at
the end, and every `--checkpoint-minutes`), so a rerun after a kill resumes a cut row from its newest
checkpoint, to the row an uninterrupted run gives. The "final" numbers are the means over the last
`--final-chunks` chunks.

Two success measures, both from the task's true predicate (which the learner never sees):
- `true_success_rate`: the fraction of training steps inside the goal radius, under the stochastic
  training policy (exploration noise included);
- `eval/success_rate` (and `eval/final_success`, the fraction of episodes that end inside it): the
  deterministic policy over one full episode in `--eval-envs` fresh environments after every chunk
  (`goal_classifier.make_goal_eval_fn`; the same episodes for every run). The targets use it when
  both rows have it; rows from older result files fall back to the training-time measure.

`--sweep NAME=V1,V2,...` (a classifier hyperparameter, repeatable: the grid of all) runs each listed
variant once per setting, every (setting, seed) pair vmapped in one program, and names the rows
`variant[NAME=V]`. One value overrides the default for every variant. The oracle, which never uses
its classifier, runs once. The targets are checked on the plain `adversarial` row only; swept
adversarial rows (and adversarial-logit) get an informational ratio to the oracle.

A finished row in `--out` is reused, not rerun. The loop settings that are not classifier
hyperparameters (`--negative-window`, `--classifier-steps`, `--classifier-dropout`, ...) are
recorded with each row but do not name it, so a rerun into the same `--out` with another of them,
or with other seeds or env steps, is refused: give each such setting its own `--out`.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import time

import jax
import numpy as np

from agents.goal_classifier import ClassifierHparams
from agents.sac import SACHparams
from experiments.compare_seeds import permutation_test
from experiments.goal_classifier import (MIXED, GoalConfig, goal_variant, ignore_arg, make_goal_eval_fn, make_goal_rl,
                                         query_rounds, query_schedule_end, unregularised)
from rl_core import driver, sweep
from rl_core.logging import merge_results, process_age_s, read_json, save_figure, write_json, write_text

VARIANTS = {
    "oracle": dict(mode="oracle", action_cost=0.0),  # its environment reward has its own control cost
    "naive": dict(mode="naive"),
    "adversarial": dict(mode="adversarial"),
    "no-balance": dict(mode="adversarial", balanced=False),
    "no-regularisation": dict(mode="adversarial", regularise=False),
    "raq": dict(mode="raq"),
    "adversarial-logit": dict(mode="adversarial", classifier_reward="logit"),
}
DEFAULT_VARIANTS = ("oracle", "naive", "adversarial", "no-balance", "no-regularisation", "raq")  # the six


# env_reward: the environment's own (dense) reward per training step, which only the oracle optimises: it
# shows whether a run is getting closer while its success is still 0 (absent from older files)
CURVES = ("true_success_rate", "classifier_reward", "policy_state_accuracy", "heldout_positive_accuracy",
          "positive_fraction", "env_reward", "action_sq", "eval/success_rate",
          "eval/final_success")  # eval/*: not with --eval-envs 0; action_sq: sum of squared actions, absent from older files


def _row(name: str, config: GoalConfig, seeds: int, run_history: list, wall: float, chunk_wall: list[float],
         traces: int, partial: bool, runs_in_program: int | None = None) -> dict:
    """One variant's (or swept setting's) row; `env_steps_per_s` is the whole program's throughput.

    `chunk_wall`: seconds from the start (set-up and compilation included) to the end of each chunk's
    host work (its evaluation included), as `wall_s_after_chunk`. Files from before the forty-eighth
    session have `elapsed_s` instead, computed from the chunks' compute throughput alone, which
    counted every chunk's evaluation time as set-up before the first chunk."""
    runs_in_program = runs_in_program or seeds
    # per_run: each seed's value at every chunk, so the final number can be a mean ± std over seeds
    curves = {k: {"mean": [float(np.mean(r[k])) for r in run_history],
                  "std": [float(np.std(r[k])) for r in run_history],
                  "per_run": [np.ravel(r[k]).astype(float).tolist() for r in run_history]}
              for k in CURVES if k in run_history[-1]}
    steps = [int(r["iteration"]) * config.num_envs for r in run_history]
    return {"variant": name, "task": config.task, "seeds": seeds, "num_envs": config.num_envs, "env_steps": steps,
            "curves": curves, "wall_s_incl_compile": wall, "wall_s_after_chunk": [None if t is None else float(t) for t in chunk_wall],
            "env_steps_per_s": steps[-1] * runs_in_program / wall, "runs_in_program": runs_in_program,
            "queries_used": float(np.mean(run_history[-1]["queries_used_total"])),
            # of those, how many the true predicate called successes (each became a positive example)
            **({"queried_successes": float(np.mean(run_history[-1]["positives_total"])) - config.num_success_examples}
               if "positives_total" in run_history[-1] else {}),
            "device": jax.devices()[0].device_kind, "traces": traces, "partial": partial,
            "classifier_reward": config.classifier_reward, "negative_window": config.negative_window,
            "classifier_every": config.classifier_every, "classifier_steps": config.classifier_steps,
            "classifier_dropout": config.classifier_dropout, "updates_per_step": config.updates_per_step,
            "goal_config": config_record(config)}


def config_record(config: GoalConfig) -> dict:
    """Every field of the loop's configuration, as JSON writes it (tuples become lists)."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in config._asdict().items()}


def recorded_config(row: dict) -> dict:
    """A row's `goal_config`, a field added to GoalConfig after the row was written at its default
    (the run had it at that value then)."""
    return {**config_record(GoalConfig()), **row.get("goal_config", {})}


def variant_config(name: str, base: GoalConfig) -> tuple[GoalConfig, bool]:
    """The loop configuration of variant `name` on `base`, and whether its classifier is regularised."""
    spec = dict(VARIANTS[name])
    regularise = spec.pop("regularise", True)
    config = base._replace(**spec)
    if not regularise:  # no regulariser at all, dropout included
        config, _ = unregularised(config)
    return config, regularise


# what rows written before `goal_config` was recorded can be checked on
RECORDED = ("task", "num_envs", "updates_per_step", "classifier_reward", "negative_window",
            "classifier_every", "classifier_steps", "classifier_dropout")


def check_finished_row(path: str, name: str, row: dict, config: GoalConfig, seeds: int, iterations: int,
                       eval_envs: int | None = None):
    """A finished row in `path` is reused only if it was run with this command's settings: every
    field of the loop's configuration (`goal_config`), the seed count, the env-step budget and the
    evaluation's size. A recorded configuration that lacks a newer field is taken to have run at
    that field's default; rows from before `goal_config` are checked on `RECORDED` only."""
    def refuse(what, was, asked):
        raise ValueError(f"{path}: the finished row {name!r} was run with {what}={was!r}, and this command asks "
                         f"for {asked!r}; give this run its own --out (finished rows in --out are reused, not rerun)")
    if row.get("env_steps") and row["env_steps"][-1] != iterations * config.num_envs:
        raise ValueError(f"{path}: the finished row {name!r} ran {row['env_steps'][-1]} env steps, and this command "
                         f"asks for {iterations * config.num_envs}; give this run its own --out")
    if "seeds" in row and row["seeds"] != seeds:
        refuse("seeds", row["seeds"], seeds)
    if eval_envs is not None and "eval_envs" in row and row["eval_envs"] != eval_envs:
        refuse("eval_envs", row["eval_envs"], eval_envs)
    if "goal_config" in row:
        want = config_record(config)
        was = recorded_config(row)
        for k in sorted(set(want) | set(was)):
            if was.get(k) != want.get(k):
                refuse(k, was.get(k), want.get(k))
        return
    for k in RECORDED:
        if k in row and hasattr(config, k) and row[k] != getattr(config, k):
            refuse(k, row[k], getattr(config, k))


def check_same_setting(name: str, new: tuple, kept: tuple) -> None:
    """Two finished rows of one name from the files being merged must share their settings (the loop's
    configuration, seeds, env steps, evaluation size): the merge keeps one row per name, so rows of
    other settings (another --classifier-ignore, --action-cost, ...) would otherwise be dropped unseen."""
    (f_new, a), (f_kept, b) = new, kept
    was, now = recorded_config(b), recorded_config(a)
    fields = [(k, was.get(k), now.get(k)) for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k)]
    fields += [(k, b.get(k), a.get(k)) for k in ("seeds", "eval_envs") if b.get(k) != a.get(k)]
    if b.get("env_steps", [None])[-1] != a.get("env_steps", [None])[-1]:
        fields.append(("env_steps", b.get("env_steps", [None])[-1], a.get("env_steps", [None])[-1]))
    if fields:
        k, x, y = fields[0]
        raise ValueError(f"--merge: the finished row {name!r} has {k}={x!r} in {f_kept} and {k}={y!r} in {f_new}; "
                         "the merge keeps one row per name, so merge rows of one setting at a time (into their own "
                         "--out)")


def row_name(name: str, setting: dict) -> str:
    """`adversarial` or, for a swept setting, `adversarial[grad_penalty=0.0001]`."""
    return name if not setting else f"{name}[{','.join(f'{k}={v:g}' for k, v in setting.items())}]"


def parse_sweep(specs: list[str]) -> list[dict]:
    """["grad_penalty=0,1e-4", "mixup_alpha=0.2"] -> the grid of classifier settings; [] -> [{}]."""
    fields = set(ClassifierHparams.__dataclass_fields__)
    values = {}
    for spec in specs:
        name, sep, vals = spec.partition("=")
        if not sep or not vals:
            raise ValueError(f"--sweep wants NAME=V1,V2,..., got {spec!r}")
        if name not in fields:
            raise ValueError(f"--sweep: {name!r} is not a classifier hyperparameter; choose from {sorted(fields)}")
        try:
            values[name] = [float(v) for v in vals.split(",")]
        except ValueError:
            raise ValueError(f"--sweep {name}: values must be numbers, got {vals!r}") from None
    return sweep.grid(**values) if values else [{}]


def program_config(configs: list[GoalConfig]) -> GoalConfig:
    """The "mixed" loop configuration that runs variants of these configurations in one program: they
    may differ only in what each run's GoalVariant carries (mode, balancing) and in the oracle's action
    cost (it learns from the environment's reward, never from the classifier's). Else a ValueError
    names the field (e.g. adversarial-logit's classifier_reward: it needs its own program)."""
    cost = next((c.action_cost for c in configs if c.mode != "oracle"), configs[0].action_cost)
    program = configs[0]._replace(mode=MIXED, balanced=True, action_cost=cost)
    for c in configs:
        other = c._replace(mode=MIXED, balanced=True, action_cost=cost if c.mode == "oracle" else c.action_cost)
        for k in GoalConfig._fields:
            if getattr(other, k) != getattr(program, k):
                raise ValueError(f"variants of one program must share {k}: {getattr(program, k)!r} against "
                                 f"{getattr(other, k)!r} (mode {c.mode!r})")
    return program


def group_variants(names: list[str], base: GoalConfig) -> list[list[str]]:
    """The variants in as few programs as `program_config` allows, in the given order (a variant
    joins the first program it can share)."""
    jobs: list[list[str]] = []
    for name in names:
        for job in jobs:
            try:
                program_config([variant_config(n, base)[0] for n in job + [name]])
            except ValueError:
                continue
            job.append(name)
            break
        else:
            jobs.append([name])
    return jobs


def build_program(names: list[str], base: GoalConfig, seeds: int, settings: list[dict] | None = None,
                  seed0: int = 0):
    """One program of these variants (a mixed one for several) x classifier `settings` x seeds:
    (its loop configuration, its run groups [(variant, setting, the variant's configuration, its
    classifier hparams)] in run order, start() -> the vmapped initial carry (`sweep.share`d), and the
    loop's step)."""
    settings = settings or [{}]
    groups = []
    for n in names:
        config_n, regularise = variant_config(n, base)
        base_hp = ClassifierHparams() if regularise else unregularised(config_n)[1]
        for s in ([{}] if len(names) > 1 and VARIANTS[n]["mode"] == "oracle" else settings):
            groups.append((n, s, config_n, dataclasses.replace(base_hp, **s)))  # a swept weight overrides the zero
    hps = [g[3] for g in groups]
    clf_hp, keys, _ = sweep.batch(hps[0], [dataclasses.asdict(h) for h in hps], seeds, seed_offset=seed0)
    config = groups[0][2] if len(names) == 1 else program_config([g[2] for g in groups])
    init, step, _, _ = make_goal_rl(config)

    def start():
        if len(names) == 1:
            return sweep.share(jax.jit(jax.vmap(init, in_axes=(0, None, 0)))(keys, SACHparams(), clf_hp))
        variants = jax.tree.map(lambda *x: jax.numpy.stack(x),  # dtypes kept (hparams.stack casts to float32)
                                *[goal_variant(c.mode, c.balanced) for _, _, c, _ in groups for _ in range(seeds)])
        return sweep.share(jax.jit(jax.vmap(lambda k, h, v: init(k, SACHparams(), h, variant=v)))(keys, clf_hp,
                                                                                                   variants))
    return config, groups, start, step


def run_variant(name, base: GoalConfig, seeds: int, iterations: int, chunk: int, seed0: int = 0,
                on_partial=None, settings: list[dict] | None = None, eval_envs: int = 16,
                log_dir: str | None = None, checkpoint_every_s: float | None = None,
                earlier: dict | None = None) -> dict:
    """One variant, its seeds (and classifier `settings`, overrides of ClassifierHparams) vmapped in
    one program; or, with `name` a list of variants, all of them in one "mixed" program
    (`program_config`), each run's mode and balancing in its carry, their rows named `program` (the
    oracle, whose classifier is unused, runs once, not per setting). Returns {row_name: row}. `on_partial(rows)` gets the curves so far after every
    chunk (each row marked `"partial": True`), so a killed run still leaves its finished chunks
    behind. A partial row's `"traces"` is -1: the compile count is known only once the run ends.
    After every chunk each run's deterministic policy plays one episode in `eval_envs` fresh
    environments (0: no evaluation); wall-clock and throughput include that time.

    With `log_dir` the program checkpoints there (at the end, and after any chunk that ends
    `checkpoint_every_s` after the last save), and a call that finds a checkpoint resumes from it to the
    rows an uninterrupted run gives (its curves come from the driver's logs), provided the run's settings
    match what the checkpoint's run recorded. `earlier`: the killed process's partial rows ({row_name: row}),
    whose `wall_s_after_chunk` the resumed rows continue (a chunk whose time it lacks gets None); a resumed
    row records `resumed_at_env_steps`, and its wall times add both processes' up to the checkpoint."""
    names = [name] if isinstance(name, str) else list(name)
    config, groups, start, step = build_program(names, base, seeds, settings, seed0)
    hps = [g[3] for g in groups]
    startup_s = process_age_s()  # before the clock: interpreter, imports, tasks and success examples
    t0 = time.perf_counter()
    carry = start()

    chunk_wall = []  # measured when each chunk's host work (its evaluation included) is done
    # a resumed run: the chunks before its checkpoint, and the killed process's time up to there
    resumed = {"chunks": None, "offset": 0.0}
    earlier_wall = next(iter((earlier or {}).values()), {}).get("wall_s_after_chunk", [])

    def continue_walls(done_before):
        if resumed["chunks"] is None:
            resumed["chunks"] = done_before
            chunk_wall.extend(earlier_wall[i] if i < len(earlier_wall) else None for i in range(done_before))
            resumed["offset"] = (chunk_wall[-1] or 0.0) if done_before else 0.0

    def rows_of(run_history, traces, partial):
        # a checkpoint without the per-run values logged before it
        if not run_history or run_history[0]["iteration"] != chunk:
            raise ValueError(f"{log_dir}: the per-run values of the chunks before the checkpoint "
                             f"({driver.RUN_HISTORY_FILE}) are missing, so the resumed rows would lack their first "
                             "chunks; move the folder away to rerun this variant from the start")
        out = {}
        for i, (n, s, config_n, hp) in enumerate(groups):  # group-major: group i holds runs [i*seeds, (i+1)*seeds)
            part = [{k: (np.asarray(v)[i * seeds:(i + 1) * seeds] if np.ndim(v) else v) for k, v in r.items()}
                    for r in run_history]
            row = _row(n, config_n, seeds, part, resumed["offset"] + time.perf_counter() - t0,
                       chunk_wall[:len(part)], traces, partial, len(groups) * seeds)
            row["classifier_hparams"] = dataclasses.asdict(hp)
            row["eval_envs"] = eval_envs
            row["startup_s"] = startup_s  # this process's (a resumed row's walls hold the killed one's too)
            if len(names) > 1:
                row["program"] = "+".join(names)
            if resumed["chunks"]:
                row["resumed_at_env_steps"] = row["env_steps"][resumed["chunks"] - 1]
            out[row_name(n, s)] = row
        return out

    eval_fn = make_goal_eval_fn(config, eval_envs, vmapped=True)

    def hook(history, run_history):
        continue_walls(len(run_history) - 1)
        chunk_wall.append(resumed["offset"] + time.perf_counter() - t0)
        if on_partial is not None:
            on_partial(rows_of(run_history, -1, True))

    run_settings = {"goal_config": config_record(config), "seeds": seeds, "seed0": seed0, "iterations": iterations,
                    "chunk": chunk, "eval_envs": eval_envs, "classifier_hparams": [dataclasses.asdict(h) for h in hps],
                    **({"variants": names} if len(names) > 1 else {})}
    res = driver.run(sweep.vmap_runs(step), carry, driver.DriverConfig(
        num_iterations=iterations, chunk_size=chunk, progress=False, eval_every_chunks=int(eval_fn is not None),
        log_dir=log_dir, resume=log_dir is not None, tensorboard=False, checkpoint_every_s=checkpoint_every_s,
        settings=run_settings), eval_fn=eval_fn, on_chunk=hook)
    runs = res.run_history or []
    continue_walls(len(runs))  # resumed after the run had ended: no chunk ran
    return rows_of(runs, res.trace_count, False)


def final(row: dict, key: str, chunks: int, end: int | None = None) -> tuple[float, float]:
    """Mean and spread over seeds of the last `chunks` chunks (of the first `end` chunks, when
    given): each seed's mean over those chunks, then mean ± std across seeds. Rows written before
    `per_run` existed give the mean of the per-chunk stds instead (which is larger when a seed's
    value moves between chunks)."""
    c = row["curves"][key]
    end = len(c["mean"]) if end is None else end
    seeds = per_seed(row, key, chunks, end)
    if seeds is not None:
        return float(seeds.mean()), float(seeds.std())
    start = max(end - chunks, 0)
    return float(np.mean(c["mean"][start:end])), float(np.mean(c["std"][start:end]))


def per_seed(row: dict, key: str, chunks: int, end: int | None = None) -> np.ndarray | None:
    """Each seed's mean over the last `chunks` chunks (of the first `end`), or None for rows written
    before `per_run` existed."""
    c = row["curves"][key]
    if "per_run" not in c:
        return None
    end = len(c["per_run"]) if end is None else end
    return np.mean(np.asarray(c["per_run"][max(end - chunks, 0):end], float), axis=0)


def p_against(row: dict, reference: dict, key: str, chunks: int) -> str:
    """The two-sided permutation test of the row's seeds against the reference row's over the same last
    chunks, as " (p 0.10)", when both kept their seeds' values at the same env steps; else "" (older
    rows, other budgets, or the reference itself)."""
    if row is reference or key not in row["curves"] or key not in reference["curves"] \
            or list(row["env_steps"]) != list(reference["env_steps"]):
        return ""
    x, y = per_seed(row, key, chunks), per_seed(reference, key, chunks)
    if x is None or y is None:
        return ""
    return f" (p {permutation_test(x, y)['p']:.2f})"


EVAL = "eval/success_rate"


def success_key(*rows: dict) -> str:
    """The deterministic evaluation's success when every row has it, else the training-time one."""
    return EVAL if all(EVAL in r["curves"] for r in rows) else "true_success_rate"


def common_budget(a: dict, b: dict) -> int | None:
    """How many chunks two rows share (the shorter one's length) when both were logged at the same env
    steps up to there, else None: they cannot be compared at one budget."""
    m = min(len(a["env_steps"]), len(b["env_steps"]))
    return m if list(a["env_steps"][:m]) == list(b["env_steps"][:m]) else None


def cut_short(row: dict, oracle: dict, key: str, chunks: int) -> str:
    """For a row that stopped before the oracle's last chunk (a run killed by a time limit), where it
    stopped and the oracle's value there, since the comparison above is with the oracle's final one."""
    n = len(row["env_steps"])
    if n >= len(oracle["env_steps"]):
        return ""
    return (f"; the run stopped at {row['env_steps'][-1]} of {oracle['env_steps'][-1]} env steps, "
            f"where the oracle had {final(oracle, key, chunks, end=n)[0]:.3f}")


def against_oracle(row: dict, oracle: dict, key: str, chunks: int) -> tuple[float, str, bool]:
    """The row's success to set against the oracle's final one, what the line should say about budgets,
    and whether the two could be set at one budget (else no verdict).

    A row cut before the oracle's end keeps its own final value (the stricter test) and `cut_short`
    says where the oracle was then. An oracle cut before the row's end sets the budget: the row is
    taken at the oracle's last step when both were logged at the same steps, else the line says that
    the budgets differ."""
    n, m = len(row["env_steps"]), len(oracle["env_steps"])
    if n <= m:
        return final(row, key, chunks)[0], cut_short(row, oracle, key, chunks), True
    ended = final(row, key, chunks)[0]
    if list(row["env_steps"][:m]) == list(oracle["env_steps"]):
        return final(row, key, chunks, end=m)[0], (
            f"; the oracle stopped at {oracle['env_steps'][-1]} of {row['env_steps'][-1]} env steps, so this run is "
            f"taken there too (it ended at {ended:.3f})"), True
    return ended, (f"; not the same budget: the oracle stopped at {oracle['env_steps'][-1]} env steps, this run at "
                   f"{row['env_steps'][-1]}"), False


SOLVED_SUCCESS, SOLVED_SECONDS = 0.8, 300.0  # the speed target: >= 80% success within 5 min, compile included


def solved_in_time(row: dict) -> str:
    """The speed target's line for one row: the first chunk whose success (mean over seeds) reaches
    SOLVED_SUCCESS, and the wall clock from the start to the end of that chunk, or the best chunk when
    none does. The wall clock is the whole program's, so with several seeds vmapped in it the time
    is an upper bound on one seed's. It counts from the process's start where the row records its
    start-up before the loop's clock (`startup_s`, since the sixty-ninth session), else from the
    loop's clock (compilation included, the start-up not)."""
    k = success_key(row)
    success = row["curves"][k]["mean"]
    startup = row.get("startup_s")
    walls = [None if t is None else t + (startup or 0.0) for t in row.get("wall_s_after_chunk") or []]
    where = (f"({row['seeds']} seed(s) in one program, {row.get('num_envs', '?')} envs, "
             f"{row.get('device', 'unknown device')}"
             + (f"; the times include the process's {startup:.0f} s of start-up before the loop's clock"
                if startup is not None else "") + f") [{k}]")
    timed = len(walls) == len(success) and all(t is not None for t in walls)
    first = next((i for i, v in enumerate(success) if v >= SOLVED_SUCCESS), None)
    if first is None:
        best = int(np.argmax(success))
        at = (lambda i: f", {walls[i]:.0f} s") if timed else (lambda i: "")
        return (f"FAIL solved in {SOLVED_SECONDS:.0f} s: adversarial success never reached {SOLVED_SUCCESS:.2f} in "
                f"{row['env_steps'][-1]} env steps{at(-1)}; best chunk {success[best]:.3f} at "
                f"{row['env_steps'][best]} env steps{at(best)} {where}")
    if not timed:
        return (f"NO VERDICT solved in {SOLVED_SECONDS:.0f} s: success {success[first]:.3f} >= {SOLVED_SUCCESS:.2f} "
                f"first at {row['env_steps'][first]} env steps, but this row has no wall clock for every chunk (files "
                f"before the forty-eighth session, or a resumed run that lacks some) {where}")
    ok = walls[first] <= SOLVED_SECONDS
    return (f"{'PASS' if ok else 'FAIL'} solved in {SOLVED_SECONDS:.0f} s: adversarial success {success[first]:.3f} "
            f">= {SOLVED_SUCCESS:.2f} first at {row['env_steps'][first]} env steps, {walls[first]:.0f} s from the "
            f"start, compilation included {where}")


def check_targets(rows: dict, chunks: int) -> list[str]:
    lines = []
    if "oracle" in rows and "adversarial" in rows:
        k = success_key(rows["oracle"], rows["adversarial"])
        o = final(rows["oracle"], k, chunks)[0]
        a, budget, matched = against_oracle(rows["adversarial"], rows["oracle"], k, chunks)
        verdict = ("INCONCLUSIVE (the oracle itself did not learn)" if o < 0.1
                   else "NO VERDICT (not the same budget)" if not matched
                   else "PASS" if a >= 0.8 * o else "FAIL")
        lines.append(f"{verdict} adversarial success {a:.3f} >= 0.8 x oracle {o:.3f} (= {0.8 * o:.3f}) [{k}]"
                     + budget)
    if "naive" in rows and "adversarial" in rows:
        naive, adv = rows["naive"], rows["adversarial"]
        k = success_key(naive, adv)
        end = common_budget(naive, adv)
        cr = naive["curves"]["classifier_reward"]["mean"][:end]  # the whole curve when there is no common budget
        rising = np.mean(cr[-chunks:]) > np.mean(cr[:chunks])
        if end is None:
            lines.append(f"NO VERDICT (not the same budget) naive exploitation: naive stopped at "
                         f"{naive['env_steps'][-1]} env steps, adversarial at {adv['env_steps'][-1]}")
        else:
            # both at the shorter run's last step: a run cut short would otherwise be set against a longer one
            n, a = final(naive, k, chunks, end=end)[0], final(adv, k, chunks, end=end)[0]
            at = ("" if end == len(naive["env_steps"]) == len(adv["env_steps"])
                  else f"; both taken at {naive['env_steps'][end - 1]} env steps, where the shorter run stopped")
            ok = rising and n < a
            # a reward already near its maximum barely rises: say how many policy states it takes for successes
            fooled = (f"; it takes {1 - final(naive, 'policy_state_accuracy', chunks, end=end)[0]:.1%} of the policy's "
                      "states for successes" if "policy_state_accuracy" in naive["curves"] else "")
            lines.append(f"{'PASS' if ok else 'FAIL'} naive exploitation: classifier reward {np.mean(cr[:chunks]):.2f} "
                         f"-> {np.mean(cr[-chunks:]):.2f} ({'rises' if rising else 'does not rise'}), success "
                         f"{n:.3f} vs adversarial {a:.3f} [{k}]" + at + fooled)
    if "adversarial" in rows:
        lines.append(solved_in_time(rows["adversarial"]))
    if "oracle" in rows:
        for name, row in rows.items():
            k = success_key(rows["oracle"], row)
            o = final(rows["oracle"], k, chunks)[0]
            if (name.startswith("adversarial[") or name.startswith("adversarial-logit")) and o > 0:
                a, budget, matched = against_oracle(row, rows["oracle"], k, chunks)
                ratio = f"= {a / o:.2f} x oracle" if matched else "(no ratio to the oracle)"
                lines.append(f"SWEEP {name}: success {a:.3f} {ratio} [{k}]" + budget)
    return lines


def write_report(rows: dict, out: str, task: str, chunks: int) -> str:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    keys = ("true_success_rate", EVAL, "classifier_reward")
    fig, axes = plt.subplots(1, 3, figsize=(16, 4))
    for i, (name, r) in enumerate(rows.items()):
        x = np.asarray(r["env_steps"])
        for ax, key in zip(axes, keys):
            if (name == "oracle" and key == "classifier_reward") or key not in r["curves"]:
                continue  # the oracle's classifier is never trained: its reward means nothing
            m, s = np.asarray(r["curves"][key]["mean"]), np.asarray(r["curves"][key]["std"])
            # one colour per variant in every panel (the oracle has no curve in the last one)
            ax.plot(x, m, label=name, color=f"C{i % 10}")
            ax.fill_between(x, m - s, m + s, alpha=0.2, color=f"C{i % 10}")
    # two-line titles: on one line the three overlap at this width
    axes[0].set_title(f"{task}: true success\nwhile training (stochastic)")
    axes[1].set_title(f"{task}: true success,\ndeterministic evaluation")
    if not any(EVAL in r["curves"] for r in rows.values()):
        axes[1].text(0.5, 0.5, "no deterministic evaluation in these rows\n(run with --eval-envs 0, or older files)",
                     ha="center", va="center", transform=axes[1].transAxes)
    axes[2].set_title(f"{task}: mean classifier reward on policy states\n(log D, or the logit where named)")
    for ax in axes:
        ax.set_xlabel("environment steps per seed")
    axes[0].legend()
    fig.tight_layout()
    png = os.path.join(out, f"{task}-goal-compare.png")
    save_figure(fig, png, dpi=120)
    plt.close(fig)
    # the permutation test's p against the adversarial row, the one #4's comparisons are about
    reference = rows.get("adversarial")
    lines = [f"| variant | eval success (deterministic{'; p against adversarial' if reference else ''}) "
             "| episodes ending in success | true success while training "
             "| classifier reward | policy-state accuracy | task reward per step (first -> last; Σa²: squared action) "
             "| true-success labels queried | seeds | env steps | wall (s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, r in rows.items():
        s, c, acc = (final(r, k, chunks) for k in ("true_success_rate", "classifier_reward", "policy_state_accuracy"))
        ev, fin = ("n/a" if k not in r["curves"] else "{:.3f} ± {:.3f}".format(*final(r, k, chunks))
                   for k in (EVAL, "eval/final_success"))
        if reference is not None and ev != "n/a":
            ev += p_against(r, reference, EVAL, chunks)
        label = f"{name} (partial: killed before the end)" if r.get("partial") else name
        cost = r.get("goal_config", {}).get("action_cost", 0.0)
        label += f" (action cost {cost:g})" if cost else ""
        er = r["curves"].get("env_reward")
        task_r = "n/a" if er is None else \
            f"{np.mean(er['mean'][:chunks]):.3f} -> {final(r, 'env_reward', chunks)[0]:.3f}"
        asq = r["curves"].get("action_sq")
        if asq is not None:  # effort, to tell a policy that reaches with larger actions from one that reaches less
            task_r += f" (Σa² {np.mean(asq['mean'][:chunks]):.2f} -> {final(r, 'action_sq', chunks)[0]:.2f})"
        unit = " (logit)" if r.get("classifier_reward") == "logit" else ""  # not comparable with log D rows
        # VICE-RAQ asks the true success function about some visited states; the others never do
        queried = "n/a" if "queries_used" not in r else f"{r['queries_used']:.0f}"
        if r.get("queries_used") and "queried_successes" in r:  # the positives the queries added (mean over seeds)
            queried += f" ({r['queried_successes']:.1f} successes)"
        lines.append(f"| {label} | {ev} | {fin} | {s[0]:.3f} ± {s[1]:.3f} | {c[0]:.2f} ± {c[1]:.2f}{unit} | "
                     f"{acc[0]:.2f} | {task_r} | {queried} | {r['seeds']} | {r['env_steps'][-1]} "
                     f"| {r['wall_s_incl_compile']:.0f} |")
    lines += [""] + check_targets(rows, chunks)
    md = "\n".join(lines)
    write_text(os.path.join(out, f"{task}-goal-compare.md"), md + "\n")
    return md


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="point_mass")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS),
                   choices=list(VARIANTS))
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--steps", type=int, default=32_000, help="environment steps per seed")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--updates-per-step", type=int, default=8)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--classifier-every", type=int, default=10)
    p.add_argument("--classifier-steps", type=int, default=10)
    p.add_argument("--negative-window", type=int, default=0,
                   help="classifier negatives from the last W vector steps only (0: every visited state)")
    p.add_argument("--action-cost", type=float, default=0.0,
                   help="every classifier variant's SAC reward is the classifier's minus this times |a|^2 (0: none, "
                        "VICE's choice); the oracle's row does not use it, so it is shared; other rows are not "
                        "renamed: give each cost its own --out")
    p.add_argument("--classifier-dropout", type=float, default=0.0,
                   help="the classifier's dropout rate, for every variant but no-regularisation; a static "
                        "setting, so it is not a --sweep name (rows are not renamed: give each rate its own --out)")
    p.add_argument("--classifier-ignore", nargs="+", default=[], metavar="DIM",
                   help="observation dimensions no variant's classifier sees (zeroed), e.g. 6 7 on reacher (the "
                        "fingertip velocity), or 'velocity' for the task's velocity dimensions (recorded as "
                        "integers); a static setting like --classifier-dropout: give it its own --out")
    p.add_argument("--episode-length", type=int, default=None,
                   help="steps per episode, in training and in the evaluation (default: the environment's own, "
                        "1000 for the Brax tasks); a static setting: give it its own --out")
    p.add_argument("--chunks", type=int, default=10, help="logged chunks over the run")
    p.add_argument("--final-chunks", type=int, default=2)
    p.add_argument("--eval-envs", type=int, default=16,
                   help="fresh episodes of each run's deterministic policy after every chunk (0: none)")
    p.add_argument("--query-every", type=int, default=GoalConfig().query_every,
                   help=f"VICE-RAQ's rounds: {GoalConfig().queries_per_round} true-success queries every this many "
                        f"iterations until its budget of {GoalConfig().query_budget} is spent (the default's last round "
                        f"is at iteration {query_schedule_end(GoalConfig()):,})")
    p.add_argument("--out", default="runs/goal_compare")
    p.add_argument("--sweep", nargs="+", default=[], metavar="NAME=V1,V2",
                   help="classifier hyperparameters to sweep (vmapped with the seeds), e.g. grad_penalty=0,1e-4,1e-3")
    p.add_argument("--checkpoint-dir", default=None,
                   help="where each variant's program checkpoints (<dir>/<task>/<variant>; default <out>/runs), so "
                        "a rerun after a kill resumes a cut row from its newest checkpoint instead of from the start; "
                        "a checkpoint holds the replay buffers (235 MB a seed on pusher at 1.02M env steps, 128 envs)")
    driver.add_checkpoint_flag(p)
    p.add_argument("--no-checkpoints", action="store_true",
                   help="train without checkpoints (a cut row reruns from the start), e.g. on a machine that keeps "
                        "nothing between calls, where the end-of-run save would only cost time")
    p.add_argument("--vmap-variants", action="store_true",
                   help="run the variants in as few programs as their static settings allow (all six of the "
                        "issue's in one: each run's mode and batch balancing ride in its carry, and "
                        "no-regularisation's settings are traced), instead of one program each; the rows are "
                        "the same, each naming its `program`, and the program checkpoints under "
                        "<checkpoint-dir>/<task>/<variant+variant+...>")
    p.add_argument("--merge", nargs="+", metavar="RESULTS_JSON",
                   help="train nothing: merge these <task>-results.json files (e.g. one per variant, run as "
                        "separate processes) into --out and write the report")
    args = p.parse_args(argv)
    driver.check_flags(p, args, at_least={
        "num_envs": 1, "updates_per_step": 1, "hidden": 1, "classifier_every": 1, "classifier_steps": 1, "query_every": 1,
        "negative_window": 0, "classifier_dropout": 0, "chunks": 1, "final_chunks": 1, "action_cost": 0})
    if not math.isfinite(args.action_cost):
        p.error(f"--action-cost must be a finite number, got {args.action_cost}")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"{args.task}-results.json")
    if args.merge:
        found, complete = [], {}
        for f in args.merge:
            for name, row in read_json(f).items():
                if row.get("task", args.task) != args.task:
                    raise ValueError(f"{f}: variant {name!r} is for task {row.get('task')!r}, not --task {args.task!r}")
                if not row.get("partial", False):
                    check_same_setting(name, (f, row), complete.setdefault(name, (f, row)))
                found.append((name, row))
        merged = merge_results(found)
        rows = {n: merged[n] for v in VARIANTS for n in merged if n.partition("[")[0] == v}
        write_json(path, rows)
        print(write_report(rows, args.out, args.task, args.final_chunks))
        return rows
    if args.seeds <= 0 or args.steps < args.num_envs:
        p.error("--seeds must be positive and --steps at least --num-envs")
    if args.episode_length is not None and args.episode_length <= 0:
        p.error(f"--episode-length must be positive, got {args.episode_length}")
    if args.eval_envs < 0:
        p.error(f"--eval-envs must be 0 (no evaluation) or positive, got {args.eval_envs}")
    iterations = args.steps // args.num_envs
    chunk = max(1, iterations // args.chunks)
    iterations = chunk * (iterations // chunk)
    base = GoalConfig(task=args.task, backend=args.backend, num_envs=args.num_envs, hidden_sizes=tuple(args.hidden),
                      classifier_hidden=tuple(args.hidden), buffer_rows=max(iterations, 1),
                      updates_per_step=args.updates_per_step, classifier_every=args.classifier_every,
                      classifier_steps=args.classifier_steps, negative_window=args.negative_window,
                      classifier_dropout=args.classifier_dropout, episode_length=args.episode_length,
                      action_cost=args.action_cost, query_every=args.query_every,
                      classifier_ignore=ignore_arg(p, args.classifier_ignore, args.task))
    if "raq" in args.variants:  # where the budget ends, against the run: queries late in a run see a better policy
        last = query_schedule_end(base)
        print(f"VICE-RAQ: {base.query_budget} queries, {query_rounds(base)[0]} a round every "
              f"{base.query_every} iterations: the last round at env step {last * base.num_envs:,} of "
              f"{iterations * base.num_envs:,}" + ("" if last < iterations else " (after the run's end: part of the "
                                                                               "budget is never spent)"))
    try:
        settings = parse_sweep(args.sweep)
    except ValueError as e:
        p.error(str(e))
    rows = read_json(path, {})
    checkpoints = args.checkpoint_dir or os.path.join(args.out, "runs")

    def row_names(name):  # the oracle never uses its classifier: one row, not one per setting
        return [row_name(name, s) for s in ([{}] if VARIANTS[name]["mode"] == "oracle" else settings)]

    pending = []
    for name in args.variants:
        if all(n in rows and not rows[n].get("partial", False) for n in row_names(name)):
            for n in row_names(name):
                check_finished_row(path, n, rows[n], variant_config(name, base)[0], args.seeds, iterations,
                                   args.eval_envs)
        else:
            pending.append(name)
    for job in group_variants(pending, base) if args.vmap_variants else [[n] for n in pending]:
        names = [n for v in job for n in row_names(v)]
        v_settings = [{}] if len(job) == 1 and VARIANTS[job[0]]["mode"] == "oracle" else settings

        def save_partial(new_rows):
            rows.update(new_rows)
            write_json(path, rows)
            for n, row in new_rows.items():
                ev = f" (eval {row['curves'][EVAL]['mean'][-1]:.3f})" if EVAL in row["curves"] else ""
                print(f"  {args.task} {n}: {row['env_steps'][-1]} steps, success "
                      f"{row['curves']['true_success_rate']['mean'][-1]:.3f}{ev}, classifier reward "
                      f"{row['curves']['classifier_reward']['mean'][-1]:.2f}, {row['wall_s_incl_compile']:.0f}s",
                      flush=True)

        done = run_variant(job[0] if len(job) == 1 else job, base, args.seeds, iterations, chunk,
                           on_partial=save_partial, settings=v_settings, eval_envs=args.eval_envs,
                           log_dir=None if args.no_checkpoints else os.path.join(checkpoints, args.task, "+".join(job)),
                           checkpoint_every_s=60 * args.checkpoint_minutes,
                           earlier={n: rows[n] for n in names if n in rows})
        rows.update(done)
        for n, row in done.items():
            s = final(row, success_key(row), args.final_chunks)
            print(f"[{row['device']}] {args.task} {n}: success {s[0]:.3f} ± {s[1]:.3f} [{success_key(row)}], "
                  f"{row['wall_s_incl_compile']:.0f}s", flush=True)
        write_json(path, rows)
    print(write_report(rows, args.out, args.task, args.final_chunks))
    return rows


if __name__ == "__main__":
    main()
