"""Functional vectorised environments with auto-reset, episode metrics and time limits.

A `VecEnv` wraps any single-environment `EnvFns` (pure `reset(key)` and `step(state, action)`),
vmaps it over `num_envs` copies and adds what training loops need:
- auto-reset: a finished environment restarts in the same step; the step's `Transition` still
  carries the true final observation as `next_obs`;
- a time limit that sets `truncated` (bootstrap) distinct from `terminated` (do not bootstrap);
- running episode return and length, reported when episodes finish;
- optional running observation normalisation (Welford mean/variance in the state).

Auto-reset has two modes. "cached" (the default, as Brax's training wrappers do) restarts an
environment from the initial state it drew at `reset`, which is a cheap select; "full" draws a
fresh initial state every time, which costs an extra reset computation per step.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from rl_core.types import EnvSpec, Transition


class EnvFns(NamedTuple):
    """A single, unbatched environment as pure functions.

    reset(key) -> (inner_state, obs)
    step(inner_state, action) -> (inner_state, obs, reward, terminated)
    """

    reset: Callable[[jax.Array], tuple[Any, jax.Array]]
    step: Callable[[Any, jax.Array], tuple[Any, jax.Array, jax.Array, jax.Array]]
    spec: EnvSpec


@struct.dataclass
class ObsStats:
    """Running mean and variance of observations (parallel Welford update)."""

    mean: jax.Array
    var: jax.Array
    count: jax.Array

    @classmethod
    def create(cls, size: int) -> "ObsStats":
        return cls(jnp.zeros(size), jnp.ones(size), jnp.asarray(1e-4))

    def update(self, batch: jax.Array) -> "ObsStats":
        b_mean, b_var, b_n = batch.mean(0), batch.var(0), batch.shape[0]
        delta = b_mean - self.mean
        total = self.count + b_n
        mean = self.mean + delta * b_n / total
        m2 = self.var * self.count + b_var * b_n + delta**2 * self.count * b_n / total
        return ObsStats(mean, m2 / total, total)

    def normalize(self, obs: jax.Array) -> jax.Array:
        return jnp.clip((obs - self.mean) / jnp.sqrt(self.var + 1e-8), -10.0, 10.0)


@struct.dataclass
class VecEnvState:
    """Batched state of `num_envs` environments; `obs` is what the policy should see now."""

    inner: Any
    initial_inner: Any  # the state each env restarts from in "cached" auto-reset mode
    initial_obs: jax.Array  # [num_envs, obs_dim] raw observation of initial_inner
    obs: jax.Array  # [num_envs, obs_dim], normalised if the env normalises
    raw_obs: jax.Array  # [num_envs, obs_dim]
    episode_return: jax.Array  # [num_envs]
    episode_step: jax.Array  # [num_envs] int32, steps taken in the current episode
    key: jax.Array
    obs_stats: ObsStats | None = None


@struct.dataclass
class StepInfo:
    """Per-step episode bookkeeping: the return and length of episodes that just finished."""

    done: jax.Array  # [num_envs] bool
    episode_return: jax.Array  # [num_envs], valid where done
    episode_length: jax.Array  # [num_envs] int32, valid where done
    episode_step: jax.Array  # [num_envs] int32, index of this transition within its episode


class VecEnv:
    """`num_envs` copies of a single environment behind pure, jittable `reset` and `step`."""

    def __init__(self, fns: EnvFns, num_envs: int, max_episode_steps: int | None = None,
                 autoreset: str = "cached", normalize_obs: bool = False):
        if num_envs <= 0:
            raise ValueError(f"num_envs must be positive, got {num_envs}")
        if autoreset not in ("cached", "full"):
            raise ValueError(f"autoreset must be 'cached' or 'full', got {autoreset!r}")
        self.fns = fns
        self.num_envs = num_envs
        self.max_episode_steps = int(max_episode_steps or fns.spec.max_episode_steps)
        if self.max_episode_steps <= 0:
            raise ValueError(f"max_episode_steps must be positive, got {self.max_episode_steps}")
        self.spec = fns.spec._replace(max_episode_steps=self.max_episode_steps)
        self.autoreset = autoreset
        self.normalize_obs = normalize_obs

    def reset(self, key: jax.Array) -> VecEnvState:
        """Reset all environments; pure in `key`."""
        key, sub = jax.random.split(key)
        inner, obs = jax.vmap(self.fns.reset)(jax.random.split(sub, self.num_envs))
        stats = ObsStats.create(obs.shape[-1]).update(obs) if self.normalize_obs else None
        return VecEnvState(
            inner=inner, initial_inner=inner, initial_obs=obs, obs=stats.normalize(obs) if stats else obs, raw_obs=obs,
            episode_return=jnp.zeros(self.num_envs), episode_step=jnp.zeros(self.num_envs, jnp.int32),
            key=key, obs_stats=stats)

    def step(self, state: VecEnvState, action: jax.Array) -> tuple[VecEnvState, Transition, StepInfo]:
        """Step every environment; finished ones restart. Returns (state, transition, info)."""
        inner, next_obs, reward, terminated = jax.vmap(self.fns.step)(state.inner, action)
        reward = reward.astype(jnp.float32)
        terminated = terminated.astype(bool)
        length = state.episode_step + 1
        truncated = jnp.logical_and(length >= self.max_episode_steps, ~terminated)
        done = jnp.logical_or(terminated, truncated)
        ep_return = state.episode_return + reward

        key = state.key
        if self.autoreset == "full":
            key, sub = jax.random.split(key)
            fresh, fresh_obs = jax.vmap(self.fns.reset)(jax.random.split(sub, self.num_envs))
        else:
            fresh = state.initial_inner
            fresh_obs = state.initial_obs
        inner = _select(done, fresh, inner)
        raw_obs = jnp.where(done[:, None], fresh_obs, next_obs)

        stats = state.obs_stats
        if stats is not None:
            stats = stats.update(next_obs)
            norm = stats.normalize
            obs_t, next_obs_t, obs_out = norm(state.raw_obs), norm(next_obs), norm(raw_obs)
        else:
            obs_t, next_obs_t, obs_out = state.raw_obs, next_obs, raw_obs

        transition = Transition(obs=obs_t, action=action, reward=reward, next_obs=next_obs_t,
                                terminated=terminated, truncated=truncated)
        info = StepInfo(done=done, episode_return=ep_return, episode_length=length,
                        episode_step=state.episode_step)
        new_state = state.replace(
            inner=inner, obs=obs_out, raw_obs=raw_obs, key=key, obs_stats=stats,
            episode_return=jnp.where(done, 0.0, ep_return),
            episode_step=jnp.where(done, 0, length))
        return new_state, transition, info


def _select(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    def pick(a, b):
        m = mask.reshape(mask.shape + (1,) * (a.ndim - 1))
        return jnp.where(m, a, b)
    return jax.tree.map(pick, on_true, on_false)
