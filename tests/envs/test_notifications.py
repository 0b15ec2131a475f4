import jax
import jax.numpy as jnp

import envs
from envs.collection import rollout
from envs.notifications import EPISODE_DAYS
from experiments import notifications


def _run(policy, users=256):
    env = envs.make("notifications", users)
    traj = jax.jit(lambda k: rollout(env, policy, k, EPISODE_DAYS))(jax.random.PRNGKey(0))
    return traj


def test_clicks_need_sends_and_episodes_are_truncated_at_the_horizon():
    traj = _run(lambda o, k: jnp.zeros(o.shape[0], jnp.int32))
    assert float(traj.reward.sum()) == 0.0  # no notification, no click
    assert bool(traj.truncated[-1].all()) and not bool(traj.terminated.any())
    assert traj.obs.shape[-1] == envs.make("notifications").spec.observation_size


def test_over_sending_lowers_engagement_and_click_through():
    spam = _run(lambda o, k: jnp.ones(o.shape[0], jnp.int32))
    every_third = _run(lambda o, k: jnp.where((o[:, -1] * EPISODE_DAYS).round() % 3 == 0, 1, 0).astype(jnp.int32))
    ctr = lambda t: float(t.reward.sum() / jnp.maximum((t.action > 0).sum(), 1))
    late_active = lambda t: float((t.next_obs[-10:, :, 3] == 0).mean())
    assert ctr(every_third) > 1.5 * ctr(spam)
    assert late_active(every_third) > late_active(spam)


def test_report_runs_end_to_end(tmp_path):
    out = notifications.main(["--users", "64", "--eval-users", "64", "--steps", "50", "--seeds", "1",
                              "--cql-alpha", "1.0", "--hidden", "16", "--batch-size", "32", "--log-dir", str(tmp_path)])
    table = out["table"]
    assert set(table) == {"logging policy (heuristic)", "discrete CQL (alpha=1)", "offline DQN (alpha=0)"}
    for row in table.values():
        assert 0.0 <= row["ctr"][0] <= 1.0 and 0.0 <= row["weekly_active_users"][0] <= 1.0
    assert (tmp_path / "results.md").exists()
