"""Train SAC online on a vectorised environment, entirely inside one compiled loop.

    python -m experiments.train_sac --env inverted_pendulum --steps 20000

Prints the deterministic policy's evaluation return at the end (and writes CSV/TensorBoard logs,
checkpoints, and `final_eval.json` under --log-dir). The defaults finish in a few minutes on a
2-core CPU and learn inverted_pendulum to near its maximum return.
"""
from __future__ import annotations

import argparse
import os

import jax

import envs
from agents.sac import SACConfig, SACHparams, make_sac
from rl_core import driver
from rl_core.evaluation import evaluate
from rl_core.logging import write_json
from rl_core.online import DATA_AXIS, OnlineConfig, make_data_parallel_online_step, make_online_step
from rl_core.sweep import initialize_distributed, select_devices


def build(args):
    """Environment, agent and online step for the parsed arguments."""
    env = envs.make(args.env, args.num_envs, backend=args.backend, max_episode_steps=args.episode_length)
    eval_env = envs.make(args.env, args.eval_envs, backend=args.backend, max_episode_steps=args.episode_length)
    agent = make_sac(SACConfig(hidden_sizes=tuple(args.hidden)))
    online = OnlineConfig(batch_size=args.batch_size, buffer_rows=max(args.steps // args.num_envs, 1),
                          warmup_steps=args.warmup, updates_per_step=args.updates_per_step)
    devices = select_devices(getattr(args, "devices", 1))
    if len(devices) == 1:
        init, step = make_online_step(env, agent, online)
    else:  # the environments (and their buffers) split over devices, gradients averaged
        import numpy as np
        mesh = jax.sharding.Mesh(np.asarray(devices), (DATA_AXIS,))
        init, step, _ = make_data_parallel_online_step(env, agent, online, mesh)
        init = jax.jit(init)  # shard_map needs its closed-over constants staged, not committed to one device
    return env, eval_env, agent, init, step


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="inverted_pendulum", choices=envs.available())
    p.add_argument("--backend", default="generalized", help="mjx, generalized, positional or spring")
    p.add_argument("--steps", type=int, default=16_000, help="environment steps in total (all envs)")
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--episode-length", type=int, default=None)
    p.add_argument("--updates-per-step", type=int, default=4)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--warmup", type=int, default=250, help="vector steps with random actions")
    p.add_argument("--hidden", type=int, nargs="+", default=[64, 64])
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--eval-envs", type=int, default=8)
    p.add_argument("--chunk", type=int, default=500, help="vector steps per compiled chunk")
    p.add_argument("--log-dir", default="runs/sac")
    p.add_argument("--resume", action="store_true")
    driver.add_checkpoint_flag(p)
    p.add_argument("--devices", type=int, default=1,
                   help="split --num-envs over this many devices (0 = all), averaging gradients; the batch size "
                        "is per device")
    p.add_argument("--distributed", action="store_true",
                   help="multi-host: call jax.distributed.initialize() first (JAX_COORDINATOR_ADDRESS, "
                        "JAX_NUM_PROCESSES and JAX_PROCESS_ID, or the cluster's own variables; see the README)")
    args = p.parse_args(argv)
    driver.check_flags(p, args, at_least={"num_envs": 1, "episode_length": 1, "updates_per_step": 1, "batch_size": 1,
                                          "warmup": 0, "hidden": 1, "eval_envs": 1, "chunk": 1, "devices": 0},
                       positive=("lr",))
    if args.steps < args.num_envs:
        p.error(f"--steps ({args.steps}) must be at least --num-envs ({args.num_envs})")
    return args


def train(args):
    """Run training for parsed `args`; returns (final evaluation dict, final carry, agent)."""

    initialize_distributed(getattr(args, "distributed", False))  # before anything touches a device
    env, eval_env, agent, init, step = build(args)
    hparams = SACHparams(actor_lr=args.lr, critic_lr=args.lr, alpha_lr=args.lr)
    carry = init(jax.random.PRNGKey(args.seed), hparams)
    iterations = args.steps // args.num_envs

    @jax.jit
    def eval_policy(agent_state, key):
        res = evaluate(eval_env, lambda o, k: agent.act(agent_state, o, k, deterministic=True), key)
        return {"return": res.episode_return.mean(), "length": res.episode_length.mean()}

    eval_fn = lambda c: eval_policy(c.agent, jax.random.PRNGKey(args.seed + 1))
    result = driver.run(step, carry, driver.DriverConfig(
        num_iterations=iterations, chunk_size=args.chunk, log_dir=args.log_dir, eval_every_chunks=4,
        resume=args.resume, checkpoint_every_s=60 * args.checkpoint_minutes,
        settings=driver.command_settings(args, may_change=("devices", "distributed")),
        settings_defaults=driver.flag_defaults(args)),
        eval_fn=eval_fn, params_of=lambda c: c.agent)
    final = {k: float(v) for k, v in eval_policy(result.carry.agent, jax.random.PRNGKey(args.seed + 2)).items()}
    chunk = min(args.chunk, iterations)  # the driver runs whole chunks, so it may pass `iterations`
    final.update(env=args.env, backend=args.backend, env_steps=-(-iterations // chunk) * chunk * args.num_envs,
                 device=str(jax.devices()[0].device_kind), compiled_step_traces=result.trace_count)
    if jax.process_index() == 0:  # of several processes, one writes (they share --log-dir)
        os.makedirs(args.log_dir, exist_ok=True)
        write_json(os.path.join(args.log_dir, "final_eval.json"), final)
    return final, result.carry, agent


def main(argv=None):
    final, _, _ = train(parse(argv))
    print(f"SAC on {final['env']}: evaluation return {final['return']:.1f} "
          f"(episode length {final['length']:.0f}) after {final['env_steps']} env steps")
    return final


if __name__ == "__main__":
    main()
