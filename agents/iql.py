"""Implicit Q-Learning (Kostrikov et al. 2021) as pure functions: the in-sample offline baseline.

    V:  min_V E_D[ L_τ( min_i Q̄_i(s,a) - V(s) ) ]                      (expectile regression, τ = 0.7)
    Q:  min_Q Σ_i E_D[ (Q_i(s,a) - r - γ (1 - terminated) V(s'))^2 ]
    π:  max_π E_D[ min(exp(β (min_i Q̄_i(s,a) - V(s))), 100) · log π(a|s) ]   (AWR, β = 3)

Unlike CQL it never queries Q at actions outside the dataset. Defaults follow the paper's MuJoCo
settings (2x256 networks, lr 3e-4, τ = 0.7, β = 3). The paper's reference code also decays the
actor's learning rate along a cosine to 0 over the whole run; `actor_lr_decay_steps` turns that on
(0, the default here, keeps it constant, because only the caller knows the run's length;
`experiments.cql --algo iql` sets it to `--steps`).
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rl_core import hparams as hp_lib
from rl_core import optim
from rl_core.losses import advantage_weights, expectile_loss
from rl_core.networks import MLP, CriticEnsemble, TanhGaussianPolicy, policy_action, tanh_gaussian_log_prob
from rl_core.types import Agent, EnvSpec, Transition


@struct.dataclass
class IQLHparams:
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    value_lr: float = 3e-4
    discount: float = 0.99
    tau: float = 5e-3
    expectile: float = 0.7
    beta: float = 3.0
    actor_lr_decay_steps: float = 0.0  # > 0: cosine decay of actor_lr to 0 over this many updates


class IQLConfig(NamedTuple):
    hidden_sizes: Sequence[int] = (256, 256)
    num_critics: int = 2
    layer_norm: bool = False


@struct.dataclass
class IQLState:
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    value_params: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    value_opt: optax.OptState
    hparams: IQLHparams
    key: jax.Array
    step: jax.Array
    spec: EnvSpec = struct.field(pytree_node=False)


def cosine_decayed(lr, step, decay_steps):
    """`lr` decayed along a cosine from `lr` at step 0 to 0 at `decay_steps` (and after); `lr` itself
    where `decay_steps` is 0. All three may be traced, so a sweep can vary the schedule's length."""
    decay_steps = jnp.asarray(decay_steps, jnp.float32)
    progress = jnp.clip(step / jnp.maximum(decay_steps, 1.0), 0.0, 1.0)
    return jnp.where(decay_steps > 0, lr * 0.5 * (1.0 + jnp.cos(jnp.pi * progress)), lr)


def critic_network(config: IQLConfig) -> CriticEnsemble:
    """IQL's twin critics for `config` (also what callers use to read Q from a state's critic_params)."""
    return CriticEnsemble(tuple(config.hidden_sizes), config.num_critics, config.layer_norm)


def make_iql(config: IQLConfig = IQLConfig()) -> Agent:
    """IQL as an `Agent` of pure functions closed over the static `config`."""
    tx = optim.adam()
    hidden = tuple(config.hidden_sizes)
    value_net = MLP(hidden, 1, layer_norm=config.layer_norm)
    critic = critic_network(config)

    def actor(spec):
        return TanhGaussianPolicy(hidden, spec.action_size, config.layer_norm)

    def init(key, spec: EnvSpec, hparams: IQLHparams = IQLHparams()) -> IQLState:
        hp_lib.check_positive(hparams, "actor_lr", "critic_lr", "value_lr")
        hp_lib.check_range(hparams, "expectile", 0.0, 1.0)
        hp_lib.check_range(hparams, "discount", 0.0, 1.0)
        hp_lib.check_range(hparams, "actor_lr_decay_steps", 0.0, float("inf"))
        k_a, k_c, k_v, key = jax.random.split(key, 4)
        obs, act = jnp.zeros((1, spec.observation_size)), jnp.zeros((1, spec.action_size))
        a, c, v = actor(spec).init(k_a, obs), critic.init(k_c, obs, act), value_net.init(k_v, obs)
        return IQLState(a, c, jax.tree.map(jnp.copy, c), v, tx.init(a), tx.init(c), tx.init(v),
                        hp_lib.as_traced(hparams), key, jnp.zeros((), jnp.int32), spec)

    def update(state: IQLState, batch: Transition):
        hp, spec = state.hparams, state.spec
        q_target = critic.apply(state.target_critic_params, batch.obs, batch.action).min(axis=0)

        def value_loss(vp):
            v = value_net.apply(vp, batch.obs)[..., 0]
            return jnp.mean(expectile_loss(q_target - v, hp.expectile)), v

        (v_loss, v), v_grads = jax.value_and_grad(value_loss, has_aux=True)(state.value_params)
        value_params, value_opt = optim.apply_updates(tx, v_grads, state.value_opt, state.value_params, hp.value_lr)

        next_v = value_net.apply(value_params, batch.next_obs)[..., 0]
        y = jax.lax.stop_gradient(batch.reward + hp.discount * batch.discount_mask * next_v)

        def critic_loss(cp):
            q = critic.apply(cp, batch.obs, batch.action)
            return jnp.mean((q - y[None]) ** 2, axis=1).sum(), q

        (c_loss, q), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic_params)
        critic_params, critic_opt = optim.apply_updates(tx, c_grads, state.critic_opt, state.critic_params,
                                                        hp.critic_lr)
        weights = jax.lax.stop_gradient(advantage_weights(q_target - v, hp.beta))

        def actor_loss(ap):
            mean, log_std = actor(spec).apply(ap, batch.obs)
            logp = tanh_gaussian_log_prob(batch.action, mean, log_std, spec.action_low, spec.action_high)
            return -jnp.mean(weights * logp)

        a_loss, a_grads = jax.value_and_grad(actor_loss)(state.actor_params)
        actor_lr = cosine_decayed(hp.actor_lr, state.step, hp.actor_lr_decay_steps)
        actor_params, actor_opt = optim.apply_updates(tx, a_grads, state.actor_opt, state.actor_params, actor_lr)
        state = state.replace(actor_params=actor_params, actor_opt=actor_opt, critic_params=critic_params,
                              critic_opt=critic_opt, value_params=value_params, value_opt=value_opt,
                              target_critic_params=optim.polyak(state.target_critic_params, critic_params, hp.tau),
                              step=state.step + 1)
        return state, {"value_loss": v_loss, "critic_loss": c_loss, "actor_loss": a_loss, "q_data": q.mean(),
                       "v_mean": v.mean(), "adv_weight_mean": weights.mean(), "actor_lr": actor_lr}

    def act(state: IQLState, obs, key, deterministic: bool = False):
        return policy_action(actor(state.spec), state.actor_params, obs, key, state.spec.action_low,
                             state.spec.action_high, deterministic)

    return Agent(init=init, update=update, act=act)
