"""The online off-policy training step: env steps, buffer writes and gradient updates in one function.

`make_online_step(env, agent, config)` returns `(init, step)`: `init(key, hparams) -> carry` and a
pure `step(carry) -> (carry, metrics)`. One step advances all `num_envs` environments once, writes
the transitions to the device buffer and runs `updates_per_step` agent updates on sampled batches,
so `lax.scan(step)` is the whole training loop (PureJaxRL style) and the driver only chunks it.
Random uniform actions are used for the first `warmup_steps` vector steps.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs.core import VecEnv
from rl_core.buffer import BufferState, make_trajectory_buffer
from rl_core.types import Agent


class OnlineConfig(NamedTuple):
    """Static settings of the online loop."""

    batch_size: int = 256
    buffer_rows: int = 100_000  # capacity in vector steps; holds buffer_rows * num_envs transitions
    warmup_steps: int = 1_000  # vector steps of uniform random actions before learning starts
    updates_per_step: int = 1


@struct.dataclass
class OnlineCarry:
    agent: Any
    env: Any
    buffer: BufferState
    key: jax.Array
    env_steps: jax.Array  # [] int32, vector steps taken
    last_return: jax.Array  # [num_envs], return of each env's last completed episode
    episodes: jax.Array  # [] int32, episodes completed


def make_online_step(env: VecEnv, agent: Agent, config: OnlineConfig):
    """Build `init(key, hparams)` and `step(carry)` for online off-policy training."""
    if config.batch_size <= 0 or config.updates_per_step < 0:
        raise ValueError(f"batch_size must be > 0 and updates_per_step >= 0, got {config}")
    buffer = make_trajectory_buffer(config.buffer_rows, env.num_envs)
    spec = env.spec

    def init(key, hparams) -> OnlineCarry:
        k_agent, k_env, key = jax.random.split(key, 3)
        agent_state = agent.init(k_agent, spec, hparams)
        env_state = env.reset(k_env)
        example = jax.tree.map(lambda x: x[0], env.step(env_state, jnp.zeros((env.num_envs, spec.action_size)))[1])
        return OnlineCarry(agent=agent_state, env=env_state, buffer=buffer.init(example), key=key,
                           env_steps=jnp.zeros((), jnp.int32), last_return=jnp.zeros(env.num_envs),
                           episodes=jnp.zeros((), jnp.int32))

    def step(carry: OnlineCarry):
        key, k_act, k_rand, k_upd = jax.random.split(carry.key, 4)
        obs = carry.env.obs
        policy_action = agent.act(carry.agent, obs, k_act)
        random_action = jax.random.uniform(k_rand, policy_action.shape, minval=spec.action_low,
                                           maxval=spec.action_high)
        action = jnp.where(carry.env_steps < config.warmup_steps, random_action, policy_action)
        env_state, transition, info = env.step(carry.env, action)
        buf = buffer.add(carry.buffer, transition, info.episode_step)

        def one_update(agent_state, k):
            batch = buffer.sample(buf, k, config.batch_size)
            return agent.update(agent_state, batch)

        def learn(agent_state):
            keys = jax.random.split(k_upd, config.updates_per_step)
            agent_state, metrics = jax.lax.scan(one_update, agent_state, keys)
            return agent_state, jax.tree.map(jnp.mean, metrics)

        # depends on the step counter only, so vmapped runs keep a real cond (rl_core.sweep.vmap_runs)
        ready = jnp.logical_and(carry.env_steps >= config.warmup_steps,
                                (carry.env_steps + 1) * env.num_envs >= config.batch_size)
        _, metric_shape = jax.eval_shape(learn, carry.agent)
        zeros = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), metric_shape)
        agent_state, metrics = jax.lax.cond(ready, learn, lambda a: (a, zeros), carry.agent)

        last_return = jnp.where(info.done, info.episode_return, carry.last_return)
        episodes = carry.episodes + info.done.sum()
        # "_total" metrics are counters: the driver logs their last value in a chunk, not the mean
        metrics = {**metrics, "episode_return": last_return.mean(), "episodes_total": episodes.astype(jnp.float32),
                   "env_steps_total": ((carry.env_steps + 1) * env.num_envs).astype(jnp.float32)}
        new = OnlineCarry(agent=agent_state, env=env_state, buffer=buf, key=key, env_steps=carry.env_steps + 1,
                          last_return=last_return, episodes=episodes)
        return new, metrics

    return init, step


DATA_AXIS = "data"


def make_data_parallel_online_step(env: VecEnv, agent: Agent, config: OnlineConfig, mesh=None):
    """The online step of one large run with its environments split over the devices of `mesh`
    (default: all local devices, axis "data").

    Each of the D devices steps `env.num_envs // D` environments, keeps its own buffer of their
    transitions and samples its own `config.batch_size` batch (so the global batch is D times
    larger). Gradients are averaged over devices (`rl_core.optim.average_gradients_over`), so every
    device applies the same update and the agent stays replicated. The carry is an `OnlineCarry`
    whose non-agent leaves have a leading device axis [D, ...], sharded so that each device holds
    only its slice; metrics are averaged over devices (counters ending in "_total" are summed).
    Returns (init(key, hparams) -> carry, step(carry) -> (carry, metrics), mesh).
    """
    from jax.sharding import PartitionSpec as P

    from envs.core import VecEnv as _VecEnv
    from rl_core import optim
    from rl_core.sweep import shard_map_unchecked
    if mesh is None:
        import numpy as np
        mesh = jax.sharding.Mesh(np.asarray(jax.local_devices()), (DATA_AXIS,))
    axis = mesh.axis_names[0]
    d = mesh.devices.size
    if env.num_envs % d:
        raise ValueError(f"num_envs ({env.num_envs}) must be a multiple of the number of devices ({d})")
    if env.normalize_obs:
        raise ValueError("observation normalisation keeps per-device statistics; it is not supported with "
                         "data-parallel environments")
    local_env = _VecEnv(env.fns, env.num_envs // d, max_episode_steps=env.max_episode_steps,
                        autoreset=env.autoreset)
    local_init, local_step = make_online_step(local_env, agent, config)

    def split(c):  # agent replicated, everything else with a leading device axis
        return c.agent, c.replace(agent=None)

    def specs(c):
        agent, rest = split(c)
        return jax.tree.map(lambda _: P(), agent), jax.tree.map(lambda _: P(axis), rest)

    def expand(tree):
        return jax.tree.map(lambda x: x[None], tree)

    def squeeze(tree):
        return jax.tree.map(lambda x: x[0], tree)

    def per_device_init(key, hparams):
        # device 0 starts exactly like a single-device run from `key`; device i > 0 from fold_in(key, i),
        # so environments differ across devices while the agent (always from `key`) is the same
        i = jax.lax.axis_index(axis)
        k_dev = jnp.where(i == 0, key, jax.random.fold_in(key, i))
        c = local_init(k_dev, hparams).replace(agent=local_init(key, hparams).agent)
        agent_state, rest = split(c)
        return agent_state, expand(rest)

    def wrap(fn, in_specs, out_specs):
        return shard_map_unchecked(fn, mesh, in_specs, out_specs)

    def init(key, hparams):
        a_spec, r_spec = specs(jax.eval_shape(local_init, key, hparams))
        h_spec = jax.tree.map(lambda _: P(), hparams)
        out = wrap(per_device_init, in_specs=(P(), h_spec), out_specs=(a_spec, r_spec))(key, hparams)
        return out[1].replace(agent=out[0])

    def per_device_step(agent_state, rest):
        c = squeeze(rest).replace(agent=agent_state)
        with optim.average_gradients_over(axis):
            c, metrics = local_step(c)
        metrics = {k: (jax.lax.psum(v, axis) if k.endswith("_total") else jax.lax.pmean(v, axis))
                   for k, v in metrics.items()}
        agent_state, rest = split(c)
        return agent_state, expand(rest), metrics

    def step(carry):
        agent_state, rest = split(carry)
        a_spec, r_spec = specs(carry)
        fn = wrap(per_device_step, in_specs=(a_spec, r_spec), out_specs=(a_spec, r_spec, P()))
        agent_state, rest, metrics = fn(agent_state, rest)
        return rest.replace(agent=agent_state), metrics

    return init, step, mesh

