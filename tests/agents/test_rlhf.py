import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents import rlhf
from agents.transformer import Transformer, TransformerConfig, init_params
from envs import number_lists as task


def test_kl_penalty_rewards_against_hand_computation():
    logp = jnp.array([[-1.0, -2.0, -0.5, -3.0]])
    ref = jnp.array([[-1.5, -1.0, -0.5, -9.0]])
    mask = jnp.array([[1.0, 1.0, 1.0, 0.0]])  # the last token is past EOS
    r, kl = rlhf.kl_penalty_rewards(logp, ref, mask, jnp.array([2.0]), 0.1)
    np.testing.assert_allclose(r, [[-0.1 * 0.5, -0.1 * -1.0, 2.0, 0.0]], rtol=1e-6)
    np.testing.assert_allclose(kl, [0.5 - 1.0 + 0.0], rtol=1e-6)


def test_gae_against_hand_computation():
    r = jnp.array([[0.0, 0.5, 1.0, 9.0]])
    v = jnp.array([[0.2, 0.4, 0.6, 9.0]])
    mask = jnp.array([[1.0, 1.0, 1.0, 0.0]])
    g, lam = 0.9, 0.8
    d2 = 1.0 - 0.6
    d1 = 0.5 + g * 0.6 - 0.4
    d0 = 0.0 + g * 0.4 - 0.2
    a2 = d2
    a1 = d1 + g * lam * a2
    a0 = d0 + g * lam * a1
    adv, ret = rlhf.gae(r, v * mask, mask, g, lam)
    np.testing.assert_allclose(adv, [[a0, a1, a2, 0.0]], rtol=1e-5)
    np.testing.assert_allclose(ret, [[a0 + 0.2, a1 + 0.4, a2 + 0.6, 0.0]], rtol=1e-5)


def test_ppo_clip_loss_against_hand_computation():
    logp = jnp.log(jnp.array([[0.5, 0.9, 0.2]]))
    old = jnp.log(jnp.array([[0.25, 1.0, 0.2]]))
    adv = jnp.array([[1.0, -2.0, 3.0]])
    mask = jnp.ones((1, 3))
    ratio = np.array([2.0, 0.9, 1.0])
    surr = [min(2.0 * 1, 1.2 * 1), min(0.9 * -2, 0.9 * -2), 3.0]  # ratio 0.9 lies inside [0.8, 1.2]
    np.testing.assert_allclose(rlhf.ppo_clip_loss(logp, old, adv, mask, 0.2), -np.mean(surr), rtol=1e-6)
    assert ratio[0] > 1.2  # the first token's gain is clipped


def test_adaptive_kl_moves_toward_the_target():
    assert float(rlhf.adapt_kl(0.1, 10.0, 5.0, 0.1)) == pytest.approx(0.1 * 1.02)  # error clipped to +0.2
    assert float(rlhf.adapt_kl(0.1, 4.0, 5.0, 0.1)) == pytest.approx(0.1 * (1 - 0.02))


def test_reward_model_learns_a_toy_preference():
    """Prefer sequences with more 7s: a tiny transformer RM reaches high held-out accuracy."""
    cfg = TransformerConfig(vocab_size=16, context=10, layers=1, width=32, heads=2)
    m = Transformer(cfg)
    params = init_params(m, jax.random.PRNGKey(0))

    def pairs(key, n):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        a = jax.random.randint(k1, (n, 10), 3, 13).at[:, -1].set(2)
        b = jax.random.randint(k2, (n, 10), 3, 13).at[:, -1].set(2)
        a = jnp.where(jax.random.bernoulli(k3, 0.3, a.shape), 10, a).at[:, -1].set(2)  # token 10 = digit 7
        b = jnp.where(jax.random.bernoulli(k4, 0.15, b.shape), 10, b).at[:, -1].set(2)
        more_a = (a == 10).sum(1) > (b == 10).sum(1)
        keep = (a == 10).sum(1) != (b == 10).sum(1)
        w = jnp.where(more_a[:, None], a, b)
        l = jnp.where(more_a[:, None], b, a)
        return w[keep], l[keep]
    w, l = pairs(jax.random.PRNGKey(1), 2048)
    tx = rlhf.make_lm_optimizer(1e-3, warmup=10, total=300)
    state = rlhf.LMState(params, tx.init(params), jnp.zeros((), jnp.int32))

    @jax.jit
    def train(state):
        def one(s, k):
            i = jax.random.randint(k, (64,), 0, w.shape[0])
            return rlhf.rm_update(m, tx, s, w[i], l[i])
        return jax.lax.scan(one, state, jax.random.split(jax.random.PRNGKey(2), 300))
    state, _ = train(state)
    hw, hl = pairs(jax.random.PRNGKey(3), 1024)
    acc = float((rlhf.reward_scores(m, state.params, hw) > rlhf.reward_scores(m, state.params, hl)).mean())
    assert acc > 0.9, acc


def test_ppo_iteration_is_one_jitted_function_and_improves_a_simple_reward():
    """Reward = fraction of response tokens equal to digit 7; a few PPO iterations raise it."""
    tc = task.TaskConfig()
    cfg = TransformerConfig(vocab_size=task.VOCAB_SIZE, context=tc.context, layers=1, width=32, heads=2)
    m = Transformer(cfg)
    params = init_params(m, jax.random.PRNGKey(0))

    def prefixes(key, n):
        return jnp.concatenate([jnp.ones((n, 1), jnp.int32), task.sample_prompts(key, n)], 1)

    def reward(_, seqs):  # needs no reward model: reward_params stays ()
        resp = seqs[:, 5:]
        return ((resp == task.DIGIT0 + 7).sum(1) / jnp.maximum((resp != 0).sum(1), 1)).astype(jnp.float32)
    init, iteration = rlhf.make_ppo(m, reward, prefixes, 5, rlhf.PPOConfig(batch_size=32, max_new=tc.max_response))
    state = init(jax.random.PRNGKey(1), params, rlhf.PPOHparams(lr=3e-3, kl_coef=0.0))
    it = jax.jit(iteration)
    first = None
    for i in range(15):
        state, met, seqs = it(state)
        first = float(met["rm_score"]) if first is None else first
    assert float(met["rm_score"]) > first + 0.1
    assert it._cache_size() == 1


def test_task_bad_input_fails_clearly():
    with pytest.raises(ValueError, match="must not be empty"):
        task.demonstrations(jax.random.PRNGKey(0), 0)
    with pytest.raises(ValueError, match="exceeds the context"):
        task.pretraining_corpus(jax.random.PRNGKey(0), 4, task.TaskConfig(context=10, max_response=9))


def test_true_score_of_hand_written_responses():
    def score(prompt, response):
        toks = [task.VOCAB.index(ch) for ch in prompt]
        resp = [task.VOCAB.index(ch) if ch != "|" else task.EOS for ch in response] + [0] * 4
        return float(task.true_score(jnp.array(toks), jnp.array(resp)))
    assert score("a35:", "12345|") == pytest.approx(1.0)
    assert score("a35:", "") == 0.0
    # length 1 - 2/5, order 1, contains 0, distinct 1, ended 1
    assert score("a35:", "124|") == pytest.approx((0.6 + 1 + 0 + 1 + 1) / 5)
    # descending asked, ascending given: order 0
    assert score("d33:", "135|") == pytest.approx((1 + 0 + 1 + 1 + 1) / 5)
