"""SAC learning benchmark: return and wall-clock of online SAC on Brax/MJX tasks (run on the GPU).

    python -m experiments.bench.sac_learning --envs hopper halfcheetah --steps 1000000

Each run is `experiments.train_sac` (one compiled loop: N vectorised envs, device buffer, updates)
with the settings below. Reports the deterministic evaluation return, wall-clock including
compilation, and env steps / gradient updates per second, with the device name.

The final agent (actor, critics, log α) is saved as `<out>/sac_<env>.msgpack` (`agents.sac.save_agent`:
msgpack with a checked header, no pickle), so the Gymnasium cross-check can also run later on another
machine, and its critic can label preferences (`experiments.preferences --teacher critic --critic-path`):

    python -m experiments.bench.sac_learning --check-policy runs/bench_sac/sac_hopper.msgpack --envs hopper
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

from agents.sac import SACConfig, load_agent, make_sac, save_agent
from envs.gym_adapter import GYMNASIUM_IDS, evaluate_in_gymnasium
from experiments import train_sac
from rl_core.logging import write_json
from rl_core.types import EnvSpec

HIDDEN = (256, 256)


def _spec(name: str) -> EnvSpec:
    """Observation and action sizes of `name`, read from its Gymnasium twin (fast, no MJX tracing)."""
    import gymnasium as gym
    env = gym.make(GYMNASIUM_IDS[name])
    return EnvSpec(name, int(env.observation_space.shape[0]), int(env.action_space.shape[0]))


def gym_check(name: str, actor_params, episodes: int = 5, config: SACConfig = SACConfig(hidden_sizes=HIDDEN)) -> dict:
    """Returns of the deterministic policy in Gymnasium's own MuJoCo version of `name`."""
    agent = make_sac(config)
    state = agent.init(jax.random.PRNGKey(0), _spec(name))
    state = state.replace(actor_params=actor_params)
    act = jax.jit(lambda o: agent.act(state, o[None], jax.random.PRNGKey(0), deterministic=True)[0])
    rets = evaluate_in_gymnasium(act, GYMNASIUM_IDS[name], episodes=episodes)
    return {"gymnasium_env": GYMNASIUM_IDS[name], "gymnasium_return_mean": float(rets.mean()),
            "gymnasium_return_std": float(np.std(rets)), "gymnasium_episodes": episodes}


def load_policy(path: str, name: str):
    """(config, actor parameters) of an agent saved by `save_agent` for env `name` (sizes checked)."""
    config, state, _ = load_agent(path, _spec(name))
    return config, state.actor_params


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--envs", nargs="+", default=["hopper", "halfcheetah"])
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--num-envs", type=int, default=128)
    p.add_argument("--updates-per-step", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=512)
    p.add_argument("--lr", type=float, default=6e-4)
    p.add_argument("--backend", default="mjx")
    p.add_argument("--out", default="runs/bench_sac")
    p.add_argument("--no-gym-check", dest="gym_check", action="store_false",
                   help="skip evaluating the final policy in Gymnasium's own MuJoCo env")
    p.add_argument("--check-policy", default=None,
                   help="only run the Gymnasium check of a saved sac_<env>.msgpack (for the single env in --envs)")
    p.add_argument("--gym-episodes", type=int, default=5)
    args = p.parse_args(argv)
    if args.check_policy:
        if len(args.envs) != 1 or args.envs[0] not in GYMNASIUM_IDS:
            raise SystemExit(f"--check-policy needs exactly one --envs among {sorted(GYMNASIUM_IDS)}")
        config, actor_params = load_policy(args.check_policy, args.envs[0])
        row = {"env": args.envs[0], "policy": args.check_policy,
               **gym_check(args.envs[0], actor_params, args.gym_episodes, config)}
        print(json.dumps(row), flush=True)
        return [row]
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    rows = []
    for name in args.envs:
        t0 = time.perf_counter()
        final, carry, agent = train_sac.train(train_sac.parse([
            "--env", name, "--backend", args.backend, "--steps", str(args.steps), "--num-envs", str(args.num_envs),
            "--updates-per-step", str(args.updates_per_step), "--batch-size", str(args.batch_size),
            "--hidden", *map(str, HIDDEN), "--lr", str(args.lr), "--warmup", str(max(1, 10_000 // args.num_envs)),
            "--chunk", "1000", "--eval-envs", "16", "--log-dir", os.path.join(args.out, name)]))
        wall = time.perf_counter() - t0
        updates = (args.steps // args.num_envs) * args.updates_per_step
        row = {"env": name, "return": final["return"], "env_steps": final["env_steps"], "updates": updates,
               "wall_s_incl_compile": wall, "env_steps_per_s": final["env_steps"] / wall,
               "updates_per_s": updates / wall, "device": device, "jax": jax.__version__,
               "num_envs": args.num_envs, "updates_per_step": args.updates_per_step, "batch": args.batch_size}
        os.makedirs(args.out, exist_ok=True)
        save_agent(os.path.join(args.out, f"sac_{name}.msgpack"), SACConfig(hidden_sizes=HIDDEN),
                   jax.device_get(carry.agent), {"policy_eval_return": final["return"], "backend": args.backend,
                                                 "sac_env_steps": final["env_steps"]})
        if args.gym_check and name in GYMNASIUM_IDS:
            try:
                row.update(gym_check(name, carry.agent.actor_params, args.gym_episodes))
            except Exception as e:  # the cross-check is optional; say why it did not run
                row["gymnasium_error"] = repr(e)
        rows.append(row)
        print(f"[{device}] SAC {name}: return {row['return']:.0f} after {row['env_steps']} env steps, "
              f"{wall:.0f}s wall incl. compile ({row['env_steps_per_s']:.0f} env steps/s, "
              f"{row['updates_per_s']:.0f} updates/s); Gymnasium {row.get('gymnasium_env')}: "
              f"{row.get('gymnasium_return_mean', row.get('gymnasium_error'))}", flush=True)
        write_json(os.path.join(args.out, "sac_learning.json"), rows)  # after every env: a cut run keeps its rows
    return rows


if __name__ == "__main__":
    main()
