import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from agents.sac import SACConfig, SACHparams, make_sac
from rl_core import sweep
from rl_core.online import OnlineConfig, make_online_step


def test_grid_batch_and_gather_by_hand():
    configs = sweep.grid(tau=[0.1, 0.2], discount=[0.9])
    assert configs == [{"tau": 0.1, "discount": 0.9}, {"tau": 0.2, "discount": 0.9}]
    hp, keys, index = sweep.batch(SACHparams(), configs, seeds=3)
    np.testing.assert_allclose(hp.tau, [0.1] * 3 + [0.2] * 3)
    assert keys.shape == (6, 2) and index[4] == (1, 1)
    rows = sweep.gather({"score": jnp.array([1.0, 2.0, 3.0, 10.0, 20.0, 30.0])}, configs, 3)
    assert rows[0]["score_mean"] == pytest.approx(2.0) and rows[1]["score_mean"] == pytest.approx(20.0)
    assert rows[1]["score_std"] == pytest.approx(np.std([10.0, 20.0, 30.0]))
    with pytest.raises(ValueError, match="unknown hyperparameter"):
        sweep.batch(SACHparams(), [{"cql_alpha": 1.0}], seeds=1)


def test_vmapped_online_training_sweep_equals_separate_runs():
    # the closed-form point mass: the sweep's machinery is under test, and it compiles quickly
    env = envs.make("point_mass", 2, backend="jax", max_episode_steps=30)
    agent = make_sac(SACConfig(hidden_sizes=(16, 16)))
    init, step = make_online_step(env, agent, OnlineConfig(batch_size=16, buffer_rows=40, warmup_steps=5))

    def train(key, hp):
        carry = init(key, hp)
        carry, metrics = jax.lax.scan(lambda c, _: step(c), carry, None, length=25)
        return {"critic_loss": metrics["critic_loss"][-1], "q": metrics["q_mean"][-1]}

    configs = sweep.grid(critic_lr=[1e-3, 1e-2])
    out, rows = sweep.run(train, SACHparams(), configs, seeds=2)
    hp, keys, index = sweep.batch(SACHparams(), configs, seeds=2)
    single = jax.jit(train)
    for i in range(len(index)):
        ref = single(keys[i], jax.tree.map(lambda x: x[i], hp))
        np.testing.assert_allclose(out["q"][i], ref["q"], rtol=1e-4, atol=1e-5)
    assert len(rows) == 2 and "q_mean" in rows[0]


def test_vmap_runs_keeps_schedule_conds_and_matches_separate_runs():
    from flax import struct
    from rl_core.sweep import share, vmap_runs

    @struct.dataclass
    class C:
        x: jax.Array
        iteration: jax.Array

    def step(c):  # an expensive branch every third iteration
        y = jax.lax.cond(c.iteration % 3 == 0, lambda x: x * 2.0 + 1.0, lambda x: x, c.x)
        return C(y, c.iteration + 1), {"y": y}

    init = jax.vmap(lambda k: C(k.astype(jnp.float32), jnp.int32(0)))(jnp.arange(3.0))
    run = jax.jit(lambda c: jax.lax.scan(lambda c, _: vmap_runs(step)(c), c, None, length=7))
    c, m = run(share(init))
    for i in range(3):
        ci, mi = jax.lax.scan(lambda c, _: step(c), C(jnp.float32(i), jnp.int32(0)), None, length=7)
        np.testing.assert_allclose(m["y"][:, i], mi["y"])
    assert int(c.iteration) == 7 and c.iteration.shape == ()
    hlo = jax.jit(vmap_runs(step)).lower(share(init)).as_text()
    assert "case" in hlo  # a real conditional, not a select over both branches
    with pytest.raises(ValueError, match="differs across runs"):
        share(init.replace(iteration=jnp.arange(3)))


def test_initialize_distributed_names_a_bad_process_variable(monkeypatch):
    # checked before jax.distributed.initialize runs, so nothing is initialised here
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES must be an integer, got 'two'"):
        sweep.initialize_distributed(True)
    monkeypatch.setenv("JAX_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAX_PROCESS_ID", "2")
    with pytest.raises(ValueError, match=r"JAX_PROCESS_ID \(2\) must be in \[0, JAX_NUM_PROCESSES\)"):
        sweep.initialize_distributed(True)
    sweep.initialize_distributed(False)  # off: the variables are not read
