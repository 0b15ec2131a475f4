"""SAC learning benchmark: return and wall-clock of online SAC on Brax/MJX tasks (run on the GPU).

    python -m experiments.bench.sac_learning --envs hopper halfcheetah --steps 1000000

Each run is `experiments.train_sac` (one compiled loop: N vectorised envs, device buffer, updates)
with the settings below. Reports the deterministic evaluation return, wall-clock including
compilation, and env steps / gradient updates per second, with the device name.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax

from envs.gym_adapter import GYMNASIUM_IDS, evaluate_in_gymnasium
from experiments import train_sac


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
    args = p.parse_args(argv)
    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    rows = []
    for name in args.envs:
        t0 = time.perf_counter()
        final, carry, agent = train_sac.train(train_sac.parse([
            "--env", name, "--backend", args.backend, "--steps", str(args.steps), "--num-envs", str(args.num_envs),
            "--updates-per-step", str(args.updates_per_step), "--batch-size", str(args.batch_size),
            "--hidden", "256", "256", "--lr", str(args.lr), "--warmup", str(max(1, 10_000 // args.num_envs)),
            "--chunk", "1000", "--eval-envs", "16", "--log-dir", os.path.join(args.out, name)]))
        wall = time.perf_counter() - t0
        updates = (args.steps // args.num_envs) * args.updates_per_step
        row = {"env": name, "return": final["return"], "env_steps": final["env_steps"], "updates": updates,
               "wall_s_incl_compile": wall, "env_steps_per_s": final["env_steps"] / wall,
               "updates_per_s": updates / wall, "device": device, "jax": jax.__version__,
               "num_envs": args.num_envs, "updates_per_step": args.updates_per_step, "batch": args.batch_size}
        if args.gym_check and name in GYMNASIUM_IDS:
            act = jax.jit(lambda o: agent.act(carry.agent, o[None], jax.random.PRNGKey(0), deterministic=True)[0])
            try:
                rets = evaluate_in_gymnasium(act, GYMNASIUM_IDS[name], episodes=5)
                row["gymnasium_env"] = GYMNASIUM_IDS[name]
                row["gymnasium_return_mean"] = float(rets.mean())
                row["gymnasium_return_std"] = float(rets.std())
            except Exception as e:  # the cross-check is optional; say why it did not run
                row["gymnasium_error"] = repr(e)
        rows.append(row)
        print(f"[{device}] SAC {name}: return {row['return']:.0f} after {row['env_steps']} env steps, "
              f"{wall:.0f}s wall incl. compile ({row['env_steps_per_s']:.0f} env steps/s, "
              f"{row['updates_per_s']:.0f} updates/s); Gymnasium {row.get('gymnasium_env')}: "
              f"{row.get('gymnasium_return_mean', row.get('gymnasium_error'))}", flush=True)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "sac_learning.json"), "w") as f:
        json.dump(rows, f, indent=2)
    return rows


if __name__ == "__main__":
    main()
