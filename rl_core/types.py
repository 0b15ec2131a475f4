"""Pytree types shared by environments, buffers, datasets and agents.

`Transition` is the unit every learner consumes. Termination (the MDP ended: do not bootstrap) is
kept apart from truncation (a time limit cut the episode: do bootstrap), so that backups are right.
Leaves may carry any leading batch axes; the docstrings give the per-transition shapes.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

PRNGKey = jax.Array
Params = Any
Metrics = dict[str, jax.Array]


@struct.dataclass
class Transition:
    """One environment step: s, a, r, s', and how the episode ended at s'."""

    obs: jax.Array  # [obs_dim]
    action: jax.Array  # [action_dim] (continuous) or [] int32 (discrete)
    reward: jax.Array  # []
    next_obs: jax.Array  # [obs_dim], the true s' even when the env auto-reset afterwards
    terminated: jax.Array  # [] bool: s' is terminal, the backup must not bootstrap
    truncated: jax.Array  # [] bool: a time limit ended the episode at s', bootstrapping is right

    @property
    def discount_mask(self) -> jax.Array:
        """1.0 where the backup bootstraps from s', 0.0 where s' is terminal."""
        return 1.0 - self.terminated.astype(jnp.float32)

    @property
    def done(self) -> jax.Array:
        """True where the episode ended at s', for either reason."""
        return jnp.logical_or(self.terminated, self.truncated)


class EnvSpec(NamedTuple):
    """Static facts about an environment that networks and datasets need."""

    name: str
    observation_size: int
    action_size: int  # for discrete envs: number of actions
    action_low: float = -1.0
    action_high: float = 1.0
    discrete: bool = False
    max_episode_steps: int = 1000


class Agent(NamedTuple):
    """A learner as pure functions, in the manner of an optax GradientTransformation.

    init(key, spec, hparams) -> state
    update(state, batch) -> (state, metrics)   # state carries hparams and its own PRNG key
    act(state, obs, key, deterministic=False) -> action
    """

    init: Callable[..., Any]
    update: Callable[..., tuple[Any, Metrics]]
    act: Callable[..., jax.Array]


@struct.dataclass
class Segment:
    """Contiguous steps of one trajectory, leaves [..., H, ...]. `reward` is the environment's hidden
    true reward; learners never see it, teachers and evaluation do."""

    obs: jax.Array  # [..., H, obs_dim]
    action: jax.Array  # [..., H, action_dim]
    next_obs: jax.Array  # [..., H, obs_dim]
    reward: jax.Array  # [..., H]


@struct.dataclass
class PreferenceBatch:
    """Pairs of segments with P(a ≻ b) labels in {0, 0.5, 1} and weights (0 = ignore)."""

    a: Segment
    b: Segment
    label: jax.Array  # [B]
    weight: jax.Array  # [B]


@struct.dataclass
class RankingBatch:
    """k segments per query and their ranking, `order` [B, k] holding segment indices best first."""

    segments: Segment  # leaves [B, k, H, ...]
    order: jax.Array  # [B, k] int32
    weight: jax.Array  # [B]
