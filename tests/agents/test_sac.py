import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.sac import SACConfig, SACHparams, make_sac
from rl_core import sweep
from tests.helpers import assert_vmap_matches_separate_runs, random_batch
from rl_core.types import EnvSpec

SPEC = EnvSpec("toy", observation_size=3, action_size=2)


def _batch(key, n=32):
    return random_batch(key, n, obs_dim=3, action_dim=2)


def test_update_is_jittable_and_vmap_over_seeds_and_lrs_equals_separate_runs():
    agent = make_sac(SACConfig(hidden_sizes=(32, 32)))
    configs = sweep.grid(critic_lr=[1e-3, 3e-4], discount=[0.9, 0.99])
    hp, keys, index = sweep.batch(SACHparams(), configs, seeds=2)
    batch = _batch(jax.random.PRNGKey(9))

    def train(key, h):
        s = agent.init(key, SPEC, h)
        for _ in range(3):
            s, m = agent.update(s, batch)
        return s, m

    states, metrics = assert_vmap_matches_separate_runs(train, keys, hp, rtol=2e-5, atol=2e-6)
    # different configurations really differ
    assert not np.allclose(metrics["critic_loss"][0], metrics["critic_loss"][4])


def test_critic_regresses_to_the_soft_bellman_target_of_a_bandit():
    # One state, terminal transitions with reward 1: every Q(s, a) must go to 1.
    agent = make_sac(SACConfig(hidden_sizes=(32, 32)))
    state = agent.init(jax.random.PRNGKey(0), SPEC, SACHparams(critic_lr=3e-3))
    batch = _batch(jax.random.PRNGKey(1))
    batch = batch.replace(reward=jnp.ones(32), terminated=jnp.ones(32, bool))
    step = jax.jit(agent.update)
    for _ in range(300):
        state, m = step(state, batch)
    assert abs(float(m["q_mean"]) - 1.0) < 0.05
    assert float(m["critic_loss"]) < 1e-2


def test_entropy_temperature_moves_toward_target():
    # With the target entropy far above the policy's, alpha must grow; far below, it must shrink.
    agent = make_sac(SACConfig(hidden_sizes=(16,)))
    batch = _batch(jax.random.PRNGKey(2))
    for scale, direction in [(-50.0, +1), (50.0, -1)]:
        state = agent.init(jax.random.PRNGKey(0), SPEC, SACHparams(target_entropy_scale=scale, alpha_lr=1e-2))
        for _ in range(20):
            state, m = jax.jit(agent.update)(state, batch)
        assert direction * (float(m["alpha"]) - 1.0) > 0


def test_act_respects_bounds_and_discrete_env_is_rejected():
    agent = make_sac(SACConfig(hidden_sizes=(8,)))
    spec = SPEC._replace(action_low=-2.0, action_high=0.5)
    s = agent.init(jax.random.PRNGKey(0), spec)
    a = agent.act(s, jnp.ones((100, 3)) * 10, jax.random.PRNGKey(1))
    assert a.shape == (100, 2) and float(a.min()) >= -2.0 and float(a.max()) <= 0.5
    with pytest.raises(ValueError, match="continuous"):
        agent.init(jax.random.PRNGKey(0), SPEC._replace(discrete=True))


def test_sac_learns_inverted_pendulum_in_one_compiled_loop(tmp_path):
    from envs.gym_adapter import evaluate_in_gymnasium
    from experiments import train_sac
    final, carry, agent = train_sac.train(train_sac.parse(["--log-dir", str(tmp_path)]))
    assert final["compiled_step_traces"] == 1
    assert final["return"] >= 900.0, final  # maximum is 1000 (1000-step episodes, reward 1 per step)
    # Outside cross-check: the policy learned in Brax also balances Gymnasium's independent MuJoCo version.
    act = jax.jit(lambda o: agent.act(carry.agent, o[None], jax.random.PRNGKey(0), deterministic=True)[0])
    gym_returns = evaluate_in_gymnasium(act, "InvertedPendulum-v5", episodes=3)
    assert gym_returns.mean() >= 900.0, gym_returns


def test_a_saved_agent_loads_with_the_same_critic_and_other_sizes_are_refused(tmp_path):
    from agents.sac import critic_functions, load_agent, save_agent
    config = SACConfig(hidden_sizes=(16, 8), num_critics=3)
    agent = make_sac(config)
    state = agent.init(jax.random.PRNGKey(0), SPEC, SACHparams(discount=0.97, init_alpha=0.3))
    path = str(tmp_path / "toy-expert-sac.msgpack")
    save_agent(path, config, state, {"policy_eval_return": 12.5})
    config2, loaded, meta = load_agent(path, SPEC)
    assert config2.hidden_sizes == (16, 8) and config2.num_critics == 3
    assert meta["discount"] == pytest.approx(0.97) and meta["policy_eval_return"] == 12.5
    obs, act = jax.random.normal(jax.random.PRNGKey(2), (5, 4, 3)), jnp.zeros((5, 4, 2))
    key = jax.random.PRNGKey(3)
    (q1, v1), (q2, v2) = (jax.tree.map(jax.jit, critic_functions(c, st, key)) for c, st in
                          ((config, state), (config2, loaded)))
    np.testing.assert_allclose(q1(obs, act), q2(obs, act), rtol=1e-6)
    np.testing.assert_allclose(v1(obs), v2(obs), rtol=1e-6)
    assert q1(obs, act).shape == v1(obs).shape == (5, 4)
    # q_fn averages the critics; v_fn is the soft value mean_k [min_i Q_i(s, a_k) - α log π(a_k|s)], by hand:
    from agents.sac import make_networks, sample_actions
    nets = make_networks(config, SPEC.action_size)
    np.testing.assert_allclose(q1(obs, act), nets.critic.apply(state.critic_params, obs, act).mean(0), rtol=1e-6)
    @jax.jit
    def soft_value(k):
        a, logp = sample_actions(nets, state.actor_params, obs, k, SPEC)
        return nets.critic.apply(state.critic_params, obs, a).min(0) - jnp.exp(state.log_alpha) * logp
    soft = [soft_value(k) for k in jax.random.split(key, 8)]
    np.testing.assert_allclose(v1(obs), np.mean(soft, axis=0), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="'observation_size' is 3, expected 4"):
        load_agent(path, EnvSpec("toy", observation_size=4, action_size=2))
