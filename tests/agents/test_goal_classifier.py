import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.goal_classifier import (ClassifierConfig, ClassifierHparams, balanced_batch, check_examples,
                                    make_goal_classifier)
from rl_core import sweep
from rl_core.losses import mixup, sigmoid_bce, smooth_labels
from tests.helpers import assert_vmap_matches_separate_runs

NO_REG = ClassifierHparams(lr=3e-3, weight_decay=0.0, mixup_alpha=0.0, label_smoothing=0.0, grad_penalty=0.0)


@pytest.mark.parametrize("n_pos, n_neg", [(3, 1000), (1000, 3), (50, 50)])
def test_balanced_batches_are_exactly_half_positive_whatever_the_pool_sizes(n_pos, n_neg):
    pos, neg = jnp.ones((n_pos, 2)), jnp.zeros((n_neg, 2))
    x, y = balanced_batch(jax.random.PRNGKey(0), pos, neg, 64)
    assert float(y.mean()) == 0.5 and bool((x[:, 0] == y).all())
    _, y_unbal = balanced_batch(jax.random.PRNGKey(0), pos, neg, 4096, balanced=False)
    assert abs(float(y_unbal.mean()) - n_pos / (n_pos + n_neg)) < 0.03


def test_unbalanced_batches_follow_the_pool_that_the_negatives_were_sampled_from():
    # the compiled loop hands over a batch-sized sample of every visited state: the labels must
    # follow the size of that pool, not of the sample
    pos, neg = jnp.ones((100, 2)), jnp.zeros((32, 2))
    for pool in (10_000, 100):
        x, y = balanced_batch(jax.random.PRNGKey(1), pos, neg, 8192, balanced=False, negative_pool_size=pool)
        assert abs(float(y.mean()) - 100 / (100 + pool)) < 0.02 and bool((x[:, 0] == y).all())
    _, y = balanced_batch(jax.random.PRNGKey(1), pos, neg, 64, negative_pool_size=10_000)
    assert float(y.mean()) == 0.5  # balanced batches ignore the pool sizes


def test_label_smoothing_and_bce_by_hand():
    np.testing.assert_allclose(smooth_labels(jnp.array([0.0, 1.0]), 0.2), [0.1, 0.9])
    z, y = 0.3, 0.9
    by_hand = -(y * np.log(1 / (1 + np.exp(-z))) + (1 - y) * np.log(1 - 1 / (1 + np.exp(-z))))
    np.testing.assert_allclose(sigmoid_bce(jnp.array(z), jnp.array(y)), by_hand, rtol=1e-6)


def test_mixup_by_hand_and_off_at_alpha_zero():
    key = jax.random.PRNGKey(3)
    x, y = jnp.arange(8.0).reshape(4, 2), jnp.array([1.0, 0.0, 1.0, 0.0])
    xm, ym = mixup(key, x, y, 0.4)
    k_lam, k_perm = jax.random.split(key)
    lam = np.asarray(jax.random.beta(k_lam, 0.4, 0.4, (4,)))
    perm = np.asarray(jax.random.permutation(k_perm, 4))
    np.testing.assert_allclose(xm, lam[:, None] * np.asarray(x) + (1 - lam[:, None]) * np.asarray(x)[perm], rtol=1e-5)
    np.testing.assert_allclose(ym, lam * np.asarray(y) + (1 - lam) * np.asarray(y)[perm], rtol=1e-5)
    x0, y0 = mixup(key, x, y, 0.0)
    np.testing.assert_array_equal(x0, x) and np.testing.assert_array_equal(y0, y)


def test_gradient_penalty_of_a_linear_classifier_is_the_squared_weight_norm():
    clf = make_goal_classifier(ClassifierConfig(hidden_sizes=(), batch_size=8))
    state = clf.init(jax.random.PRNGKey(0), 3, NO_REG)
    w = np.asarray(state.params["params"]["Dense_0"]["kernel"])[:, 0]
    _, m = clf.update(state, jnp.ones((5, 3)), jnp.zeros((5, 3)))
    np.testing.assert_allclose(m["grad_penalty"], np.sum(w**2), rtol=1e-5)


def _disk(key, n):
    x = jax.random.uniform(key, (n, 2), minval=-1, maxval=1)
    return x, jnp.linalg.norm(x, axis=-1) < 0.5


def test_classifier_learns_a_separable_success_region():
    x, inside = _disk(jax.random.PRNGKey(0), 4000)
    pos, neg = x[inside], x[~inside]
    clf = make_goal_classifier(ClassifierConfig(hidden_sizes=(64, 64), batch_size=128))
    state = clf.init(jax.random.PRNGKey(1), 2, ClassifierHparams(lr=3e-3, weight_decay=1e-4, mixup_alpha=0.2,
                                                                   label_smoothing=0.05, grad_penalty=0.01))
    state, _ = jax.jit(lambda s: jax.lax.scan(lambda s, _: clf.update(s, pos, neg), s, None, length=1500))(state)
    xt, it = _disk(jax.random.PRNGKey(2), 2000)
    pred = clf.logits(state, xt) > 0
    # balanced accuracy: the classifier is trained 50/50, so judge it on both classes equally
    acc = 0.5 * (float(pred[it].mean()) + float((~pred[~it]).mean()))
    assert acc >= 0.95, acc
    r = clf.reward(state, xt)
    assert float(r.max()) <= 0.0  # log D ≤ 0
    assert float(r[it].mean()) > float(r[~it].mean())


def test_vmap_over_seeds_and_regularisation_weights_equals_separate_runs():
    clf = make_goal_classifier(ClassifierConfig(hidden_sizes=(16,), batch_size=16, dropout=0.1))
    pos, neg = jnp.ones((10, 2)), -jnp.ones((30, 2))
    configs = sweep.grid(grad_penalty=[0.0, 1.0], mixup_alpha=[0.0, 0.5])
    hp, keys, index = sweep.batch(ClassifierHparams(), configs, seeds=2)

    def train(key, h):
        s = clf.init(key, 2, h)
        for _ in range(3):
            s, _ = clf.update(s, pos, neg)
        return s.params

    assert_vmap_matches_separate_runs(train, keys, hp)


def test_bad_examples_and_hyperparameters_fail_clearly():
    with pytest.raises(ValueError, match="empty"):
        check_examples(jnp.zeros((0, 4)), 4)
    with pytest.raises(ValueError, match="observation size 3 but the environment observes 4"):
        check_examples(jnp.zeros((10, 3)), 4)
    with pytest.raises(ValueError, match=r"\[num_examples, obs_dim\]"):
        check_examples(jnp.zeros(10), 4)
    with pytest.raises(ValueError, match="NaN"):
        check_examples(jnp.full((2, 4), jnp.nan), 4)
    with pytest.raises(ValueError, match="label_smoothing"):
        make_goal_classifier().init(jax.random.PRNGKey(0), 4, ClassifierHparams(label_smoothing=1.5))
    with pytest.raises(ValueError, match="reward"):
        make_goal_classifier(ClassifierConfig(reward="prob"))
