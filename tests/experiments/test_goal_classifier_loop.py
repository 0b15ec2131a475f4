import jax
import pytest

from agents.goal_classifier import ClassifierHparams
from agents.sac import SACHparams
from experiments.goal_classifier import GoalConfig, make_goal_rl, query_schedule_end
from rl_core import driver

TINY = GoalConfig(task="point_mass", num_envs=4, buffer_rows=200, warmup_steps=5, sac_batch_size=32,
                  hidden_sizes=(16, 16), classifier_hidden=(16, 16), classifier_batch_size=32, classifier_every=2,
                  classifier_steps=4, pretrain_steps=50, query_every=3, queries_per_round=4, query_budget=5)
# the active-query test runs the loop on MJX; the others use the closed-form point mass, which
# compiles in a fraction of MJX's time and behaves the same away from the walls
FAST = TINY._replace(backend="jax")


def _run(config, iterations=60):
    init, step, _, _ = make_goal_rl(config)
    carry = jax.jit(init)(jax.random.PRNGKey(0), SACHparams(), ClassifierHparams(lr=3e-3))
    res = driver.run(step, carry, driver.DriverConfig(num_iterations=iterations, chunk_size=20, progress=False))
    return res


def test_adversarial_loop_compiles_once_and_trains_the_classifier_on_policy_states():
    adv = _run(FAST._replace(mode="adversarial"))
    naive = _run(FAST._replace(mode="naive"))
    assert adv.trace_count == 1
    # the adversarial classifier has seen the visited states as negatives, so it rates them lower
    # and classifies them better than the frozen naive one
    assert adv.history[-1]["classifier_reward"] < naive.history[-1]["classifier_reward"]
    assert adv.history[-1]["policy_state_accuracy"] > naive.history[-1]["policy_state_accuracy"]
    assert adv.history[-1]["positive_fraction"] == pytest.approx(0.5)


def test_without_balancing_the_positive_share_follows_every_visited_state():
    iterations, config = 60, FAST._replace(mode="adversarial", balanced=False, num_success_examples=20)
    res = _run(config, iterations)
    # the last classifier round (iteration 58) sees 59 rows of 4 envs against 20 success examples
    visited = (iterations - 1) * config.num_envs
    assert res.history[-1]["positive_fraction"] == pytest.approx(20 / (20 + visited), abs=0.07)
    assert res.history[-1]["positive_fraction"] < 20 / (20 + config.classifier_batch_size) - 0.15


def test_active_queries_respect_the_budget_and_the_schedule():
    config = TINY._replace(mode="raq", query_every=30)  # rounds of 4 at iterations 0 and 30 (chunks of 20)
    res = _run(config)
    used = [r["queries_used_total"] for r in res.history]
    assert used == [4, 5, 5]
    assert 20 <= query_schedule_end(config) < 40  # the round that spends the last query falls in the second chunk
    added = res.history[-1]["positives_total"] - TINY.num_success_examples
    assert 0 <= added <= used[-1]


def test_bad_configuration_fails_clearly():
    with pytest.raises(ValueError, match="mode"):
        make_goal_rl(TINY._replace(mode="vice"))
    with pytest.raises(ValueError, match="num_success_examples"):
        make_goal_rl(TINY._replace(num_success_examples=0))
    with pytest.raises(ValueError, match="unknown goal task"):
        make_goal_rl(TINY._replace(task="maze"))
    with pytest.raises(ValueError, match="negative_window"):
        make_goal_rl(TINY._replace(negative_window=-1))
    with pytest.raises(ValueError, match="queries_per_round"):
        make_goal_rl(TINY._replace(queries_per_round=0))
    with pytest.raises(ValueError, match=r"dropout must be in \[0, 1\), got 1.0"):
        make_goal_rl(TINY._replace(classifier_dropout=1.0))
    with pytest.raises(ValueError, match="negative_window .* more than the buffer holds"):
        make_goal_rl(TINY._replace(negative_window=TINY.buffer_rows + 1))
    with pytest.raises(ValueError, match=r"classifier_ignore must be distinct observation dimensions in \[0, 8\)"):
        make_goal_rl(FAST._replace(classifier_ignore=(2, 8)))
    with pytest.raises(ValueError, match="classifier_ignore must be distinct"):
        make_goal_rl(FAST._replace(classifier_ignore=(2, 2)))
    with pytest.raises(ValueError, match="hides all 8 observation dimensions"):
        make_goal_rl(FAST._replace(classifier_ignore=tuple(range(8))))
    # a mixed program's runs say what they are; other programs' runs are their program's mode
    from experiments.goal_classifier import goal_variant
    init, *_ = make_goal_rl(FAST._replace(mode="mixed"))
    with pytest.raises(ValueError, match="variant= .* is for mode='mixed' programs, and one of those needs it"):
        init(jax.random.PRNGKey(0))
    init, *_ = make_goal_rl(FAST)
    with pytest.raises(ValueError, match="this program's mode is 'adversarial'"):
        init(jax.random.PRNGKey(0), variant=goal_variant("naive"))
    with pytest.raises(ValueError, match="a run's mode must be one of"):
        goal_variant("mixed")


def test_ignored_dimensions_never_reach_the_classifier():
    from agents.goal_classifier import ClassifierConfig, make_goal_classifier
    from experiments.goal_classifier import ignoring, loop_classifier
    import jax.numpy as jnp
    import numpy as np
    clf = make_goal_classifier(ClassifierConfig(hidden_sizes=(16,), batch_size=16))
    blind = ignoring(clf, (1, 3), 4)
    state = clf.init(jax.random.PRNGKey(0), 4)
    obs = jax.random.normal(jax.random.PRNGKey(1), (50, 4))
    moved = obs.at[:, jnp.array([1, 3])].set(jax.random.normal(jax.random.PRNGKey(2), (50, 2)))
    np.testing.assert_array_equal(blind.logits(state, obs), blind.logits(state, moved))
    np.testing.assert_array_equal(blind.reward(state, obs), blind.reward(state, moved))
    assert not np.allclose(clf.logits(state, obs), clf.logits(state, moved))
    # updates see the zeroed inputs too: pools that differ only in ignored dimensions train alike
    update = jax.jit(blind.update)
    a, _ = update(state, obs[:25], obs[25:])
    b, _ = update(state, moved[:25], moved[25:])
    for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)):
        np.testing.assert_array_equal(x, y)
    # and the loop's classifier is the blind one: after its pre-training (in init), Adam's second
    # moment of the first layer's kernel is exactly 0 on the rows of the ignored inputs only
    config = FAST._replace(classifier_ignore=(2, 3))
    init, _, _, _ = make_goal_rl(config)
    loop_clf = jax.jit(init)(jax.random.PRNGKey(0), SACHparams(), ClassifierHparams()).clf
    opt = loop_clf.opt
    nu = [leaf for path, leaf in jax.tree_util.tree_leaves_with_path(opt)
          if "nu" in jax.tree_util.keystr(path) and "Dense_0" in jax.tree_util.keystr(path)
          and "kernel" in jax.tree_util.keystr(path)]
    rows = np.abs(np.asarray(nu[0])).sum(1)  # one per observation dimension
    assert len(nu) == 1 and rows.shape == (8,)
    assert (rows[[2, 3]] == 0).all() and (rows[[0, 1, 4, 5, 6, 7]] > 0).all()
    # loop_classifier(config), which tools such as the feature probe use to read carry.clf, is blind too
    reader = loop_classifier(config, 8)
    obs8 = jax.random.normal(jax.random.PRNGKey(3), (20, 8))
    np.testing.assert_array_equal(reader.logits(loop_clf, obs8), reader.logits(loop_clf, obs8.at[:, 2:4].set(5.0)))
    assert not np.allclose(reader.logits(loop_clf, obs8), reader.logits(loop_clf, obs8.at[:, 0].set(5.0)))


def test_the_logit_reward_option_reaches_the_loop():
    # random actions throughout (warmup), so both runs see the same states and train the same
    # classifier; only the reward differs: logit z against log sigmoid(z) = z - log(1 + e^z) < z
    config = FAST._replace(mode="adversarial", warmup_steps=100)
    log_d = _run(config, iterations=40).history
    logit = _run(config._replace(classifier_reward="logit"), iterations=40).history
    for a, b in zip(log_d, logit):
        assert a["policy_state_accuracy"] == pytest.approx(b["policy_state_accuracy"])
        assert a["classifier_reward"] < 0 and b["classifier_reward"] > a["classifier_reward"]
    with pytest.raises(ValueError, match="reward"):
        make_goal_rl(TINY._replace(classifier_reward="prob"))


def test_a_negative_window_reaches_the_loop():
    # same seed and states until the classifier's first round; negatives from the last 2 vector
    # steps train a different classifier than negatives from the whole buffer
    config = FAST._replace(mode="adversarial", warmup_steps=100)
    full = _run(config, iterations=20)
    recent = _run(config._replace(negative_window=2), iterations=20)
    assert recent.trace_count == 1 and recent.history[-1]["positive_fraction"] == pytest.approx(0.5)
    assert recent.history[-1]["classifier_reward"] != pytest.approx(full.history[-1]["classifier_reward"])


def test_an_action_cost_comes_off_the_classifier_reward_in_the_classifier_modes_only():
    import jax.numpy as jnp
    import numpy as np

    from agents.goal_classifier import ClassifierConfig, make_goal_classifier
    from experiments import goal_compare as gc
    from experiments.goal_classifier import classifier_sac_reward
    from rl_core.types import Transition
    clf = make_goal_classifier(ClassifierConfig(hidden_sizes=(16,), batch_size=16))
    state = clf.init(jax.random.PRNGKey(0), 4)
    k_o, k_a = jax.random.split(jax.random.PRNGKey(1))
    batch = Transition(obs=jnp.zeros((6, 4)), action=jax.random.uniform(k_a, (6, 2), minval=-1, maxval=1),
                       reward=jnp.zeros(6), next_obs=jax.random.normal(k_o, (6, 4)),
                       terminated=jnp.zeros(6, bool), truncated=jnp.zeros(6, bool))
    r_clf = np.asarray(clf.reward(state, batch.next_obs))
    a = np.asarray(batch.action)
    np.testing.assert_allclose(classifier_sac_reward(FAST, clf, state, batch), r_clf)
    np.testing.assert_allclose(classifier_sac_reward(FAST._replace(action_cost=0.3), clf, state, batch),
                               r_clf - 0.3 * (a ** 2).sum(1), rtol=1e-6)
    # it reaches the loop: from iteration 5 (the end of the warm-up) SAC trains on another reward
    config = FAST._replace(mode="adversarial")
    plain, costly = _run(config, iterations=20), _run(config._replace(action_cost=1.0), iterations=20)
    assert costly.trace_count == 1
    assert plain.history[-1]["critic_loss"] != pytest.approx(costly.history[-1]["critic_loss"], rel=1e-2)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="action_cost must be a finite number >= 0"):
            make_goal_rl(FAST._replace(action_cost=bad))
    # goal_compare's oracle row ignores the cost, so one oracle row serves every cost
    base = FAST._replace(action_cost=0.1)
    assert gc.variant_config("oracle", base)[0].action_cost == 0.0
    assert gc.variant_config("adversarial", base)[0].action_cost == 0.1


def test_the_command_refuses_a_used_log_dir_and_a_killed_run_resumes_to_the_same_result(tmp_path):
    import os
    import shutil

    from experiments import goal_classifier as cmd
    args = ["--task", "point_mass", "--backend", "jax", "--iterations", "80", "--num-envs", "4", "--hidden", "16",
            "--chunk", "40", "--eval-envs", "2", "--updates-per-step", "1", "--no-progress"]
    whole = cmd.main(args + ["--log-dir", str(tmp_path / "whole")])
    assert whole["compiled_step_traces"] == 1 and 0.0 <= whole["final"]["true_success_rate"] <= 1.0
    with pytest.raises(ValueError, match="already holds a checkpoint .iteration 80. of an earlier run: pass --resume"):
        cmd.main(args + ["--log-dir", str(tmp_path / "whole")])
    # checkpointed after every chunk, then killed before the last checkpoint: --resume continues from 40
    cmd.main(args + ["--log-dir", str(tmp_path / "cut"), "--checkpoint-minutes", "0"])
    shutil.rmtree(tmp_path / "cut" / "checkpoints" / "80")
    resumed = cmd.main(args + ["--log-dir", str(tmp_path / "cut"), "--resume"])
    for k, v in whole["final"].items():
        if k != "iterations_per_s":  # wall clock
            assert resumed["final"][k] == pytest.approx(v, rel=1e-5, abs=1e-6), k
    assert os.path.exists(tmp_path / "cut" / "summary.json")
