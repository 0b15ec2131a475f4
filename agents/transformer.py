"""A small decoder-only transformer in flax with a key-value cache, a scalar head and a jitted sampler.

    model = Transformer(TransformerConfig(vocab_size=16, context=16))
    params = model.init(key, jnp.zeros((1, 16), jnp.int32))
    logits, scalar, cache = model.apply(params, tokens)               # full causal pass, pos 0
    logits, scalar, cache = model.apply(params, tok[:, None], cache, pos)  # one cached decoding step
    seqs = generate(model, params, key, prefix, max_new, temperature)  # lax.scan with the cache

Every call writes its tokens' keys and values into a cache of the full context length at `pos`
and attends to cache positions <= its own, so a full pass is just a prefill of an empty cache, and
cached decoding computes exactly what the full pass does (tests check both the causal mask and the
equivalence). Pre-LayerNorm blocks (attention, 4x GELU MLP), learned positional embeddings. The
scalar head (one number per position) is the value head of a PPO policy or the output of a reward
model; language models simply ignore it.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

NEG_INF = -1e9


class TransformerConfig(NamedTuple):
    vocab_size: int
    context: int
    layers: int = 2
    width: int = 128
    heads: int = 4
    mlp_ratio: int = 4
    dtype: str | None = None  # "bfloat16" for the matmuls on a GPU; parameters stay float32

    def check(self):
        if self.width % self.heads:
            raise ValueError(f"width ({self.width}) must be divisible by heads ({self.heads})")
        for f in ("vocab_size", "context", "layers", "width", "heads"):
            if getattr(self, f) <= 0:
                raise ValueError(f"{f} must be positive, got {getattr(self, f)}")


class Cache(NamedTuple):
    k: jax.Array  # [layers, B, context, heads, head_dim]
    v: jax.Array


def empty_cache(config: TransformerConfig, batch: int) -> Cache:
    shape = (config.layers, batch, config.context, config.heads, config.width // config.heads)
    dt = jnp.bfloat16 if config.dtype == "bfloat16" else jnp.float32
    return Cache(jnp.zeros(shape, dt), jnp.zeros(shape, dt))


class Block(nn.Module):
    config: TransformerConfig

    @nn.compact
    def __call__(self, x, k_cache, v_cache, pos):
        c = self.config
        dt = jnp.bfloat16 if c.dtype == "bfloat16" else None
        b, t, _ = x.shape
        hd = c.width // c.heads
        h = nn.LayerNorm(dtype=dt)(x)
        qkv = nn.Dense(3 * c.width, use_bias=False, dtype=dt)(h).reshape(b, t, 3, c.heads, hd)
        q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
        k_cache = jax.lax.dynamic_update_slice(k_cache, k.astype(k_cache.dtype), (0, pos, 0, 0))
        v_cache = jax.lax.dynamic_update_slice(v_cache, v.astype(v_cache.dtype), (0, pos, 0, 0))
        att = jnp.einsum("bthd,bshd->bhts", q, k_cache.astype(q.dtype)) / jnp.sqrt(hd).astype(q.dtype)
        allowed = jnp.arange(c.context)[None, :] <= (pos + jnp.arange(t))[:, None]  # [t, s] causal over the cache
        att = jnp.where(allowed[None, None], att.astype(jnp.float32), NEG_INF)
        att = jax.nn.softmax(att, axis=-1).astype(q.dtype)
        out = jnp.einsum("bhts,bshd->bthd", att, v_cache.astype(q.dtype)).reshape(b, t, c.width)
        x = x + nn.Dense(c.width, dtype=dt)(out).astype(x.dtype)
        h = nn.LayerNorm(dtype=dt)(x)
        h = nn.Dense(c.mlp_ratio * c.width, dtype=dt)(h)
        x = x + nn.Dense(c.width, dtype=dt)(nn.gelu(h)).astype(x.dtype)
        return x, k_cache, v_cache


class Transformer(nn.Module):
    """Returns (logits [B, T, vocab], scalar [B, T], cache) for tokens [B, T] written at `pos`."""

    config: TransformerConfig

    @nn.compact
    def __call__(self, tokens, cache: Cache | None = None, pos=0):
        c = self.config
        b, t = tokens.shape
        if cache is None:
            cache = empty_cache(c, b)
        x = nn.Embed(c.vocab_size, c.width)(tokens) + nn.Embed(c.context, c.width)(pos + jnp.arange(t))[None]
        ks, vs = [], []
        for i in range(c.layers):
            x, k_i, v_i = Block(c, name=f"block_{i}")(x, cache.k[i], cache.v[i], pos)
            ks.append(k_i)
            vs.append(v_i)
        x = nn.LayerNorm()(x)
        logits = nn.Dense(c.vocab_size, name="lm_head")(x)
        scalar = nn.Dense(1, name="scalar_head")(x)[..., 0]
        return logits.astype(jnp.float32), scalar.astype(jnp.float32), Cache(jnp.stack(ks), jnp.stack(vs))


def init_params(model: Transformer, key) -> dict:
    model.config.check()
    return model.init(key, jnp.zeros((1, model.config.context), jnp.int32))


def token_logprobs(model: Transformer, params, seqs: jax.Array):
    """(log p(seq[t+1] | seq[:t+1]) [B, T-1], scalar head [B, T], entropy [B, T-1]) from one full pass."""
    logits, scalar, _ = model.apply(params, seqs)
    logp = jax.nn.log_softmax(logits[:, :-1], axis=-1)
    taken = jnp.take_along_axis(logp, seqs[:, 1:, None], axis=-1)[..., 0]
    entropy = -jnp.sum(jnp.exp(logp) * logp, axis=-1)
    return taken, scalar, entropy


def generate(model: Transformer, params, key, prefix: jax.Array, max_new: int, temperature=1.0, eos: int = 2,
             pad: int = 0) -> jax.Array:
    """Sample `max_new` tokens after `prefix` [B, P] with the KV cache, in one `lax.scan`.

    Returns full sequences [B, context]: prefix, sampled tokens (PAD after the first EOS), PAD.
    `temperature` may be traced; 0 gives greedy decoding.
    """
    c = model.config
    b, p = prefix.shape
    if p + max_new > c.context:
        raise ValueError(f"prefix ({p}) + max_new ({max_new}) tokens exceed the context ({c.context})")
    logits, _, cache = model.apply(params, prefix, empty_cache(c, b), 0)
    temperature = jnp.asarray(temperature, jnp.float32)

    def sample(k, logit):
        greedy = jnp.argmax(logit, -1)
        drawn = jax.random.categorical(k, logit / jnp.maximum(temperature, 1e-6), axis=-1)
        return jnp.where(temperature > 0, drawn, greedy).astype(jnp.int32)

    def body(carry, k):
        cache, last_logits, done, pos = carry
        tok = sample(k, last_logits)
        tok = jnp.where(done, pad, tok)
        done = jnp.logical_or(done, tok == eos)
        logits, _, cache = model.apply(params, tok[:, None], cache, pos)
        return (cache, logits[:, -1], done, pos + 1), tok

    init = (cache, logits[:, -1], jnp.zeros((b,), bool), jnp.asarray(p, jnp.int32))
    _, toks = jax.lax.scan(body, init, jax.random.split(key, max_new))
    seqs = jnp.concatenate([prefix, toks.T, jnp.full((b, c.context - p - max_new), pad, jnp.int32)], axis=1)
    return seqs


@functools.lru_cache(maxsize=8)
def _full_logits(model: Transformer):
    return jax.jit(lambda prm, s: model.apply(prm, s)[0])


def generate_uncached(model: Transformer, params, key, prefix, max_new, temperature=1.0, eos: int = 2, pad: int = 0):
    """The naive sampler most tutorials show: a Python loop, one full forward pass (a separate `jit` call) per
    new token and no cache. Kept as the speed baseline of `experiments.bench.rlhf_speed`."""
    c = model.config
    b, p = prefix.shape
    seqs = jnp.concatenate([prefix, jnp.full((b, c.context - p), pad, jnp.int32)], axis=1)
    done = jnp.zeros((b,), bool)
    fwd = _full_logits(model)
    for i in range(max_new):
        key, k = jax.random.split(key)
        logits = fwd(params, seqs)[:, p + i - 1]
        tok = jax.random.categorical(k, logits / temperature, axis=-1).astype(jnp.int32)
        tok = jnp.where(done, pad, tok)
        done = jnp.logical_or(done, tok == eos)
        seqs = seqs.at[:, p + i].set(tok)
    return seqs
