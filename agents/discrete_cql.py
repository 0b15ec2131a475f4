"""Discrete-action CQL (Kumar et al. 2020, section 3.2 with a DQN backbone), as pure functions.

    L = E_D[(Q(s,a) - y)^2] + α_cql · E_D[ τ logsumexp_a' (Q(s,a')/τ) - Q(s,a) ],
    y = r + γ (1 - terminated) max_a' Q̄(s', a')           (or Q̄(s', argmax_a' Q(s', a')) with double_q)

The logsumexp is exact here (`rl_core.losses.cql_discrete_penalty`): no sampling. With
`cql_alpha = 0` this is plain offline DQN, the baseline that overestimates unseen actions.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rl_core import hparams as hp_lib
from rl_core import optim
from rl_core.losses import cql_discrete_penalty
from rl_core.networks import DiscreteQNetwork
from rl_core.types import Agent, EnvSpec, Transition


@struct.dataclass
class DiscreteCQLHparams:
    lr: float = 3e-4
    discount: float = 0.99
    tau: float = 5e-3
    cql_alpha: float = 1.0
    cql_temperature: float = 1.0
    epsilon: float = 0.0  # exploration rate of act(deterministic=False)


class DiscreteCQLConfig(NamedTuple):
    hidden_sizes: Sequence[int] = (256, 256)
    layer_norm: bool = False
    double_q: bool = True


@struct.dataclass
class DiscreteCQLState:
    params: dict
    target_params: dict
    opt: optax.OptState
    hparams: DiscreteCQLHparams
    key: jax.Array
    step: jax.Array
    spec: EnvSpec = struct.field(pytree_node=False)


def make_discrete_cql(config: DiscreteCQLConfig = DiscreteCQLConfig()) -> Agent:
    """Discrete CQL as an `Agent` of pure functions closed over the static `config`."""
    tx = optim.adam()

    def net(spec: EnvSpec) -> DiscreteQNetwork:
        return DiscreteQNetwork(tuple(config.hidden_sizes), spec.action_size, config.layer_norm)

    def init(key, spec: EnvSpec, hparams: DiscreteCQLHparams = DiscreteCQLHparams()) -> DiscreteCQLState:
        if not spec.discrete:
            raise ValueError(f"discrete CQL needs a discrete action space; env {spec.name!r} is continuous")
        hp_lib.check_positive(hparams, "lr", "cql_temperature")
        hp_lib.check_range(hparams, "cql_alpha", 0.0, float("inf"))
        hp_lib.check_range(hparams, "discount", 0.0, 1.0)
        k_net, key = jax.random.split(key)
        params = net(spec).init(k_net, jnp.zeros((1, spec.observation_size)))
        return DiscreteCQLState(params=params, target_params=jax.tree.map(jnp.copy, params), opt=tx.init(params),
                                hparams=hp_lib.as_traced(hparams), key=key, step=jnp.zeros((), jnp.int32), spec=spec)

    def loss_fn(params, state: DiscreteCQLState, batch: Transition):
        hp, q_net = state.hparams, net(state.spec)
        q = q_net.apply(params, batch.obs)  # [B, A]
        action = batch.action.astype(jnp.int32)
        q_data = jnp.take_along_axis(q, action[:, None], -1)[:, 0]
        next_target = q_net.apply(state.target_params, batch.next_obs)
        if config.double_q:
            best = jnp.argmax(q_net.apply(params, batch.next_obs), -1)
            next_v = jnp.take_along_axis(next_target, best[:, None], -1)[:, 0]
        else:
            next_v = next_target.max(-1)
        y = jax.lax.stop_gradient(batch.reward + hp.discount * batch.discount_mask * next_v)
        td = jnp.mean((q_data - y) ** 2)
        gap = jnp.mean(jax.vmap(cql_discrete_penalty, (0, 0, None))(q, action, hp.cql_temperature))
        return td + hp.cql_alpha * gap, {"td_loss": td, "cql_gap": gap, "q_data": q_data.mean(), "q_mean": q.mean()}

    def update(state: DiscreteCQLState, batch: Transition):
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state, batch)
        params, opt = optim.apply_updates(tx, grads, state.opt, state.params, state.hparams.lr)
        state = state.replace(params=params, opt=opt, step=state.step + 1,
                              target_params=optim.polyak(state.target_params, params, state.hparams.tau))
        return state, {"loss": loss, **aux}

    def act(state: DiscreteCQLState, obs, key, deterministic: bool = False):
        q = net(state.spec).apply(state.params, obs)
        greedy = jnp.argmax(q, -1)
        if deterministic:
            return greedy
        k_eps, k_rand = jax.random.split(key)
        rand = jax.random.randint(k_rand, greedy.shape, 0, state.spec.action_size)
        return jnp.where(jax.random.uniform(k_eps, greedy.shape) < state.hparams.epsilon, rand, greedy)

    return Agent(init=init, update=update, act=act)


def q_values(config: DiscreteCQLConfig, state: DiscreteCQLState, obs: jax.Array) -> jax.Array:
    """Q(s, ·) [..., num_actions] of the learned network."""
    return DiscreteQNetwork(tuple(config.hidden_sizes), state.spec.action_size, config.layer_norm).apply(
        state.params, obs)
