import jax
import jax.numpy as jnp
import numpy as np

from rl_core.networks import (MLP, CriticEnsemble, TanhGaussianPolicy, deterministic_action, sample_tanh_gaussian,
                              tanh_gaussian_log_prob)


def test_tanh_gaussian_log_prob_matches_change_of_variables_by_hand():
    mean, log_std = jnp.array([[0.3]]), jnp.array([[-0.5]])
    action, logp = sample_tanh_gaussian(jax.random.PRNGKey(0), mean, log_std)
    u = np.arctanh(np.asarray(action)[0, 0])
    sigma = np.exp(-0.5)
    by_hand = -0.5 * ((u - 0.3) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2)
    np.testing.assert_allclose(logp[0], by_hand, rtol=1e-5)
    np.testing.assert_allclose(tanh_gaussian_log_prob(action, mean, log_std)[0], by_hand, rtol=1e-4)


def test_tanh_gaussian_density_integrates_to_one_with_rescaled_bounds():
    # Numerically integrate exp(log π(a)) over [low, high] for a 1-D policy.
    low, high = -3.0, 3.0
    grid = jnp.linspace(low + 1e-4, high - 1e-4, 200_001)[:, None]
    logp = tanh_gaussian_log_prob(grid, jnp.array([[0.2]]), jnp.array([[-0.3]]), low, high)
    integral = float(jnp.trapezoid(jnp.exp(logp), grid[:, 0]))
    assert abs(integral - 1.0) < 1e-3
    a, _ = sample_tanh_gaussian(jax.random.PRNGKey(1), jnp.zeros((1000, 1)), jnp.zeros((1000, 1)), low, high)
    assert float(a.min()) >= low and float(a.max()) <= high


def test_deterministic_action_is_rescaled_tanh_of_mean():
    np.testing.assert_allclose(deterministic_action(jnp.array([0.0, 100.0, -100.0]), -2.0, 4.0), [1.0, 4.0, -2.0],
                               atol=1e-5)


def test_critic_ensemble_has_independent_members_with_leading_axis():
    net = CriticEnsemble((16, 16), num_critics=3)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, 4)), jnp.zeros((1, 2)))
    kernels = [x for x in jax.tree.leaves(params) if x.ndim == 3]
    assert kernels and all(k.shape[0] == 3 for k in kernels)
    q = net.apply(params, jnp.ones((5, 4)), jnp.ones((5, 2)))
    assert q.shape == (3, 5)
    assert not np.allclose(q[0], q[1])


def test_mlp_layer_norm_option_and_policy_shapes():
    params = MLP((8,), 2, layer_norm=True).init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    assert any("LayerNorm" in k for k in params["params"])
    mean, log_std = TanhGaussianPolicy((8,), 2).apply(
        TanhGaussianPolicy((8,), 2).init(jax.random.PRNGKey(0), jnp.zeros((1, 3))), jnp.zeros((4, 3)))
    assert mean.shape == log_std.shape == (4, 2)


def test_bf16_critic_compute_keeps_f32_params_and_outputs_close_values():
    f32 = CriticEnsemble((32, 32), num_critics=2)
    bf16 = CriticEnsemble((32, 32), num_critics=2, dtype=jnp.bfloat16)
    obs, act = jax.random.normal(jax.random.PRNGKey(1), (8, 4)), jnp.ones((8, 2)) * 0.5
    params = f32.init(jax.random.PRNGKey(0), obs, act)
    assert jax.tree.structure(params) == jax.tree.structure(bf16.init(jax.random.PRNGKey(0), obs, act))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(bf16.init(jax.random.PRNGKey(0), obs, act)))
    q32, q16 = f32.apply(params, obs, act), bf16.apply(params, obs, act)
    assert q16.dtype == jnp.float32
    np.testing.assert_allclose(q16, q32, rtol=0.05, atol=0.05)


def test_bf16_critic_output_layer_accumulates_and_returns_float32():
    # bf16 keeps 8 significant bits, so a bf16 output would put a Q value near 240 on whole numbers:
    # with the last layer's weights at zero and its bias at 240.3, the bf16 critic must still say 240.3,
    # on the plain and the split-first-layer paths; the gated path (merged actor pass) must equal the plain
    from rl_core.networks import MLP
    obs, act = jax.random.normal(jax.random.PRNGKey(1), (8, 4)), jnp.ones((8, 3, 2)) * 0.5
    net = CriticEnsemble((32, 32), num_critics=2, dtype=jnp.bfloat16)
    params = net.init(jax.random.PRNGKey(0), obs, act[:, 0])
    flat = jax.tree_util.tree_flatten_with_path(params)[0]
    out_kernel = [p for p, _ in flat if "Dense_2" in jax.tree_util.keystr(p) and "kernel" in jax.tree_util.keystr(p)]
    assert out_kernel, [jax.tree_util.keystr(p) for p, _ in flat]
    def set_out(path, x):
        k = jax.tree_util.keystr(path)
        if "Dense_2" in k:
            return jnp.zeros_like(x) if "kernel" in k else jnp.full_like(x, 240.3)
        return x
    params = jax.tree_util.tree_map_with_path(set_out, params)
    for q in (net.apply(params, obs, act[:, 0]), net.apply(params, obs[:, None], act)):
        assert q.dtype == jnp.float32
        np.testing.assert_array_equal(np.asarray(q), np.float32(240.3))
    mlp = MLP((16,), 1, dtype=jnp.bfloat16)
    p = mlp.init(jax.random.PRNGKey(0), obs)
    p = jax.tree_util.tree_map_with_path(lambda path, x: jnp.full_like(x, 240.3) if "Dense_1" in jax.tree_util.keystr(path)
                                         and "bias" in jax.tree_util.keystr(path) else x, p)
    gate = (jnp.arange(8) < 4).astype(jnp.float32)
    plain, gated = mlp.apply(p, obs), mlp.apply(p, obs, gate)
    np.testing.assert_array_equal(np.asarray(gated), np.asarray(plain))
    # gradients through the gated float32 output: the weights' only from gated rows, the input's from all
    f = lambda p, x, g: jnp.sum(mlp.apply(p, x, g) ** 2)
    gw = jax.grad(f)(p, obs, gate)
    gw_rows = jax.grad(lambda p: jnp.sum(mlp.apply(p, obs[:4]) ** 2))(p)
    for a, b in zip(jax.tree.leaves(gw), jax.tree.leaves(gw_rows)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-2, atol=2e-2)


def test_critic_scores_many_actions_per_state_without_copying_the_state():
    # obs [B, 1, d_s] against actions [B, n, d_a] (the split first layer) equals the explicit copy.
    net = CriticEnsemble((16, 16), num_critics=2)
    obs = jax.random.normal(jax.random.PRNGKey(0), (5, 3))
    acts = jax.random.uniform(jax.random.PRNGKey(1), (5, 7, 2), minval=-1, maxval=1)
    params = net.init(jax.random.PRNGKey(2), obs, acts[:, 0])
    split = net.apply(params, obs[:, None], acts)
    copied = net.apply(params, jnp.broadcast_to(obs[:, None], (5, 7, 3)), acts)
    assert split.shape == (2, 5, 7)
    np.testing.assert_allclose(np.asarray(split), np.asarray(copied), rtol=1e-5, atol=1e-6)
    # and the single-action call (the concatenating path) agrees with the split one
    np.testing.assert_allclose(np.asarray(net.apply(params, obs, acts[:, 3])), np.asarray(split[:, :, 3]),
                               rtol=1e-5, atol=1e-6)


def test_gated_matmul_weight_gradient_counts_only_gated_rows_and_input_gradient_all():
    from rl_core.networks import gated_matmul
    kx, kw, kc = jax.random.split(jax.random.PRNGKey(0), 3)
    x = jax.random.normal(kx, (4, 1, 3))  # one state row broadcast over 5 action rows
    w = jax.random.normal(kw, (3, 2))
    c = jax.random.normal(kc, (4, 5, 2))  # a fixed cotangent
    gate = jnp.array([1.0, 1.0, 0.0, 1.0, 0.0])
    f = lambda x, w: jnp.sum(gated_matmul(x, w, gate) * c)
    y = gated_matmul(x, w, gate)
    np.testing.assert_allclose(y, np.broadcast_to(np.asarray(x) @ np.asarray(w), (4, 5, 2)), rtol=1e-6)
    dx, dw = jax.grad(f, argnums=(0, 1))(x, w)
    xn, wn, cn, gn = map(np.asarray, (x, w, c, gate))
    np.testing.assert_allclose(dx, (cn.sum(1, keepdims=True)) @ wn.T, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(dw, np.einsum("bi,bj->ij", xn[:, 0], (cn * gn[None, :, None]).sum(1)),
                               rtol=1e-5, atol=1e-6)


def test_split_weight_gradient_is_the_single_gemm_and_falls_back_where_rows_do_not_divide():
    from rl_core.networks import gated_matmul, split_grad_matmul, weight_grad
    kx, kw, kc = jax.random.split(jax.random.PRNGKey(1), 3)
    x = jax.random.normal(kx, (16, 13, 3))  # 208 rows: split 2 keeps 104 a group, split 4 only 52 (< 64)
    w = jax.random.normal(kw, (3, 2))
    c = jax.random.normal(kc, (16, 13, 2))
    by_hand = np.einsum("bni,bnj->ij", np.asarray(x), np.asarray(c))
    for split in (1, 2, 4, 5):  # 5 does not divide 208
        np.testing.assert_allclose(weight_grad(x, c, split), by_hand, rtol=1e-5, atol=1e-5)
    # the split product is two partial GEMMs and a sum in the jaxpr; 4 and 5 fall back to one GEMM
    def dots(split):
        return str(jax.make_jaxpr(lambda a, b: weight_grad(a, b, split))(x, c)).count("dot_general")
    assert "reduce_sum" in str(jax.make_jaxpr(lambda a, b: weight_grad(a, b, 2))(x, c))
    assert dots(2) == dots(4) == dots(5) == 1
    # both custom-gradient matmuls: the same value and gradients as the plain product
    f_plain = lambda x, w: jnp.sum((x @ w) * c)
    for f in (lambda x, w: jnp.sum(split_grad_matmul(x, w, None, 2) * c),
              lambda x, w: jnp.sum(gated_matmul(x, w, jnp.ones(13), None, 2) * c)):
        np.testing.assert_allclose(f(x, w), f_plain(x, w), rtol=1e-5)
        for g, g_plain in zip(jax.grad(f, argnums=(0, 1))(x, w), jax.grad(f_plain, argnums=(0, 1))(x, w)):
            np.testing.assert_allclose(g, g_plain, rtol=1e-5, atol=1e-5)
    # in bf16 (operands) the split gradient stays close to the single product's
    xb, cb = x.astype(jnp.bfloat16), c.astype(jnp.bfloat16)
    np.testing.assert_allclose(np.asarray(weight_grad(xb, cb, 2), np.float32), by_hand, rtol=0.05, atol=0.3)
