import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rl_core.buffer import make_packed_sampler, make_stacked_sampler, make_trajectory_buffer, sample_from_arrays
from rl_core.types import Transition


def _tr(t, num_envs, done_at=()):
    e = jnp.arange(num_envs, dtype=jnp.float32)
    done = jnp.isin(jnp.full((num_envs,), t), jnp.asarray(done_at or (-1,)))
    return Transition(obs=jnp.stack([jnp.full(num_envs, t, jnp.float32), e], -1), action=jnp.zeros((num_envs, 1)),
                      reward=t * 10.0 + e, next_obs=jnp.zeros((num_envs, 2)), terminated=done,
                      truncated=jnp.zeros(num_envs, bool))


def test_add_inside_scan_keeps_time_and_env_structure_and_wraps():
    buf = make_trajectory_buffer(capacity=4, num_envs=3)
    state = buf.init(jax.tree.map(lambda x: x[0], _tr(0, 3)))

    def body(s, t):
        return buf.add(s, _tr(t, 3), jnp.full((3,), t, jnp.int32)), None

    state, _ = jax.lax.scan(body, state, jnp.arange(6))
    assert int(buf.size(state)) == 12 and int(state.insert_row) == 2
    # rows 0,1 were overwritten by steps 4,5; rows 2,3 still hold steps 2,3
    np.testing.assert_array_equal(state.data.obs[:, 0, 0], [4, 5, 2, 3])
    np.testing.assert_array_equal(state.data.obs[:, :, 1], np.tile(np.arange(3), (4, 1)))
    np.testing.assert_array_equal(state.episode_step[:, 0], [4, 5, 2, 3])


def test_sample_draws_only_filled_items():
    buf = make_trajectory_buffer(capacity=10, num_envs=2)
    state = buf.init(jax.tree.map(lambda x: x[0], _tr(0, 2)))
    for t in range(3):
        state = buf.add(state, _tr(t + 1, 2))
    batch = jax.jit(lambda s, k: buf.sample(s, k, 500))(state, jax.random.PRNGKey(0))
    assert set(np.asarray(batch.obs[:, 0]).tolist()) == {1.0, 2.0, 3.0}
    assert bool(buf.can_sample(state, 6)) and not bool(buf.can_sample(state, 7))


def test_sample_recent_draws_only_the_newest_rows_across_the_ring_wrap():
    buf = make_trajectory_buffer(capacity=5, num_envs=2)
    state = buf.init(jax.tree.map(lambda x: x[0], _tr(0, 2)))
    recent = jax.jit(lambda s, k, rows: buf.sample_recent(s, k, 600, rows), static_argnums=2)
    state = buf.add(buf.add(state, _tr(1, 2)), _tr(2, 2))
    # fewer rows filled than the window: every filled item, from both envs
    batch = recent(state, jax.random.PRNGKey(0), 4)
    assert set(np.asarray(batch.obs[:, 0]).tolist()) == {1.0, 2.0}
    assert set(np.asarray(batch.obs[:, 1]).tolist()) == {0.0, 1.0}
    for t in range(3, 8):  # steps 6 and 7 overwrite rows 0 and 1: the newest rows straddle the wrap
        state = buf.add(state, _tr(t, 2))
    batch = recent(state, jax.random.PRNGKey(1), 3)
    assert set(np.asarray(batch.obs[:, 0]).tolist()) == {5.0, 6.0, 7.0}
    with pytest.raises(ValueError, match="rows must be positive"):
        buf.sample_recent(state, jax.random.PRNGKey(0), 4, 0)
    with pytest.raises(ValueError, match=r"rows \(6\) is more than the buffer holds \(5 rows\)"):
        buf.sample_recent(state, jax.random.PRNGKey(0), 4, 6)


def test_segments_are_contiguous_single_env_and_masked_after_done():
    buf = make_trajectory_buffer(capacity=8, num_envs=2)
    state = buf.init(jax.tree.map(lambda x: x[0], _tr(0, 2)))
    for t in range(11):  # wraps: oldest kept step is 3
        state = buf.add(state, _tr(t, 2, done_at=(6,)), jnp.full((2,), t, jnp.int32))
    seg = buf.sample_segments(state, jax.random.PRNGKey(1), 64, 4)
    times, envs_ = np.asarray(seg.data.obs[..., 0]), np.asarray(seg.data.obs[..., 1])
    np.testing.assert_array_equal(np.diff(times, axis=1), 1)  # consecutive steps, never across the write position
    assert times.min() >= 3 and times.max() <= 10
    assert (envs_ == np.asarray(seg.env_index)[:, None]).all()
    np.testing.assert_array_equal(seg.start_step, times[:, 0])
    mask = np.asarray(seg.mask)
    np.testing.assert_array_equal(mask, times <= np.where((times[:, :1] <= 6), 6, 99))


def test_episode_segments_never_cross_episode_or_env_boundaries():
    """Envs with different episode lengths (auto-reset: episode_step restarts at 0 after done)."""
    num_envs, capacity, length = 3, 40, 5
    buf = make_trajectory_buffer(capacity=capacity, num_envs=num_envs)
    state = buf.init(jax.tree.map(lambda x: x[0], _tr(0, num_envs)))
    ep_len = np.array([4, 7, 12])  # env 0's episodes are shorter than the segment: never valid
    for t in range(60):  # wraps the ring too
        step_in_ep = t % ep_len
        tr = _tr(t, num_envs)
        tr = tr.replace(terminated=jnp.asarray(step_in_ep == ep_len - 1))
        state = buf.add(state, tr, jnp.asarray(step_in_ep, jnp.int32))
    seg = jax.jit(lambda s, k: buf.sample_episode_segments(s, k, 64, length))(state, jax.random.PRNGKey(3))
    valid = np.asarray(seg.valid)
    times, envs_ = np.asarray(seg.data.obs[..., 0]).astype(int), np.asarray(seg.data.obs[..., 1]).astype(int)
    assert valid.sum() > 32  # env 1 and 2 windows exist; valid ones come first
    assert (valid[:-1] >= valid[1:]).all()
    for v, t, e in zip(valid, times, envs_):
        assert (e == e[0]).all()  # one environment
        episode = t // ep_len[e[0]]
        if v:
            assert (episode == episode[0]).all(), (t, e)  # one episode: no reset inside the window
            assert e[0] != 0
        else:
            assert e[0] == 0 or (episode != episode[0]).any()
    assert np.asarray(seg.mask)[valid].all()  # valid windows are unmasked throughout


def test_bad_capacity_is_rejected():
    with pytest.raises(ValueError, match="capacity"):
        make_trajectory_buffer(0, 2)


def test_packed_sampler_returns_the_same_batch_as_per_leaf_gathers():
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    n = 50
    data = Transition(obs=jax.random.normal(k[0], (n, 3, 2)), action=jax.random.randint(k[1], (n,), 0, 5),
                      reward=jax.random.normal(k[2], (n,)), next_obs=jax.random.normal(k[3], (n, 3, 2)),
                      terminated=jax.random.bernoulli(k[4], 0.3, (n,)), truncated=jnp.zeros(n, bool))
    data = data.replace(action=data.action.at[0].set(2**25))  # too large for float32: gathered on its own
    sample = jax.jit(make_packed_sampler(data), static_argnums=1)
    for seed in range(3):
        got, want = sample(jax.random.PRNGKey(seed), 17), sample_from_arrays(data, jax.random.PRNGKey(seed), 17)
        for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            assert g.dtype == w.dtype and g.shape == w.shape
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))
    with pytest.raises(ValueError, match="leading axis"):
        make_packed_sampler({"a": jnp.zeros((4, 2)), "b": jnp.zeros((3,))})


def test_stacked_sampler_draws_each_datasets_own_batches_and_never_its_padding():
    # datasets of different lengths, one with a loose (unpackable) leaf; dataset d under any `which`,
    # traced under vmap or not, gives make_packed_sampler(datasets[d])'s batch for the same key
    def data(n, seed):
        k = jax.random.split(jax.random.PRNGKey(seed), 3)
        return {"obs": jax.random.normal(k[0], (n, 3)), "done": jax.random.bernoulli(k[1], 0.3, (n,)),
                "id": jnp.arange(n) + (2**25 if seed == 2 else 0)}  # dataset 2's ids need their own gather
    sets = [data(40, 0), data(90, 1), data(7, 2)]
    stacked = make_stacked_sampler(sets)
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    vmapped = jax.jit(jax.vmap(lambda k, w: stacked(k, 64, w)))(keys, jnp.arange(3))
    for d, ds in enumerate(sets):
        want = make_packed_sampler(ds)(keys[d], 64)
        got = stacked(keys[d], 64, d)
        for name in want:
            np.testing.assert_array_equal(np.asarray(got[name]), np.asarray(want[name]))
            np.testing.assert_array_equal(np.asarray(vmapped[name][d]), np.asarray(want[name]))
            assert got[name].dtype == want[name].dtype
        ids = np.asarray(got["id"]) - (2**25 if d == 2 else 0)
        assert ids.max() < ds["obs"].shape[0]  # below its own length: no padding row
    with pytest.raises(ValueError, match="leaf 0 of dataset 1 is float32\\[4\\] per row, dataset 0's is float32\\[3\\]"):
        make_stacked_sampler([{"a": jnp.zeros((4, 3))}, {"a": jnp.zeros((5, 4))}])
    with pytest.raises(ValueError, match="dataset 1 has another structure"):
        make_stacked_sampler([{"a": jnp.zeros((4, 3))}, {"b": jnp.zeros((5, 3))}])
