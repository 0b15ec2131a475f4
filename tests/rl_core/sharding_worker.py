"""Run by test_sharding.py in a fresh process with 8 virtual CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=8); every check is an assert."""

import jax
import jax.numpy as jnp
import numpy as np

from agents.cql import CQLConfig, CQLHparams, make_cql
from rl_core import driver, sweep
from rl_core.offline import make_offline_step
from rl_core.types import EnvSpec
from tests.helpers import random_batch


def cql_setup(runs):
    spec = EnvSpec(name="toy", observation_size=3, action_size=2, max_episode_steps=10)
    data = random_batch(jax.random.PRNGKey(0), n=256)
    agent = make_cql(CQLConfig(hidden_sizes=(16, 16), num_sampled_actions=2))
    init, step = make_offline_step(agent, data, 32)
    configs = sweep.grid(cql_alpha=[0.5, 5.0])
    hp, keys, _ = sweep.batch(CQLHparams(), configs, seeds=runs // 2)
    carry = jax.vmap(init, in_axes=(0, None, 0))(keys, spec, hp)
    return carry, jax.vmap(step)


def run_chunks(step, carry, n=20):
    return driver.run(step, carry, driver.DriverConfig(num_iterations=n, chunk_size=10, progress=False))


def check_sharded_equals_unsharded(runs, devices):
    carry, step = cql_setup(runs)
    plain = run_chunks(step, carry)
    mesh = sweep.run_mesh(jax.devices()[:devices])
    padded = sweep.padded_runs(runs, mesh)
    sharded_carry = sweep.shard_runs(sweep.pad_runs(carry, padded), mesh)
    # each device holds only its slice of every leaf
    per_device = padded // devices
    for leaf in jax.tree.leaves(sharded_carry):
        shards = leaf.addressable_shards
        assert len(shards) == devices and len({s.device for s in shards}) == devices
        assert all(s.data.shape[0] == per_device for s in shards), (leaf.shape, [s.data.shape for s in shards])
    res = run_chunks(sweep.sharded_step(step, mesh, sharded_carry), sharded_carry)
    assert res.trace_count == 1
    for leaf in jax.tree.leaves(res.carry):  # still sharded after training, nothing gathered
        assert len(leaf.sharding.device_set) == devices and leaf.addressable_shards[0].data.shape[0] == per_device
    a = jax.tree.leaves(jax.device_get(plain.carry.agent))
    b = jax.tree.leaves(jax.device_get(res.carry.agent))
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(y)[:runs], np.asarray(x), rtol=2e-5, atol=2e-6)
    for k in plain.history[-1]:
        if k != "iterations_per_s" and padded == runs:
            np.testing.assert_allclose(res.history[-1][k], plain.history[-1][k], rtol=2e-5, atol=2e-6)


def check_gradient_averaging():
    from jax.sharding import PartitionSpec as P

    from rl_core import optim
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))
    tx = optim.adam()
    params = {"w": jnp.arange(3.0)}
    grads = jnp.arange(24.0).reshape(8, 3) ** 1.5  # one gradient per device

    def per_device(g):
        with optim.average_gradients_over("data"):
            new, _ = optim.apply_updates(tx, {"w": g[0]}, tx.init(params), params, 0.1)
        return new["w"][None]
    out = jax.jit(sweep.shard_map_unchecked(per_device, mesh, in_specs=P("data"), out_specs=P("data")))(grads)
    want, _ = optim.apply_updates(tx, {"w": grads.mean(0)}, tx.init(params), params, 0.1)
    np.testing.assert_allclose(np.asarray(out), np.tile(np.asarray(want["w"]), (8, 1)), rtol=1e-6)


def check_data_parallel_online():
    import envs
    from agents.sac import SACConfig, SACHparams, make_sac
    from rl_core.online import OnlineConfig, make_data_parallel_online_step, make_online_step
    agent = make_sac(SACConfig(hidden_sizes=(16, 16)))
    config = OnlineConfig(batch_size=16, buffer_rows=64, warmup_steps=4, updates_per_step=2)
    hp = SACHparams()

    # on a 1-device mesh the data-parallel step is exactly the plain one (the closed-form point
    # mass: what is checked is the sharding, and MJX would only add compilation time)
    env2 = envs.make("point_mass", 2, backend="jax")
    init, step = make_online_step(env2, agent, config)
    mesh1 = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("data",))
    dinit, dstep, _ = make_data_parallel_online_step(env2, agent, config, mesh1)
    plain = run_chunks(step, jax.jit(init)(jax.random.PRNGKey(0), hp), n=20)
    dp = run_chunks(dstep, jax.jit(dinit)(jax.random.PRNGKey(0), hp), n=20)
    for k in ("critic_loss", "episode_return", "env_steps_total"):
        np.testing.assert_allclose(dp.history[-1][k], plain.history[-1][k], rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(plain.carry.agent.actor_params), jax.tree.leaves(dp.carry.agent.actor_params)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6)

    # 16 environments over 8 devices: 2 each, own buffers, one replicated agent
    env16 = envs.make("point_mass", 16, backend="jax")
    dinit, dstep, mesh = make_data_parallel_online_step(env16, agent, config)
    res = run_chunks(dstep, jax.jit(dinit)(jax.random.PRNGKey(0), hp), n=20)
    assert res.trace_count == 1
    c = res.carry
    assert res.history[-1]["env_steps_total"] == 20 * 16
    obs = c.env.obs
    assert obs.shape == (8, 2, 8) and len(obs.addressable_shards) == 8
    assert all(s.data.shape == (1, 2, 8) for s in obs.addressable_shards)
    firsts = np.asarray(obs)[:, 0]
    assert len({tuple(np.round(x, 5)) for x in firsts}) == 8  # every device runs different environments
    buf = c.buffer.data.obs
    assert buf.shape == (8, 64, 2, 8) and all(s.data.shape == (1, 64, 2, 8) for s in buf.addressable_shards)
    for leaf in jax.tree.leaves(c.agent.critic_params):  # replicated, and equal on every device
        shards = [np.asarray(s.data) for s in leaf.addressable_shards]
        assert len(shards) == 8 and all(np.array_equal(shards[0], x) for x in shards[1:])
    # learning starts once a device holds a batch: (steps + 1) * 2 envs >= 16, i.e. from step 7
    assert int(np.asarray(c.agent.step)) == 2 * (20 - 7)


if __name__ == "__main__":  # the sweep command's sharding is checked in test_sharding itself
    assert len(jax.devices()) == 8, jax.devices()
    check_sharded_equals_unsharded(runs=8, devices=8)
    check_gradient_averaging()
    check_data_parallel_online()
    print("sharding checks passed")
