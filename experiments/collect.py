"""Generate D4RL-style offline datasets for an environment by training SAC here.

    python -m experiments.collect --env hopper --sac-steps 1000000 --size 1000000 --out data/

Writes <out>/<env>-{random,medium,expert,medium-replay,medium-expert}.h5 (format: rl_core/datasets.py).
- expert: the final SAC policy (stochastic, as D4RL's were); its evaluation return is ref_max_score.
- medium: the training snapshot whose evaluation return is closest to R_random + (R_expert - R_random)/3.
- medium-replay: everything the replay buffer held up to the medium snapshot, random warm-up included.
- random: uniform actions; its mean episode return is ref_min_score.
- medium-expert: medium followed by expert.
Also <out>/<env>-expert-sac.msgpack: the final SAC agent (actor, critics, log α; `agents.sac.save_agent`),
whose critic `experiments.offline_preferences --teacher critic` labels preferences with (RLAIF).
The SAC run logs and checkpoints in <out>/<env>-collect-run/, with each chunk's policy in snapshots/<chunk>.msgpack
(the medium one is loaded from there), so a killed run continues with --resume to the same datasets.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import envs
from agents.sac import SACConfig, SACHparams, load_agent, make_sac, save_agent
from envs.collection import collect_dataset, flatten_time_major, hardware, uniform_policy, versions
from rl_core import datasets, driver
from rl_core.evaluation import evaluate
from rl_core.logging import write_json
from rl_core.online import OnlineConfig, make_online_step

KINDS = ("random", "medium", "expert", "medium-replay", "medium-expert")
RUN_DIR_SUFFIX = "-collect-run"  # <out>/<env>-collect-run: the SAC run's log, checkpoints and snapshots


def parse(argv=None):
    p = argparse.ArgumentParser(description="Generate D4RL-style datasets with SAC.")
    p.add_argument("--env", default="hopper", choices=envs.available())
    p.add_argument("--backend", default="mjx")
    p.add_argument("--sac-steps", type=int, default=1_000_000, help="env steps of SAC training")
    p.add_argument("--size", type=int, default=1_000_000, help="transitions per rollout dataset")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--updates-per-step", type=int, default=None, help="default: num_envs (one update per env step)")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--warmup", type=int, default=None, help="vector steps of random actions (default 10k env steps)")
    p.add_argument("--episode-length", type=int, default=None)
    p.add_argument("--chunk", type=int, default=None, help="vector steps per compiled chunk / snapshot")
    p.add_argument("--eval-envs", type=int, default=16)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="data")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--resume", action="store_true",
                   help=f"continue the SAC run in <out>/<env>{RUN_DIR_SUFFIX} from its newest checkpoint (with the "
                        "flags it started with; --size may change, and --out where the folder was moved), then collect")
    p.add_argument("--rebuild-medium-expert", action="store_true",
                   help="only write <out>/<env>-medium-expert.h5 again from the medium and expert sets there "
                        "(e.g. after copying the datasets without it: it is the largest)")
    p.add_argument("--compact", action="store_true",
                   help="write the datasets in rl_core.datasets.COMPACT_FORMAT (lossless, about 40%% smaller: "
                        "next_observations only where they are not the next row's observation)")
    p.add_argument("--compact-files", nargs="+", default=None, metavar="H5",
                   help="only rewrite these files of ours in the compact format, each replaced atomically once its "
                        "rewritten copy has loaded back to the same arrays (fingerprint)")
    driver.add_checkpoint_flag(p)
    args = p.parse_args(argv)
    driver.check_flags(p, args, at_least={"sac_steps": 1, "size": 1, "num_envs": 1, "updates_per_step": 1, "hidden": 1,
                                          "batch_size": 1, "warmup": 0, "episode_length": 1, "chunk": 1,
                                          "eval_envs": 1},
                       positive=("lr",))
    return args


# the generation's own fields every dataset's metadata starts with (the keys of main's base_meta; the collect
# test compares a rebuilt medium-expert's metadata with the generation's, so the two lists cannot drift apart)
BASE_META = ("env", "backend", "versions", "hardware", "seed", "max_episode_steps", "sac_env_steps")


def join_medium_expert(medium: datasets.OfflineDataset, expert: datasets.OfflineDataset) -> datasets.OfflineDataset:
    """medium-expert: the medium set followed by the expert set, with the generation's fields of the medium one."""
    return datasets.concatenate([medium, expert], {**{k: medium.metadata[k] for k in BASE_META if k in medium.metadata},
                                                   "policy": "medium followed by expert"})


def _save_with_returns(path: str, ds: datasets.OfflineDataset, refs: dict, compact: bool = False) -> None:
    ds.metadata.update(refs)
    if "policy_returns" not in ds.metadata:
        rets = ds.episode_returns()
        ds.metadata["policy_returns"] = {"mean": float(rets.mean()), "std": float(rets.std()), "episodes": int(rets.size)}
    datasets.save(path, ds, compact=compact)


def compact_files(paths: list[str]) -> list[dict]:
    """Rewrites each of our files in COMPACT_FORMAT, in place: the copy is written beside it, loaded back and
    compared with the original's fingerprint before it replaces the original, so nothing is lost if any step
    fails. D4RL and Minari files are refused (their own readers expect their own layout)."""
    import tempfile
    out = []
    for path in paths:
        ds = datasets.load(path)
        if ds.metadata.get("source") == "d4rl-hdf5" or "minari" in str(ds.metadata.get("source", "")):
            raise ValueError(f"{path}: not a file of ours (source {ds.metadata.get('source')!r}); --compact-files "
                             "rewrites only rl_core.datasets files")
        before = os.path.getsize(path)
        fd, tmp = tempfile.mkstemp(prefix=".compact-", suffix=".h5", dir=os.path.dirname(os.path.abspath(path)))
        os.close(fd)
        try:
            datasets.save(tmp, ds, compact=True)
            if datasets.load(tmp).fingerprint() != ds.fingerprint():
                raise RuntimeError(f"{path}: the compact copy did not load back to the same arrays; the file is kept")
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
        out.append({"path": path, "bytes_before": before, "bytes_after": os.path.getsize(path)})
        print(f"{path}: {before / 1e6:.1f} MB -> {out[-1]['bytes_after'] / 1e6:.1f} MB", flush=True)
    return out


def rebuild_medium_expert(out: str, env_name: str, compact: bool = False) -> str:
    """Writes <out>/<env>-medium-expert.h5 again from <out>/<env>-{medium,expert}.h5, the same file the generation
    wrote (so a copy of the datasets can leave it out: it is the two joined, the largest of the five). Refuses two
    files that are not of one generation (other env, backend, seed, SAC run or reference returns)."""
    paths = {k: os.path.join(out, f"{env_name}-{k}.h5") for k in ("medium", "expert")}
    target = os.path.join(out, f"{env_name}-medium-expert.h5")
    if os.path.exists(target):
        raise FileExistsError(f"{target} exists; --rebuild-medium-expert writes no file over another (move it away)")
    for k, path in paths.items():
        if not os.path.exists(path):
            raise FileNotFoundError(f"--rebuild-medium-expert needs {path} (the {k} set of the same generation)")
    medium, expert = (datasets.load(paths[k]) for k in ("medium", "expert"))  # a learner checks the env's spec
    for key in BASE_META + ("ref_min_score", "ref_max_score"):
        if medium.metadata.get(key) != expert.metadata.get(key):
            raise ValueError(f"{paths['medium']} and {paths['expert']} are not of one generation: their {key!r} "
                             f"differ ({medium.metadata.get(key)!r} against {expert.metadata.get(key)!r})")
    for field in ("observations", "actions"):
        if getattr(medium, field).shape[1:] != getattr(expert, field).shape[1:]:
            raise ValueError(f"{paths['medium']} and {paths['expert']}: {field} of shape "
                             f"{getattr(medium, field).shape[1:]} against {getattr(expert, field).shape[1:]}")
    if medium.metadata.get("env") not in (None, env_name):
        raise ValueError(f"{paths['medium']} holds env {medium.metadata['env']!r}, not --env {env_name!r}")
    refs = {k: medium.metadata[k] for k in ("ref_min_score", "ref_max_score") if k in medium.metadata}
    _save_with_returns(target, join_medium_expert(medium, expert), refs, compact=compact)
    return target


def main(argv=None) -> dict:
    args = parse(argv)
    if args.compact_files:
        return {"compacted": compact_files(args.compact_files)}
    if args.rebuild_medium_expert:
        path = rebuild_medium_expert(args.out, args.env, compact=args.compact)
        print(f"wrote {path}")
        return {"files": {"medium-expert": {"path": path}}}
    run_dir = os.path.join(args.out, f"{args.env}{RUN_DIR_SUFFIX}")
    existing = [p for p in (os.path.join(args.out, f"{args.env}-{kind}.h5") for kind in KINDS) if os.path.exists(p)]
    if existing and driver.latest_checkpoint(run_dir) is None:  # not this run's own output: another SAC run's
        raise ValueError(f"{', '.join(existing)} already exist{'s' if len(existing) == 1 else ''}, from an earlier "
                         "generation that left no checkpoint here: a new one would replace them with another SAC "
                         "run's datasets (other reference returns, so other normalised scores); move them away or "
                         "choose another --out")
    t_start = time.time()
    env = envs.make(args.env, args.num_envs, backend=args.backend, max_episode_steps=args.episode_length)
    eval_env = envs.make(args.env, args.eval_envs, backend=args.backend, max_episode_steps=args.episode_length)
    iterations = max(1, args.sac_steps // args.num_envs)
    upd = args.updates_per_step or args.num_envs
    warmup = args.warmup if args.warmup is not None else max(1, 10_000 // args.num_envs)
    chunk = args.chunk or max(1, iterations // 50)
    sac_config = SACConfig(hidden_sizes=tuple(args.hidden))
    agent = make_sac(sac_config)
    init, step = make_online_step(env, agent, OnlineConfig(batch_size=args.batch_size, buffer_rows=iterations,
                                                           warmup_steps=warmup, updates_per_step=upd))
    carry = init(jax.random.PRNGKey(args.seed), SACHparams(actor_lr=args.lr, critic_lr=args.lr, alpha_lr=args.lr))

    @jax.jit
    def eval_return(agent_state, key):
        return evaluate(eval_env, lambda o, k: agent.act(agent_state, o, k), key).episode_return.mean()

    chunk_used = min(chunk, iterations)

    def snapshot_path(i):
        return os.path.join(run_dir, "snapshots", f"{i}.msgpack")

    def snapshot(c):  # after every chunk: the policy's evaluation, and the policy itself on disk
        r = float(eval_return(c.agent, jax.random.PRNGKey(args.seed + 1)))
        save_agent(snapshot_path(int(c.env_steps) // chunk_used), sac_config, jax.device_get(c.agent),
                   {"backend": args.backend, "policy_eval_return": r})
        return {"return": r}

    result = driver.run(step, carry, driver.DriverConfig(
        num_iterations=iterations, chunk_size=chunk, eval_every_chunks=1, progress=not args.no_progress,
        log_dir=run_dir, resume=args.resume, tensorboard=False, checkpoint_every_s=60 * args.checkpoint_minutes,
        settings=driver.command_settings(args, may_change=("size", "out", "compact", "compact_files")),
        settings_defaults=driver.flag_defaults(args)),
        eval_fn=snapshot, params_of=lambda c: c.agent)
    final = result.carry
    # every chunk's evaluation, those before a resumed run's checkpoint read back from its log
    snapshots = [(i + 1, row["eval/return"]) for i, row in enumerate(result.history)]

    key = jax.random.PRNGKey(args.seed + 100)
    k_rand, k_med, k_exp = jax.random.split(key, 3)
    base_meta = {"env": args.env, "backend": args.backend, "versions": versions(), "hardware": hardware(),
                 "seed": args.seed, "max_episode_steps": env.max_episode_steps,
                 "sac_env_steps": iterations * args.num_envs}
    random_ds = collect_dataset(env, uniform_policy(env), k_rand, args.size, {**base_meta, "policy": "uniform random"})
    r_random = float(random_ds.episode_returns().mean())
    r_expert = snapshots[-1][1]
    target = r_random + (r_expert - r_random) / 3.0
    med_idx = int(np.argmin([abs(r - target) for _, r in snapshots[:-1]] or [0.0]))
    med_chunk, r_medium = snapshots[med_idx]
    med_state = load_agent(snapshot_path(med_chunk), env.spec)[1]

    def stochastic(agent_state):
        return lambda o, k: agent.act(agent_state, o, k)

    refs = {"ref_min_score": r_random, "ref_max_score": r_expert}
    out = {
        "random": random_ds,
        "medium": collect_dataset(env, stochastic(med_state), k_med, args.size,
                                  {**base_meta, "policy": f"SAC snapshot after {med_chunk * chunk_used * args.num_envs} "
                                   f"env steps", "policy_eval_return": r_medium}),
        "expert": collect_dataset(env, stochastic(final.agent), k_exp, args.size,
                                  {**base_meta, "policy": "final SAC policy", "policy_eval_return": r_expert}),
    }
    replay_rows = med_chunk * chunk_used
    replay = flatten_time_major(jax.tree.map(np.asarray, final.buffer.data), rows=replay_rows)
    out["medium-replay"] = datasets.from_transitions(replay, {**base_meta, "policy": "SAC replay buffer up to the "
                                                              f"medium snapshot ({replay_rows * args.num_envs} transitions)"})
    out["medium-expert"] = join_medium_expert(out["medium"], out["expert"])
    summary = {"env": args.env, "R_random": r_random, "R_medium_eval": r_medium, "R_expert_eval": r_expert,
               "snapshots": snapshots, "hardware": base_meta["hardware"], "files": {}}
    os.makedirs(args.out, exist_ok=True)
    for kind in KINDS:
        ds = out[kind]
        path = os.path.join(args.out, f"{args.env}-{kind}.h5")
        _save_with_returns(path, ds, refs, compact=args.compact)
        # the fingerprint a results row records, so that rows can be told apart by the data they trained on
        summary["files"][kind] = {"path": path, "transitions": ds.size,
                                  "mean_episode_return": ds.metadata["policy_returns"]["mean"],
                                  "sha256": ds.fingerprint()}
    agent_path = os.path.join(args.out, f"{args.env}-expert-sac.msgpack")
    save_agent(agent_path, sac_config, jax.device_get(final.agent),
               {"backend": args.backend, "policy_eval_return": r_expert, "sac_env_steps": iterations * args.num_envs})
    summary["files"]["expert-sac"] = {"path": agent_path}
    summary["seconds"] = time.time() - t_start
    summary["device"] = jax.devices()[0].device_kind
    write_json(os.path.join(args.out, f"{args.env}-summary.json"), summary)
    print(json.dumps({k: v for k, v in summary.items() if k != "snapshots"}, indent=2))
    return summary


if __name__ == "__main__":
    main()
