import itertools
import json

import numpy as np
import pytest

from experiments import compare_seeds as cs


def _run(path, scores, updates=(10, 20, 30), env="hopper", curve=True, seeds=None):
    """A results.json as experiments.cql writes it: scores [evaluations][seeds]; `seeds` its seed_list
    (None: a report written before it was recorded)."""
    path.mkdir()
    summary = {"algo": "cql", "env": env, "dataset": "medium", "updates": updates[-1],
               "final_per_seed": {"normalized_score": list(scores[-1]), "return": [10 * s for s in scores[-1]]}}
    if seeds is not None:
        summary["seed_list"] = list(seeds)
    if curve:
        summary["per_seed_curve"] = {"updates": list(updates), "normalized_score": [list(r) for r in scores]}
    (path / "results.json").write_text(json.dumps(summary))
    return str(path)


def test_permutation_test_is_exact_for_small_groups_and_seeded_beyond():
    x, y = np.array([5.0, 6.0, 7.0]), np.array([1.0, 2.0, 3.0])
    t = cs.permutation_test(x, y)
    # the observed split is the most extreme of the C(6, 3) = 20 and so is its mirror: p = 2 / 20
    assert t["kind"] == "exact" and t["splits"] == 20 and t["p"] == pytest.approx(0.1)
    assert t["difference"] == pytest.approx(4.0)
    # by brute force on an uneven example
    a, b = np.array([0.3, -1.2, 4.0, 2.2]), np.array([1.0, 0.1, -0.5])
    both = np.concatenate([a, b])
    obs = abs(a.mean() - b.mean())
    hits = [abs(both[list(i)].mean() - np.delete(both, list(i)).mean()) >= obs - 1e-12
            for i in itertools.combinations(range(7), 4)]
    assert cs.permutation_test(a, b)["p"] == pytest.approx(np.mean(hits))
    # beyond max_splits: random permutations, repeatable with the seed and close to the exact value
    u, v = np.random.default_rng(0).normal(0.0, 1.0, (2, 10)) + np.array([[0.8], [0.0]])
    exact = cs.permutation_test(u, v)  # C(20, 10) = 184,756 splits
    mc = cs.permutation_test(u, v, max_splits=20_000, seed=1)
    assert exact["kind"] == "exact" and exact["splits"] == 184_756
    assert mc["kind"] == "monte-carlo" and mc == cs.permutation_test(u, v, max_splits=20_000, seed=1)
    assert mc["p"] == pytest.approx(exact["p"], abs=0.01) and 0.0 < exact["p"] < 1.0
    assert cs.permutation_test(np.ones(3), np.ones(4))["p"] == 1.0  # identical values: every split ties


def test_stratified_permutation_test_permutes_within_strata_only():
    x, y = np.array([5.0, 6.0, 7.0]), np.array([1.0, 2.0, 3.0])
    one = cs.stratified_permutation_test([(x, y)])
    assert one["p"] == pytest.approx(cs.permutation_test(x, y)["p"]) and one["splits"] == 20
    # by brute force over every pair of within-stratum splits, strata of different scales
    a, b = np.array([0.3, -1.2, 4.0]), np.array([1.0, 0.1, -0.5, 2.0])
    c, d = np.array([100.0, 140.0]), np.array([90.0, 95.0, 150.0])

    def diffs(u, v):
        both = np.concatenate([u, v])
        return [both[list(i)].mean() - np.delete(both, list(i)).mean()
                for i in itertools.combinations(range(len(both)), len(u))]
    obs = ((a.mean() - b.mean()) + (c.mean() - d.mean())) / 2
    hits = [abs((e + f) / 2) >= abs(obs) - 1e-12 for e in diffs(a, b) for f in diffs(c, d)]
    t = cs.stratified_permutation_test([(a, b), (c, d)])
    assert t["kind"] == "exact" and t["splits"] == 35 * 10 and t["strata"] == 2
    assert t["difference"] == pytest.approx(obs) and t["p"] == pytest.approx(np.mean(hits))
    # two strata each at their most extreme split, the same way: 2 of 20 x 20 combinations
    assert cs.stratified_permutation_test([(x, y), (x + 50.0, y + 50.0)])["p"] == pytest.approx(2 / 400)
    # opposite ways: they cancel
    assert cs.stratified_permutation_test([(x, y), (y, x)])["p"] == 1.0
    # beyond max_splits: random draws, repeatable with the seed, close to the exact value
    exact = cs.stratified_permutation_test([(a, b), (c, d), (x, y)])  # 350 x 20 = 7,000 combinations
    mc = cs.stratified_permutation_test([(a, b), (c, d), (x, y)], max_splits=3_000, seed=2)
    assert mc["kind"] == "monte-carlo" and mc == cs.stratified_permutation_test([(a, b), (c, d), (x, y)],
                                                                               max_splits=3_000, seed=2)
    assert mc["p"] == pytest.approx(exact["p"], abs=0.03)
    with pytest.raises(ValueError, match="at least one stratum"):
        cs.stratified_permutation_test([])
    with pytest.raises(ValueError, match="every stratum"):
        cs.stratified_permutation_test([(x, np.array([]))])


def test_groups_pool_their_runs_and_average_the_last_evaluations(tmp_path, capsys):
    ref = _run(tmp_path / "ref", [[1, 2, 3], [10, 11, 12], [20, 21, 22]])
    ref2 = _run(tmp_path / "ref2", [[0, 0, 0], [13, 14, 15], [23, 24, 25]])
    low = _run(tmp_path / "low", [[0, 0, 0], [1, 2, 3], [4, 5, 6]])
    out = tmp_path / "cmp.json"
    res = cs.main([f"ref={ref},{ref2}", f"low={low}", "--last", "2", "--out", str(out)])
    assert res["evaluations"] == [20, 30]
    np.testing.assert_allclose(res["groups"][0]["values"], [15, 16, 17, 18, 19, 20])
    np.testing.assert_allclose(res["groups"][1]["values"], [2.5, 3.5, 4.5])
    t = res["tests"][0]
    assert t["difference"] == pytest.approx(3.5 - 17.5) and t["splits"] == 84
    assert t["p"] == pytest.approx(1 / 84)  # only the observed split (the three lowest of nine) is as extreme
    assert json.loads(out.read_text())["tests"][0]["p"] == t["p"]
    printed = capsys.readouterr().out
    assert "| ref | 6 | 17.5 ± 1.7 |" in printed and "low minus ref: -14.0" in printed
    # the last evaluation alone is final_per_seed's value
    assert cs.main([f"ref={ref}", "--metric", "return"])["groups"][0]["values"] == [200, 210, 220]


def test_runs_pooled_in_one_group_must_not_share_a_seed(tmp_path, capsys):
    a = _run(tmp_path / "a", [[1, 2, 3]], updates=(10,), seeds=[0, 1, 2])
    b = _run(tmp_path / "b", [[4, 5]], updates=(10,), seeds=[2, 3])  # --seed 2 --seeds 2: seed 2 again
    c = _run(tmp_path / "c", [[6, 7]], updates=(10,), seeds=[3, 4])
    with pytest.raises(cs.RunError, match=f"group 'g' pools {a} and {b}, which both trained seed 2"):
        cs.main([f"g={a},{b}"])
    assert cs.main([f"g={a},{c}"])["groups"][0]["values"] == [1, 2, 3, 6, 7]  # disjoint: pooled
    assert "do not record their seeds" not in capsys.readouterr().out
    assert cs.main([f"ref={a}", f"other={b}"])["groups"][1]["seeds"] == 2  # across groups shared seeds are fine
    old = _run(tmp_path / "old", [[8]], updates=(10,))
    cs.main([f"g={a},{old}"])
    assert f"note: group 'g': {old} do not record their seeds" in capsys.readouterr().out


def test_runs_that_do_not_compare_are_refused_by_name(tmp_path):
    ref = _run(tmp_path / "ref", [[1, 2], [3, 4], [5, 6]])
    old = _run(tmp_path / "old", [[1, 2], [3, 4], [5, 6]], curve=False)  # written before per_seed_curve
    assert cs.main([f"old={old}"])["groups"][0]["values"] == [5, 6]
    with pytest.raises(cs.RunError, match="old: --last 2 needs a per-seed curve of 'normalized_score', but this run "
                                          "predates"):
        cs.main([f"old={old}", "--last", "2"])
    # the curve holds the score only: other metrics come from the last evaluation
    assert cs.main([f"ref={ref}", "--metric", "return"])["groups"][0]["values"] == [50, 60]
    with pytest.raises(cs.RunError, match=r"per_seed_curve holds \['normalized_score'\] only"):
        cs.main([f"ref={ref}", "--metric", "return", "--last", "2"])
    with pytest.raises(cs.RunError, match="--last 4 but the run has 3 evaluations"):
        cs.main([f"ref={ref}", "--last", "4"])
    other = _run(tmp_path / "walker", [[1, 2], [3, 4], [5, 6]], env="walker2d")
    with pytest.raises(cs.RunError, match="different envs"):
        cs.main([f"ref={ref}", f"w={other}"])
    short = _run(tmp_path / "short", [[1, 2], [3, 4]], updates=(10, 20))
    with pytest.raises(cs.RunError, match="different updates"):
        cs.main([f"ref={ref}", f"s={short}"])
    with pytest.raises(cs.RunError, match="no per-seed 'q_s0'"):
        cs.main([f"ref={ref}", "--metric", "q_s0"])
    with pytest.raises(cs.RunError, match="no such run directory"):
        cs.main([f"ref={tmp_path / 'missing'}"])
    (tmp_path / "cut").mkdir()
    with pytest.raises(cs.RunError, match="cut: no results.json"):
        cs.main([f"ref={tmp_path / 'cut'}"])
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "results.json").write_text("{")
    with pytest.raises(cs.RunError, match="not valid JSON"):
        cs.main([f"ref={tmp_path / 'bad'}"])
    for argv in (["nolabel"], [f"a={ref}", f"a={ref}"], [f"a={ref}", "--last", "0"]):
        with pytest.raises(SystemExit):
            cs.main(argv)


def _sweep(path, configs, updates=(10, 20, 30), grid=("cql_alpha",), curve=True):
    """A sweep.json as experiments.sweep writes it: configs [(cql_alpha, scores [evaluations][seeds])]."""
    path.mkdir()
    rows = []
    for alpha, scores in configs:
        row = {"cql_alpha": alpha, "normalized_score_mean": float(np.mean(scores[-1])),
               "per_seed": {"normalized_score": list(scores[-1])}}
        if curve:
            row["per_seed_curve"] = {"updates": list(updates), "normalized_score": [list(r) for r in scores]}
        rows.append(row)
    summary = {"algo": "cql", "env": "hopper", "dataset": "medium", "updates": updates[-1], "configs": rows}
    if grid is not None:
        summary["grid"] = list(grid)
    (path / "sweep.json").write_text(json.dumps(summary))
    return str(path)


def test_a_sweep_becomes_one_group_per_configuration_with_holm_adjusted_tests(tmp_path, capsys):
    sweep = _sweep(tmp_path / "sweep", [(0.0, [[0, 1, 2], [1, 2, 3], [2, 3, 4]]),
                                        (5.0, [[5, 6, 7], [8, 9, 10], [9, 10, 11]]),
                                        (10.0, [[1, 2, 3], [2, 3, 4], [2, 3, 5]])])
    res = cs.main([sweep, "--last", "2", "--reference", "cql_alpha=5"])
    assert [g["label"] for g in res["groups"]] == ["cql_alpha=5", "cql_alpha=0", "cql_alpha=10"]
    np.testing.assert_allclose(res["groups"][0]["values"], [8.5, 9.5, 10.5])
    np.testing.assert_allclose(res["groups"][2]["values"], [2.0, 3.0, 4.5])
    assert res["groups"][1]["runs"][0]["config"] == "cql_alpha=0" and res["evaluations"] == [20, 30]
    p = [t["p"] for t in res["tests"]]
    assert all(t["reference"] == "cql_alpha=5" for t in res["tests"])
    assert p == [pytest.approx(0.1)] * 2  # 3 against 3 fully separated: the most extreme 2 of 20 splits
    # Holm with two tests: the smaller p doubled, the larger at least that (here both 0.2)
    assert [t["p_holm"] for t in res["tests"]] == [pytest.approx(0.2)] * 2
    assert "Holm-adjusted p = 0.200 over 2 tests" in capsys.readouterr().out
    assert cs.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert cs.holm([0.5, 0.01]) == pytest.approx([0.5, 0.02])
    # one configuration pooled with an experiments.cql run of other seeds, and compared with another
    run = _run(tmp_path / "more", [[4, 4], [9, 9], [9, 9]])
    res = cs.main([f"five={sweep}@1,{run}", f"ten={sweep}@2"])
    np.testing.assert_allclose(res["groups"][0]["values"], [9, 10, 11, 9, 9])
    assert "p_holm" not in res["tests"][0]  # a single test needs no adjustment
    # a bare experiments.cql directory is a group named after it
    assert cs.main([run])["groups"][0]["label"] == "more"
    # a sweep from before sweep.json named its grid or kept curves: labelled by its fields, --last 1 only
    old = _sweep(tmp_path / "old", [(1.0, [[1, 2], [3, 4], [5, 6]]), (2.0, [[1, 2], [3, 4], [7, 8]])],
                 grid=None, curve=False)
    res = cs.main([old])
    assert [g["label"] for g in res["groups"]] == ["cql_alpha=1", "cql_alpha=2"]
    assert res["groups"][1]["values"] == [7, 8]
    with pytest.raises(cs.RunError, match=r"old@0 \(cql_alpha=1\): --last 2 needs a per-seed curve"):
        cs.main([old, "--last", "2"])


def test_sweep_groups_that_do_not_resolve_are_refused_by_name(tmp_path, capsys):
    sweep = _sweep(tmp_path / "sweep", [(0.0, [[0, 1], [1, 2], [2, 3]]), (5.0, [[5, 6], [8, 9], [9, 10]])])
    run = _run(tmp_path / "run", [[1, 2], [3, 4], [5, 6]])
    with pytest.raises(cs.RunError, match=r"a sweep of 2 configurations; name one as .*sweep@i \(i from 0 to 1\)"):
        cs.main([f"a={sweep}"])
    with pytest.raises(cs.RunError, match="the sweep has configurations 0 to 1, not '2'"):
        cs.main([f"a={sweep}@2"])
    with pytest.raises(cs.RunError, match="not a sweep: drop @0"):
        cs.main([f"a={run}@0"])
    both = tmp_path / "both"
    both.mkdir()
    for name in ("results.json", "sweep.json"):
        (both / name).write_text((tmp_path / ("run" if name == "results.json" else "sweep") / name).read_text())
    with pytest.raises(cs.RunError, match="holds both results.json and sweep.json"):
        cs.main([f"a={both}"])
    (tmp_path / "notsweep").mkdir()
    (tmp_path / "notsweep" / "sweep.json").write_text("[1, 2]")
    with pytest.raises(cs.RunError, match="not a sweep report"):
        cs.main([str(tmp_path / "notsweep")])
    for argv, message in (([sweep, "--reference", "cql_alpha=7"], "--reference 'cql_alpha=7' names no group"),
                          ([f"a={sweep}@1", f"b={sweep}@1"], "named more than once"),
                          ([str(tmp_path / "nowhere")], "or a run or sweep directory")):
        with pytest.raises(SystemExit):
            cs.main(argv)
        assert message in capsys.readouterr().err


def test_plot_draws_each_groups_pooled_mean_curve(tmp_path, monkeypatch):
    ref = _run(tmp_path / "ref", [[1, 2, 3], [10, 11, 12], [20, 21, 22]])
    ref2 = _run(tmp_path / "ref2", [[0, 0, 0], [13, 14, 15], [23, 24, 25]])
    sweep = _sweep(tmp_path / "sweep", [(0.0, [[0, 1], [1, 2], [2, 3]]), (5.0, [[5, 6], [8, 9], [9, 10]])])
    drawn = []
    real_plot = cs.plot_curves

    def spy(groups, metric, path):  # draw, then record what was drawn
        real_plot(groups, metric, path)
        drawn.extend((g["label"], np.concatenate([c[1] for c in g["curves"]], axis=1)) for g in groups)
    monkeypatch.setattr(cs, "plot_curves", spy)
    png = tmp_path / "curves.png"
    cs.main([f"ref={ref},{ref2}", f"five={sweep}@1", "--plot", str(png)])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert [d[0] for d in drawn] == ["ref", "five"]
    np.testing.assert_allclose(drawn[0][1].mean(1), [1.0, 12.5, 22.5])  # six pooled seeds per evaluation
    assert drawn[1][1].shape == (3, 2)
    old = _run(tmp_path / "old", [[1, 2], [3, 4], [5, 6]], curve=False)
    with pytest.raises(cs.RunError, match="old: --plot needs a per-seed curve"):
        cs.main([f"ref={ref}", f"old={old}", "--plot", str(png)])
    later = _run(tmp_path / "later", [[1, 2], [3, 4], [5, 6], [7, 8]], updates=(5, 10, 20, 30))
    with pytest.raises(cs.RunError, match=r"later: --plot needs every run evaluated at the same updates"):
        cs.main([f"ref={ref}", f"later={later}", "--plot", str(png)])  # the last evaluations agree, the curves not
