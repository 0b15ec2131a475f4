"""Run by test_sharding.py in a fresh process with 8 virtual CPU devices
(XLA_FLAGS=--xla_force_host_platform_device_count=8); every check is an assert."""
import sys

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


def check_sweep_command(tmp):
    from experiments import sweep as sweep_cmd
    from tests.experiments.test_cql_command import TINY
    import envs
    from envs.collection import collect_dataset, uniform_policy
    from rl_core import datasets
    env = envs.make("inverted_pendulum", 4, backend="generalized", max_episode_steps=50)
    ds = collect_dataset(env, uniform_policy(env), jax.random.PRNGKey(0), 400,
                         {"env": "inverted_pendulum", "ref_min_score": 5.0, "ref_max_score": 50.0})
    path = f"{tmp}/ip.h5"
    datasets.save(path, ds)
    args = TINY + ["--dataset-path", path, "--grid", "cql_alpha=0,5"]
    one = sweep_cmd.main(args + ["--devices", "1", "--log-dir", f"{tmp}/one"])
    # 4 runs over 8 devices would leave devices idle; over 3 devices: 2 padding runs
    three = sweep_cmd.main(args + ["--devices", "3", "--log-dir", f"{tmp}/three"])
    for r1, r3 in zip(one["configs"], three["configs"]):
        for k in ("normalized_score_mean", "q_s0"):
            np.testing.assert_allclose(r3[k], r1[k], rtol=1e-4, atol=1e-4)


if __name__ == "__main__":
    assert len(jax.devices()) == 8, jax.devices()
    check_sharded_equals_unsharded(runs=8, devices=8)
    check_sharded_equals_unsharded(runs=6, devices=4)  # padded to 8
    check_sweep_command(sys.argv[1])
    print("sharding checks passed")
