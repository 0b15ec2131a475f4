import os

import numpy as np
import pytest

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
    assert lines[1].endswith("it takes 50.0% of the policy's states for successes")  # accuracy 0.5 in _row
    rows["adversarial"] = _row([0.1, 0.5], [-1, -1])
    assert gc.check_targets(rows, 1)[0].startswith("FAIL")
    rows["oracle"] = _row([0.0, 0.05], [0, 0])  # an oracle that never learned proves nothing
    assert gc.check_targets(rows, 1)[0].startswith("INCONCLUSIVE")
    # an adversarial run cut short is judged on the steps it ran, and the line says where the oracle was then
    rows = {"oracle": _row([0.1, 0.3, 0.9], [0, 0, 0]), "adversarial": _row([0.1, 0.8], [-1, -1])}
    line = gc.check_targets(rows, 1)[0]
    assert line.startswith("PASS adversarial success 0.800 >= 0.8 x oracle 0.900")
    assert line.endswith("the run stopped at 2 of 3 env steps, where the oracle had 0.300")
    assert gc.final(rows["oracle"], "true_success_rate", 2, end=2)[0] == pytest.approx(0.2)
    # an oracle cut short sets the budget: the adversarial run is taken at the oracle's last step
    rows = {"oracle": _row([0.1, 0.5], [0, 0]), "adversarial": _row([0.1, 0.3, 0.9], [-1, -1, -1])}
    line = gc.check_targets(rows, 1)[0]
    assert line.startswith("FAIL adversarial success 0.300 >= 0.8 x oracle 0.500")
    assert line.endswith("the oracle stopped at 2 of 3 env steps, so this run is taken there too (it ended at 0.900)")
    rows["adversarial"]["env_steps"] = [2, 4, 6]  # logged at other steps: no common point, so the line says so
    line = gc.check_targets(rows, 1)[0]
    assert line.startswith("NO VERDICT (not the same budget) adversarial success 0.900")
    assert line.endswith("not the same budget: the oracle stopped at 2 env steps, this run at 6")


def test_naive_exploitation_is_judged_at_the_shorter_runs_budget():
    # naive cut after 2 chunks: the adversarial run is taken there too (0.2), not at its end (0.9)
    rows = {"naive": _row([0.1, 0.3], [-2.0, -0.1]), "adversarial": _row([0.1, 0.2, 0.9], [-1, -1, -1])}
    line = gc.check_targets(rows, 1)[0]
    assert line.startswith("FAIL naive exploitation: classifier reward -2.00 -> -0.10 (rises), success 0.300 vs "
                           "adversarial 0.200")
    assert "; both taken at 2 env steps, where the shorter run stopped" in line
    rows["adversarial"]["env_steps"] = [2, 4, 6]  # logged at other steps: no common budget
    assert gc.check_targets(rows, 1)[0] == ("NO VERDICT (not the same budget) naive exploitation: naive stopped "
                                            "at 2 env steps, adversarial at 6")
    rows["naive"]["env_steps"] = [2, 4]  # a shared grid: compared where naive stopped
    assert gc.common_budget(rows["naive"], rows["adversarial"]) == 2
    rows = {"naive": _row([0.1, 0.3], [-2.0, -0.1]), "adversarial": _row([0.1, 0.5], [-1, -1])}  # no note
    line = gc.check_targets(rows, 1)[0]
    assert line.startswith("PASS") and "both taken" not in line


def test_targets_use_the_deterministic_evaluation_when_both_rows_have_it():
    oracle, adv = _row([0.2, 0.4], [0, 0]), _row([0.1, 0.3], [-1, -1])  # training-time: 0.3 < 0.8 x 0.4
    assert gc.check_targets({"oracle": oracle, "adversarial": adv}, 1)[0].startswith("FAIL")
    oracle["curves"]["eval/success_rate"] = {"mean": [0.5, 0.9], "std": [0.0, 0.0]}
    assert gc.success_key(oracle, adv) == "true_success_rate"  # an older row without it: no mixing
    adv["curves"]["eval/success_rate"] = {"mean": [0.4, 0.8], "std": [0.0, 0.0]}
    line = gc.check_targets({"oracle": oracle, "adversarial": adv}, 1)[0]
    assert line.startswith("PASS adversarial success 0.800") and line.endswith("[eval/success_rate]")


def test_the_speed_target_takes_the_first_chunk_at_80_percent_and_its_wall_clock():
    adv = _row([0.3, 0.85, 0.9], [-1, -1, -1])
    adv.update(wall_s_after_chunk=[100.0, 250.0, 400.0], num_envs=8, device="cpu")
    assert gc.solved_in_time(adv) == ("PASS solved in 300 s: adversarial success 0.850 >= 0.80 first at 2 env steps, "
                                      "250 s from the start, compilation included (2 seed(s) in one program, 8 envs, "
                                      "cpu) [true_success_rate]")
    adv["wall_s_after_chunk"] = [100.0, 301.0, 400.0]
    assert gc.solved_in_time(adv).startswith("FAIL solved in 300 s: adversarial success 0.850 >= 0.80 first at 2")
    adv["curves"]["true_success_rate"]["mean"] = [0.3, 0.7, 0.5]
    assert gc.solved_in_time(adv).startswith("FAIL solved in 300 s: adversarial success never reached 0.80 in 3 env "
                                             "steps, 400 s; best chunk 0.700 at 2 env steps, 301 s (")
    del adv["wall_s_after_chunk"]  # older files: a run that never got there still fails, one that did is not timed
    assert gc.solved_in_time(adv).startswith("FAIL solved in 300 s: adversarial success never reached 0.80 in 3 env "
                                             "steps; best chunk 0.700 at 2 env steps (")
    adv["curves"]["true_success_rate"]["mean"] = [0.3, 0.8, 0.5]
    assert gc.solved_in_time(adv).startswith("NO VERDICT solved in 300 s: success 0.800 >= 0.80 first at 2 env steps")
    # a row that records its process's start-up before the loop's clock counts it too
    adv["curves"]["true_success_rate"]["mean"] = [0.3, 0.85, 0.9]
    adv.update(wall_s_after_chunk=[100.0, 250.0, 400.0], startup_s=60.0)
    assert gc.solved_in_time(adv) == ("FAIL solved in 300 s: adversarial success 0.850 >= 0.80 first at 2 env steps, "
                                      "310 s from the start, compilation included (2 seed(s) in one program, 8 envs, "
                                      "cpu; the times include the process's 60 s of start-up before the loop's clock) "
                                      "[true_success_rate]")
    age = gc.process_age_s()  # this test process's age: on Linux, more than its own imports took
    assert age is None or 0.0 < age < 7 * 24 * 3600
    del adv["startup_s"]
    adv["curves"]["true_success_rate"]["mean"] = [0.3, 0.8, 0.5]
    adv["wall_s_after_chunk"] = [100.0, None, 400.0]  # a resumed run that lacks a chunk's time
    assert gc.solved_in_time(adv).startswith("NO VERDICT solved in 300 s")
    # it follows the oracle and naive checks (swept rows, when there are any, come after it)
    assert gc.check_targets({"oracle": _row([0.1, 0.9, 0.9], [0, 0, 0]), "adversarial": adv}, 1)[-1].startswith(
        "NO VERDICT solved in 300 s")


def test_one_variant_with_a_classifier_sweep_is_one_program_and_writes_a_report(tmp_path):
    base = GoalConfig(task="point_mass", backend="jax", num_envs=4, hidden_sizes=(16,), classifier_hidden=(16,), buffer_rows=40,
                      warmup_steps=5, sac_batch_size=16, classifier_batch_size=16, pretrain_steps=5,
                      classifier_every=3, classifier_steps=2, query_every=4, queries_per_round=2, query_budget=5,
                      classifier_dropout=0.1)
    partial = []
    settings = gc.parse_sweep(["grad_penalty=0,1e3"])
    rows = gc.run_variant("raq", base, seeds=2, iterations=40, chunk=20, on_partial=partial.append,
                          settings=settings)
    assert list(rows) == ["raq[grad_penalty=0]", "raq[grad_penalty=1000]"]
    row, other = rows.values()
    assert row["traces"] == 1 and len(row["env_steps"]) == 2 and not row["partial"]
    assert row["runs_in_program"] == 4  # 2 settings x 2 seeds, vmapped together
    assert row["startup_s"] is None or row["startup_s"] > 0  # the process's age when the loop's clock started
    # the loop settings that are not classifier hyperparameters are recorded with the row
    assert (row["classifier_every"], row["classifier_steps"], row["negative_window"]) == (3, 2, 0)
    assert row["classifier_dropout"] == 0.1
    assert row["classifier_hparams"]["grad_penalty"] == 0.0 and other["classifier_hparams"]["grad_penalty"] == 1e3
    # the whole loop configuration too: a finished row is reused only by a command with all of it
    import json

    saved, config = json.loads(json.dumps(row)), gc.variant_config("raq", base)[0]  # as read back from --out
    assert saved["goal_config"] == gc.config_record(config) and saved["eval_envs"] == 16
    gc.check_finished_row("out.json", "raq", saved, config, 2, 40, 16)  # the same settings: no error
    with pytest.raises(ValueError, match=r"run with hidden_sizes=\[16\], and this command asks for \[32\]"):
        gc.check_finished_row("out.json", "raq", saved, config._replace(hidden_sizes=(32,)), 2, 40, 16)
    with pytest.raises(ValueError, match="run with eval_envs=16, and this command asks for 8"):
        gc.check_finished_row("out.json", "raq", saved, config, 2, 40, 8)
    # a row recorded before a GoalConfig field existed ran at that field's default
    older = {**saved, "goal_config": {k: v for k, v in saved["goal_config"].items() if k != "classifier_ignore"}}
    gc.check_finished_row("out.json", "raq", older, config, 2, 40, 16)
    with pytest.raises(ValueError, match=r"run with classifier_ignore=\[\], and this command asks for \[6, 7\]"):
        gc.check_finished_row("out.json", "raq", older, config._replace(classifier_ignore=(6, 7)), 2, 40, 16)
    assert row["classifier_hparams"]["mixup_alpha"] == other["classifier_hparams"]["mixup_alpha"] > 0  # defaults
    # both settings use the same seeds, so differing curves mean the setting reached its runs
    assert row["curves"]["classifier_reward"] != other["curves"]["classifier_reward"]
    # rows after every chunk, so a killed process still leaves its finished chunks behind
    assert [len(r["raq[grad_penalty=0]"]["env_steps"]) for r in partial] == [1, 2]
    assert all(r["partial"] for p_ in partial for r in p_.values())
    assert partial[-1]["raq[grad_penalty=0]"]["curves"] == row["curves"]
    assert row["queries_used"] == other["queries_used"] == 5  # the budget, over rounds at iterations 0, 4, 8
    # the deterministic evaluation after every chunk, one value per seed averaged into each curve point
    for k in ("eval/success_rate", "eval/final_success"):
        assert len(row["curves"][k]["mean"]) == 2 and all(0.0 <= v <= 1.0 for v in row["curves"][k]["mean"])
    # each seed's own value is kept, and the final number is the mean ± std of the seeds' final means
    per_run = np.asarray(row["curves"]["true_success_rate"]["per_run"])
    assert per_run.shape == (2, 2) and np.allclose(per_run.mean(1), row["curves"]["true_success_rate"]["mean"])
    assert np.allclose(gc.final(row, "true_success_rate", 2), (per_run.mean(0).mean(), per_run.mean(0).std()))
    # the environment's own reward per step, first chunk -> last, as the report's task-reward column
    er = row["curves"]["env_reward"]["mean"]
    assert len(er) == 2 and all(np.isfinite(er))
    md = gc.write_report({"raq": row}, str(tmp_path), "point_mass", 1)
    assert "| raq |" in md and os.path.exists(tmp_path / "point_mass-goal-compare.png")
    asq = row["curves"]["action_sq"]["mean"]  # the acting policy's squared action norm, beside it
    assert len(asq) == 2 and all(0.0 <= v <= 2.0 for v in asq)  # point_mass: 2 actions in [-1, 1]
    # then the true-success labels VICE-RAQ asked for, and how many of them were successes (each a new positive)
    assert 0 <= row["queried_successes"] <= 5
    assert (f"| {er[0]:.3f} -> {er[1]:.3f} (Σa² {asq[0]:.2f} -> {asq[1]:.2f}) | 5 ({row['queried_successes']:.1f} "
            "successes) | 2 |") in md
    assert "| raq | 0." in md  # the eval column is filled
    swept = {"oracle": _row([0.5, 0.5], [0, 0]), "adversarial[grad_penalty=0]": _row([0.1, 0.4], [-1, -1])}
    assert "SWEEP adversarial[grad_penalty=0]: success 0.400 = 0.80 x oracle [true_success_rate]" in \
        gc.check_targets(swept, 1)
    swept["adversarial[grad_penalty=0]"]["env_steps"] = [2, 4, 6]  # with no common budget, no ratio is printed
    swept["adversarial[grad_penalty=0]"]["curves"]["true_success_rate"]["mean"].append(0.5)
    (line,) = [x for x in gc.check_targets(swept, 1) if x.startswith("SWEEP")]
    assert line.startswith("SWEEP adversarial[grad_penalty=0]: success 0.500 (no ratio to the oracle)")
    # the wall clock after each chunk, measured, rising, and within the whole run's
    wall = row["wall_s_after_chunk"]
    assert len(wall) == 2 and 0 < wall[0] < wall[1] <= row["wall_s_incl_compile"]
    # with a log dir the program checkpoints, and a killed one resumes to the rows an uninterrupted run gives
    _a_killed_run_resumes_from_its_checkpoint_to_the_same_rows(rows, base, settings, str(tmp_path / "raq"))


def _a_killed_run_resumes_from_its_checkpoint_to_the_same_rows(whole, base, settings, log_dir):
    import shutil

    class Killed(Exception):
        pass
    saved = []

    def killed_after_the_last_chunk(rows):
        saved.append(rows)
        if len(saved) == 2:
            raise Killed
    kw = dict(seeds=2, iterations=40, chunk=20, settings=settings)
    with pytest.raises(Killed):  # killed in the last chunk's host work, after its checkpoint
        gc.run_variant("raq", base, on_partial=killed_after_the_last_chunk, log_dir=log_dir, checkpoint_every_s=0,
                       **kw)
    shutil.rmtree(os.path.join(log_dir, "checkpoints", "40"))  # and say that checkpoint was lost: resume from 20
    resumed = gc.run_variant("raq", base, log_dir=log_dir, checkpoint_every_s=0, earlier=saved[-1], **kw)
    assert list(resumed) == list(whole)
    for name, row in whole.items():
        again = resumed[name]
        assert again["env_steps"] == row["env_steps"] and not again["partial"] and again["traces"] == 1
        assert again["curves"] == row["curves"], name  # bit-identical on the CPU, per seed and per chunk
        assert again["queries_used"] == row["queries_used"]  # the active queries' counters were restored too
        assert again["resumed_at_env_steps"] == 80 and "resumed_at_env_steps" not in row
        wall = again["wall_s_after_chunk"]
        assert wall[0] == saved[-1][name]["wall_s_after_chunk"][0] and wall[0] < wall[1]
    # a rerun after the end (its results file lost) trains nothing and rebuilds the same rows from the logs
    for name, row in gc.run_variant("raq", base, log_dir=log_dir, earlier=resumed, **kw).items():
        assert row["curves"] == whole[name]["curves"] and row["traces"] == 0 and row["resumed_at_env_steps"] == 160
        assert row["wall_s_after_chunk"] == resumed[name]["wall_s_after_chunk"]
    # and without the killed process's rows (none saved): the same curves, the chunks' times unknown (before the
    # sixty-ninth session this raised a TypeError)
    for name, row in gc.run_variant("raq", base, log_dir=log_dir, **kw).items():
        assert row["curves"] == whole[name]["curves"] and row["wall_s_after_chunk"] == [None, None]
        assert gc.solved_in_time(row).startswith(("NO VERDICT", "FAIL"))
    # nor does a checkpoint continue under other settings
    with pytest.raises(ValueError, match="started with other settings .*eval_envs was 16, now 8"):
        gc.run_variant("raq", base, log_dir=log_dir, eval_envs=8, **kw)
    # nor without the per-run values logged before the checkpoint: the rows would lack their first chunks
    os.remove(os.path.join(log_dir, "run_history.npz"))
    with pytest.raises(ValueError, match=r"run_history.npz\) are missing, so the resumed rows would lack"):
        gc.run_variant("raq", base, log_dir=log_dir, **kw)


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
    with pytest.raises(ValueError, match="task 'pusher'"):
        gc.main(["--task", "reacher", "--out", str(out), "--merge", str(c)])
    # two finished rows of one name and other settings would lose one unseen: refused, naming the setting
    # (the same row in two files merges)
    d, e = tmp_path / "d.json", tmp_path / "e.json"
    d.write_text(json.dumps({"oracle": {**done, "goal_config": {"classifier_ignore": [6, 7]}}}))
    e.write_text(json.dumps({"oracle": {**done, "goal_config": {"classifier_ignore": []}}}))
    with pytest.raises(ValueError, match=r"'oracle' has classifier_ignore=\[6, 7\] in .*d.json and "
                                         r"classifier_ignore=\[\] in .*e.json"):
        gc.main(["--task", "reacher", "--out", str(out), "--merge", str(d), str(e)])
    e.write_text(json.dumps({"oracle": {**done, "seeds": 5, "goal_config": {"classifier_ignore": [6, 7]}}}))
    with pytest.raises(ValueError, match="'oracle' has seeds=2 in .* and seeds=5 in"):
        gc.main(["--task", "reacher", "--out", str(out), "--merge", str(d), str(e)])
    assert list(gc.main(["--task", "reacher", "--out", str(out), "--merge", str(d), str(d), str(a)])) == ["oracle"]


def test_a_finished_row_is_reused_only_with_the_settings_it_was_run_with(tmp_path):
    import json

    out = tmp_path / "out"
    out.mkdir()
    settings = dict(task="point_mass", seeds=2, num_envs=16, updates_per_step=8, classifier_reward="log_d",
                    negative_window=0, classifier_every=10, classifier_steps=10, classifier_dropout=0.0)
    done = {**_row([0.5, 0.9], [0, 0]), **settings, "env_steps": [32, 64], "partial": False}
    (out / "point_mass-results.json").write_text(json.dumps({"oracle": done}))
    cmd = ["--task", "point_mass", "--variants", "oracle", "--seeds", "2", "--steps", "64", "--num-envs", "16",
           "--chunks", "2", "--final-chunks", "1", "--out", str(out)]
    assert gc.main(cmd)["oracle"] == done  # the same settings: reused, nothing trained
    with pytest.raises(ValueError, match="'oracle' was run with negative_window=0, and this command asks for 2"):
        gc.main(cmd + ["--negative-window", "2"])
    with pytest.raises(ValueError, match="was run with seeds=2, and this command asks for 3"):
        gc.main(cmd + ["--seeds", "3"])
    with pytest.raises(ValueError, match="ran 64 env steps, and this command asks for 128"):
        gc.main(cmd + ["--steps", "128"])


def test_sweep_specs_are_checked():
    assert gc.parse_sweep([]) == [{}]
    assert gc.parse_sweep(["grad_penalty=0,1", "mixup_alpha=0.2"]) == [
        {"grad_penalty": 0.0, "mixup_alpha": 0.2}, {"grad_penalty": 1.0, "mixup_alpha": 0.2}]
    for bad, msg in (("gp=1", "not a classifier hyperparameter"), ("grad_penalty", "NAME=V1"),
                     ("grad_penalty=a", "must be numbers")):
        with pytest.raises(ValueError, match=msg):
            gc.parse_sweep([bad])


def test_report_names_the_logit_rows_and_rates_them_against_the_oracle(tmp_path):
    rows = {"oracle": _row([0.2, 0.5], [0, 0]), "adversarial": _row([0.1, 0.3], [-1.0, -2.0]),
            "adversarial-logit": {**_row([0.1, 0.4], [1.5, 2.5]), "classifier_reward": "logit"}}
    md = gc.write_report(rows, str(tmp_path), "point_mass", 1)
    assert "| adversarial-logit |" in md and "2.50 ± 0.00 (logit)" in md and "-2.00 ± 0.00 |" in md
    assert "SWEEP adversarial-logit: success 0.400 = 0.80 x oracle [true_success_rate]" in md


def test_default_variants_are_the_issues_six_and_extra_variants_run_on_request():
    assert gc.DEFAULT_VARIANTS == ("oracle", "naive", "adversarial", "no-balance", "no-regularisation", "raq")
    assert set(gc.DEFAULT_VARIANTS) < set(gc.VARIANTS) and "adversarial-logit" not in gc.DEFAULT_VARIANTS


def test_no_regularisation_turns_every_regulariser_off_in_both_entry_points():
    from agents.goal_classifier import ClassifierHparams
    from experiments.goal_classifier import unregularised

    base = GoalConfig(task="point_mass", classifier_dropout=0.2)
    config, hp = unregularised(base, ClassifierHparams(lr=1e-3))
    assert config.classifier_dropout == 0.0 and hp.lr == 1e-3  # the learning rate is not a regulariser
    assert (hp.weight_decay, hp.mixup_alpha, hp.label_smoothing, hp.grad_penalty) == (0.0, 0.0, 0.0, 0.0)
    assert ClassifierHparams().weight_decay > 0 and ClassifierHparams().mixup_alpha > 0  # so the check bites
    compare_config, regularise = gc.variant_config("no-regularisation", base)
    assert not regularise and compare_config == config._replace(mode="adversarial")
    kept, regularise = gc.variant_config("adversarial", base)
    assert regularise and kept.classifier_dropout == 0.2


def test_a_bad_episode_length_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        gc.main(["--task", "point_mass", "--episode-length", "0"])
    assert e.value.code == 2 and "--episode-length must be positive, got 0" in capsys.readouterr().err


def test_vmapped_variants_are_one_program_whose_rows_are_the_separate_programs_rows(tmp_path):
    import numpy as np

    common = ["--task", "point_mass", "--backend", "jax", "--seeds", "2", "--steps", "320", "--num-envs", "4",
              "--hidden", "16", "--updates-per-step", "2", "--classifier-every", "3", "--classifier-steps", "2",
              "--chunks", "2", "--eval-envs", "0", "--no-checkpoints", "--action-cost", "0.1", "--query-every", "60"]
    mixed = gc.main(common + ["--out", str(tmp_path / "mixed"), "--vmap-variants"])  # the issue's six
    assert list(mixed) == list(gc.DEFAULT_VARIANTS)
    for row in mixed.values():  # one program: 6 variants x 2 seeds, compiled once
        assert row["program"] == "+".join(gc.DEFAULT_VARIANTS) and row["runs_in_program"] == 12
        assert row["traces"] == 1 and not row["partial"]
    # each row records its own variant's configuration, so reuse and merge checks treat it as a separate run's
    assert mixed["no-balance"]["goal_config"]["balanced"] is False and mixed["raq"]["goal_config"]["mode"] == "raq"
    assert mixed["oracle"]["goal_config"]["action_cost"] == 0.0 and mixed["naive"]["goal_config"]["action_cost"] == 0.1
    assert mixed["no-regularisation"]["classifier_hparams"]["mixup_alpha"] == 0.0
    # the naive and oracle runs keep their pre-trained classifier (the same, from the same seeds), which
    # the adversarial run retrains
    held = {n: mixed[n]["curves"]["heldout_positive_accuracy"]["per_run"] for n in ("oracle", "naive", "adversarial")}
    assert held["oracle"] == held["naive"] != held["adversarial"]
    # the variant's own program gives the same runs: unbalanced batches, in pre-training too (the raq runs
    # likewise, checked on the CPU: experiments/bench/NOTES.md, fifty-fourth session)
    alone = gc.main(common + ["--out", str(tmp_path / "alone"), "--variants", "no-balance"])
    for name, row in alone.items():
        assert "program" not in row and row["runs_in_program"] == 2
        for k in ("true_success_rate", "classifier_reward", "policy_state_accuracy", "positive_fraction"):
            np.testing.assert_allclose(mixed[name]["curves"][k]["per_run"], row["curves"][k]["per_run"], atol=1e-4,
                                       err_msg=f"{name} {k}")
    # only the raq runs ask: 80 iterations hold the rounds at 0 and 60 (--query-every), 4 queries each
    assert mixed["raq"]["queries_used"] == 8 and mixed["adversarial"]["queries_used"] == 0
    # how many of them the true predicate called successes: each became a positive, and the report says so
    assert 0 <= mixed["raq"]["queried_successes"] <= 8 and mixed["adversarial"]["queried_successes"] == 0
    report = (tmp_path / "mixed" / "point_mass-goal-compare.md").read_text()
    assert f"| 8 ({mixed['raq']['queried_successes']:.1f} successes) |" in report
    # a variant with another static setting gets its own program; one that cannot share says why
    base = GoalConfig(task="point_mass")
    assert gc.group_variants(["oracle", "adversarial-logit", "adversarial", "naive"], base) == [
        ["oracle", "adversarial", "naive"], ["adversarial-logit"]]
    assert gc.group_variants(["adversarial", "no-regularisation"], base._replace(classifier_dropout=0.1)) == [
        ["adversarial"], ["no-regularisation"]]
    with pytest.raises(ValueError, match="must share classifier_dropout: 0.1 against 0.0"):
        gc.program_config([gc.variant_config(n, base._replace(classifier_dropout=0.1))[0]
                           for n in ("adversarial", "no-regularisation")])


def test_report_tests_each_row_against_the_adversarial_one_over_its_seeds(tmp_path):
    def with_eval(per_run):  # chunks x seeds of the deterministic evaluation's success
        row = _row([0.1] * len(per_run), [0.0] * len(per_run))
        row["seeds"] = len(per_run[0])
        row["curves"]["eval/success_rate"] = {"mean": np.mean(per_run, 1).tolist(), "std": np.std(per_run, 1).tolist(),
                                              "per_run": per_run}
        return row
    rows = {"adversarial": with_eval([[0.0, 0.0, 0.0], [0.5, 0.6, 0.7]]),
            "no-regularisation": with_eval([[0.0, 0.0, 0.0], [0.8, 0.9, 1.0]]),
            "raq": with_eval([[0.0, 0.0, 0.0], [0.55, 0.6, 0.65]])}
    md = gc.write_report(rows, str(tmp_path), "point_mass", 1)
    # the last chunk: 0.8, 0.9, 1.0 against 0.5, 0.6, 0.7 is the most extreme of 20 splits either way
    assert "| no-regularisation | 0.900 ± 0.082 (p 0.10) |" in md
    assert "| raq | 0.600 ± 0.041 (p 1.00) |" in md  # the same mean: every split at least as extreme
    assert "| adversarial | 0.600 ± 0.082 |" in md  # no test against itself
    # rows without their seeds' values, or logged at other env steps, get no p
    old = {**rows["raq"], "curves": {**rows["raq"]["curves"], "eval/success_rate": {
        k: v for k, v in rows["raq"]["curves"]["eval/success_rate"].items() if k != "per_run"}}}
    assert gc.p_against(old, rows["adversarial"], gc.EVAL, 1) == ""
    assert gc.p_against({**rows["raq"], "env_steps": [2, 4]}, rows["adversarial"], gc.EVAL, 1) == ""
