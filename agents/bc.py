"""Behaviour cloning: maximum likelihood of dataset actions under a tanh-Gaussian policy.

    L = -E_D[log π(a|s)]

The baseline CQL must beat. Same `Agent` API and policy network as SAC/CQL, so the evaluation code
is shared. Deliberately left out: deterministic MSE cloning (a one-line change of the loss).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rl_core import hparams as hp_lib
from rl_core import optim
from rl_core.networks import TanhGaussianPolicy, policy_action, tanh_gaussian_log_prob
from rl_core.types import Agent, EnvSpec, Transition


@struct.dataclass
class BCHparams:
    actor_lr: float = 1e-4


class BCConfig(NamedTuple):
    hidden_sizes: Sequence[int] = (256, 256, 256)
    layer_norm: bool = False


@struct.dataclass
class BCState:
    actor_params: dict
    actor_opt: optax.OptState
    hparams: BCHparams
    key: jax.Array
    step: jax.Array
    spec: EnvSpec = struct.field(pytree_node=False)


def make_bc(config: BCConfig = BCConfig()) -> Agent:
    """Behaviour cloning as an `Agent` of pure functions."""
    tx = optim.adam()

    def actor(spec):
        return TanhGaussianPolicy(tuple(config.hidden_sizes), spec.action_size, config.layer_norm)

    def init(key, spec: EnvSpec, hparams: BCHparams = BCHparams()) -> BCState:
        hp_lib.check_positive(hparams, "actor_lr")
        k, key = jax.random.split(key)
        params = actor(spec).init(k, jnp.zeros((1, spec.observation_size)))
        return BCState(params, tx.init(params), hp_lib.as_traced(hparams), key, jnp.zeros((), jnp.int32), spec)

    def update(state: BCState, batch: Transition):
        spec = state.spec

        def loss_fn(p):
            mean, log_std = actor(spec).apply(p, batch.obs)
            return -jnp.mean(tanh_gaussian_log_prob(batch.action, mean, log_std, spec.action_low, spec.action_high))

        loss, grads = jax.value_and_grad(loss_fn)(state.actor_params)
        params, opt = optim.apply_updates(tx, grads, state.actor_opt, state.actor_params, state.hparams.actor_lr)
        return state.replace(actor_params=params, actor_opt=opt, step=state.step + 1), {"bc_nll": loss}

    def act(state: BCState, obs, key, deterministic: bool = False):
        return policy_action(actor(state.spec), state.actor_params, obs, key, state.spec.action_low,
                             state.spec.action_high, deterministic)

    return Agent(init=init, update=update, act=act)
