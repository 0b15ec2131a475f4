import dataclasses
import json
import os

import jax
import numpy as np
import pytest

import envs
from envs import teachers as teachers_lib
from envs.collection import collect_dataset, uniform_policy
from experiments import offline_preferences as op
from rl_core import datasets, preference_data


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    # a dense, informative reward: -distance to goal; the closed-form point mass compiles quickly
    env = envs.make("point_mass", 4, backend="jax", max_episode_steps=50)
    ds = collect_dataset(env, uniform_policy(env), jax.random.PRNGKey(0), 400,
                         {"env": "point_mass", "ref_min_score": -20.0, "ref_max_score": 0.0})
    path = str(tmp_path_factory.mktemp("data") / "ip.h5")
    datasets.save(path, ds)
    return path, ds


def test_segment_starts_stay_inside_episodes(dataset):
    _, ds = dataset
    starts = op.segment_starts(ds, 4)
    ends = np.logical_or(ds.terminals, ds.timeouts)
    assert starts.size > 0
    for s in starts[:200]:
        assert not ends[s:s + 3].any()  # an episode may end at the segment's last step, never inside it


def test_offline_preference_pipeline_runs_and_reports_both_scores(dataset, tmp_path):
    path, ds = dataset
    log = str(tmp_path / "run")
    args = ["--env", "point_mass", "--backend", "jax", "--dataset-path", path,
            "--queries", "200", "--segment-length", "4", "--reward-updates", "200", "--reward-batch", "32",
            "--algo", "iql", "--steps", "40", "--seeds", "2", "--eval-every", "20", "--hidden", "16", "16",
            "--eval-episodes", "2", "--episode-length", "50", "--batch-size", "32", "--no-progress", "--log-dir", log]
    summary = op.main(args)
    assert summary["pairs"] == 200  # the oracle answers every query
    assert np.isfinite(summary["score_learned_reward"][0]) and np.isfinite(summary["score_true_reward"][0])
    assert summary["reward_correlation"] > 0.3  # a reward model from 200 oracle pairs tracks the true reward
    assert summary["reward_model"]["heldout_accuracy"] > 0.7  # on 1,000 fresh oracle-labelled pairs
    assert summary["reward_shift"] == 0.0  # point_mass does not end on failure: no shift by default
    # where episodes end on a fall the offline default is +3, above the online loop's +1
    assert op.default_reward_shift("hopper") == op.default_reward_shift("walker2d") == 3.0
    assert op.default_reward_shift("halfcheetah") == op.default_reward_shift("point_mass") == 0.0
    prefs, meta = preference_data.load(os.path.join(log, "preferences.h5"))
    assert meta["teacher"] == "oracle" and prefs.a.obs.shape[1] == 4
    relabelled = datasets.load(os.path.join(log, "relabelled.h5"))
    assert relabelled.size == ds.size and not np.allclose(relabelled.rewards, ds.rewards)
    assert json.load(open(os.path.join(log, "summary.json")))["algo"] == "iql"
    # the same command again into the same log dir is refused before it replaces the run's preferences
    written = os.stat(os.path.join(log, "preferences.h5")).st_mtime_ns
    with pytest.raises(ValueError, match="learned-reward/checkpoints already holds a checkpoint"):
        op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--teacher", "mistake",
                 "--log-dir", log, "--no-progress"])
    with pytest.raises(ValueError, match="learned-reward/checkpoints already holds a checkpoint"):
        op.main(args + ["--reward-only"])  # which trains no learner, but would replace the same files
    assert os.stat(os.path.join(log, "preferences.h5")).st_mtime_ns == written
    # --resume with another teacher would relabel the dataset under the same file name, which the learners'
    # checkpoints cannot show: refused, naming the flag, before anything is rewritten
    with pytest.raises(ValueError, match=r"started with other settings \(teacher was \"oracle\", now \"mistake\"\)"):
        op.main(args + ["--teacher", "mistake", "--resume"])
    assert os.stat(os.path.join(log, "preferences.h5")).st_mtime_ns == written
    again = op.main(args + ["--resume"])  # the same flags: the finished learners return their reports
    assert again["score_learned_reward"] == summary["score_learned_reward"]
    assert again["score_true_reward"] == summary["score_true_reward"]


def test_standardised_true_reward_has_the_learned_reward_scale_and_keeps_the_rest(dataset):
    _, ds = dataset
    out = op.standardise_rewards(ds)
    assert abs(float(out.rewards.mean())) < 1e-4 and abs(float(out.rewards.std()) - 1.0) < 1e-4
    # an affine map with positive slope: the ordering of transitions by reward is unchanged
    np.testing.assert_array_equal(np.argsort(out.rewards, kind="stable"), np.argsort(ds.rewards, kind="stable"))
    np.testing.assert_array_equal(out.observations, ds.observations)
    np.testing.assert_array_equal(out.terminals, ds.terminals)
    assert "standardised" in out.metadata["rewards"]
    with pytest.raises(ValueError, match="standardise-true-reward"):
        op.standardise_rewards(dataclasses.replace(ds, rewards=np.ones_like(ds.rewards)))


def test_reward_shift_adds_a_constant_to_both_standardised_rewards(dataset):
    _, ds = dataset
    np.testing.assert_allclose(op.standardise_rewards(ds, 1.5).rewards, op.standardise_rewards(ds).rewards + 1.5,
                               atol=1e-5)
    prefs = op.synthesise_preferences(ds, 64, 4, teachers_lib.make_teacher("oracle"), jax.random.PRNGKey(1))
    rm, state, _ = op.train_reward_model(prefs, ds.observations.shape[1], ds.actions.shape[1], 20, 16,
                                         jax.random.PRNGKey(2), hidden=(8,), reward_shift=1.0)
    shifted = op.relabel(ds, rm, state).rewards
    plain = op.relabel(ds, rm, state.replace(hparams=state.hparams.replace(reward_shift=0.0))).rewards
    np.testing.assert_allclose(shifted, plain + 1.0, atol=1e-5)
    assert abs(float(plain.mean())) < 0.1  # fitted on the dataset itself: mean about 0 before the shift
    assert "+ 1 per step" in op.relabel(ds, rm, state).metadata["rewards"]


def test_offline_preferences_rejects_a_non_finite_shift_and_empty_sizes(dataset, capsys):
    path, _ = dataset
    with pytest.raises(ValueError, match="--reward-shift"):
        op.main(["--env", "point_mass", "--dataset-path", path, "--reward-shift", "nan", "--no-progress"])
    for flag in ("--queries", "--heldout-queries", "--segment-length"):
        with pytest.raises(SystemExit):
            op.main(["--env", "point_mass", "--dataset-path", path, flag, "0", "--no-progress"])
        assert f"{flag} must be at least 1, got 0" in capsys.readouterr().err


def test_holdout_split_is_a_partition_and_keeps_rankings_whole(dataset):
    _, ds = dataset
    prefs = op.synthesise_preferences(ds, 50, 4, teachers_lib.make_teacher("oracle"), jax.random.PRNGKey(1))
    tagged = dataclasses.replace(prefs, weight=np.arange(50.0))  # each pair's index rides in its weight
    train, val = op.split_holdout(tagged, 0.2, jax.random.PRNGKey(0))
    assert train.label.shape[0] == 40 and val.label.shape[0] == 10
    ids_train, ids_val = set(np.asarray(train.weight).tolist()), set(np.asarray(val.weight).tolist())
    assert ids_train.isdisjoint(ids_val) and ids_train | ids_val == set(range(50))
    i = int(val.weight[0])  # every field travels with its pair
    np.testing.assert_array_equal(val.a.obs[0], prefs.a.obs[i])
    np.testing.assert_array_equal(val.b.reward[0], prefs.b.reward[i])
    whole, none = op.split_holdout(prefs, 0.0, jax.random.PRNGKey(0))
    assert whole is prefs and none is None
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="reward-val-fraction"):
            op.split_holdout(prefs, bad, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="leaves 0 for validation"):
        op.split_holdout(prefs, 0.001, jax.random.PRNGKey(0))
    # rankings are split before they are expanded into pairs: an item is a whole ranking of k
    from rl_core.types import RankingBatch, Segment
    seg = Segment(obs=np.zeros((10, 3, 4, 4)), action=np.zeros((10, 3, 4, 2)), next_obs=np.zeros((10, 3, 4, 4)),
                  reward=np.zeros((10, 3, 4)))
    ranks = RankingBatch(segments=seg, order=np.tile(np.arange(3), (10, 1)), weight=np.ones(10))
    train_r, val_r = op.split_holdout(ranks, 0.3, jax.random.PRNGKey(0))
    assert train_r.order.shape == (7, 3) and val_r.segments.obs.shape == (3, 3, 4, 4)


def test_early_stopping_keeps_the_lowest_validation_loss_or_the_highest_accuracy(dataset):
    _, ds = dataset
    # 20 noisy pairs (the mistake teacher) and many updates: the validation loss turns up, the best is kept
    prefs = op.synthesise_preferences(ds, 40, 4, teachers_lib.make_teacher("mistake"), jax.random.PRNGKey(1))
    train, val = op.split_holdout(prefs, 0.5, jax.random.PRNGKey(0))
    rm, state, m = op.train_reward_model(train, ds.observations.shape[1], ds.actions.shape[1], 610, 16,
                                         jax.random.PRNGKey(2), hidden=(64, 64), val=val, eval_every=40)
    curve = m["val_curve"]
    assert curve["updates"] == list(range(40, 601, 40)) + [610]  # the last chunk is the remainder
    best = int(np.argmin(curve["loss"]))
    assert m["best_update"] == curve["updates"][best] == int(state.step)
    assert m["val_loss"] == pytest.approx(min(curve["loss"]))
    assert float(rm.evaluate(state, val)["preference_loss"]) == pytest.approx(m["val_loss"], rel=1e-5)
    assert m["best_update"] < 610 and curve["loss"][-1] > m["val_loss"] + 0.05  # stopped before the overfit end
    bad = dataclasses.replace(val, a=val.a.replace(obs=val.a.obs.at[0, 0, 0].set(np.nan)))
    with pytest.raises(FloatingPointError, match="validation loss was never finite"):
        op.train_reward_model(train, ds.observations.shape[1], ds.actions.shape[1], 20, 16, jax.random.PRNGKey(2),
                              hidden=(8,), val=bad, eval_every=10)
    with pytest.raises(ValueError, match="reward-eval-every"):
        op.train_reward_model(train, ds.observations.shape[1], ds.actions.shape[1], 10, 16, jax.random.PRNGKey(2), hidden=(8,), val=val, eval_every=0)
    # the other rule: the highest validation accuracy, ties to the latest checkpoint, from the same run
    rm, state, m = op.train_reward_model(train, ds.observations.shape[1], ds.actions.shape[1], 610, 16,
                                         jax.random.PRNGKey(2), hidden=(64, 64), val=val, eval_every=40,
                                         stop_on="accuracy")
    acc = np.asarray(m["val_curve"]["accuracy"])
    assert m["val_curve"]["loss"] == curve["loss"]  # the rule picks a checkpoint; the training is the same
    kept = len(acc) - 1 - int(np.argmax(acc[::-1]))
    assert m["stop_on"] == "accuracy" and m["best_update"] == curve["updates"][kept] == int(state.step)
    assert m["val_accuracy"] == pytest.approx(acc.max()) and m["val_loss"] == pytest.approx(curve["loss"][kept])
    # the early-stopping benchmark picks its checkpoints from saved curves: its rules agree with the command's
    from experiments.bench import early_stopping as es
    loss, val_acc = np.asarray(curve["loss"])[None, :, None], acc[None, :, None]  # 1 split, 1 validation size
    rules = es.summarise(loss, loss, np.zeros((1, len(acc))), (10,), 1, val_acc, val_acc)
    for rule, expected in (("lowest validation loss, 10 teacher-labelled pairs", best),
                           ("highest validation accuracy, 10 teacher-labelled pairs (latest of ties)", kept)):
        assert rules[rule]["kept_update"] == [expected + 1]  # eval_every=1: the checkpoint's index + 1
    with pytest.raises(FloatingPointError, match="validation loss was never finite"):  # NaN: never kept
        op.train_reward_model(train, ds.observations.shape[1], ds.actions.shape[1], 20, 16, jax.random.PRNGKey(2),
                              hidden=(8,), val=bad, eval_every=10, stop_on="accuracy")
    with pytest.raises(ValueError, match="reward-stop-on must be one of"):
        op.train_reward_model(train, ds.observations.shape[1], ds.actions.shape[1], 10, 16, jax.random.PRNGKey(2),
                              hidden=(8,), val=val, stop_on="auc")


def test_a_ranking_file_trains_on_whole_rankings_and_its_note_counts_rankings(dataset, tmp_path, capsys):
    # 40 rankings of k = 3 segments of the dataset, ordered by their true returns (a person's file)
    import jax.numpy as jnp
    from rl_core.types import RankingBatch
    path, ds = dataset
    parts = [op.synthesise_preferences(ds, 40, 4, teachers_lib.make_teacher("oracle"), jax.random.PRNGKey(i)).a
             for i in range(3)]
    segments = jax.tree.map(lambda *x: jnp.stack(x, axis=1), *parts)  # [40, 3, H, ...]
    order = jnp.argsort(-segments.reward.sum(-1), axis=-1).astype(jnp.int32)
    ranks_path = str(tmp_path / "rankings.h5")
    preference_data.save_rankings(ranks_path, RankingBatch(segments=segments, order=order, weight=jnp.ones(40)),
                                  {"env": "point_mass"})
    log = str(tmp_path / "rm")
    summary = op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--preferences", ranks_path,
                       "--segment-length", "4", "--reward-updates", "60", "--reward-batch", "16",
                       "--reward-eval-every", "20", "--reward-val-fraction", "0.25", "--heldout-queries", "200",
                       "--reward-stop-on", "accuracy", "--reward-only", "--no-progress", "--log-dir", log])
    rm = summary["reward_model"]
    # 10 of the 40 rankings held out whole, each expanded into its 3 pairs; 30 rankings train (90 pairs)
    assert summary["pairs"] == 120 and rm["val_pairs"] == 30 and rm["val_rankings"] == 10
    assert rm["stop_on"] == "accuracy" and rm["val_accuracy"] == pytest.approx(max(rm["val_curve"]["accuracy"]))
    out = capsys.readouterr().out
    assert "on 30 held-out labelled pairs (from 10 rankings)" in out and "its highest validation accuracy)" in out
    # the note bounds the standard error by the 10 independent rankings, not the 30 pairs they share
    assert "on 30 validation pairs from 10 rankings (fewer than 50 independent rankings" in out
    assert "standard error of up to 0.16" in out
    assert summary["reward_model"]["heldout_accuracy"] > 0.6  # true rankings of a dense reward teach it
    # 60 independent pairs are enough; the same 60 pairs from 10 rankings are not
    assert op.small_validation_note({"val_pairs": 60, "best_update": 20}) is None
    with pytest.raises(SystemExit):  # a stopping rule without a validation split is refused, not ignored
        op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--preferences", ranks_path,
                 "--reward-val-fraction", "0", "--reward-stop-on", "accuracy", "--reward-only", "--log-dir", log])
    assert "--reward-stop-on chooses a validation checkpoint" in capsys.readouterr().err
    assert op.small_validation_note({"val_pairs": 60, "val_rankings": 10, "best_update": 20}) is not None
    assert op.small_validation_note({"val_pairs": 150, "val_rankings": 50, "best_update": 20}) is None
    # a file of no usable answers (a labelling session of only "can't tell"s) is refused before any training
    empty_path = str(tmp_path / "empty.h5")
    preference_data.save_rankings(empty_path, RankingBatch(segments=segments, order=order, weight=jnp.zeros(40)))
    with pytest.raises(datasets.DatasetError, match="empty.h5: holds no answered queries"):
        op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--preferences", empty_path,
                 "--segment-length", "4", "--reward-only", "--no-progress", "--log-dir", str(tmp_path / "rm-empty")])


def test_reward_only_stops_after_the_reward_model(dataset, tmp_path, capsys):
    path, _ = dataset
    log = str(tmp_path / "rm")
    summary = op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--queries", "100",
                       "--segment-length", "4", "--reward-updates", "60", "--reward-batch", "16", "--reward-eval-every",
                       "20", "--heldout-queries", "200", "--reward-only", "--no-progress", "--log-dir", log])
    assert "score_learned_reward" not in summary and summary["pairs"] == 100
    assert summary["algo"] is None  # no learner ran
    assert summary["reward_model"]["val_pairs"] == 10 and summary["reward_model"]["val_curve"]["updates"] == [20, 40, 60]
    # 10 validation pairs: the command says the kept update is a noisy choice, and how to train to the end
    out = capsys.readouterr().out
    assert "on 10 validation pairs" in out and "standard error of up to 0.16" in out and "--reward-val-fraction 0" in out
    assert op.small_validation_note({"val_pairs": op.SMALL_VALIDATION_PAIRS, "best_update": 20}) is None
    assert op.small_validation_note({"preference_accuracy": 1.0}) is None  # trained to the end: no validation
    assert json.load(open(os.path.join(log, "summary.json")))["reward_model"]["best_update"] in (20, 40, 60)
    assert os.path.exists(os.path.join(log, "relabelled.h5")) and not os.path.exists(os.path.join(log, "learned-reward"))


def test_an_ai_labeller_labels_the_queries_and_its_agreement_with_the_oracle_is_measured(dataset):
    _, ds = dataset
    key = jax.random.PRNGKey(3)
    # a labeller that scores segments by minus their true return disagrees with the oracle on every untied pair
    contrary = teachers_lib.returns_labeller(lambda seg: -seg.reward.sum(-1))
    prefs = op.synthesise_preferences(ds, 200, 4, None, key, contrary)
    oracle = op.synthesise_preferences(ds, 200, 4, teachers_lib.TeacherParams(), key)
    np.testing.assert_array_equal(np.asarray(prefs.a.obs), np.asarray(oracle.a.obs))  # same pairs, other labels
    agree = op.labeller_agreement(prefs, key)
    assert agree["agreement_untied"] == 0.0
    assert op.labeller_agreement(oracle, key)["agreement"] == 1.0


def test_offline_preferences_with_an_ai_teacher(dataset, tmp_path, capsys):
    path, _ = dataset
    log = str(tmp_path / "ai")
    summary = op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--teacher", "ai",
                       "--ai-labels", "400", "--ai-dataset-path", path, "--queries", "100", "--segment-length", "4",
                       "--reward-updates", "150", "--reward-batch", "32", "--reward-eval-every", "50",
                       "--heldout-queries", "200", "--reward-only", "--no-progress", "--log-dir", log])
    ai = summary["ai_labeller"]
    assert ai["oracle_labels"] == 400 and ai["source"] == path
    # 10% of the 400 labels validate the labeller's early stopping, and 10% of the 100 queries the reward model's:
    # both are below SMALL_VALIDATION_PAIRS, so each gets its note
    assert ai["val_pairs"] == 40
    out = capsys.readouterr().out
    assert "note: the AI labeller's early stopping chose update" in out and "on 40 validation pairs" in out
    assert "note: early stopping chose update" in out and "on 10 validation pairs" in out
    # a labeller from 400 oracle pairs of the dense -distance reward mostly agrees with the oracle, and the
    # reward model it teaches ranks fresh oracle-labelled pairs well above chance
    assert ai["heldout_accuracy_on_source"] > 0.7 and ai["agreement_untied"] > 0.7
    assert summary["reward_model"]["heldout_accuracy"] > 0.65
    prefs, meta = preference_data.load(os.path.join(log, "preferences.h5"))
    assert meta["teacher"] == "ai" and prefs.label.shape[0] == 100
    with pytest.raises(SystemExit):
        op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--ai-dataset", "medium",
                 "--reward-only", "--log-dir", log])  # --ai-dataset without --teacher ai
    with pytest.raises(SystemExit):
        op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--teacher", "ai",
                 "--preferences", os.path.join(log, "preferences.h5"), "--reward-only", "--log-dir", log])
    with pytest.raises(SystemExit):
        op.main(["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--teacher", "ai",
                 "--ai-labels", "0", "--reward-only", "--log-dir", log])


def test_critic_teacher_flags_are_checked(dataset, tmp_path, capsys):
    # the end-to-end run of --teacher critic is in tests/experiments/test_collect.py, on collect's own agent
    path, _ = dataset
    base = ["--env", "point_mass", "--backend", "jax", "--dataset-path", path, "--reward-only",
            "--log-dir", str(tmp_path)]
    with pytest.raises(SystemExit):
        op.main(base + ["--critic-score", "advantage"])
    assert "--critic-path and --critic-score need --teacher critic" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        op.main(base + ["--teacher", "critic", "--preferences", path])
    assert "--teacher critic labels synthesised queries" in capsys.readouterr().err
    with pytest.raises(ValueError, match="point_mass-expert-sac.msgpack: cannot read the parameter file"):
        op.main(base + ["--teacher", "critic"])  # no agent beside a dataset that was not collected here
