"""The offline training step: sample a batch from a device-resident dataset, update the agent.

`make_offline_step(agent, data, batch_size)` returns `(init, step)` with `init(key, spec, hparams)`
and a pure `step(carry) -> (carry, metrics)` for `rl_core.driver.run`. The dataset (a flat
`Transition` [N, ...]) is closed over as a device constant, packed into one matrix so that a batch is
one gather (`rl_core.buffer.make_packed_sampler`); no host round trip happens per update.

`make_multi_dataset_step(agent, [data_0, data_1, ...], batch_size)` is the same over several datasets
(of one environment, of any sizes): `init(key, spec, hparams, dataset)` names the run's dataset by its
index, kept in the carry, so a vmap over runs trains each on its own set in one program (e.g. one
algorithm on medium, medium-replay and medium-expert together). A run on dataset d draws the batches
`make_offline_step(agent, data_d, batch_size)` draws with the same key.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from rl_core.buffer import make_packed_sampler, make_stacked_sampler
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


@struct.dataclass
class MultiDatasetCarry:
    agent: object
    key: jax.Array
    dataset: jax.Array  # int32: which of the datasets this run trains on


def make_multi_dataset_step(agent: Agent, datas: list[Transition], batch_size: int):
    """Build `init(key, spec, hparams, dataset)` and `step(carry)` for runs that each train on one of `datas`."""
    if not datas:
        raise ValueError("make_multi_dataset_step: no datasets")
    for d in datas:
        check_batch_size(d, batch_size)
    sample = make_stacked_sampler([jax.tree.map(jnp.asarray, d) for d in datas])
    count = len(datas)

    def init(key, spec: EnvSpec, hparams, dataset) -> MultiDatasetCarry:
        if not isinstance(dataset, jax.core.Tracer) and not 0 <= int(dataset) < count:
            raise ValueError(f"dataset index {int(dataset)} is out of range: there are {count} datasets")
        k_agent, key = jax.random.split(key)
        return MultiDatasetCarry(agent=agent.init(k_agent, spec, hparams), key=key,
                                 dataset=jnp.asarray(dataset, jnp.int32))

    def step(carry: MultiDatasetCarry):
        key, k_batch = jax.random.split(carry.key)
        agent_state, metrics = agent.update(carry.agent, sample(k_batch, batch_size, carry.dataset))
        return MultiDatasetCarry(agent=agent_state, key=key, dataset=carry.dataset), metrics

    return init, step
