import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.preference import (PreferenceConfig, PreferenceHparams, make_reward_model, rankings_to_pairs,
                               select_queries, true_order_accuracy)
from rl_core import hparams as hp_lib
from rl_core.losses import bradley_terry_loss, plackett_luce_loss, ranking_to_pairs
from rl_core.types import PreferenceBatch, RankingBatch, Segment
from tests.helpers import assert_vmap_matches_separate_runs


def _sig(x):
    return 1 / (1 + np.exp(-x))


def test_bradley_terry_tie_and_smoothing_against_hand_computation():
    ra, rb = jnp.array([2.0, 0.0, 1.0]), jnp.array([1.0, 1.5, 1.0])
    label = jnp.array([1.0, 0.0, 0.5])
    p = _sig(np.array([1.0, -1.5, 0.0]))
    want = [-np.log(p[0]), -np.log(1 - p[1]), -0.5 * np.log(p[2]) - 0.5 * np.log(1 - p[2])]
    np.testing.assert_allclose(bradley_terry_loss(ra, rb, label), want, rtol=1e-6)
    y = 1 * 0.8 + 0.1  # ε = 0.2
    np.testing.assert_allclose(bradley_terry_loss(ra[:1], rb[:1], label[:1], 0.2),
                               [-y * np.log(p[0]) - (1 - y) * np.log(1 - p[0])], rtol=1e-6)


def test_plackett_luce_against_hand_computation_and_reduces_to_bt_for_two():
    r = np.array([0.3, 2.0, -1.0])  # already ordered best first
    want = -(r[0] - np.log(np.exp(r).sum())) - (r[1] - np.log(np.exp(r[1:]).sum()))
    np.testing.assert_allclose(plackett_luce_loss(jnp.asarray(r)), want, rtol=1e-6)
    np.testing.assert_allclose(plackett_luce_loss(jnp.array([[1.0, 0.2]])), bradley_terry_loss(1.0, 0.2, 1.0)[None],
                               rtol=1e-6)


def _segments(key, shape, h=4, obs_dim=3, act_dim=2):
    k1, k2, k3 = jax.random.split(key, 3)
    obs = jax.random.normal(k1, shape + (h, obs_dim))
    return Segment(obs=obs, action=jax.random.uniform(k2, shape + (h, act_dim), minval=-1, maxval=1),
                   next_obs=jax.random.normal(k3, shape + (h, obs_dim)), reward=obs[..., 0])


def test_ranking_to_pairs_count_and_orientation():
    w, l = ranking_to_pairs(4)
    assert w.shape == (6,) and (np.asarray(w) < np.asarray(l)).all()
    segs = _segments(jax.random.PRNGKey(0), (2, 4))
    order = jnp.array([[2, 0, 3, 1], [0, 1, 2, 3]])
    pairs = rankings_to_pairs(RankingBatch(segments=segs, order=order, weight=jnp.ones(2)))
    assert pairs.label.shape == (12,) and (np.asarray(pairs.label) == 1).all()
    rank_of = {int(s): i for i, s in enumerate(order[0])}
    for p in range(6):  # query 0: every winner is ranked above its loser
        wi = int(np.argmax((np.asarray(segs.obs[0]) == np.asarray(pairs.a.obs[p])).all(axis=(1, 2))))
        li = int(np.argmax((np.asarray(segs.obs[0]) == np.asarray(pairs.b.obs[p])).all(axis=(1, 2))))
        assert rank_of[wi] < rank_of[li]


def _linear_pairs(key, n, w_true, h=5, obs_dim=4, act_dim=2):
    k_a, k_b = jax.random.split(key)
    a, b = _segments(k_a, (n,), h, obs_dim, act_dim), _segments(k_b, (n,), h, obs_dim, act_dim)

    def true_r(seg):
        return jnp.concatenate([seg.obs, seg.action], -1) @ w_true
    a, b = a.replace(reward=true_r(a)), b.replace(reward=true_r(b))
    label = (a.reward.sum(-1) > b.reward.sum(-1)).astype(jnp.float32)
    return PreferenceBatch(a=a, b=b, label=label, weight=jnp.ones(n))


def test_reward_model_recovers_a_linear_reward_from_oracle_preferences():
    w_true = jax.random.normal(jax.random.PRNGKey(7), (6,))
    train = _linear_pairs(jax.random.PRNGKey(1), 2000, w_true)
    held = _linear_pairs(jax.random.PRNGKey(2), 1000, w_true)
    rm = make_reward_model(PreferenceConfig(hidden_sizes=(64, 64), output_activation=None))
    state = rm.init(jax.random.PRNGKey(0), 4, 2, PreferenceHparams(lr=1e-3))

    @jax.jit
    def fit(state):
        def one(s, k):
            idx = jax.random.randint(k, (128,), 0, 2000)
            return rm.update(s, jax.tree.map(lambda x: x[idx], train))
        return jax.lax.scan(one, state, jax.random.split(jax.random.PRNGKey(3), 1500))
    state, m = fit(state)
    ra, rb = rm.segment_returns(state, held.a).mean(0), rm.segment_returns(state, held.b).mean(0)
    correct = (ra > rb) == (held.label > 0.5)
    acc = float(correct.mean())
    assert acc >= 0.95, acc
    # the shared held-out metric: the same number, masked pairs and true-return ties left out
    assert float(true_order_accuracy(rm, state, held.a, held.b)) == pytest.approx(acc)
    assert float(true_order_accuracy(rm, state, held.a, held.b, jnp.arange(1000) < 500)) == pytest.approx(
        float(correct[:500].mean()))
    tied_b = held.b.replace(reward=held.b.reward.at[:100].set(held.a.reward[:100]))
    assert float(true_order_accuracy(rm, state, held.a, tied_b)) == pytest.approx(float(correct[100:].mean()))
    assert float(m["preference_loss"][-100:].mean()) < float(m["preference_loss"][:100].mean())


def test_disagreement_selection_picks_largest_ensemble_spread():
    rm = make_reward_model(PreferenceConfig(hidden_sizes=(16,), ensemble_size=5))
    state = rm.init(jax.random.PRNGKey(0), 3, 2)
    cand = _linear_pairs(jax.random.PRNGKey(4), 64, jnp.ones(5), h=4, obs_dim=3, act_dim=2)
    idx = select_queries(rm, state, jax.random.PRNGKey(5), cand, 8, "disagreement")
    spread = np.asarray(rm.preference_probs(state, cand.a, cand.b).std(0))
    np.testing.assert_array_equal(np.sort(np.asarray(idx)), np.sort(np.argsort(-spread)[:8]))
    ent = select_queries(rm, state, jax.random.PRNGKey(5), cand, 8, "entropy")
    p = np.clip(np.asarray(rm.preference_probs(state, cand.a, cand.b).mean(0)), 1e-6, 1 - 1e-6)
    h = -(p * np.log(p) + (1 - p) * np.log(1 - p))
    np.testing.assert_array_equal(np.sort(np.asarray(ent)), np.sort(np.argsort(-h)[:8]))
    masked = cand.replace(weight=cand.weight.at[np.argsort(-spread)[:8]].set(0.0))  # invalid pairs come last
    idx2 = np.asarray(select_queries(rm, state, jax.random.PRNGKey(5), masked, 8, "disagreement"))
    assert not set(idx2) & set(np.argsort(-spread)[:8].tolist())
    with pytest.raises(ValueError, match="selection"):
        select_queries(rm, state, jax.random.PRNGKey(5), cand, 8, "largest")
    with pytest.raises(ValueError, match="candidate pool"):
        select_queries(rm, state, jax.random.PRNGKey(5), cand, 65, "uniform")
    # a traced index into SELECTIONS (for runs vmapped over the method) gives each named method's picks
    from agents.preference import SELECTIONS, query_scores
    by_index = jax.jit(jax.vmap(lambda m: select_queries(rm, state, jax.random.PRNGKey(5), cand, 8, m)))(
        jnp.arange(len(SELECTIONS)))
    for i, name in enumerate(SELECTIONS):
        np.testing.assert_array_equal(by_index[i], select_queries(rm, state, jax.random.PRNGKey(5), cand, 8, name))
        np.testing.assert_array_equal(query_scores(rm, state, jax.random.PRNGKey(6), cand, jnp.asarray(i)),
                                      query_scores(rm, state, jax.random.PRNGKey(6), cand, name))


def test_evaluate_is_the_weighted_member_mean_nll_and_takes_no_step():
    rm = make_reward_model(PreferenceConfig(hidden_sizes=(16,), ensemble_size=3))
    state = rm.init(jax.random.PRNGKey(0), 3, 2, PreferenceHparams(label_smoothing=0.2))
    batch = _linear_pairs(jax.random.PRNGKey(4), 32, jnp.ones(5), h=4, obs_dim=3, act_dim=2)
    batch = batch.replace(label=batch.label.at[:4].set(0.5), weight=batch.weight.at[4:8].set(0.0))
    m = rm.evaluate(state, batch)
    d = np.asarray(rm.segment_returns(state, batch.a) - rm.segment_returns(state, batch.b), np.float64)  # [M, B]
    y, w = np.asarray(batch.label, np.float64), np.asarray(batch.weight, np.float64)
    log_sig = lambda x: -np.logaddexp(0.0, -x)  # noqa: E731
    nll = -(y * log_sig(d) + (1 - y) * log_sig(-d)).mean(0)  # no smoothing: a validation loss
    assert float(m["preference_loss"]) == pytest.approx((w * nll).sum() / w.sum(), rel=1e-5)
    mean_d = d.mean(0)
    decided = (w > 0) & (y != 0.5)
    assert float(m["preference_accuracy"]) == pytest.approx(((mean_d > 0) == (y > 0.5))[decided].mean())
    assert int(state.step) == 0 and jax.jit(rm.evaluate)(state, batch)["preference_loss"].shape == ()


def test_plackett_luce_update_learns_rankings():
    w_true = jnp.array([1.0, -1.0, 0.5, 0.0, 0.3])
    segs = _segments(jax.random.PRNGKey(8), (512, 3), h=4, obs_dim=3, act_dim=2)
    ret = (jnp.concatenate([segs.obs, segs.action], -1) @ w_true).sum(-1)
    order = jnp.argsort(-ret, axis=-1).astype(jnp.int32)
    batch = RankingBatch(segments=segs, order=order, weight=jnp.ones(512))
    rm = make_reward_model(PreferenceConfig(hidden_sizes=(32,), output_activation=None))
    state = rm.init(jax.random.PRNGKey(0), 3, 2, PreferenceHparams(lr=3e-3))
    state, m = jax.jit(lambda s: jax.lax.scan(lambda s, _: rm.update_rankings(s, batch), s, None, length=300))(state)
    assert float(m["preference_accuracy"][-1]) > 0.85  # the predicted best matches the true best


def test_update_vmaps_over_seeds_and_traced_hparams():
    rm = make_reward_model(PreferenceConfig(hidden_sizes=(16,)))
    batch = _linear_pairs(jax.random.PRNGKey(9), 32, jnp.ones(5), h=3, obs_dim=3, act_dim=2)

    def train(key, hp):
        s = rm.init(key, 3, 2, hp)
        s, m = jax.lax.scan(lambda s, _: rm.update(s, batch), s, None, length=5)
        return s.params, m["preference_loss"]
    hps = hp_lib.stack([PreferenceHparams(lr=1e-3, label_smoothing=0.0), PreferenceHparams(lr=3e-3, weight_decay=1e-2,
                                                                                          label_smoothing=0.1)])
    assert_vmap_matches_separate_runs(train, jax.random.split(jax.random.PRNGKey(0), 2), hps)


def test_bad_config_and_hparams_fail_clearly():
    with pytest.raises(ValueError, match="inputs"):
        make_reward_model(PreferenceConfig(inputs="xyz"))
    with pytest.raises(ValueError, match="label_smoothing"):
        make_reward_model().init(jax.random.PRNGKey(0), 3, 2, PreferenceHparams(label_smoothing=1.5))
    with pytest.raises(ValueError, match="lr"):
        make_reward_model().init(jax.random.PRNGKey(0), 3, 2, PreferenceHparams(lr=-1.0))


def test_reward_shift_moves_the_standardised_reward_by_a_traced_constant():
    rm = make_reward_model(PreferenceConfig(hidden_sizes=(16,)))
    obs, act = jax.random.normal(jax.random.PRNGKey(1), (64, 3)), jax.random.normal(jax.random.PRNGKey(2), (64, 2))

    def rewards(shift):
        s = rm.init(jax.random.PRNGKey(0), 3, 2, PreferenceHparams(reward_shift=shift))
        s = rm.fit_normalizer(s, obs, act, obs)
        return rm.reward(s, obs, act, obs)
    r = jax.jit(jax.vmap(rewards))(jnp.array([0.0, 1.0, -0.5]))  # one compiled program over three shifts
    np.testing.assert_allclose(float(r[0].mean()), 0.0, atol=1e-5)  # standardised: mean 0, std 1 on visited
    np.testing.assert_allclose(float(r[0].std()), 1.0, atol=1e-3)
    np.testing.assert_allclose(np.asarray(r[1] - r[0]), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.asarray(r[2] - r[0]), -0.5, atol=1e-5)
    with pytest.raises(ValueError, match="reward_shift"):
        rm.init(jax.random.PRNGKey(0), 3, 2, PreferenceHparams(reward_shift=float("nan")))
