"""The offline training step: sample a batch from a device-resident dataset, update the agent.

`make_offline_step(agent, data, batch_size)` returns `(init, step)` with `init(key, spec, hparams)`
and a pure `step(carry) -> (carry, metrics)` for `rl_core.driver.run`. The dataset (a flat
`Transition` [N, ...]) is closed over as a device constant, packed into one matrix so that a batch is
one gather (`rl_core.buffer.make_packed_sampler`); no host round trip happens per update.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from rl_core.buffer import make_packed_sampler
from rl_core.types import Agent, EnvSpec, Transition


@struct.dataclass
class OfflineCarry:
    agent: object
    key: jax.Array


def check_batch_size(data: Transition, batch_size: int) -> None:
    n = int(jax.tree.leaves(data)[0].shape[0])
    if batch_size <= 0:
        raise ValueError(f"batch_size must be positive, got {batch_size}")
    if batch_size > n:
        raise ValueError(f"batch_size {batch_size} is larger than the dataset ({n} transitions)")


def make_offline_step(agent: Agent, data: Transition, batch_size: int):
    """Build `init(key, spec, hparams)` and `step(carry)` for offline training on `data`."""
    check_batch_size(data, batch_size)
    sample = make_packed_sampler(jax.tree.map(jnp.asarray, data))  # one gather per batch

    def init(key, spec: EnvSpec, hparams) -> OfflineCarry:
        k_agent, key = jax.random.split(key)
        return OfflineCarry(agent=agent.init(k_agent, spec, hparams), key=key)

    def step(carry: OfflineCarry):
        key, k_batch = jax.random.split(carry.key)
        agent_state, metrics = agent.update(carry.agent, sample(k_batch, batch_size))
        return OfflineCarry(agent=agent_state, key=key), metrics

    return init, step
