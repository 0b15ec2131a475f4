import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.transformer import Transformer, TransformerConfig, empty_cache, generate, init_params

CFG = TransformerConfig(vocab_size=16, context=12, layers=2, width=32, heads=4)


@pytest.fixture(scope="module")
def model_params():
    m = Transformer(CFG)
    return m, init_params(m, jax.random.PRNGKey(0))


def test_causal_mask_future_tokens_do_not_change_past_logits(model_params):
    m, p = model_params
    toks = jax.random.randint(jax.random.PRNGKey(1), (3, 12), 0, 16)
    changed = toks.at[:, 7:].set((toks[:, 7:] + 5) % 16)
    a, sa, _ = m.apply(p, toks)
    b, sb, _ = m.apply(p, changed)
    np.testing.assert_allclose(a[:, :7], b[:, :7], atol=1e-6)
    np.testing.assert_allclose(sa[:, :7], sb[:, :7], atol=1e-6)
    assert np.abs(np.asarray(a[:, 7:] - b[:, 7:])).max() > 1e-3  # and the future does change


def test_kv_cache_decoding_matches_the_full_pass(model_params):
    m, p = model_params
    toks = jax.random.randint(jax.random.PRNGKey(2), (2, 12), 0, 16)
    full, scalar, _ = m.apply(p, toks)
    cache = empty_cache(CFG, 2)
    logits, _, cache = m.apply(p, toks[:, :5], cache, 0)  # prefill 5, then one token at a time
    outs = [logits]
    for t in range(5, 12):
        l, _, cache = m.apply(p, toks[:, t:t + 1], cache, t)
        outs.append(l)
    np.testing.assert_allclose(jnp.concatenate(outs, 1), full, atol=1e-5)


def test_generate_greedy_matches_argmax_of_full_passes_and_stops_at_eos(model_params):
    m, p = model_params
    prefix = jnp.array([[1, 5, 6], [1, 7, 8]], jnp.int32)
    seqs = jax.jit(lambda k: generate(m, p, k, prefix, 6, temperature=0.0))(jax.random.PRNGKey(0))
    assert seqs.shape == (2, 12)
    for b in range(2):  # greedy: each generated token is the argmax of a full pass over what precedes it
        for t in range(3, 9):
            if int(seqs[b, t - 1]) == 2 or (t > 3 and (np.asarray(seqs[b, 3:t]) == 2).any()):
                assert int(seqs[b, t]) == 0  # PAD after EOS
                continue
            logits, _, _ = m.apply(p, seqs[b:b + 1])
            assert int(seqs[b, t]) == int(jnp.argmax(logits[0, t - 1]))
    with pytest.raises(ValueError, match="exceed the context"):
        generate(m, p, jax.random.PRNGKey(0), prefix, 10)


def test_bad_config_fails_clearly():
    with pytest.raises(ValueError, match="divisible"):
        init_params(Transformer(CFG._replace(width=30)), jax.random.PRNGKey(0))
