import jax
import jax.numpy as jnp
import numpy as np

from envs.core import EnvFns, VecEnv
from rl_core.evaluation import evaluate
from rl_core.types import EnvSpec

HORIZON = 50


def _falling_env(num_envs: int, low: int = 3, high: int = 10) -> VecEnv:
    """Each episode ends after low to high - 1 steps (drawn at reset); the reward is the action's first entry
    plus the step's index, so returns depend on the policy, its keys and the step count."""
    def reset(key):
        state = {"t": jnp.zeros((), jnp.int32), "end": jax.random.randint(key, (), low, high)}
        return state, jnp.zeros(2)

    def step(state, action):
        t = state["t"] + 1
        reward = action[0] + t.astype(jnp.float32)
        return {**state, "t": t}, jnp.stack([t.astype(jnp.float32), 0.0]), reward, t >= state["end"]

    spec = EnvSpec("falling", 2, 1, max_episode_steps=HORIZON)
    return VecEnv(EnvFns(reset, step, spec), num_envs)


def _scan_reference(env, policy, key, discount):
    """The evaluation written as a fixed-length scan over every step (what `evaluate` did before)."""
    k_reset, k_run = jax.random.split(key)
    state = env.reset(k_reset)
    n = env.num_envs

    def body(carry, k):
        state, alive, ret, disc, length, t = carry
        state, tr, info = env.step(state, policy(state.obs, k))
        ret, disc = ret + alive * tr.reward, disc + alive * discount**t * tr.reward
        length = length + alive.astype(jnp.int32)
        return (state, alive * (1.0 - info.done.astype(jnp.float32)), ret, disc, length, t + 1), None

    init = (state, jnp.ones(n), jnp.zeros(n), jnp.zeros(n), jnp.zeros(n, jnp.int32), jnp.zeros(()))
    (_, _, ret, disc, length, _), _ = jax.lax.scan(body, init, jax.random.split(k_run, env.max_episode_steps))
    return ret, disc, length


def test_evaluation_stops_when_every_first_episode_has_ended_with_the_full_length_result():
    env = _falling_env(8)
    calls = []

    def policy(obs, k):  # a stochastic policy: the keys must be step t's whatever the loop's length
        jax.debug.callback(lambda: calls.append(1))
        return jax.random.uniform(k, (obs.shape[0], 1))

    key = jax.random.PRNGKey(3)
    res = jax.jit(lambda k: evaluate(env, policy, k, discount=0.9))(key)
    ret, disc, length = _scan_reference(env, policy, key, 0.9)
    np.testing.assert_array_equal(res.episode_return, ret)
    np.testing.assert_array_equal(res.discounted_return, disc)
    np.testing.assert_array_equal(res.episode_length, length)
    assert 3 <= int(length.min()) and int(length.max()) <= 9
    # the loop ran the longest first episode's steps, not the horizon's (the reference ran 50 more)
    assert len(calls) == int(length.max()) + HORIZON


def test_evaluation_vmaps_over_policies_and_runs_to_the_horizon_without_endings():
    never = evaluate(_falling_env(4, 100, 200), lambda o, k: jnp.zeros((o.shape[0], 1)), jax.random.PRNGKey(0))
    np.testing.assert_array_equal(never.episode_length, HORIZON)  # the time limit ends them all
    np.testing.assert_allclose(never.episode_return, HORIZON * (HORIZON + 1) / 2)
    env = _falling_env(4)
    params = jnp.array([0.0, 1.0, 2.0])

    def one(p):
        return evaluate(env, lambda o, k: jnp.full((o.shape[0], 1), p), jax.random.PRNGKey(0)).episode_return

    rets = jax.jit(jax.vmap(one))(params)
    # same reset key for every policy: the same episode lengths, and the constant action adds p a step
    lengths = evaluate(env, lambda o, k: jnp.zeros((o.shape[0], 1)), jax.random.PRNGKey(0)).episode_length
    np.testing.assert_allclose(rets[2] - rets[0], 2.0 * lengths, rtol=1e-6)
    np.testing.assert_allclose(rets[1] - rets[0], lengths, rtol=1e-6)
