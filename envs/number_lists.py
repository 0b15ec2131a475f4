"""A text task with a hidden, programmatic notion of a good response: ordered lists of digits.

Prompt: a direction ("a" ascending or "d" descending), a digit that must appear, and a length, then
":" (for example `a35:`: five digits, ascending, containing 3). Response: digits, then the end token.
A response can be partly right, so preferences between responses are informative. The hidden true
score (never shown to a learner; used only to simulate labellers and to evaluate) is the mean of:
- length: max(0, 1 - |L - n| / n) for requested length n;
- order: the fraction of adjacent pairs that strictly follow the direction;
- contains: 1 if the prompt's digit appears;
- distinct: distinct digits / L;
- ended: 1 if the response ends with the end token within the context.
An empty response scores 0.

Tokens (character level): PAD, BOS, EOS, the digits 0-9, "a", "d" and ":". A sequence is
`BOS prompt response EOS PAD...`, prompts are always `PROMPT_LEN` = 4 tokens.

Corpora, generated here (no downloads):
- pre-training: prompts with random digit strings of random length (the format, not the task);
- demonstrations (SFT): responses from a noisy demonstrator that breaks each criterion with
  probability `noise`, so imitation alone stays partly right.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

PAD, BOS, EOS = 0, 1, 2
DIGIT0 = 3  # tokens 3..12 are the digits 0..9
ASC, DESC, COLON = 13, 14, 15
VOCAB = ("<pad>", "<bos>", "<eos>", *"0123456789", "a", "d", ":")
VOCAB_SIZE = len(VOCAB)
PROMPT_LEN = 4  # direction, digit, length, ":"
MIN_LEN, MAX_LEN = 3, 7  # requested response lengths


class TaskConfig(NamedTuple):
    context: int = 16  # BOS + prompt (4) + response + EOS must fit
    max_response: int = 11  # response tokens the policy may generate, EOS included

    def check(self):
        if self.context < 1 + PROMPT_LEN + 2:
            raise ValueError(f"context {self.context} is too short for BOS + a {PROMPT_LEN}-token prompt + a response")
        if 1 + PROMPT_LEN + self.max_response > self.context:
            raise ValueError(f"prompt ({1 + PROMPT_LEN} tokens with BOS) + max_response ({self.max_response}) exceeds "
                             f"the context ({self.context})")


def decode(tokens) -> str:
    return "".join(VOCAB[int(t)] if int(t) > EOS else ("|" if int(t) == EOS else "") for t in tokens)


@functools.partial(jax.jit, static_argnums=1)  # jitted: one compile per n, not one per op per call
def sample_prompts(key, n: int) -> jax.Array:
    """[n, PROMPT_LEN] prompt tokens."""
    k_dir, k_dig, k_len = jax.random.split(key, 3)
    direction = jnp.where(jax.random.bernoulli(k_dir, 0.5, (n,)), ASC, DESC)
    digit = DIGIT0 + jax.random.randint(k_dig, (n,), 0, 10)
    length = DIGIT0 + jax.random.randint(k_len, (n,), MIN_LEN, MAX_LEN + 1)
    return jnp.stack([direction, digit, length, jnp.full((n,), COLON)], axis=1).astype(jnp.int32)


def true_score(prompt: jax.Array, response: jax.Array) -> jax.Array:
    """Hidden score in [0, 1] of one response ([R] tokens after the prompt, EOS/PAD-terminated)."""
    is_digit = (response >= DIGIT0) & (response < DIGIT0 + 10)
    # the response is the digits before the first non-digit token
    first_stop = jnp.argmax(~is_digit)
    length = jnp.where(is_digit.all(), response.shape[0], first_stop)
    ended = jnp.logical_and(~is_digit.all(), response[jnp.minimum(first_stop, response.shape[0] - 1)] == EOS)
    pos = jnp.arange(response.shape[0])
    valid = pos < length
    digits = response - DIGIT0
    n_req = (prompt[2] - DIGIT0).astype(jnp.float32)
    lf = length.astype(jnp.float32)
    s_len = jnp.maximum(0.0, 1.0 - jnp.abs(lf - n_req) / n_req)
    asc = prompt[0] == ASC
    step_ok = jnp.where(asc, digits[1:] > digits[:-1], digits[1:] < digits[:-1])
    pair_valid = valid[1:]
    s_order = jnp.where(length > 1, jnp.sum(step_ok & pair_valid) / jnp.maximum(length - 1, 1), 0.0)
    s_contains = jnp.any((digits == prompt[1] - DIGIT0) & valid).astype(jnp.float32)
    counts = jnp.zeros(10).at[jnp.where(valid, digits, 0)].add(valid.astype(jnp.float32))
    s_distinct = jnp.sum(counts > 0) / jnp.maximum(lf, 1.0)
    score = (s_len + s_order + s_contains + s_distinct + ended.astype(jnp.float32)) / 5.0
    return jnp.where(length > 0, score, 0.0)


@jax.jit  # one compiled program per batch shape; op by op it takes seconds on a CPU
def batch_true_score(prompts: jax.Array, responses: jax.Array) -> jax.Array:
    return jax.vmap(true_score)(prompts, responses)


def _layout(prompt, response_digits, resp_len, config: TaskConfig, ended=True):
    """BOS prompt digits[:resp_len] EOS PAD... as one [context] sequence."""
    ctx = config.context
    seq = jnp.full((ctx,), PAD, jnp.int32).at[0].set(BOS).at[1:1 + PROMPT_LEN].set(prompt)
    pos = jnp.arange(config.max_response)
    resp = jnp.where(pos < resp_len, DIGIT0 + response_digits[:config.max_response], PAD)
    resp = jnp.where((pos == resp_len) & ended, EOS, resp)
    return seq.at[1 + PROMPT_LEN:1 + PROMPT_LEN + config.max_response].set(resp)


def pretraining_corpus(key, n: int, config: TaskConfig = TaskConfig()) -> jax.Array:
    """[n, context] sequences: prompts followed by random digit strings of random length."""
    config.check()
    k_p, k_d, k_l = jax.random.split(key, 3)
    prompts = sample_prompts(k_p, n)
    digits = jax.random.randint(k_d, (n, config.max_response), 0, 10)
    lengths = jax.random.randint(k_l, (n,), 1, config.max_response)
    return jax.vmap(lambda p, d, l: _layout(p, d, l, config))(prompts, digits, lengths)


def demonstrations(key, n: int, config: TaskConfig = TaskConfig(), noise: float = 0.3) -> jax.Array:
    """[n, context] demonstrations from a noisy demonstrator (each criterion broken with prob `noise`)."""
    config.check()
    if not 0.0 <= noise <= 1.0:
        raise ValueError(f"noise must be in [0, 1], got {noise}")
    if n <= 0:
        raise ValueError(f"the demonstration set must not be empty (n={n})")

    def one(key):
        k_p, k_perm, k_flags, k_len, k_swap, k_dup = jax.random.split(key, 6)
        prompt = sample_prompts(k_p, 1)[0]
        n_req, d = prompt[2] - DIGIT0, prompt[1] - DIGIT0
        broken = jax.random.bernoulli(k_flags, noise, (4,))  # length, order, contains, distinct
        off = jax.random.choice(k_len, jnp.array([-2, -1, 1, 2]))
        length = jnp.where(broken[0], jnp.clip(n_req + off, 1, 9), n_req)
        perm = jax.random.permutation(k_perm, 10)
        perm = perm[jnp.argsort(jnp.where(perm == d, -1, jnp.arange(10)))]  # d first, the rest in random order
        pool = jnp.where(broken[2], jnp.roll(perm, -1), perm)  # without d: its 9 others come first
        take = jnp.arange(10) < length
        asc = prompt[0] == ASC
        vals = jnp.where(asc, jnp.sort(jnp.where(take, pool, 99)), -jnp.sort(-jnp.where(take, pool, -99)))
        i = jax.random.randint(k_swap, (), 0, jnp.maximum(length - 1, 1))
        vals = jnp.where(broken[1] & (length > 1), vals.at[i].set(vals[i + 1]).at[i + 1].set(vals[i]), vals)
        j = jax.random.randint(k_dup, (), 1, jnp.maximum(length, 2))
        vals = jnp.where(broken[3] & (length > 1), vals.at[j].set(vals[j - 1]), vals)
        digits = jnp.concatenate([jnp.clip(vals, 0, 9), jnp.zeros(config.max_response, jnp.int32)])
        return _layout(prompt, digits, length, config)

    return jax.vmap(one)(jax.random.split(key, n))


def split(seqs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(prompts [n, PROMPT_LEN], responses [n, rest]) of full sequences."""
    return seqs[:, 1:1 + PROMPT_LEN], seqs[:, 1 + PROMPT_LEN:]
