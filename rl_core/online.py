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
