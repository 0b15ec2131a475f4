import jax
import numpy as np
import pytest

from experiments.preferences import PrefLoopConfig, make_preference_rl
from rl_core import driver

SMALL = dict(env="point_mass", num_envs=8, buffer_rows=300, warmup_steps=30, segment_length=10, feedback_every=20,
             queries_per_round=8, budget=36, reward_updates=5, reward_batch=16, heldout_pairs=32, sac_hidden=(32, 32),
             reward_hidden=(32, 32), sac_batch_size=32)


def test_preference_loop_runs_end_to_end_compiles_once_and_respects_the_budget():
    init, step, _, _ = make_preference_rl(PrefLoopConfig(**SMALL))
    carry = jax.jit(init)(jax.random.PRNGKey(0))
    res = driver.run(step, carry, driver.DriverConfig(num_iterations=160, chunk_size=80, progress=False))
    assert res.trace_count == 1
    c, last = res.carry, res.history[-1]
    # rounds at iterations 30, 50, 70, 90, 110: 5 x 8 = 40 asked, capped at the budget of 36
    assert int(c.queries_used) == 36 and last["queries_used_total"] == 36
    assert 0 < int(c.stored) <= 36
    stored = np.asarray(c.store.weight) > 0
    assert stored[:int(c.stored)].all() and not stored[int(c.stored):].any()
    labels = np.asarray(c.store.label)[:int(c.stored)]
    assert set(labels.tolist()) <= {0.0, 0.5, 1.0}
    # stored oracle labels agree with the hidden rewards of the stored segments
    ra = np.asarray(c.store.a.reward).sum(-1)[:int(c.stored)]
    rb = np.asarray(c.store.b.reward).sum(-1)[:int(c.stored)]
    np.testing.assert_array_equal(labels, (ra > rb).astype(np.float32))
    assert all(np.isfinite(v) for v in last.values())
    assert int(c.rm.step) == 5 * 5  # reward_updates per round


def test_bad_loop_settings_fail_clearly():
    with pytest.raises(ValueError, match="queries_per_round"):
        make_preference_rl(PrefLoopConfig(**{**SMALL, "queries_per_round": 50}))
    with pytest.raises(ValueError, match="segment_length"):
        make_preference_rl(PrefLoopConfig(**{**SMALL, "segment_length": 0}))
