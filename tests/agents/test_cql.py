import jax
import jax.numpy as jnp
import numpy as np
import pytest

from agents.cql import CQLConfig, CQLHparams, make_cql
from rl_core import sweep
from rl_core.losses import cql_importance_sampled_logsumexp, cql_sampled_logsumexp, lagrange_alpha_prime_loss
from rl_core.offline import make_offline_step
from rl_core.types import EnvSpec
from tests.helpers import assert_vmap_matches_separate_runs, random_batch

SPEC = EnvSpec("toy", observation_size=3, action_size=2)
SMALL = CQLConfig(hidden_sizes=(32, 32), num_sampled_actions=4)


def _batch(key, n=32):
    return random_batch(key, n, obs_dim=3, action_dim=2)


def _three_updates(configs, batch, hp=CQLHparams()):
    """(state, metrics) after three jitted updates on `batch`, one pair per config, same init key."""
    out = []
    for config in configs:
        agent = make_cql(config)
        state = agent.init(jax.random.PRNGKey(0), SPEC, hp)
        for _ in range(3):
            state, m = jax.jit(agent.update)(state, batch)
        out.append((state, m))
    return out


def _assert_same_leaves(a, b, rtol):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=1e-6)


def test_importance_sampled_logsumexp_matches_hand_computation():
    q_rand, q_pi, q_next = np.array([0.5, -1.0]), np.array([2.0, 1.0]), np.array([0.0, 3.0])
    lp_pi, lp_next = np.array([-0.2, -1.5]), np.array([0.3, -0.7])
    d, temp = 3, 2.0
    # uniform density on [-1,1]^3 is (1/2)^3, so its log-weight correction adds 3 log 2
    terms = np.concatenate([q_rand + 3 * np.log(2.0), q_next - lp_next, q_pi - lp_pi])
    expected = temp * np.log(np.sum(np.exp(terms / temp)))
    got = cql_importance_sampled_logsumexp(jnp.array(q_rand), jnp.array(q_pi), jnp.array(q_next),
                                           jnp.array(lp_pi), jnp.array(lp_next), d, temp)
    np.testing.assert_allclose(got, expected, rtol=1e-6)


def test_unweighted_logsumexp_matches_hand_computation_and_weighs_policy_samples_fully():
    q_data, q_rand, q_pi, q_next = np.array(0.7), np.array([0.5, -1.0]), np.array([2.0, 1.0]), np.array([0.0, 3.0])
    temp = 2.0
    terms = np.concatenate([q_rand, [q_data], q_next, q_pi])
    expected = temp * np.log(np.sum(np.exp(terms / temp)))
    got = cql_sampled_logsumexp(jnp.array(q_data), jnp.array(q_rand), jnp.array(q_pi), jnp.array(q_next), temp)
    np.testing.assert_allclose(got, expected, rtol=1e-6)
    # A concentrated policy (log π = +6, entropy about -6 in 6 dimensions) at equal Q: the importance
    # weights give each policy sample exp(-6 - 6 log 2) of a uniform sample's push; unweighted, the same.
    q = jnp.zeros(2)
    g_is = jax.grad(lambda qp: cql_importance_sampled_logsumexp(q, qp, q, jnp.full(2, 6.0), jnp.full(2, 6.0), 6))(q)
    g_rand = jax.grad(lambda qr: cql_importance_sampled_logsumexp(qr, q, q, jnp.full(2, 6.0), jnp.full(2, 6.0), 6))(q)
    np.testing.assert_allclose(g_is / g_rand, np.exp(-6.0 - 6 * np.log(2.0)), rtol=1e-4)
    g_pi = jax.grad(lambda qp: cql_sampled_logsumexp(jnp.array(0.0), q, qp, q))(q)
    g_r = jax.grad(lambda qr: cql_sampled_logsumexp(jnp.array(0.0), qr, q, q))(q)
    np.testing.assert_allclose(g_pi, g_r, rtol=1e-6)


def test_a_critic_constant_over_actions_has_the_gap_the_lagrange_target_must_clear():
    # agents/cql.py: the gap's floor for a flat critic sets the scale of target_action_gap.
    n, d, c = 4, 3, 7.0
    flat = jnp.full(n, c)
    for logp in (np.full(n, -3.0), np.array([0.5, 1.0, 2.0, 6.0]), np.full(n, 40.0)):
        gap = cql_importance_sampled_logsumexp(flat, flat, flat, jnp.array(logp), jnp.array(logp), d) - c
        np.testing.assert_allclose(gap, np.log(n * 2.0**d + 2 * np.sum(np.exp(-logp))), rtol=1e-5)
        assert float(gap) >= np.log(n) + d * np.log(2.0) - 1e-5
    # a concentrated policy (log π = 40) leaves only the uniform samples: log N + d log 2
    np.testing.assert_allclose(gap, np.log(n) + d * np.log(2.0), rtol=1e-5)
    unweighted = cql_sampled_logsumexp(jnp.array(c), flat, flat, flat) - c
    np.testing.assert_allclose(unweighted, np.log(3 * n + 1), rtol=1e-5)


def test_unweighted_penalty_in_update_is_nonnegative_and_leaves_td_unchanged():
    batch = _batch(jax.random.PRNGKey(2))
    out = {}
    for weighted in (True, False):
        agent = make_cql(SMALL._replace(importance_sampling=weighted))
        _, out[weighted] = jax.jit(agent.update)(agent.init(jax.random.PRNGKey(0), SPEC), batch)
    assert float(out[False]["cql_gap"]) >= 0.0  # the logsumexp includes Q(s, a_data) itself
    assert out[True]["cql_gap"] != pytest.approx(out[False]["cql_gap"])
    assert out[True]["td_loss"] == pytest.approx(out[False]["td_loss"], rel=1e-5)


def test_lagrange_dual_loss_raises_alpha_prime_when_gap_exceeds_target():
    grad = jax.grad(lagrange_alpha_prime_loss)
    assert float(grad(0.0, jnp.array(8.0), 5.0, 1.0)) < 0  # descent increases log α'
    assert float(grad(0.0, jnp.array(2.0), 5.0, 1.0)) > 0  # descent decreases log α'


@pytest.mark.parametrize("target_gap, direction", [(-50.0, +1), (50.0, -1)])
def test_lagrange_alpha_prime_moves_in_the_right_direction_in_update(target_gap, direction):
    agent = make_cql(SMALL._replace(lagrange=True))
    state = agent.init(jax.random.PRNGKey(0), SPEC, CQLHparams(target_action_gap=target_gap, alpha_prime_lr=1e-2))
    update = jax.jit(agent.update)
    for _ in range(10):
        state, m = update(state, _batch(jax.random.PRNGKey(1)))
    assert direction * (float(m["alpha_prime"]) - 1.0) > 0


def test_penalty_uses_all_three_action_sources_and_scoring_option_matters():
    batch = _batch(jax.random.PRNGKey(2))
    out = {}
    for scoring in ("current", "next"):
        agent = make_cql(SMALL._replace(next_action_scoring=scoring))
        state = agent.init(jax.random.PRNGKey(0), SPEC)
        _, out[scoring] = jax.jit(agent.update)(state, batch)
    assert out["current"]["cql_gap"] != pytest.approx(out["next"]["cql_gap"])
    assert out["current"]["td_loss"] == pytest.approx(out["next"]["td_loss"], rel=1e-5)  # same critic, same target


def test_cql_penalty_pushes_dataset_q_above_random_action_q():
    batch = _batch(jax.random.PRNGKey(3), 64)
    agent = make_cql(SMALL)
    state = agent.init(jax.random.PRNGKey(0), SPEC, CQLHparams(cql_alpha=5.0, critic_lr=3e-3))
    update = jax.jit(agent.update)
    for _ in range(200):
        state, m = update(state, batch)
    assert float(m["q_data"]) > float(m["q_random"]) + 1.0
    plain = agent.init(jax.random.PRNGKey(0), SPEC, CQLHparams(cql_alpha=0.0, critic_lr=3e-3))
    for _ in range(200):
        plain, pm = update(plain, batch)
    assert float(m["cql_gap"]) < float(pm["cql_gap"])


def test_update_vmapped_over_cql_alpha_and_seeds_equals_separate_runs():
    agent = make_cql(SMALL._replace(lagrange=True, bc_steps=2))
    configs = sweep.grid(cql_alpha=[0.5, 5.0])
    hp, keys, index = sweep.batch(CQLHparams(), configs, seeds=2)
    batch = _batch(jax.random.PRNGKey(4))

    def train(key, h):
        s = agent.init(key, SPEC, h)
        for _ in range(3):
            s, m = agent.update(s, batch)
        return s, m

    assert_vmap_matches_separate_runs(train, keys, hp, rtol=5e-5, atol=5e-5)


def test_max_backup_and_bc_warm_start_run():
    agent = make_cql(SMALL._replace(max_backup=True, bc_steps=5, backup_entropy=True, orthogonal=True))
    state = agent.init(jax.random.PRNGKey(0), SPEC)
    state, m = jax.jit(agent.update)(state, _batch(jax.random.PRNGKey(5)))
    assert all(np.isfinite(float(v)) for v in m.values())


def test_bad_hyperparameters_and_batch_size_fail_clearly():
    agent = make_cql(SMALL)
    with pytest.raises(ValueError, match="cql_alpha"):
        agent.init(jax.random.PRNGKey(0), SPEC, CQLHparams(cql_alpha=-1.0))
    with pytest.raises(ValueError, match="discount"):
        agent.init(jax.random.PRNGKey(0), SPEC, CQLHparams(discount=1.5))
    with pytest.raises(ValueError, match="next_action_scoring"):
        make_cql(SMALL._replace(next_action_scoring="future"))
    with pytest.raises(ValueError, match="larger than the dataset"):
        make_offline_step(agent, _batch(jax.random.PRNGKey(0), 10), batch_size=64)


def test_bf16_critic_update_is_finite_and_close_to_f32():
    batch = _batch(jax.random.PRNGKey(6))
    out = {}
    for dtype in (None, "bfloat16"):
        agent = make_cql(SMALL._replace(critic_dtype=dtype))
        state = agent.init(jax.random.PRNGKey(0), SPEC)
        _, out[dtype] = jax.jit(agent.update)(state, batch)
    assert all(np.isfinite(float(v)) for v in out["bfloat16"].values())
    assert float(out["bfloat16"]["td_loss"]) == pytest.approx(float(out[None]["td_loss"]), rel=0.05)


def test_fused_update_differs_from_sequential_only_in_which_critic_the_actor_sees():
    # With a negligible critic learning rate (Adam moves each weight by about lr) the critic does not
    # move, so "pre-update" and "updated" critic are the same and both orders must give the same step.
    batch = _batch(jax.random.PRNGKey(4))
    (s_f, m_f), (s_s, m_s) = _three_updates([SMALL._replace(fused_update=f) for f in (True, False)], batch,
                                            CQLHparams(critic_lr=1e-12))
    _assert_same_leaves((s_f.actor_params, s_f.critic_params, s_f.log_alpha),
                        (s_s.actor_params, s_s.critic_params, s_s.log_alpha), rtol=1e-4)
    np.testing.assert_allclose(float(m_f["actor_loss"]), float(m_s["actor_loss"]), rtol=1e-4)
    # With a learning critic they differ: the sequential actor is scored by the freshly updated critic.
    init = make_cql(SMALL).init(jax.random.PRNGKey(0), SPEC, CQLHparams(critic_lr=1e-2))
    losses = [float(jax.jit(make_cql(SMALL._replace(fused_update=f)).update)(init, batch)[1]["actor_loss"])
              for f in (True, False)]
    assert abs(losses[0] - losses[1]) > 1e-4, losses


def test_flat_optimizer_takes_the_same_steps_and_vmaps():
    # Adam is elementwise, so one concatenated vector per tree must give the per-leaf result
    batch = _batch(jax.random.PRNGKey(7))
    (s0, _), (s1, _) = _three_updates([SMALL._replace(flat_optimizer=f, lagrange=True) for f in (False, True)], batch)
    _assert_same_leaves((s0.actor_params, s0.critic_params, s0.log_alpha_prime),
                        (s1.actor_params, s1.critic_params, s1.log_alpha_prime), rtol=1e-5)
    agent = make_cql(SMALL._replace(flat_optimizer=True))
    hp, keys, _ = sweep.batch(CQLHparams(), sweep.grid(critic_lr=[1e-4, 1e-3]), seeds=1)

    def train(key, h):
        s = agent.init(key, SPEC, h)
        return agent.update(s, batch)

    assert_vmap_matches_separate_runs(train, keys, hp, rtol=5e-5, atol=5e-5)


def test_split_critic_weight_gradients_take_the_same_steps():
    # 32 states x 13 actions = 416 rows a critic layer: split 4 gives groups of 104 (the next-state
    # target's 32 rows stay one GEMM); the update must be the same function up to rounding
    batch = _batch(jax.random.PRNGKey(9))
    (s0, m0), (s1, m1) = _three_updates([SMALL, SMALL._replace(critic_weight_grad_split=4)], batch)
    _assert_same_leaves((s0.actor_params, s0.critic_params, s0.log_alpha),
                        (s1.actor_params, s1.critic_params, s1.log_alpha), rtol=1e-4)
    np.testing.assert_allclose(float(m0["critic_loss"]), float(m1["critic_loss"]), rtol=1e-5)
    with pytest.raises(ValueError, match="critic_weight_grad_split"):
        make_cql(SMALL._replace(critic_weight_grad_split=0))


def test_merged_actor_pass_takes_the_same_steps_as_a_separate_actor_call():
    # The actor's Q(s, π(s)) rides in the critic loss's pass with its rows gated out of the critics'
    # gradients: every parameter must move exactly as with the actor's own critic call.
    batch = _batch(jax.random.PRNGKey(8))
    (s0, m0), (s1, m1) = _three_updates(
        [SMALL._replace(merged_actor_pass=m, autotune_alpha=True) for m in (False, True)], batch)
    _assert_same_leaves((s0.actor_params, s0.critic_params, s0.log_alpha),
                        (s1.actor_params, s1.critic_params, s1.log_alpha), rtol=1e-4)
    assert set(m0) == set(m1)
    np.testing.assert_allclose(float(m0["actor_loss"]), float(m1["actor_loss"]), rtol=1e-5)
    assert float(jnp.abs(s1.actor_params["params"]["MLP_0"]["Dense_0"]["kernel"]
                         - make_cql(SMALL).init(jax.random.PRNGKey(0), SPEC).actor_params["params"]["MLP_0"]
                         ["Dense_0"]["kernel"]).max()) > 0  # the actor did learn through the merged column
    with pytest.raises(ValueError, match="fused_update"):
        make_cql(SMALL._replace(merged_actor_pass=True, fused_update=False))
    with pytest.raises(ValueError, match="layer_norm"):
        make_cql(SMALL._replace(merged_actor_pass=True, layer_norm=True))
