"""Offline RL for a notification policy: discrete CQL on logs of a heuristic sender.

    python -m experiments.notifications --users 2048 --steps 20000

1. Log `--users` users for one 60-day episode each under the heuristic policy (envs/notifications.py).
2. Train discrete CQL (one run per --cql-alpha value) and plain offline DQN (cql_alpha = 0) on the
   log, `--seeds` seeds each, vmapped.
3. Deploy each greedy policy in fresh simulated users and report, against the logging policy:
   click-through rate (clicks / notifications sent), notifications sent per user, clicks per user,
   and two active-user proxies: the fraction of user-days active and the fraction of users active
   at least once in the final week ("weekly active users").
Writes `results.md` / `results.json` to --log-dir.
"""
from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

import envs
from agents.discrete_cql import DiscreteCQLConfig, DiscreteCQLHparams, make_discrete_cql
from envs.collection import flatten_time_major, rollout
from envs.notifications import EPISODE_DAYS, heuristic_policy
from rl_core import driver
from rl_core.datasets import from_transitions
from rl_core.logging import write_json, write_text
from rl_core.offline import make_offline_step


def deployment_metrics(env, policy, key) -> dict:
    """Simulate one episode per user under `policy(obs, key)` and summarise it."""
    traj = jax.jit(lambda k: rollout(env, policy, k, EPISODE_DAYS))(key)  # [T, users]
    sent = np.asarray(traj.action > 0, np.float64)
    clicks = np.asarray(traj.reward, np.float64)
    active = np.asarray(traj.next_obs[..., 3] == 0.0, np.float64)
    return {"ctr": clicks.sum() / max(sent.sum(), 1.0), "sent_per_user": sent.sum(0).mean(),
            "clicks_per_user": clicks.sum(0).mean(), "active_day_fraction": active.mean(),
            "weekly_active_users": (active[-7:].max(0)).mean()}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--users", type=int, default=2048, help="users in the logged dataset (one episode each)")
    p.add_argument("--eval-users", type=int, default=4096)
    p.add_argument("--steps", type=int, default=20_000, help="gradient updates")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--cql-alpha", type=float, nargs="+", default=[0.1, 1.0], help="one CQL run per value")
    p.add_argument("--discount", type=float, default=0.95)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--hidden", type=int, nargs="+", default=[128, 128])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--log-dir", default="runs/notifications")
    args = p.parse_args(argv)
    driver.check_flags(p, args, at_least={"users": 1, "eval_users": 1, "steps": 1, "seeds": 1, "hidden": 1,
                                          "batch_size": 1, "cql_alpha": 0}, positive=("lr",),
                       within={"discount": (0.0, 1.0)})

    log_env = envs.make("notifications", args.users)
    eval_env = envs.make("notifications", args.eval_users)
    logging_policy = heuristic_policy()
    logged = jax.jit(lambda k: rollout(log_env, logging_policy, k, EPISODE_DAYS))(jax.random.PRNGKey(0))
    data = from_transitions(flatten_time_major(logged), {"env": "notifications", "policy": "heuristic"})
    config = DiscreteCQLConfig(hidden_sizes=tuple(args.hidden))
    agent = make_discrete_cql(config)
    init, step = make_offline_step(agent, data.as_transitions(), args.batch_size)

    def train(key, cql_alpha):
        carry = init(key, log_env.spec, DiscreteCQLHparams(lr=args.lr, discount=args.discount, cql_alpha=cql_alpha))
        carry, m = jax.lax.scan(lambda c, _: step(c), carry, None, length=args.steps)
        return carry.agent, jax.tree.map(lambda x: x[-1], m)

    eval_key = jax.random.PRNGKey(123)
    rows = {"logging policy (heuristic)": [deployment_metrics(eval_env, logging_policy, eval_key)]}
    runs = [(f"discrete CQL (alpha={a:g})", a) for a in args.cql_alpha] + [("offline DQN (alpha=0)", 0.0)]
    for name, alpha in runs:
        keys = jnp.stack([jax.random.PRNGKey(s) for s in range(args.seeds)])
        states, _ = jax.jit(jax.vmap(train, (0, None)))(keys, jnp.float32(alpha))
        rows[name] = []
        for s in range(args.seeds):
            st = jax.tree.map(lambda x: x[s], states)
            rows[name].append(deployment_metrics(eval_env, lambda o, k, st=st: agent.act(st, o, k, deterministic=True),
                                                 eval_key))
    table = {name: {k: (float(np.mean([r[k] for r in rs])), float(np.std([r[k] for r in rs]))) for k in rs[0]}
             for name, rs in rows.items()}
    base = table["logging policy (heuristic)"]
    lines = ["| policy | CTR | sent / user | clicks / user | active days | weekly active users |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name, t in table.items():
        cells = [f"{t[k][0]:.3f} ± {t[k][1]:.3f} ({100 * (t[k][0] / base[k][0] - 1):+.0f}%)" if name != list(table)[0]
                 else f"{t[k][0]:.3f}" for k in ("ctr", "sent_per_user", "clicks_per_user", "active_day_fraction",
                                                 "weekly_active_users")]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    print(f"{data.size} logged transitions from {args.users} users; {args.seeds} seeds; "
          f"device {jax.devices()[0].device_kind}\n" + text)
    os.makedirs(args.log_dir, exist_ok=True)
    summary = {"table": table, "logged_transitions": data.size,
               "args": {**driver.command_settings(args), "log_dir": args.log_dir},
               "device": jax.devices()[0].device_kind}
    write_text(os.path.join(args.log_dir, "results.md"), text + "\n")
    write_json(os.path.join(args.log_dir, "results.json"), summary)
    return summary


if __name__ == "__main__":
    main()
