"""Soft Actor-Critic (Haarnoja et al. 2018, "SAC: Algorithms and Applications") as pure functions.

    agent = make_sac(SACConfig())
    state = agent.init(key, spec, SACHparams())
    state, metrics = agent.update(state, batch)        # jax.jit(jax.vmap(agent.update)) works
    action = agent.act(state, obs, key, deterministic=False)

Twin (or more) critics in one `nn.vmap` ensemble with Polyak-averaged targets, a min-Q backup,
a tanh-Gaussian actor and automatic entropy tuning toward `-target_entropy_scale * action_dim`.
Traced hyperparameters (`SACHparams`) ride in the state, so a vmapped batch of states is a sweep.
The loss pieces are separate functions so that CQL (agents/cql.py) can extend the critic loss.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from rl_core import hparams as hp_lib
from rl_core import optim
from rl_core.networks import CriticEnsemble, TanhGaussianPolicy, policy_action, sample_tanh_gaussian
from rl_core.types import Agent, EnvSpec, Transition


@struct.dataclass
class SACHparams:
    """Traced hyperparameters: every field may be a batched array under `vmap`."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    discount: float = 0.99
    tau: float = 5e-3
    target_entropy_scale: float = 1.0  # target entropy = -scale * action_dim
    init_alpha: float = 1.0  # read by init only
    reward_scale: float = 1.0


class SACConfig(NamedTuple):
    """Static configuration: shapes and branches."""

    hidden_sizes: Sequence[int] = (256, 256)
    num_critics: int = 2
    layer_norm: bool = False
    orthogonal: bool = False
    backup_entropy: bool = True  # subtract α log π(a'|s') in the backup
    autotune_alpha: bool = True
    critic_dtype: str | None = None  # e.g. "bfloat16": critic matmuls in bf16, parameters, Q outputs and losses in f32
    # Adam on one concatenated vector per parameter tree (optax.flatten): the same arithmetic in a
    # few large kernels instead of one small one per leaf. A speed option for the GPU (cql_speed).
    flat_optimizer: bool = False
    # > 1: each critic layer's weight gradient as that many partial GEMMs and a sum
    # (rl_core.networks.weight_grad): a GPU speed knob, the same function up to rounding
    critic_weight_grad_split: int = 1


@struct.dataclass
class SACState:
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    alpha_opt: optax.OptState
    hparams: SACHparams
    key: jax.Array
    step: jax.Array
    spec: EnvSpec = struct.field(pytree_node=False)


class Networks(NamedTuple):
    actor: TanhGaussianPolicy
    critic: CriticEnsemble
    tx: optax.GradientTransformation


def make_networks(config: SACConfig, action_size: int) -> Networks:
    return Networks(
        actor=TanhGaussianPolicy(tuple(config.hidden_sizes), action_size, config.layer_norm, config.orthogonal),
        critic=CriticEnsemble(tuple(config.hidden_sizes), config.num_critics, config.layer_norm, config.orthogonal,
                              dtype=jnp.dtype(config.critic_dtype) if config.critic_dtype else None,
                              weight_grad_split=config.critic_weight_grad_split),
        tx=optax.flatten(optim.adam()) if config.flat_optimizer else optim.adam())


def init_state(nets: Networks, key: jax.Array, spec: EnvSpec, hparams: SACHparams) -> SACState:
    """Initial parameters and optimiser states; hparams are stored traced."""
    if spec.discrete:
        raise ValueError(f"SAC needs a continuous action space; env {spec.name!r} is discrete")
    hp_lib.check_positive(hparams, "actor_lr", "critic_lr", "alpha_lr", "init_alpha")  # traced values are skipped
    hp_lib.check_range(hparams, "discount", 0.0, 1.0)
    hp_lib.check_range(hparams, "tau", 0.0, 1.0)
    k_actor, k_critic, key = jax.random.split(key, 3)
    obs = jnp.zeros((1, spec.observation_size))
    act = jnp.zeros((1, spec.action_size))
    actor_params = nets.actor.init(k_actor, obs)
    critic_params = nets.critic.init(k_critic, obs, act)
    log_alpha = jnp.log(jnp.asarray(hparams.init_alpha, jnp.float32))
    return SACState(
        actor_params=actor_params, critic_params=critic_params,
        target_critic_params=jax.tree.map(jnp.copy, critic_params),  # own buffers, so the carry can be donated
        log_alpha=log_alpha, actor_opt=nets.tx.init(actor_params), critic_opt=nets.tx.init(critic_params),
        alpha_opt=nets.tx.init(log_alpha), hparams=jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), hparams),
        key=key, step=jnp.zeros((), jnp.int32), spec=spec)


def sample_actions(nets: Networks, actor_params, obs, key, spec: EnvSpec):
    """Reparameterised a ~ π(·|s) and log π(a|s)."""
    mean, log_std = nets.actor.apply(actor_params, obs)
    return sample_tanh_gaussian(key, mean, log_std, spec.action_low, spec.action_high)


def td_target(nets: Networks, config: SACConfig, state: SACState, batch: Transition, key) -> jax.Array:
    """y = r·scale + γ (1 - terminated) (min_i Q̄_i(s', a') - α log π(a'|s')),  a' ~ π(·|s')."""
    hp = state.hparams
    next_action, next_logp = sample_actions(nets, state.actor_params, batch.next_obs, key, state.spec)
    next_q = nets.critic.apply(state.target_critic_params, batch.next_obs, next_action).min(axis=0)
    if config.backup_entropy:
        next_q = next_q - jnp.exp(state.log_alpha) * next_logp
    return jax.lax.stop_gradient(hp.reward_scale * batch.reward + hp.discount * batch.discount_mask * next_q)


def critic_td_loss(nets: Networks, critic_params, batch: Transition, target: jax.Array):
    """Σ_i mean_b (Q_i(s,a) - y)^2 over the ensemble; returns (loss, q_values [num_critics, batch])."""
    q = nets.critic.apply(critic_params, batch.obs, batch.action)
    return jnp.mean((q - target[None]) ** 2, axis=1).sum(), q


def actor_loss(nets: Networks, actor_params, critic_params, log_alpha, obs, key, spec: EnvSpec):
    """mean_b [α log π(a|s) - min_i Q_i(s, a)],  a ~ π(·|s) reparameterised."""
    action, logp = sample_actions(nets, actor_params, obs, key, spec)
    q = nets.critic.apply(critic_params, obs, action).min(axis=0)
    return jnp.mean(jnp.exp(log_alpha) * logp - q), logp


def alpha_loss(log_alpha, logp, target_entropy):
    """-mean_b log α · (log π(a|s) + H_target)   (Haarnoja et al. 2018b, eq. 18)."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(logp + target_entropy))


def update_actor_and_alpha(nets: Networks, config: SACConfig, state: SACState, obs, key):
    """One actor step and (if autotuned) one temperature step; returns (state, metrics)."""
    hp = state.hparams
    (a_loss, logp), a_grads = jax.value_and_grad(actor_loss, argnums=1, has_aux=True)(
        nets, state.actor_params, state.critic_params, state.log_alpha, obs, key, state.spec)
    actor_params, actor_opt = optim.apply_updates(nets.tx, a_grads, state.actor_opt, state.actor_params, hp.actor_lr)
    target_entropy = -hp.target_entropy_scale * state.spec.action_size
    log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
    if config.autotune_alpha:
        al_loss, al_grad = jax.value_and_grad(alpha_loss)(state.log_alpha, logp, target_entropy)
        log_alpha, alpha_opt = optim.apply_updates(nets.tx, al_grad, state.alpha_opt, state.log_alpha, hp.alpha_lr)
    else:
        al_loss = jnp.zeros(())
    metrics = {"actor_loss": a_loss, "alpha_loss": al_loss, "alpha": jnp.exp(log_alpha), "entropy": -logp.mean()}
    return state.replace(actor_params=actor_params, actor_opt=actor_opt, log_alpha=log_alpha,
                         alpha_opt=alpha_opt), metrics


def make_sac(config: SACConfig = SACConfig()) -> Agent:
    """SAC as an `Agent` of pure functions closed over the static `config`."""

    def init(key, spec: EnvSpec, hparams: SACHparams = SACHparams()) -> SACState:
        return init_state(make_networks(config, spec.action_size), key, spec, hparams)

    def update(state: SACState, batch: Transition):
        nets = make_networks(config, state.spec.action_size)
        key, k_target, k_actor = jax.random.split(state.key, 3)
        target = td_target(nets, config, state, batch, k_target)
        (c_loss, q), c_grads = jax.value_and_grad(critic_td_loss, argnums=1, has_aux=True)(
            nets, state.critic_params, batch, target)
        critic_params, critic_opt = optim.apply_updates(
            nets.tx, c_grads, state.critic_opt, state.critic_params, state.hparams.critic_lr)
        state = state.replace(critic_params=critic_params, critic_opt=critic_opt)
        state, a_metrics = update_actor_and_alpha(nets, config, state, batch.obs, k_actor)
        state = state.replace(
            target_critic_params=optim.polyak(state.target_critic_params, critic_params, state.hparams.tau),
            key=key, step=state.step + 1)
        return state, {"critic_loss": c_loss, "q_mean": q.mean(), **a_metrics}

    def act(state: SACState, obs, key, deterministic: bool = False):
        nets = make_networks(config, state.spec.action_size)
        return policy_action(nets.actor, state.actor_params, obs, key, state.spec.action_low, state.spec.action_high,
                             deterministic)

    return Agent(init=init, update=update, act=act)


# --- a trained agent as a file, and its critic as functions (the RLAIF critic labeller reads both) ---

AGENT_FILE_KIND = "sac-agent"


def save_agent(path: str, config: SACConfig, state: SACState, extra_meta: dict | None = None) -> None:
    """Write the actor, critics, target critics and log α of one (unbatched) `state` to `path`
    (rl_core.params_io: msgpack, atomic), with the config and the env's sizes in the header."""
    from rl_core import params_io
    meta = {"kind": AGENT_FILE_KIND, "env": state.spec.name, "observation_size": state.spec.observation_size,
            "action_size": state.spec.action_size, "action_low": state.spec.action_low,
            "action_high": state.spec.action_high, "hidden_sizes": list(config.hidden_sizes),
            "num_critics": config.num_critics, "layer_norm": config.layer_norm, "orthogonal": config.orthogonal,
            "discount": float(state.hparams.discount), **(extra_meta or {})}
    params = {"actor": state.actor_params, "critic": state.critic_params,
              "target_critic": state.target_critic_params, "log_alpha": state.log_alpha}
    params_io.save_params(path, params, meta)


def load_agent(path: str, spec: EnvSpec) -> tuple[SACConfig, SACState, dict]:
    """(config, state, meta) of an agent saved by `save_agent`, for an env of `spec`'s sizes; a file of
    another kind, env size or shape fails with a ValueError naming the field. The optimiser states are
    fresh (a loaded agent is for acting and scoring, not for resuming training)."""
    from rl_core import params_io
    meta = params_io.read_meta(path)
    expect = {"kind": AGENT_FILE_KIND, "observation_size": spec.observation_size, "action_size": spec.action_size}
    for field in ("hidden_sizes", "num_critics", "layer_norm", "orthogonal", "discount"):
        if field not in meta:
            raise ValueError(f"{path}: metadata has no field '{field}'")
    config = SACConfig(hidden_sizes=tuple(int(h) for h in meta["hidden_sizes"]), num_critics=int(meta["num_critics"]),
                       layer_norm=bool(meta["layer_norm"]), orthogonal=bool(meta["orthogonal"]))
    template = make_sac(config).init(jax.random.PRNGKey(0), spec, SACHparams(discount=float(meta["discount"])))
    tree = {"actor": template.actor_params, "critic": template.critic_params,
            "target_critic": template.target_critic_params, "log_alpha": template.log_alpha}
    params, meta = params_io.load_params(path, tree, expect)
    state = template.replace(actor_params=params["actor"], critic_params=params["critic"],
                             target_critic_params=params["target_critic"],
                             log_alpha=jnp.asarray(params["log_alpha"], jnp.float32))
    return config, state, meta


def critic_functions(config: SACConfig, state: SACState, key: jax.Array, num_action_samples: int = 8):
    """(q_fn, v_fn) of a trained agent, over leading batch axes:
        q_fn(obs, action) = mean_i Q_i(s, a)                               (the critics' estimate)
        v_fn(obs) = mean_k [min_i Q_i(s, a_k) - α log π(a_k|s)],  a_k ~ π(·|s)  (the soft value of its backup)
    v_fn draws the same `num_action_samples` noise for every call (a fixed `key`), so it is a
    deterministic function of obs. With these, Q(s,a) - γ V(s') estimates the reward the critic
    was trained on (the soft Bellman equation read backwards)."""
    nets = make_networks(config, state.spec.action_size)

    def q_fn(obs, action):
        return nets.critic.apply(state.critic_params, obs, action).mean(axis=0)

    def v_fn(obs):
        keys = jax.random.split(key, num_action_samples)

        def one(k):
            a, logp = sample_actions(nets, state.actor_params, obs, k, state.spec)
            return nets.critic.apply(state.critic_params, obs, a).min(axis=0) - jnp.exp(state.log_alpha) * logp
        return jax.vmap(one)(keys).mean(axis=0)
    return q_fn, v_fn


def load_critic(path: str, spec: EnvSpec, env_name: str, key: jax.Array):
    """(q_fn, v_fn, info) of the agent saved at `path` (`critic_functions` of `load_agent`'s result),
    refusing a file saved for another env than `env_name`. `info` names the file, the discount the
    critic was trained with and the agent's recorded evaluation return, for a run's summary."""
    from rl_core import params_io
    file_env = params_io.read_meta(path).get("env")
    if file_env != env_name:
        raise ValueError(f"{path}: the critic is of env {file_env!r}, not --env {env_name!r}")
    config, state, meta = load_agent(path, spec)
    q_fn, v_fn = critic_functions(config, state, key)
    return q_fn, v_fn, {"critic": path, "discount": float(meta["discount"]),
                        "expert_eval_return": meta.get("policy_eval_return")}
