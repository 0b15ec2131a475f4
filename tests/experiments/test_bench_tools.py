"""The benchmark helpers that carry results between machines: saved policies and profile summaries."""
import os

import jax
import numpy as np
import pytest

from agents.sac import SACConfig, make_sac, save_agent
from experiments.bench import gpu_profile, sac_learning


def test_saved_sac_agent_round_trips_and_bad_files_are_named(tmp_path):
    config = SACConfig(hidden_sizes=sac_learning.HIDDEN)
    state = make_sac(config).init(jax.random.PRNGKey(3), sac_learning._spec("hopper"))
    path = str(tmp_path / "sac_hopper.msgpack")
    save_agent(path, config, state)
    loaded_config, loaded = sac_learning.load_policy(path, "hopper")
    assert loaded_config.hidden_sizes == sac_learning.HIDDEN
    for a, b in zip(jax.tree.leaves(loaded), jax.tree.leaves(state.actor_params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"not msgpack")
    with pytest.raises(ValueError, match="bad.msgpack"):
        sac_learning.load_policy(str(bad), "hopper")
    with pytest.raises(ValueError, match="'observation_size' is 11, expected"):
        sac_learning.load_policy(path, "ant")  # ant has another observation and action size


def test_profile_summary_reports_a_trace_without_device_kernels(tmp_path):
    f = jax.jit(lambda x: (x @ x).sum())
    x = jax.numpy.ones((64, 64))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path)):
        f(x).block_until_ready()
    summary = gpu_profile.kernel_summary(str(tmp_path), units=1)
    assert "no device kernel events" in summary["error"]  # a CPU trace has no GPU planes
    assert "no .xplane.pb" in gpu_profile.kernel_summary(str(tmp_path / "empty"))["error"]


def test_profile_counts_streams_that_compute_and_skips_span_and_copy_lines():
    # the first two line names are from the 2026-12-21 H200 traces
    assert gpu_profile.is_kernel_line("Stream #14(MemcpyD2D,Compute)")  # one-seed CQL's only stream
    assert gpu_profile.is_kernel_line("Stream #14(Compute,MemcpyD2D)")
    assert gpu_profile.is_kernel_line("Stream #7")
    assert not gpu_profile.is_kernel_line("Stream #3(MemcpyH2D)")
    assert not gpu_profile.is_kernel_line("XLA Modules")
    assert not gpu_profile.is_kernel_line("XLA Ops")


def test_preference_bench_merges_result_files_and_names_unknown_entries(tmp_path, capsys):
    import json
    from experiments.bench import preference_bench as pb

    def entry(kind, value, ret, partial=False):
        return {"env": "hopper", "kind": kind, "value": value, "seeds": 2, "env_steps": 100, "true_return_mean": ret,
                "true_return_std": 1.0, "heldout_accuracy": 0.9, "queries_used": 1000.0, "wall_s": 1.0,
                "partial": partial}
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps([entry("true-reward", "sac", 1000.0), entry("budget", 1000, 300.0, partial=True)]))
    b.write_text(json.dumps([entry("budget", 1000, 800.0)]))
    rows = pb.main(["--merge", str(a), str(b), "--results", str(tmp_path / "all.json")])
    assert sorted((r["kind"], r["true_return_mean"]) for r in rows) == [("budget", 800.0), ("true-reward", 1000.0)]
    out = capsys.readouterr().out
    assert "| 0.80 |  | 0.900 |" in out  # 800 / 1000 of the true-reward run (no control), its reward model's accuracy
    assert "| true-reward=sac | 1000.0 ± 1.0 | 1.00 |  |  |  |" in out  # no reward model: no accuracy
    assert json.loads((tmp_path / "all.json").read_text()) == rows
    # a partial (killed) budget run never counts towards the target: with no finished one, nothing is checked
    assert pb.table([entry("true-reward", "sac", 1.0), entry("budget", 1000, 1.0, True)], 1000).endswith(
        "NOT CHECKED >= 70% of the true-reward return with 1000 oracle queries: no environment has both a "
        "true-reward entry of positive return and a finished budget=1000 entry")
    # negative returns (point_mass): no ratio, and a worse run never passes for "more than 70%"
    neg = pb.table([entry("true-reward", "sac", -6.0), entry("budget", 1000, -9.0)], 1000)
    assert "| nan |" in neg and "NOT CHECKED" in neg.splitlines()[-1]
    # an ablation program without a true-reward run: not checked rather than failed; a row beside its
    # program's control gets the ratio and the permutation test's p over its seeds (4 a side: 70 splits)
    prog = [{**entry("teacher", v, ret), "program": "teacher=oracle+mistake", "true_return_per_seed": seeds}
            for v, ret, seeds in [("oracle", 800.0, [700.0, 750.0, 850.0, 900.0]),
                                  ("mistake", 400.0, [350.0, 380.0, 420.0, 450.0])]]
    ablation = pb.table(prog, 1000)
    assert "| teacher=oracle | 800.0 ± 1.0 | nan | 1.00 |" in ablation  # the control: no test against itself
    assert "| teacher=mistake | 400.0 ± 1.0 | nan | 0.50 (p 0.03) |" in ablation  # 2 of 70 splits as extreme
    assert ablation.splitlines()[-1].startswith("NOT CHECKED")
    # rows written before the per-seed returns were kept: the ratio alone
    old_rows = [{k: v for k, v in r.items() if k != "true_return_per_seed"} for r in prog]
    assert "| teacher=mistake | 400.0 ± 1.0 | nan | 0.50 |" in pb.table(old_rows, 1000)
    # against the true-reward run, too, the p over both rows' seeds (4 a side, identical: p 1)
    per_seed = [{**entry(k, v, 800.0), "true_return_per_seed": [700.0, 750.0, 850.0, 900.0]}
                for k, v in [("true-reward", "sac"), ("budget", 1000)]]
    assert "| budget=1000 | 800.0 ± 1.0 | 1.00 (p 1.00) |" in pb.table(per_seed, 1000)
    # a teacher that skipped: shown and answered queries both appear
    skip = {**entry("teacher", "skip", 500.0), "labels_stored": 850.0}
    assert "| 1000 (850 answered) |" in pb.table([entry("true-reward", "sac", 1000.0), skip], 1000)
    # a run with a reward shift is its own entry: merging keeps both, and the env counts once
    c = tmp_path / "c.json"
    c.write_text(json.dumps([{**entry("budget", 1000, 900.0), "reward_shift": 1.0, "feedback_span": 0.5}]))
    rows = pb.main(["--merge", str(a), str(b), str(c), "--results", str(tmp_path / "all2.json")])
    assert sorted(r["true_return_mean"] for r in rows if r["kind"] == "budget") == [800.0, 900.0]
    out = capsys.readouterr().out
    assert "| budget=1000 shift=1 | 900.0 ± 1.0 | 0.90 |" in out
    # one environment can pass its own 70% but not the two-environment target: not checked, and it says so
    assert ("NOT CHECKED >= 70% of the true-reward return with 1000 oracle queries on two environments: only hopper "
            "has both entries; hopper (budget=1000) 0.80 passes, hopper (budget=1000 shift=1) 0.90 passes") in out
    two = [entry("true-reward", "sac", 1000.0), entry("budget", 1000, 800.0),
           {**entry("true-reward", "sac", 500.0), "env": "walker2d"}, {**entry("budget", 1000, 300.0), "env": "walker2d"}]
    assert pb.table(two, 1000).splitlines()[-1] == (
        "FAIL >= 70% of the true-reward return with 1000 oracle queries on 1 environment(s) of 2 checked: "
        "hopper (budget=1000) 0.80 passes, walker2d (budget=1000) 0.60 fails")
    two[-1]["true_return_mean"] = 400.0
    assert pb.table(two, 1000).splitlines()[-1].startswith("PASS")
    assert "cards" not in pb.table(two, 1000)  # no row names a card: nothing to say
    # rows of one merged table from two cards: the table says which ran where
    carded = [{**r, "device": "NVIDIA H100" if r["env"] == "hopper" else "NVIDIA H200"} for r in two]
    assert ("Rows from 2 cards (wall times compare only within one): NVIDIA H100: hopper true-reward=sac, "
            "hopper budget=1000; NVIDIA H200: walker2d true-reward=sac, walker2d budget=1000") in pb.table(carded, 1000)
    assert "SPEED" not in pb.table(carded, 1000)  # no row of 1M env steps: no speed line
    # issue #5's speed target: a learned-reward row of its own program with 1M env steps and 1000 queries is
    # timed against 600 s, beside the true-reward run of the same steps, seeds and card
    fast = [{**entry(k, v, 900.0), "env_steps": 1_000_960, "seeds": 1, "device": "NVIDIA H200", "wall_s": w}
            for k, v, w in [("true-reward", "sac", 186.0), ("budget", 1000, 190.0)]]
    speed = pb.table(fast, 1000).splitlines()
    assert ("SPEED PASS (1,000,000 env steps with 1000 queries in under 600 s) on NVIDIA H200 (the target names one "
            "H100): hopper budget=1000, 1,000,960 env steps x 1 seed(s), 1000 queries, 190 s; 1.02x the true-reward "
            "run's 186 s") in speed
    assert speed[-1].startswith("NOT CHECKED >= 70%")  # the target line stays last
    # a row that records its process's start-up before the entry's clock counts it in the verdict
    late = [fast[0], {**fast[1], "startup_s": 420.0}]
    assert ("SPEED FAIL (1,000,000 env steps with 1000 queries in under 600 s) on NVIDIA H200 (the target names one "
            "H100): hopper budget=1000, 1,000,960 env steps x 1 seed(s), 1000 queries, 190 s (610 s with the "
            "process's 420 s of start-up before the entry's clock); 1.02x the true-reward run's 186 s"
            ) in pb.table(late, 1000).splitlines()
    slow = [{**r, "wall_s": 700.0, "device": "NVIDIA H100 80GB HBM3"} for r in fast[1:]]  # no baseline on this card
    assert ("SPEED FAIL (1,000,000 env steps with 1000 queries in under 600 s) on NVIDIA H100 80GB HBM3: hopper "
            "budget=1000, 1,000,960 env steps x 1 seed(s), 1000 queries, 700 s") in pb.table(slow, 1000).splitlines()
    shared = [{**r, "program": "teacher=oracle+mistake"} for r in slow]  # a vmapped program's wall is not one run's
    assert ("SPEED NOT CHECKED (1,000,000 env steps with 1000 queries in under 600 s): no finished learned-reward "
            "row of its own program has that many env steps and queries") in pb.table(shared, 1000)
    other = {**entry("budget", 1000, 1.0), "reward_shift": 0.0, "reward_output": "linear", "reward_updates": 200}
    assert pb.label(other) == "budget=1000 output=linear rm-updates=200"
    assert pb.entry_key(other) != pb.entry_key(entry("budget", 1000, 1.0))
    # the baseline is one entry whatever the learned-reward settings were
    assert pb.entry_key({**entry("true-reward", "sac", 1.0), "reward_shift": None}) == \
        pb.entry_key(entry("true-reward", "sac", 2.0))
    # finished rows of one entry at other budgets: refused, not one dropped unseen
    d = tmp_path / "d.json"
    d.write_text(json.dumps([{**entry("budget", 1000, 700.0), "env_steps": 200}]))
    with pytest.raises(ValueError, match="the finished entry hopper budget=1000 has env_steps=100 in .*b.json and "
                                         "env_steps=200 in .*d.json"):
        pb.main(["--merge", str(b), str(d), "--results", str(tmp_path / "all3.json")])
    with pytest.raises(SystemExit):
        pb.main(["--envs", "hopper", "--only", "budget=30", "--results", str(tmp_path / "x.json")])
    assert "no such entry [('budget', '30')]" in capsys.readouterr().err


def test_cql_quality_targets_hold_for_negative_returns_too():
    from experiments.bench import cql_quality as cq
    assert cq.overestimates(30.0, 9.0, 3.0) and not cq.overestimates(20.0, 9.0, 3.0)  # positive: q > 3 mc
    assert cq.overestimates(21.0, -4.0, 3.0) and not cq.overestimates(-2.0, -4.0, 3.0)

    def r(d, algo, score, q, mc):
        return {"env": "e", "dataset": d, "algo": algo, "score": score, "q_s0": q, "mc": mc}
    rows = [r("medium", "cql", 80, -13, -9), r("medium", "bc", 60, float("nan"), -15), r("medium", "sac", 90, 21, -4),
            r("medium-replay", "cql", 70, -10, -8), r("medium-replay", "bc", 65, float("nan"), -20),
            r("medium-replay", "sac", 90, -3, -4)]
    lines = cq.check_targets(rows, 3.0)
    assert lines[0].startswith("PASS e-medium:") and lines[1].startswith("FAIL e-medium-replay")  # +10 needed
    assert lines[2].startswith("FAIL") and "on 1 datasets" in lines[2]  # -3 against -4 is no 3x overestimate
    assert lines[3].startswith("PASS") and "2/2" in lines[3]
    lines = cq.check_targets([x for x in rows if x["algo"] == "bc"], 3.0)  # one process's file: BC alone
    assert lines == ["NOT CHECKED offline SAC's overestimate: no offline SAC entry",
                     "NOT CHECKED CQL's targets: no CQL entry finished"]


def test_cql_quality_says_which_q_overestimates_are_beyond_the_seeds_noise():
    from experiments.bench import cql_quality as cq

    def r(d, q, mc):  # per-seed Q(s0) and MC return; the row's values are their means
        return {"env": "e", "dataset": d, "algo": "cql", "score": 50.0, "q_s0": sum(q) / 3, "mc": sum(mc) / 3,
                "per_seed": {"q_s0": q, "mc_discounted_return": mc}}
    rows = [r("medium", [101.0, 130.0, 109.0], [100.0, 101.0, 100.0]),  # +1, +29, +9: mean 13, SE 8.3
            r("medium-expert", [277.0, 247.0, 251.0], [227.0, 241.0, 208.0]),  # +50, +6, +43: mean 33, SE 13.6
            r("medium-replay", [90.0, 95.0, 99.0], [100.0, 100.0, 100.0])]  # below
    m, se, n = cq.q_excess(rows[0])
    assert (round(m, 3), round(se, 3), n) == (13.0, 8.327, 3)
    assert cq.q_excess({"per_seed": {"q_s0": [1.0], "mc_discounted_return": [0.0]}}) is None  # one seed: no spread
    line = [x for x in cq.check_targets(rows, 3.0) if "Q(s0" in x][0]
    assert line == ("FAIL CQL's Q(s0,π) at or below its MC return on 1/3 datasets; of the 2 above it, 1 by more than "
                    "2 standard errors of the per-seed Q - return [('e', 'medium-expert')]")


def test_cql_quality_merges_per_process_files_and_checks_labelled_cql_entries(tmp_path, capsys):
    # gpu_foundation.sh quality writes one results file per (dataset, algo[, label]) process
    from experiments.bench import cql_quality as cq
    from rl_core.logging import write_json

    def r(d, algo, score, q, mc, label="", curve=None):
        return {"env": "e", "dataset": d, "algo": algo, "label": label, "score": score, "score_std": 1.0,
                "q_s0": q, "mc": mc, "per_seed_curve": curve}
    curve = {"updates": [1, 2, 3, 4], "normalized_score": [[0, 0], [10, 20], [20, 40], [30, 60]]}
    files = {"cql": [r("medium-replay", "cql", 80, -13, -9, curve=curve)], "bc": [r("medium-replay", "bc", 75, 0, -15)],
             "bf16": [r("medium-replay", "cql", 90, -20, -9, label="bf16")], "sac": [r("medium-replay", "sac", 5, 40, -4)]}
    for name, rows in files.items():
        write_json(str(tmp_path / f"{name}.json"), rows)
    paths = [str(tmp_path / f"{n}.json") for n in files] + [str(tmp_path / "cut.json")]  # cut: never written
    rows = cq.main(["--merge", *paths, "--results", str(tmp_path / "all.json")])
    out = capsys.readouterr().out
    assert "no finished entry in" in out and "cut.json" in out
    assert [(x["algo"], x["label"]) for x in rows] == [("bc", ""), ("cql", ""), ("cql", "bf16"), ("sac", "")]
    assert "| cql (bf16) | 90.0 ± 1.0 |" in out
    assert "| 30.0 ± 10.0 (n=3) |" in out  # each seed's last three evaluations: 20 and 40
    lines = cq.check_targets(rows, 3.0)
    assert lines[0] == "FAIL e-medium-replay: CQL 80.0 vs BC 75.0 (+10 required)"  # BC has no curve: no last-3 verdict
    assert lines[1].startswith("PASS e-medium-replay: CQL (BF16) 90.0 vs BC 75.0")
    assert lines[2].startswith("FAIL") and "on 1 datasets" in lines[2]  # offline SAC: 40 against -4
    assert lines[3].startswith("PASS CQL's Q") and lines[4].startswith("PASS CQL (BF16)'s Q")
    assert "last 3 evaluations" not in lines[3]  # rows without a q_curve: the last reading only
    # with each evaluation's Q: below the return at the last one, above it on the mean of the last three
    rows[1]["q_curve"] = {"updates": [1, 2, 3, 4], "q_s0": [0.0, -4.0, -5.0, -13.0], "mc_discounted_return": [-9.0] * 4}
    rows[2]["q_curve"] = {"updates": [1], "q_s0": [-20.0], "mc_discounted_return": [-9.0]}  # one evaluation: that one
    lines = cq.check_targets(rows, 3.0)
    assert lines[3] == ("PASS CQL's Q(s0,π) at or below its MC return on 1/1 datasets; over the last 3 evaluations "
                        "(mean Q against mean return) 0/1: FAIL")
    assert lines[4].endswith("over the last 3 evaluations (mean Q against mean return) 1/1: PASS")
    rows[0]["per_seed_curve"] = {"updates": [1, 2, 3], "normalized_score": [[0, 0], [10, 10], [20, 20]]}  # BC: 10
    assert cq.check_targets(rows, 3.0)[0] == ("FAIL e-medium-replay: CQL 80.0 vs BC 75.0 (+10 required); over the "
                                              "last 3 evaluations 30.0 vs 10.0: PASS")
    write_json(str(tmp_path / "again.json"), files["bf16"])
    with pytest.raises(ValueError, match=r"entry \('e', 'medium-replay', 'cql', 'bf16'\) is in both .*bf16.json and "
                                         r".*again.json"):
        cq.merge([str(tmp_path / "bf16.json"), str(tmp_path / "again.json")])
    (tmp_path / "broken.json").write_text('[{"env": "e"')
    with pytest.raises(ValueError, match="broken.json: not valid JSON"):
        cq.merge([str(tmp_path / "broken.json")])
    write_json(str(tmp_path / "other.json"), {"configs": []})
    with pytest.raises(ValueError, match="other.json: not a cql_quality results file"):
        cq.merge([str(tmp_path / "other.json")])


def test_cql_quality_sets_each_grid_setting_against_the_smallest_over_the_seeds():
    from experiments import compare_seeds as cs
    from experiments.bench import cql_quality as cq

    def r(label, last, curve=None):
        return {"env": "e", "dataset": "medium", "algo": "cql", "label": label, "score": float(np.mean(last)),
                "score_std": 1.0, "q_s0": 0.0, "mc": 1.0, "per_seed": {"normalized_score": last},
                "per_seed_curve": curve}
    curve = {"updates": [1, 2, 3], "normalized_score": [[0, 0, 0], [10, 10, 10], [20, 20, 20]]}  # last 3: 10 a seed
    rows = [r("alpha cql_alpha=10", [40.0, 50.0, 60.0]),
            r("alpha cql_alpha=5", [10.0, 20.0, 30.0], curve),  # the smallest value is the reference, whatever the order
            r("alpha cql_alpha=20", [20.0, 20.0, 20.0], curve),
            r("", [1.0, 2.0, 3.0]), r("bf16", [1.0, 2.0, 3.0])]  # no grid values: not compared
    lines = cq.grid_lines(rows)
    # 40, 50, 60 against 10, 20, 30: the most extreme of the 20 splits of 3 a side, either way
    assert lines == ["GRID e-medium cql (alpha): cql_alpha=10 against cql_alpha=5: +30.0 (p 0.10, 3 and 3 seeds)",
                     "GRID e-medium cql (alpha): cql_alpha=20 against cql_alpha=5: +0.0 (p 1.00, 3 and 3 seeds); "
                     "over the last 3 evaluations +0.0 (p 1.00)"]
    assert lines[0] in cq.table(rows, 3.0).splitlines()
    assert cq.grid_lines(rows[:1] + rows[3:]) == []  # one setting: nothing to compare
    # the same grid on a second dataset: one pooled line per setting, seeds permuted within each dataset
    shifted = {"alpha cql_alpha=10": [15.0, 25.0, 35.0], "alpha cql_alpha=5": [10.0, 20.0, 30.0],
               "alpha cql_alpha=20": [10.0, 10.0, 10.0]}
    other = [{**row, "dataset": "medium-replay", "per_seed": {"normalized_score": shifted[row["label"]]}}
             for row in rows[:3]]
    pooled = cq.grid_lines(rows + other)[-2:]
    p = cs.stratified_permutation_test([([40.0, 50.0, 60.0], [10.0, 20.0, 30.0]),
                                        ([15.0, 25.0, 35.0], [10.0, 20.0, 30.0])])["p"]
    assert pooled[0] == ("GRID over 2 datasets cql (alpha): cql_alpha=10 against cql_alpha=5: mean +17.5, "
                         f"higher on 2 of 2 (stratified p {p:.2f}) [e-medium, e-medium-replay]")  # (30 + 5) / 2
    p = cs.stratified_permutation_test([([20.0] * 3, [10.0, 20.0, 30.0]), ([10.0] * 3, [10.0, 20.0, 30.0])])["p"]
    assert 0.1 < p < 1.0  # (0 - 10) / 2
    assert pooled[1] == ("GRID over 2 datasets cql (alpha): cql_alpha=20 against cql_alpha=5: mean -5.0, "
                         f"higher on 0 of 2 (stratified p {p:.2f}); over the last 3 evaluations mean +0.0 (stratified "
                         "p 1.00) [e-medium, e-medium-replay]")
    # rows that recorded different datasets (another collection) are not compared; unrecorded ones are
    rows[0]["dataset_sha256"], rows[1]["dataset_sha256"] = "a" * 64, "b" * 64
    assert cq.grid_lines(rows)[0] == ("GRID e-medium cql (alpha): cql_alpha=10 against cql_alpha=5: NO VERDICT, "
                                      "different datasets (sha256 aaaaaaaaaaaa against bbbbbbbbbbbb)")
    # alpha=20 recorded none: compared, and the line says the data are not verified to be the same
    assert cq.grid_lines(rows)[1].endswith("(p 1.00) (same data unverified: only one row records its dataset's sha256)")
    bc = {**r("", [1.0, 2.0, 3.0]), "algo": "bc", "label": "", "dataset_sha256": "c" * 64}
    assert cq.check_targets([rows[1], bc], 3.0)[0] == (
        "NO VERDICT e-medium: CQL (ALPHA CQL_ALPHA=5) 20.0 vs BC 2.0: different datasets (sha256 bbbbbbbbbbbb against "
        "cccccccccccc)")
    line = cq.check_targets([rows[2], bc], 3.0)[0]
    assert line.startswith("PASS e-medium: CQL (ALPHA CQL_ALPHA=20) 20.0 vs BC 2.0") and line.endswith(
        "(same data unverified: only one row records its dataset's sha256)")
    assert "unverified" not in cq.check_targets([{**rows[2], "dataset_sha256": "c" * 64}, bc], 3.0)[0]


def test_classifier_shape_shows_a_gradient_penalty_flattening_the_reward(tmp_path):
    from experiments.bench import classifier_shape
    out = tmp_path / "shape.json"
    res = classifier_shape.main(["--task", "point_mass", "--sweep", "grad_penalty=0,1", "--steps", "1500",
                                 "--hidden", "64", "--out", str(out)])
    free, flat = (np.asarray(r["mean_logit"]) for r in res["rows"])
    # unpenalised, the reward falls with distance to the goal, bin after bin
    assert free[0] > free[-1] + 0.4 and np.all(np.diff(free) < 0)
    assert np.ptp(flat) < 0.25 * np.ptp(free)  # a strong penalty flattens it
    assert res["rows"][1]["classifier_hparams"]["grad_penalty"] == 1.0 and out.exists()
    with pytest.raises(ValueError, match="supports tasks"):
        classifier_shape.measure("pusher", [{}])


def test_classifier_probe_finds_the_one_dimension_a_classifier_uses():
    from experiments.bench import classifier_probe
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    # positives have dimension 1 near 0 ("at rest"), policy states far from it; dimension 0 is
    # spread alike in both. The classifier reads dimension 1 only.
    pos = jax.numpy.stack([jax.random.normal(k1, (400,)), 0.01 * jax.random.normal(k2, (400,))], 1)
    pol = jax.numpy.stack([jax.random.normal(k2, (300,)), 3.0 + jax.random.normal(k1, (300,))], 1)
    logits = lambda o: 1.0 - jax.numpy.abs(o[:, 1])
    out = classifier_probe.probe(logits, pos, pol, jax.random.PRNGKey(1))
    assert out["positives_classified_success"] == 1.0 and out["policy_classified_success"] < 0.05
    # swapping the unused dimension changes nothing; swapping the used one moves both sets across
    assert out["positives_kept"][0] == 1.0 and out["policy_flipped"][0] == out["policy_classified_success"]
    assert out["positives_kept"][1] < 0.05 and out["policy_flipped"][1] == 1.0
    assert len(out["positive_mean"]) == 2 and out["policy_std"][1] > 0.5


def test_early_stopping_rules_pick_checkpoints_by_hand_and_the_bench_runs(tmp_path):
    from experiments.bench import early_stopping as es
    # 2 splits x 4 checkpoints (every 10 updates), validation sizes 5 and 50
    accuracy = np.array([[0.6, 0.8, 0.7, 0.75], [0.5, 0.6, 0.9, 0.7]])
    teacher = np.zeros((2, 4, 2))
    teacher[:, :, 0] = [[0.5, 0.4, 0.3, 0.6], [0.1, 0.5, 0.5, 0.5]]  # 5 pairs: minima at 3rd and 1st
    teacher[:, :, 1] = [[0.5, 0.2, 0.3, 0.3], [0.4, 0.3, 0.2, 0.2]]  # 50 pairs: minima at 2nd and 3rd (first of ties)
    oracle = np.ones((2, 4, 2))  # a flat curve: the first checkpoint is kept
    rules = es.summarise(teacher, oracle, accuracy, (5, 50), eval_every=10)
    assert rules["last update"]["kept_update"] == [40, 40]
    assert rules["best held-out accuracy (upper bound)"]["kept_update"] == [20, 30]
    small = rules["lowest validation loss, 5 teacher-labelled pairs"]
    assert small["kept_update"] == [30, 10] and small["heldout_accuracy"] == [0.7, 0.5]
    assert small["mean_gain_over_last"] == pytest.approx(((0.7 - 0.75) + (0.5 - 0.7)) / 2)
    assert small["splits_worse_than_last"] == 2 and small["splits_better_than_last"] == 0
    assert rules["lowest validation loss, 50 teacher-labelled pairs"]["kept_update"] == [20, 30]
    assert rules["lowest validation loss, 50 oracle-labelled pairs"]["kept_update"] == [10, 10]
    assert not any(r.startswith("highest validation accuracy") for r in rules)  # no accuracies given
    val_acc = np.zeros((2, 4, 2))
    val_acc[:, :, 0] = [[0.6, 0.8, 0.8, 0.4], [0.2, 0.2, 0.2, 0.2]]  # 5 pairs: ties at 2nd/3rd, all four
    rules = es.summarise(teacher, oracle, accuracy, (5, 50), 10, val_acc, np.ones((2, 4, 2)))
    assert rules["highest validation accuracy, 5 teacher-labelled pairs (latest of ties)"]["kept_update"] == [30, 40]
    assert rules["highest validation accuracy, 5 teacher-labelled pairs (first of ties)"]["kept_update"] == [20, 10]
    assert rules["highest validation accuracy, 50 oracle-labelled pairs (latest of ties)"]["kept_update"] == [40, 40]
    # the whole bench on a tiny point-mass dataset: one teacher, two vmapped splits
    import os
    import envs
    from envs.collection import collect_dataset, uniform_policy
    from rl_core import datasets
    env = envs.make("point_mass", 4, backend="jax", max_episode_steps=50)
    datasets.save(str(tmp_path / "point_mass-medium-replay.h5"),
                  collect_dataset(env, uniform_policy(env), jax.random.PRNGKey(0), 200, {"env": "point_mass"}))
    res = es.main(["--env", "point_mass", "--backend", "jax", "--data-dir", str(tmp_path), "--teachers", "mistake",
                   "--train-pairs", "30", "--val-sizes", "4", "10", "--heldout", "50", "--splits", "2", "--updates",
                   "40", "--eval-every", "20", "--batch", "8", "--hidden", "8", "--segment-length", "4",
                   "--out", str(tmp_path / "out")])
    mistake = res["teachers"]["mistake"]
    assert 0.5 < mistake["train_label_agreement_with_oracle"] < 1.0  # about 0.9: some labels are flipped
    assert len(mistake["heldout_accuracy_curve_mean"]) == 2 and len(mistake["rules"]) == 14
    assert os.path.exists(tmp_path / "out" / "early_stopping.json")
    with pytest.raises(SystemExit):
        es.main(["--data-dir", str(tmp_path), "--updates", "45", "--eval-every", "20"])


def test_preference_bench_vmaps_synthetic_teachers_in_one_program_and_gives_each_its_runs(tmp_path, monkeypatch):
    # the bench's own plumbing, on a stand-in loop whose "true return" names each run's teacher (eps)
    # and seed: the real loop's teacher axis is checked in test_preferences_loop
    import jax.numpy as jnp
    from flax import struct

    from agents.preference import SELECTIONS
    from envs import teachers as T
    from experiments.bench import preference_bench as pb

    @struct.dataclass
    class Carry:
        eps: jax.Array
        sel: jax.Array
        seed: jax.Array
        iteration: jax.Array

    built = []

    def fake_loop(cfg, teacher, labeller):
        built.append(cfg)

        def init(key, sac_hp, rm_hp, teacher_params=None, selection=None):
            eps = (teacher if teacher_params is None else T.carry_teacher(teacher_params).params()).eps
            sel = SELECTIONS.index(cfg.selection) if selection is None else selection
            return Carry(eps=jnp.asarray(eps, jnp.float32), sel=jnp.asarray(sel, jnp.float32),
                         seed=jax.random.key_data(key)[-1].astype(jnp.float32), iteration=jnp.zeros((), jnp.int32))

        def step(c):
            m = {"true_return": 100 * c.eps + 10 * c.sel + c.seed, "heldout_accuracy": c.eps,
                 "queries_used_total": c.seed, "labels_stored_total": c.seed, "labeller_agreement": 1 - c.eps,
                 "reward_correlation": 0.5 - c.eps, "learned_return": c.seed + c.iteration}
            return c.replace(iteration=c.iteration + 1), m
        return init, step, None, None
    monkeypatch.setattr(pb, "make_preference_rl", fake_loop)
    monkeypatch.setattr(pb, "make_teacher", lambda name: T.make_teacher(name, eps={"mistake": 0.1, "skip": 0.3,
                                                                                    "equal": 0.5}.get(name, 0.0)))
    common = ["--envs", "point_mass", "--backend", "jax", "--steps", "200", "--num-envs", "10", "--seeds", "3",
              "--budgets", "20", "--queries-per-round", "10", "--results", str(tmp_path / "r.json")]
    rows = pb.main(common + ["--teachers", "mistake", "skip", "equal", "ai", "--only", "teacher=mistake",
                             "teacher=skip", "teacher=equal", "teacher=oracle", "--vmap-ablations"])
    assert len(built) == 1  # one program for the three and their control, the oracle teacher
    by = {r["value"]: r for r in rows}
    for name, eps in (("oracle", 0.0), ("mistake", 0.1), ("skip", 0.3), ("equal", 0.5)):
        r = by[name]
        # seeds 0, 1, 2 (PRNGKey(i)'s last word is i) of this teacher only, selecting by disagreement (index 1)
        assert r["true_return_mean"] == pytest.approx(100 * eps + 10 + 1) and r["true_return_std"] == pytest.approx(
            np.std([0, 1, 2]))
        assert r["heldout_accuracy"] == pytest.approx(eps) and r["labeller_agreement"] == pytest.approx(1 - eps)
        assert r["program"] == "teacher=oracle+mistake+skip+equal" and r["seeds"] == 3 and not r["partial"]
        # the reward's diagnostics, per chunk: this teacher's correlation, and its seeds' mean learned return
        # (1 + the 0-based iteration, averaged over a chunk's two iterations, as the driver logs metrics)
        assert r["reward_correlation"] == pytest.approx(0.5 - eps)
        assert r["reward_correlation_curve"] == pytest.approx([0.5 - eps] * 10)
        assert r["learned_return_curve"] == pytest.approx([1.0 + 2 * i + 0.5 for i in range(10)])
    # the table sets each teacher against the oracle teacher of its own program: (100 eps + 11) / 11
    lines = {line.split(" | ")[1]: line.split(" | ") for line in pb.table(rows, 20).splitlines() if "teacher=" in line}
    # and the permutation test over their seeds: 20, 21, 22 against 10, 11, 12 is the most extreme of 20 splits
    # either way, p = 2/20
    assert by["mistake"]["true_return_per_seed"] == pytest.approx([20.0, 21.0, 22.0])
    assert lines["teacher=mistake"][4] == "1.91 (p 0.10)" and lines["teacher=oracle"][4] == "1.00"
    # a rerun skips the finished entries: only the true-reward and budget entries run, one program each, and
    # the two selections together in a third
    built.clear()
    rows = pb.main(common + ["--teachers", "mistake", "skip", "equal", "--selections", "uniform", "entropy",
                             "--vmap-ablations"])  # teacher=oracle is finished; selection=disagreement not asked for
    assert [(c.true_reward, c.selection) for c in built] == [(True, "disagreement"), (False, "disagreement"),
                                                             (False, "uniform")]
    by = {r["value"]: r for r in rows if r["kind"] == "selection"}
    assert by["uniform"]["true_return_mean"] == pytest.approx(0 + 1) and by["entropy"]["true_return_mean"] == \
        pytest.approx(10 * SELECTIONS.index("entropy") + 1)
    assert by["entropy"]["program"] == "selection=uniform+entropy"
    # without the flag a teacher is its own program, and its row names no `program`
    built.clear()
    rows = pb.main(common[:-2] + ["--results", str(tmp_path / "s.json"), "--teachers", "skip", "--only",
                                  "teacher=skip"])
    assert len(built) == 1 and "program" not in rows[0] and rows[0]["true_return_mean"] == pytest.approx(41.0)
    with pytest.raises(ValueError, match="only synthetic teachers or query selections vmap together"):
        pb.run_entries("point_mass", "budget", [100, 500], None)


def test_bf16_critic_error_fits_returns_to_go_and_compares_three_ways(tmp_path):
    from experiments.bench import bf16_critic_error
    from rl_core import datasets
    # returns-to-go restart at every episode end (terminal or timeout)
    rtg = bf16_critic_error.returns_to_go(np.array([1.0, 2.0, 3.0, 4.0]), np.array([False, True, False, False]), 0.5)
    np.testing.assert_allclose(rtg, [1 + 0.5 * 2, 2, 3 + 0.5 * 4, 4])
    rng = np.random.default_rng(0)
    n = 300
    ds = datasets.OfflineDataset(
        observations=rng.normal(size=(n, 3)).astype(np.float32), actions=rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        rewards=np.full(n, 3.0, np.float32), next_observations=rng.normal(size=(n, 3)).astype(np.float32),
        terminals=np.zeros(n, bool), timeouts=(np.arange(n) % 100 == 99), metadata={"env": "toy"})
    path = str(tmp_path / "toy.h5")
    datasets.save(path, ds)
    out = tmp_path / "err.json"
    report = bf16_critic_error.main(["--dataset", path, "--hidden", "16", "16", "--steps", "300", "--rows", "64",
                                     "--out", str(out)])
    assert out.exists() and report["returns_to_go"]["max"] > 100  # values where bf16's spacing is 0.5 or more
    for name in ("dataset actions", "uniform actions"):
        r = report[name]
        assert r["q32_mean"] > 1.0 and np.isfinite(r["bf16_now"]["rms"]) and np.isfinite(r["bf16_output_rounded"]["rms"])
        assert 0 < r["bf16_now"]["rms"] < 0.05 * abs(r["q32_mean"])  # bf16 is close, not equal
        assert -1.0 <= r["dq_da_cosine_min"] <= r["dq_da_cosine_mean"] <= 1.0
    grads = report["parameter_gradients"]
    assert set(grads) == {"regression (TD-shaped)", "CQL-style penalty"}
    for r in grads.values():  # bf16's parameter gradients point the same way as float32's, not exactly
        assert 0.9 < r["cosine_min"] <= r["cosine_mean"] < 1.0
        assert -1.0 <= r["cosine_float32_other_batch_mean"] < r["cosine_mean"]  # batches differ more than dtypes
        assert list(r["kernel_relative_error_mean"]) == ["Dense_0", "Dense_1", "Dense_2"]
        assert all(0 < v < 0.5 for v in r["kernel_relative_error_mean"].values())
    with pytest.raises(SystemExit):
        bf16_critic_error.main(["--dataset", path, "--steps", "0"])
    with pytest.raises(SystemExit):
        bf16_critic_error.main(["--dataset", path, "--td-noise", "nan"])


def test_matmul_flops_counts_dots_inside_scans_conds_and_gradients_by_hand():
    from experiments.bench.cql_speed import matmul_flops
    x, w = jax.numpy.ones((4, 3)), jax.numpy.ones((3, 5))
    assert matmul_flops(lambda x, w: x @ w, x, w) == 2 * 4 * 5 * 3
    # a scan's body counts once per step; jit's nested jaxpr is looked into
    scanned = jax.jit(lambda x, w: jax.lax.scan(lambda c, _: (c, c @ w), x, None, length=7)[1])
    assert matmul_flops(scanned, x, w) == 7 * 120
    # the gradient with respect to w adds x^T g (2 * 3 * 5 * 4); a cond counts its costliest branch
    assert matmul_flops(jax.grad(lambda w, x: (x @ w).sum()), w, x) == 240
    branchy = lambda p, x, w: jax.lax.cond(p, lambda: (x @ w).sum(), lambda: x.sum())
    assert matmul_flops(branchy, True, x, w) == 120


def test_gpu_parts_run_twice_in_one_call_keep_both_runs_files(tmp_path):
    """gpu_foundation.sh's archive helpers: a part's second run in the same device call unpacks the
    first run's archive before writing, so the archive that comes back holds both runs' files."""
    import os
    import subprocess
    import tarfile

    lib = os.path.join(os.path.dirname(__file__), "..", "..", "experiments", "bench", "gpu_lib.sh")
    run = ("set -eu; source {lib}; unpack pref; mkdir -p $OUT/pref; echo 1 > $OUT/pref/{name}.json; pack pref")
    for name in ("walker2d", "halfcheetah"):  # the first finds no archive, the second the first's
        subprocess.run(["bash", "-c", run.format(lib=lib, name=name)], check=True, env={**os.environ, "OUT": str(tmp_path)})
    with tarfile.open(tmp_path / "pref.tgz") as t:
        assert sorted(t.getnames()) == ["pref", "pref/halfcheetah.json", "pref/walker2d.json"]
    assert sorted(os.listdir(tmp_path)) == ["pref.tgz"]  # the tree went into the archive


def test_gpu_determinism_finds_a_cpu_rerun_identical_and_says_where_two_runs_part(tmp_path):
    # the same entry twice with the same keys: on the CPU XLA repeats to the bit (SAC updates from
    # iteration 157 of 200, so the runs learn before they are compared)
    import json

    from experiments.bench import gpu_determinism as gd
    row = gd.main(["--env", "point_mass", "--backend", "jax", "--steps", "6400", "--num-envs", "32", "--seeds", "2",
                   "--updates-per-step", "1", "--results", str(tmp_path / "det.json")])
    assert row["identical"] and row["first_differing_chunk"] is None and row["max_curve_gap"] == 0.0
    assert row["final_per_seed"][0] == row["final_per_seed"][1] and len(row["final_per_seed"][0]) == 2
    assert json.loads((tmp_path / "det.json").read_text()) == row and row["device"] == "cpu"
    # two runs that part: the first chunk where they differ, the largest and the final gap, the seeds' spread
    a = {"true_return_curve": [1.0, 2.0, 3.0, 4.0], "true_return_per_seed": [3.0, 5.0], "true_return_mean": 4.0,
         "true_return_std": 1.0, "wall_s": 10.0}
    b = {**a, "true_return_curve": [1.0, 2.0, 5.0, 3.5], "true_return_per_seed": [2.0, 5.0], "true_return_mean": 3.5,
         "true_return_std": 1.5, "wall_s": 8.0}
    got = gd.compare(a, b)
    assert not got["identical"] and got["first_differing_chunk"] == 2
    assert got["max_curve_gap"] == 2.0 and got["final_gap"] == 0.5 and got["seed_std"] == 1.25
    assert not gd.compare(a, {**a, "true_return_per_seed": [3.0, 5.5]})["identical"]  # same means, not the same runs
    with pytest.raises(ValueError, match="logged 4 and 3 chunks"):
        gd.compare(a, {**a, "true_return_curve": [1.0, 2.0, 3.0]})
    for bad in (["--entry", "budget=0"], ["--entry", "teacher=mistake"], ["--seeds", "1"]):
        with pytest.raises(SystemExit):
            gd.main(bad + ["--results", str(tmp_path / "bad.json")])


GPU_HLO = """HloModule jit_run, is_scheduled=true

%gemm_fusion_dot.231_computation (parameter_0: bf16[2,256,7936], parameter_1: bf16[2,7936,256]) -> bf16[2,256,256] {
  %parameter_0 = bf16[2,256,7936]{2,1,0} parameter(0)
  %parameter_1 = bf16[2,7936,256]{2,1,0} parameter(1)
  ROOT %dot.12 = bf16[2,256,256]{2,1,0} dot(%parameter_0, %parameter_1), lhs_batch_dims={0}, lhs_contracting_dims={2}, rhs_batch_dims={0}, rhs_contracting_dims={1}, metadata={op_name="jit(run)/while/body/transpose(jvp(CriticEnsemble))/dot_general" source_file="n.py" source_line=50}
}

%fused_relu (p0: bf16[2,7936,256]) -> bf16[2,7936,256] {
  %p0 = bf16[2,7936,256]{2,1,0} parameter(0)
  ROOT %m = bf16[2,7936,256]{2,1,0} maximum(%p0, %p0)
}

ENTRY %main.9 (a: bf16[2,256,7936], b: bf16[2,7936,256], c: f32[256,64], d: f32[64,32]) -> bf16[2,256,256] {
  %a = bf16[2,256,7936]{2,1,0} parameter(0)
  %b = bf16[2,7936,256]{2,1,0} parameter(1)
  %c = f32[256,64]{1,0} parameter(2)
  %d = f32[64,32]{1,0} parameter(3)
  %loop_maximum_fusion.3 = bf16[2,7936,256]{2,1,0} fusion(%b), kind=kLoop, calls=%fused_relu
  %cublas-gemm.1 = (f32[256,32]{1,0}, s8[0]{0}) custom-call(%c, %d), custom_call_target="__cublas$lt$matmul", metadata={op_name="jit(run)/dot_general"}, backend_config={"gemm_backend_config":{"alpha_real":1,"beta":0}}
  ROOT %gemm_fusion_dot.231 = bf16[2,256,256]{2,1,0} fusion(%a, %loop_maximum_fusion.3), kind=kCustom, calls=%gemm_fusion_dot.231_computation, backend_config={"operation_queue_id":"0","fusion_backend_config":{"kind":"__triton_gemm","triton_gemm_config":{"block_m":"64","block_n":"128","block_k":"64","split_k":"1","num_stages":"4","num_warps":"4","num_ctas":"1"}}}
}
"""


def test_gemm_table_names_each_gemm_kernels_dot_source_and_tiling_and_joins_the_profile(capsys, tmp_path):
    table = gpu_profile.gemm_table(GPU_HLO)
    assert set(table) == {"gemm_fusion_dot_231", "cublas_gemm_1"}  # the relu fusion is not a GEMM
    g = table["gemm_fusion_dot_231"]
    assert g["dot"].startswith("bf16[2,256,7936] x bf16[2,7936,256] -> bf16[2,256,256]")
    assert "lhs_contracting_dims={2}" in g["dot"] and "transpose(jvp(" in g["op_name"]
    assert gpu_profile.short_tiling(g["tiling"]) == "bm64 bn128 bk64 split_k1 stages4 nw4 ctas1"
    # newer XLA's generic Triton emitter prints a block-level config, with keys naming warps that must not print
    block_level = ('{"group_size":0,"is_tma_allowed":true,"is_warp_specialization_allowed":false,"num_ctas":1,'
                   '"num_stages":3,"num_warps":"4","output_tiles":[{"sizes":["1","128","128"]}],"waves_per_eu":0}')
    assert gpu_profile.short_tiling(block_level) == "ctas1 stages3 nw4 tiles 1x128x128"
    assert table["cublas_gemm_1"]["dot"].startswith("f32[256,64] x f32[64,32] -> (f32[256,32], s8[0])")
    summary = {"top": [{"name": "gemm_fusion_dot_231", "us_per_unit": 15.3, "calls_per_unit": 2.0},
                       {"name": "loop_maximum_fusion_3", "us_per_unit": 4.0, "calls_per_unit": 1.0}]}
    gpu_profile.print_gemms("bf16 fused", summary, table)
    out = capsys.readouterr().out
    assert "2 GEMM kernels in the module, 1 among the profile's busiest" in out
    assert "gemm_fusion_dot_231: bf16[2,256,7936] x" in out and "from backward" in out and "bm64" in out
    assert "warp" not in out  # the GPU scripts' log filter drops such lines
    # cql_speed writes a compiled program's HLO gzipped, atomically, and returns the text
    import gzip
    from experiments.bench.cql_speed import write_hlo
    compiled = jax.jit(lambda a: a @ a.T).lower(np.ones((4, 3), np.float32)).compile()
    text = write_hlo(compiled, str(tmp_path / "h" / "x.hlo.txt.gz"))
    assert "dot" in text and gzip.open(tmp_path / "h" / "x.hlo.txt.gz", "rt").read() == text
    assert os.listdir(tmp_path / "h") == ["x.hlo.txt.gz"]  # no temporary file left beside it
