"""Vectorised policy evaluation: undiscounted and discounted returns of one episode per env.

`evaluate` runs at most `env.max_episode_steps` vector steps in a `lax.while_loop` and counts each
environment's first episode only; it stops once every environment's first episode has ended (a
falling hopper's evaluation then costs its episodes' steps, not 1,000: on a GPU each MJX vector
step of hopper cost about 11 ms at any number of environments, bench/NOTES.md). It returns the
first observations too, so that callers can compare a critic's Q(s0, π(s0)) with the discounted
Monte-Carlo return (the CQL diagnostic).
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

    # step t's key, however early the loop stops; t is a float, as the discount's power always took it
    keys = jax.random.split(k_run, env.max_episode_steps)

    def cond(carry):
        _, alive, _, _, _, t = carry
        return jnp.logical_and(t < env.max_episode_steps, jnp.any(alive > 0))

    def body(carry):
        state, alive, ret, disc_ret, length, t = carry
        action = policy(state.obs, keys[t.astype(jnp.int32)])
        state, tr, info = env.step(state, action)
        ret = ret + alive * tr.reward
        disc_ret = disc_ret + alive * (discount**t) * tr.reward
        length = length + alive.astype(jnp.int32)
        alive = alive * (1.0 - info.done.astype(jnp.float32))
        return state, alive, ret, disc_ret, length, t + 1

    init = (state, jnp.ones(n), jnp.zeros(n), jnp.zeros(n), jnp.zeros(n, jnp.int32), jnp.zeros(()))
    _, _, ret, disc_ret, length, _ = jax.lax.while_loop(cond, body, init)
    return EvalResult(ret, disc_ret, length, initial_obs)
