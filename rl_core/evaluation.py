"""Vectorised policy evaluation: undiscounted and discounted returns of one episode per env.

`evaluate` runs `env.max_episode_steps` vector steps under `lax.scan` and counts each
environment's first episode only. It returns the first observations too, so that callers can
compare a critic's Q(s0, π(s0)) with the discounted Monte-Carlo return (the CQL diagnostic).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from envs.core import VecEnv


class EvalResult(NamedTuple):
    episode_return: jax.Array  # [num_envs]
    discounted_return: jax.Array  # [num_envs], Σ_t γ^t r_t of the first episode
    episode_length: jax.Array  # [num_envs] int32
    initial_obs: jax.Array  # [num_envs, obs_dim]


def evaluate(env: VecEnv, policy: Callable[[jax.Array, jax.Array], jax.Array], key: jax.Array,
             discount: float = 0.99) -> EvalResult:
    """Run `policy(obs, key) -> action` for one episode in each of env.num_envs environments."""
    k_reset, k_run = jax.random.split(key)
    state = env.reset(k_reset)
    initial_obs = state.obs
    n = env.num_envs

    def body(carry, k):
        state, alive, ret, disc_ret, length, t = carry
        action = policy(state.obs, k)
        state, tr, info = env.step(state, action)
        ret = ret + alive * tr.reward
        disc_ret = disc_ret + alive * (discount**t) * tr.reward
        length = length + alive.astype(jnp.int32)
        alive = alive * (1.0 - info.done.astype(jnp.float32))
        return (state, alive, ret, disc_ret, length, t + 1), None

    init = (state, jnp.ones(n), jnp.zeros(n), jnp.zeros(n), jnp.zeros(n, jnp.int32), jnp.zeros(()))
    keys = jax.random.split(k_run, env.max_episode_steps)
    (_, _, ret, disc_ret, length, _), _ = jax.lax.scan(body, init, keys)
    return EvalResult(ret, disc_ret, length, initial_obs)
