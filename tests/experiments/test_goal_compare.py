import os

from experiments import goal_compare as gc
from experiments.goal_classifier import GoalConfig


def _row(success, reward):
    n = len(success)
    return {"curves": {"true_success_rate": {"mean": success, "std": [0.0] * n},
                       "classifier_reward": {"mean": reward, "std": [0.0] * n},
                       "policy_state_accuracy": {"mean": [0.5] * n, "std": [0.0] * n}},
            "env_steps": list(range(1, n + 1)), "seeds": 2, "wall_s_incl_compile": 1.0}


def test_targets_pass_fail_and_inconclusive():
    rows = {"oracle": _row([0.1, 0.9], [0, 0]), "adversarial": _row([0.1, 0.8], [-1, -1]),
            "naive": _row([0.1, 0.3], [-2.0, -0.1])}
    lines = gc.check_targets(rows, 1)
    assert lines[0].startswith("PASS adversarial") and lines[1].startswith("PASS naive exploitation")
    rows["adversarial"] = _row([0.1, 0.5], [-1, -1])
    assert gc.check_targets(rows, 1)[0].startswith("FAIL")
    rows["oracle"] = _row([0.0, 0.05], [0, 0])  # an oracle that never learned proves nothing
    assert gc.check_targets(rows, 1)[0].startswith("INCONCLUSIVE")


def test_one_variant_runs_with_vmapped_seeds_and_writes_a_report(tmp_path):
    base = GoalConfig(task="point_mass", num_envs=4, hidden_sizes=(16,), classifier_hidden=(16,), buffer_rows=40,
                      warmup_steps=5, sac_batch_size=16, classifier_batch_size=16, pretrain_steps=5,
                      classifier_every=3, classifier_steps=2, query_every=4, queries_per_round=2, query_budget=5)
    partial = []
    row = gc.run_variant("raq", base, seeds=2, iterations=40, chunk=20, on_partial=partial.append)
    assert row["traces"] == 1 and len(row["env_steps"]) == 2 and not row["partial"]
    # a row after every chunk, so a killed process still leaves its finished chunks behind
    assert [len(r["env_steps"]) for r in partial] == [1, 2] and all(r["partial"] for r in partial)
    assert partial[-1]["curves"] == row["curves"]
    assert row["queries_used"] == 5  # the budget, spent over rounds at iterations 0, 4, 8 (2 + 2 + 1)
    md = gc.write_report({"raq": row}, str(tmp_path), "point_mass", 1)
    assert "| raq |" in md and os.path.exists(tmp_path / "point_mass-goal-compare.png")


def test_merge_prefers_complete_rows_and_rejects_another_task(tmp_path):
    import json
    a, b, c = (tmp_path / n for n in ("a.json", "b.json", "c.json"))
    done = {**_row([0.1, 0.9], [0, 0]), "task": "reacher", "partial": False}
    cut = {**_row([0.1], [0]), "task": "reacher", "partial": True}
    a.write_text(json.dumps({"oracle": cut}))
    b.write_text(json.dumps({"oracle": done, "naive": {**_row([0.1, 0.2], [-1, 0]), "task": "reacher"}}))
    out = tmp_path / "merged"
    rows = gc.main(["--task", "reacher", "--out", str(out), "--final-chunks", "1", "--merge", str(a), str(b)])
    assert list(rows) == ["oracle", "naive"] and rows["oracle"]["env_steps"] == [1, 2]
    assert json.loads((out / "reacher-results.json").read_text()).keys() == rows.keys()
    c.write_text(json.dumps({"oracle": {**done, "task": "pusher"}}))
    import pytest
    with pytest.raises(ValueError, match="task 'pusher'"):
        gc.main(["--task", "reacher", "--out", str(out), "--merge", str(c)])
