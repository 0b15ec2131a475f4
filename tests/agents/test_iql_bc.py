import jax
import jax.numpy as jnp
import numpy as np

from agents.bc import BCConfig, BCHparams, make_bc
from agents.iql import IQLConfig, IQLHparams, make_iql
from rl_core import hparams as hp_lib
from rl_core.losses import advantage_weights, expectile_loss
from rl_core.types import EnvSpec, Transition

SPEC = EnvSpec("toy", observation_size=2, action_size=1)


def test_expectile_and_awr_weights_by_hand():
    u = jnp.array([2.0, -2.0])
    np.testing.assert_allclose(expectile_loss(u, 0.7), [0.7 * 4, 0.3 * 4], rtol=1e-6)
    np.testing.assert_allclose(advantage_weights(jnp.array([0.0, 1.0, 10.0]), 3.0), [1.0, np.exp(3.0), 100.0],
                               rtol=1e-6)


def _bandit(n=256):
    # actions in the data: good ones (+0.8, reward 1) and bad ones (-0.8, reward 0), half each
    good = jnp.arange(n) % 2 == 0
    return Transition(obs=jnp.zeros((n, 2)), action=jnp.where(good, 0.8, -0.8)[:, None], reward=good.astype(jnp.float32),
                      next_obs=jnp.zeros((n, 2)), terminated=jnp.ones(n, bool), truncated=jnp.zeros(n, bool))


def _train(agent, hp, steps=600):
    state = agent.init(jax.random.PRNGKey(0), SPEC, hp)
    state, _ = jax.jit(lambda s: jax.lax.scan(lambda s, _: agent.update(s, _bandit()), s, None, length=steps))(state)
    return float(agent.act(state, jnp.zeros((1, 2)), jax.random.PRNGKey(1), deterministic=True)[0, 0])


def test_iql_picks_the_rewarded_dataset_action_where_bc_averages():
    a_iql = _train(make_iql(IQLConfig(hidden_sizes=(32, 32))), IQLHparams(actor_lr=3e-3, critic_lr=3e-3, value_lr=3e-3))
    a_bc = _train(make_bc(BCConfig(hidden_sizes=(32, 32))), BCHparams(actor_lr=3e-3))
    assert a_iql > 0.5, a_iql  # IQL's policy concentrates on the good action
    assert abs(a_bc) < a_iql  # BC imitates both modes


def test_iql_cosine_actor_schedule_decays_to_zero_and_vmaps_over_its_length():
    from agents.iql import cosine_decayed
    np.testing.assert_allclose([float(cosine_decayed(1.0, s, 100.0)) for s in (0, 50, 100, 150)],
                               [1.0, 0.5, 0.0, 0.0], atol=1e-6)
    assert float(cosine_decayed(2e-4, 70, 0.0)) == np.float32(2e-4)  # 0: constant

    agent = make_iql(IQLConfig(hidden_sizes=(8, 8)))
    hps = [IQLHparams(actor_lr_decay_steps=d) for d in (0.0, 4.0)]
    stacked = hp_lib.stack(hps)
    states = jax.vmap(agent.init, in_axes=(0, None, 0))(jax.random.split(jax.random.PRNGKey(0), 2), SPEC, stacked)
    update = jax.jit(jax.vmap(agent.update, in_axes=(0, None)))
    lrs = []
    for _ in range(5):
        states, m = update(states, _bandit(16))
        lrs.append(np.asarray(m["actor_lr"]))
    lrs = np.stack(lrs)  # [step, run]
    np.testing.assert_allclose(lrs[:, 0], 3e-4, rtol=1e-6)  # no decay
    np.testing.assert_allclose(lrs[:, 1], 3e-4 * 0.5 * (1 + np.cos(np.pi * np.minimum(np.arange(5) / 4, 1))),
                               rtol=1e-5, atol=1e-12)
    # the optimiser really stepped at that rate: the last update (lr 0) leaves the actor unchanged
    before = states.actor_params
    states, _ = update(states, _bandit(16))
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(np.asarray(a)[1], np.asarray(b)[1]), before,
                 states.actor_params)
