import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import teachers as T

N, H = 20_000, 10


def _rewards(key, scale=1.0):
    ka, kb = jax.random.split(key)
    return scale * jax.random.normal(ka, (N, H)), scale * jax.random.normal(kb, (N, H))


def test_oracle_prefers_the_higher_return():
    ra, rb = _rewards(jax.random.PRNGKey(0))
    label, answered = T.teacher_label(jax.random.PRNGKey(1), T.make_teacher("oracle"), ra, rb)
    np.testing.assert_array_equal(label, (ra.sum(-1) > rb.sum(-1)).astype(np.float32))
    assert bool(answered.all())


def test_mistake_rate_is_within_tolerance_of_eps():
    ra, rb = _rewards(jax.random.PRNGKey(0))
    oracle, _ = T.teacher_label(jax.random.PRNGKey(1), T.make_teacher("oracle"), ra, rb)
    for eps in (0.1, 0.3):
        label, _ = T.teacher_label(jax.random.PRNGKey(2), T.make_teacher("mistake", eps=eps), ra, rb)
        rate = float((label != oracle).mean())
        assert abs(rate - eps) < 4 * np.sqrt(eps * (1 - eps) / N), (eps, rate)


def test_boltzmann_teacher_matches_sigmoid_of_return_gap():
    ra, rb = _rewards(jax.random.PRNGKey(3), scale=0.3)
    beta = 0.7
    label, _ = T.teacher_label(jax.random.PRNGKey(4), T.make_teacher("stochastic", beta=beta), ra, rb)
    diff = np.asarray(ra.sum(-1) - rb.sum(-1))
    p = 1 / (1 + np.exp(-beta * diff))
    for lo, hi in ((-1.0, -0.3), (-0.3, 0.3), (0.3, 1.0)):  # calibration within bins of the gap
        sel = (diff > lo) & (diff < hi)
        assert abs(float(np.asarray(label)[sel].mean()) - p[sel].mean()) < 0.03


def test_skip_and_equal_thresholds_behave_as_documented():
    ra, rb = _rewards(jax.random.PRNGKey(5))
    ret_a, ret_b = np.asarray(ra.sum(-1)), np.asarray(rb.sum(-1))
    _, answered = T.teacher_label(jax.random.PRNGKey(6), T.make_teacher("skip", skip_threshold=1.0), ra, rb)
    np.testing.assert_array_equal(answered, np.maximum(ret_a, ret_b) >= 1.0)
    label, answered = T.teacher_label(jax.random.PRNGKey(6), T.make_teacher("equal", equal_threshold=0.5), ra, rb)
    tie = np.abs(ret_a - ret_b) < 0.5
    np.testing.assert_array_equal(np.asarray(label) == 0.5, tie)
    np.testing.assert_array_equal(np.asarray(label)[~tie], (ret_a > ret_b)[~tie].astype(np.float32))
    assert bool(answered.all())
    scaled = T.scaled_thresholds(T.make_teacher("equal"), "equal", typical_return=-20.0, equal_fraction=0.1)
    assert float(scaled.equal_threshold) == pytest.approx(2.0)
    assert float(scaled.equal_fraction) == 0.0  # an absolute threshold turns the batch-relative one off


def test_skip_and_equal_presets_follow_the_batch_returns_even_when_all_are_negative():
    ra, rb = _rewards(jax.random.PRNGKey(7))
    # one feedback round's batch, every return negative (point_mass-like): -10 per step for a failing
    # segment, about -1 otherwise; a[:32] and b[16:48] fail, so both fail in rows 16..31
    rows = np.arange(64)[:, None]
    ra = jnp.where(rows < 32, -10.0 + 0.1 * ra[:64], -1.0 + ra[:64])
    rb = jnp.where((rows >= 16) & (rows < 48), -10.0 + 0.1 * rb[:64], -1.0 + rb[:64])
    ret_a, ret_b = np.asarray(ra.sum(-1)), np.asarray(rb.sum(-1))
    both = np.concatenate([ret_a, ret_b])
    lo, span = both.min(), both.mean() - both.min()
    _, answered = T.teacher_label(jax.random.PRNGKey(8), T.make_teacher("skip"), ra, rb)
    want = np.maximum(ret_a, ret_b) >= lo + 0.1 * span
    np.testing.assert_array_equal(answered, want)
    np.testing.assert_array_equal(~want, (rows[:, 0] >= 16) & (rows[:, 0] < 32))  # (a 0 threshold skips all)
    label, answered = T.teacher_label(jax.random.PRNGKey(8), T.make_teacher("equal"), ra, rb)
    tie = np.abs(ret_a - ret_b) < 0.1 * span
    assert tie.any() and bool(answered.all())
    np.testing.assert_array_equal(np.asarray(label) == 0.5, tie)
    # the thresholds are traced: a vmapped sweep over skip fractions is one program
    frac = jnp.array([0.0, 0.5, 0.99])
    ans = jax.vmap(lambda f: T.teacher_label(jax.random.PRNGKey(8), T.TeacherParams(skip_fraction=f), ra, rb)[1])(frac)
    counts = np.asarray(ans.sum(-1))
    want = [64] + [int((np.maximum(ret_a, ret_b) >= lo + f * span).sum()) for f in (0.5, 0.99)]
    np.testing.assert_array_equal(counts, want)
    with pytest.raises(ValueError, match="skip_fraction"):
        T.make_teacher("skip", skip_fraction=1.5)
    with pytest.raises(ValueError, match="unknown teacher field"):
        T.make_teacher("skip", skip_treshold=0.2)


def test_myopic_teacher_weighs_late_steps_more():
    # a is good early, b is good late: equal plain returns, the myopic teacher prefers b
    ra = jnp.zeros((4, H)).at[:, 0].set(1.0)
    rb = jnp.zeros((4, H)).at[:, -1].set(1.0)
    np.testing.assert_allclose(T.discounted_returns(ra, 0.9), 0.9 ** (H - 1), rtol=1e-5)
    label, _ = T.teacher_label(jax.random.PRNGKey(0), T.make_teacher("myopic", gamma=0.9), ra, rb)
    assert (np.asarray(label) == 0.0).all()


def test_teacher_params_vmap_for_ablations():
    ra, rb = _rewards(jax.random.PRNGKey(7))
    params = jax.tree.map(lambda *x: jnp.stack([jnp.asarray(v, jnp.float32) for v in x]),
                          T.make_teacher("oracle"), T.make_teacher("mistake", eps=0.25))
    labels, _ = jax.vmap(T.teacher_label, (None, 0, None, None))(jax.random.PRNGKey(8), params, ra, rb)
    assert abs(float((labels[0] != labels[1]).mean()) - 0.25) < 0.02


def test_rankings_oracle_sorts_and_boltzmann_is_noisy():
    rewards = jax.random.normal(jax.random.PRNGKey(9), (2000, 4, H))
    ret = np.asarray(rewards.sum(-1))
    order = np.asarray(T.teacher_rank(jax.random.PRNGKey(0), T.make_teacher("oracle"), rewards))
    np.testing.assert_array_equal(order, np.argsort(-ret, axis=-1))
    noisy = np.asarray(T.teacher_rank(jax.random.PRNGKey(0), T.make_teacher("stochastic", beta=0.5), rewards))
    assert (np.sort(noisy, -1) == np.arange(4)).all()
    top_right = (noisy[:, 0] == order[:, 0]).mean()
    assert 0.3 < top_right < 0.95  # better than chance (0.25), worse than the oracle


def test_ai_labeller_reads_only_model_predictions_and_agreement_counts():
    from agents.preference import make_reward_model, PreferenceConfig
    from rl_core.types import Segment
    rm = make_reward_model(PreferenceConfig(hidden_sizes=(8,)))
    st = rm.init(jax.random.PRNGKey(0), 3, 2)
    seg = Segment(obs=jnp.ones((5, H, 3)), action=jnp.zeros((5, H, 2)), next_obs=jnp.ones((5, H, 3)),
                  reward=jnp.full((5, H), jnp.nan))  # a labeller that read the hidden reward would give NaN ties
    other = seg.replace(obs=-seg.obs)
    lab, answered = T.reward_model_labeller(rm, st).label(jax.random.PRNGKey(1), seg, other)
    want = (rm.segment_returns(st, seg).mean(0) > rm.segment_returns(st, other).mean(0)).astype(jnp.float32)
    np.testing.assert_array_equal(lab, want)
    assert float(T.agreement(jnp.array([1.0, 0.0, 0.5]), jnp.array([1.0, 1.0, 0.5]))) == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="unknown teacher"):
        T.make_teacher("psychic")


def test_critic_labeller_scores_the_implied_reward_or_the_advantage_by_hand():
    from rl_core.types import Segment
    # Q(s, a) = s0 + a0 and V(s) = 2 s0: implied reward r_t = s0_t + a0_t - γ (1 - d_t) 2 s0_{t+1}
    q_fn = lambda o, a: o[..., 0] + a[..., 0]  # noqa: E731
    v_fn = lambda o: 2.0 * o[..., 0]  # noqa: E731
    obs = jnp.array([[[1.0], [2.0]], [[0.0], [1.0]]])  # [B=2, H=2, 1]
    nxt = jnp.array([[[2.0], [3.0]], [[1.0], [5.0]]])
    act = jnp.array([[[0.5], [0.0]], [[3.0], [1.0]]])
    seg = Segment(obs=obs, action=act, next_obs=nxt, reward=jnp.full((2, 2), jnp.nan))  # hidden reward unread
    # reward: pair 0: (1.5 - 0.5*4) + (2 - 0.5*6) = -1.5; pair 1: (3 - 0.5*2) + (2 - 0.5*10) = -1.0
    # with the second step of pair 1 terminal: (3 - 1) + 2 = 4.0
    # per step: pair 0: 1.5 - 0.5*4 = -0.5, 2 - 0.5*6 = -1; pair 1: 3 - 0.5*2 = 2, 2 - 0.5*10 = -3 (2 if terminal)
    np.testing.assert_allclose(T.implied_reward(q_fn, v_fn, obs, act, nxt, 0.5), [[-0.5, -1.0], [2.0, -3.0]])
    np.testing.assert_allclose(T.implied_reward(q_fn, v_fn, obs, act, nxt, 0.5, jnp.array([[0, 0], [0, 1]])),
                               [[-0.5, -1.0], [2.0, 2.0]])
    zero = seg.replace(obs=jnp.zeros_like(obs), action=jnp.full_like(act, -1.25), next_obs=jnp.zeros_like(nxt))
    lab = T.critic_labeller(q_fn, v_fn, discount=0.5)
    got, answered = lab.label(jax.random.PRNGKey(0), seg, zero)  # the zero segments score 2 * -1.25 = -2.5
    np.testing.assert_array_equal(got, [1.0, 1.0])
    np.testing.assert_array_equal(answered, [True, True])
    # pair scores against a reference segment scoring exactly -1.25 per step (-2.5): -1.5 and -1.0 both
    # win; against one scoring -0.6 each (-1.2): pair 0 loses, pair 1 wins, unless pair 1 ends in a
    # termination, which lifts it to 4.0 (and pair 0 stays lost)
    ref = zero.replace(action=jnp.full_like(act, -0.6))
    np.testing.assert_array_equal(lab.label(jax.random.PRNGKey(0), seg, ref)[0], [0.0, 1.0])
    term = jnp.array([[0.0, 0.0], [0.0, 1.0]])
    ref4 = zero.replace(action=jnp.full_like(act, 1.9))  # 3.8
    np.testing.assert_array_equal(lab.label(jax.random.PRNGKey(0), seg, ref4)[0], [0.0, 0.0])
    np.testing.assert_array_equal(lab.label(jax.random.PRNGKey(0), seg, ref4, term, None)[0], [0.0, 1.0])
    # advantage: Σ_t [Q(s_t, a_t) - V(s_t)]: pair 0: (1.5 - 2) + (2 - 4) = -2.5; pair 1: (3 - 0) + (2 - 2) = 3
    adv = T.critic_labeller(q_fn, v_fn, score="advantage")
    ref0 = zero.replace(action=jnp.zeros_like(act))  # 0
    np.testing.assert_array_equal(adv.label(jax.random.PRNGKey(0), seg, ref0)[0], [0.0, 1.0])
    with pytest.raises(ValueError, match="score must be one of"):
        T.critic_labeller(q_fn, v_fn, score="value")


def test_a_carried_teacher_is_finite_and_gives_its_parameters_back():
    # a loop's carry is checked for NaN and inf after every chunk; the oracle's beta is inf
    params = jax.tree.map(lambda *x: jnp.stack(x), T.TeacherParams(), T.TeacherParams(beta=0.5, skip_threshold=2.0),
                          T.make_teacher("skip"))
    carried = T.carry_teacher(params)
    assert all(bool(jnp.isfinite(leaf).all()) for leaf in jax.tree.leaves(carried))
    back = carried.params()
    for name in ("beta", "gamma", "eps", "skip_threshold", "equal_threshold", "skip_fraction", "equal_fraction"):
        np.testing.assert_array_equal(getattr(back, name), np.asarray(getattr(params, name), np.float32), name)
    assert float(back.beta[0]) == np.inf and float(back.skip_threshold[0]) == -np.inf
    # a NaN is not hidden: it stays NaN, for the driver's check to catch
    assert bool(jnp.isnan(T.carry_teacher(T.TeacherParams(eps=float("nan"))).value.eps))
    # and labels from the carried parameters are the original's
    ra, rb = jax.random.normal(jax.random.PRNGKey(0), (2, 64, 5))
    for i in range(3):
        one = jax.tree.map(lambda x: x[i], params)
        a = T.teacher_label(jax.random.PRNGKey(1), one, ra, rb)
        b = T.teacher_label(jax.random.PRNGKey(1), jax.tree.map(lambda x: x[i], back), ra, rb)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
