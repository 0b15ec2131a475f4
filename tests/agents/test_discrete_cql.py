import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.discrete_cql import DiscreteCQLConfig, DiscreteCQLHparams, make_discrete_cql, q_values
from rl_core import sweep
from rl_core.losses import cql_discrete_penalty
from rl_core.offline import make_offline_step
from rl_core.types import EnvSpec, Transition
from tests.helpers import assert_vmap_matches_separate_runs

# A 5-state chain: action 0 moves right (reward 1 on the last move, which terminates); actions 1-3
# end the episode at once with reward -1. The logged policy only ever took action 0.
N_STATES, GAMMA = 4, 0.9
SPEC = EnvSpec("chain", observation_size=N_STATES, action_size=4, discrete=True)
TRUE_Q_SEEN = GAMMA ** np.arange(N_STATES - 1, -1, -1)  # Q(s, 0) = γ^(3-s)
TRUE_Q_UNSEEN = -1.0


def _chain_dataset():
    eye = np.eye(N_STATES, dtype=np.float32)
    obs = eye
    nxt = np.concatenate([eye[1:], np.zeros((1, N_STATES), np.float32)])
    reward = np.zeros(N_STATES, np.float32)
    reward[-1] = 1.0
    term = np.arange(N_STATES) == N_STATES - 1
    return Transition(obs=jnp.asarray(obs), action=jnp.zeros(N_STATES, jnp.int32), reward=jnp.asarray(reward),
                      next_obs=jnp.asarray(nxt), terminated=jnp.asarray(term), truncated=jnp.zeros(N_STATES, bool))


def test_closed_form_penalty_matches_hand_computation():
    q = jnp.array([1.0, 2.0, -0.5])
    np.testing.assert_allclose(cql_discrete_penalty(q, jnp.array(1)), np.log(np.exp(q).sum()) - 2.0, rtol=1e-6)
    np.testing.assert_allclose(cql_discrete_penalty(q, jnp.array(0), 0.5),
                               0.5 * np.log(np.exp(np.asarray(q) / 0.5).sum()) - 1.0, rtol=1e-6)


def _train(cql_alpha, steps=1500):
    config = DiscreteCQLConfig(hidden_sizes=(64, 64))
    agent = make_discrete_cql(config)
    init, step = make_offline_step(agent, _chain_dataset(), batch_size=N_STATES)
    carry = init(jax.random.PRNGKey(0), SPEC, DiscreteCQLHparams(lr=3e-3, discount=GAMMA, tau=0.05,
                                                                  cql_alpha=cql_alpha))
    carry, _ = jax.jit(lambda c: jax.lax.scan(lambda c, _: step(c), c, None, length=steps))(carry)
    return np.asarray(q_values(config, carry.agent, jnp.eye(N_STATES)))


def test_cql_is_conservative_on_unseen_actions_where_q_learning_overestimates():
    q_cql = _train(cql_alpha=1.0)
    q_plain = _train(cql_alpha=0.0)
    # CQL: every unseen action's value is at or below its true value ...
    assert (q_cql[:, 1:] <= TRUE_Q_UNSEEN + 1e-3).all(), q_cql
    # ... and the dataset action's value stays close to the truth (tight where there is data).
    np.testing.assert_allclose(q_cql[:, 0], TRUE_Q_SEEN, atol=0.1)
    # Plain offline Q-learning never sees the -1 and leaves the unseen actions above their true value.
    assert (q_plain[:, 1:] > TRUE_Q_UNSEEN + 0.5).mean() > 0.9, q_plain


def test_vmap_over_cql_alpha_and_seeds_equals_separate_runs():
    agent = make_discrete_cql(DiscreteCQLConfig(hidden_sizes=(16,)))
    data = _chain_dataset()
    configs = sweep.grid(cql_alpha=[0.0, 2.0], lr=[1e-3])
    hp, keys, index = sweep.batch(DiscreteCQLHparams(), configs, seeds=2)

    def train(key, h):
        s = agent.init(key, SPEC, h)
        for _ in range(3):
            s, m = agent.update(s, data)
        return s.params

    assert_vmap_matches_separate_runs(train, keys, hp)


def test_discrete_agent_rejects_continuous_env_and_negative_alpha():
    agent = make_discrete_cql()
    with pytest.raises(ValueError, match="discrete"):
        agent.init(jax.random.PRNGKey(0), SPEC._replace(discrete=False))
    with pytest.raises(ValueError, match="cql_alpha"):
        agent.init(jax.random.PRNGKey(0), SPEC, DiscreteCQLHparams(cql_alpha=-0.1))
