"""Online RL from pairwise preferences (PEBBLE-style), all inside one compiled loop.

    python -m experiments.preferences --env hopper --steps 1000000 --budget 1000 --teacher oracle

Every iteration (one `lax.scan` step) does, in order:
1. one vectorised step of N environments under SAC, acting on the learned reward;
2. buffer writes (the hidden true reward is stored for the teacher and the metrics only);
3. every `feedback_every` iterations while the query budget lasts, a feedback round:
   sample a candidate pool of segment pairs (`pool_factor` x the queries; each segment lies inside
   one episode of one environment), pick `queries_per_round` of them by uniform / disagreement /
   entropy selection, label them with the teacher, append them to the on-device preference store,
   run `reward_updates` Bradley-Terry updates on minibatches of the store, and refit the reward
   normalisation on visited transitions;
4. SAC updates on batches whose reward is recomputed by the current reward model. This is the
   relabelling step: the model only changes at feedback rounds, so recomputing on every sampled
   batch gives exactly the rewards a full relabel of the buffer would, without a pass over it.

Metrics: true return and learned-reward return of finished episodes, reward-model accuracy on
fresh oracle-labelled pairs (never trained on), the Pearson correlation of learned and true
per-step rewards on a buffer sample, and queries used. Host work happens only between chunks.

Teachers come from `envs.teachers` (oracle, stochastic, myopic, mistake, skip, equal) or are an
AI labeller (`--teacher ai`): a reward model first trained on `--ai-labels` oracle labels
(RLAIF); its agreement with the oracle is logged. Deliberately left out: PEBBLE's unsupervised
exploration pre-training.
"""
from __future__ import annotations

import argparse
import json
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

import envs
from agents.preference import (PreferenceConfig, PreferenceHparams, make_reward_model, select_queries, take)
from agents.sac import SACConfig, SACHparams, make_sac
from envs import teachers as teachers_lib
from rl_core import driver
from rl_core.buffer import make_trajectory_buffer
from rl_core.types import PreferenceBatch, Segment

TEACHER_NAMES = tuple(teachers_lib.TEACHERS) + ("ai",)


class PrefLoopConfig(NamedTuple):
    env: str = "hopper"
    backend: str = "mjx"
    num_envs: int = 16
    episode_length: int | None = None
    buffer_rows: int = 100_000
    warmup_steps: int = 100  # vector steps of random actions (no learning) before the first feedback
    sac_batch_size: int = 256
    updates_per_step: int = 1
    sac_hidden: tuple = (256, 256)
    segment_length: int = 50
    feedback_every: int = 500  # iterations between feedback rounds
    queries_per_round: int = 50
    budget: int = 1000  # total queries
    pool_factor: int = 10  # candidate pool = pool_factor * queries_per_round pairs
    selection: str = "disagreement"
    reward_updates: int = 50  # reward-model minibatch updates per feedback round
    reward_batch: int = 128
    reward_hidden: tuple = (256, 256, 256)
    ensemble_size: int = 3
    reward_inputs: str = "sa"
    heldout_pairs: int = 256
    teacher: str = "oracle"
    true_reward: bool = False  # baseline: SAC on the environment's reward, no queries (same loop, same budget)


@struct.dataclass
class PrefCarry:
    sac: object
    rm: object
    env: object
    buffer: object
    store: PreferenceBatch  # [budget] answered queries; weight 0 past `stored`
    stored: jax.Array  # [] rows written
    queries_used: jax.Array  # [] queries asked (answered or skipped)
    key: jax.Array
    iteration: jax.Array
    last_return: jax.Array  # [num_envs] true return of each env's last finished episode
    learned_return: jax.Array  # [num_envs] learned-reward return of the current episode
    last_learned_return: jax.Array  # [num_envs]
    feedback: dict  # metrics of the last feedback round


def _segments_of(seg_batch) -> Segment:
    d = seg_batch.data
    return Segment(obs=d.obs, action=d.action, next_obs=d.next_obs, reward=d.reward)


def make_preference_rl(config: PrefLoopConfig, teacher: teachers_lib.TeacherParams | None = None,
                       labeller: teachers_lib.Labeller | None = None):
    """(init(key, sac_hp, rm_hp) -> carry, step(carry) -> (carry, metrics), env, reward_model)."""
    for f in ("num_envs", "segment_length", "feedback_every", "queries_per_round", "budget", "reward_updates",
              "reward_batch", "pool_factor", "buffer_rows"):
        if getattr(config, f) <= 0:
            raise ValueError(f"{f} must be positive, got {getattr(config, f)}")
    if config.queries_per_round > config.budget:
        raise ValueError(f"queries_per_round ({config.queries_per_round}) exceeds budget ({config.budget})")
    if config.segment_length > config.buffer_rows:
        raise ValueError(f"segment_length ({config.segment_length}) exceeds buffer_rows ({config.buffer_rows})")
    teacher = teacher if teacher is not None else teachers_lib.TeacherParams()
    env = envs.make(config.env, config.num_envs, backend=config.backend, max_episode_steps=config.episode_length)
    spec = env.spec
    sac = make_sac(SACConfig(hidden_sizes=config.sac_hidden))
    rm = make_reward_model(PreferenceConfig(hidden_sizes=config.reward_hidden, ensemble_size=config.ensemble_size,
                                            inputs=config.reward_inputs))
    buffer = make_trajectory_buffer(config.buffer_rows, config.num_envs)
    h, q = config.segment_length, config.queries_per_round
    rounds = -(-config.budget // q)

    def empty_store():
        def seg():
            return Segment(obs=jnp.zeros((config.budget, h, spec.observation_size)),
                           action=jnp.zeros((config.budget, h, spec.action_size)),
                           next_obs=jnp.zeros((config.budget, h, spec.observation_size)),
                           reward=jnp.zeros((config.budget, h)))
        return PreferenceBatch(a=seg(), b=seg(), label=jnp.zeros(config.budget), weight=jnp.zeros(config.budget))

    def init(key, sac_hp=SACHparams(), rm_hp=PreferenceHparams()) -> PrefCarry:
        k_sac, k_rm, k_env, key = jax.random.split(key, 4)
        env_state = env.reset(k_env)
        example = jax.tree.map(lambda x: x[0], env.step(env_state, jnp.zeros((config.num_envs, spec.action_size)))[1])
        zeros = jnp.zeros(config.num_envs)
        feedback = {"reward_loss": jnp.float32(0.0), "reward_train_accuracy": jnp.float32(0.0),
                    "heldout_accuracy": jnp.float32(0.5), "labeller_agreement": jnp.float32(1.0),
                    "reward_correlation": jnp.float32(0.0), "answered_fraction": jnp.float32(0.0)}
        return PrefCarry(sac=sac.init(k_sac, spec, sac_hp), rm=rm.init(k_rm, spec.observation_size, spec.action_size,
                                                                        rm_hp),
                         env=env_state, buffer=buffer.init(example), store=empty_store(),
                         stored=jnp.zeros((), jnp.int32), queries_used=jnp.zeros((), jnp.int32), key=key,
                         iteration=jnp.zeros((), jnp.int32), last_return=zeros, learned_return=zeros,
                         last_learned_return=zeros, feedback=feedback)

    def sample_pairs(buf, key, n):
        k_a, k_b = jax.random.split(key)
        sa = buffer.sample_episode_segments(buf, k_a, n, h)
        sb = buffer.sample_episode_segments(buf, k_b, n, h)
        valid = jnp.logical_and(sa.valid, sb.valid).astype(jnp.float32)
        return PreferenceBatch(a=_segments_of(sa), b=_segments_of(sb), label=jnp.zeros(n), weight=valid)

    def label(key, pairs: PreferenceBatch):
        if labeller is not None:
            return labeller.label(key, pairs.a, pairs.b)
        return teachers_lib.teacher_label(key, teacher, pairs.a.reward, pairs.b.reward)

    def feedback_round(c: PrefCarry, buf, key):
        k_pool, k_sel, k_lab, k_upd, k_held, k_norm = jax.random.split(key, 6)
        pool = sample_pairs(buf, k_pool, q * config.pool_factor)
        idx = select_queries(rm, c.rm, k_sel, pool, q, config.selection)
        asked = take(pool, idx)
        lab, answered = label(k_lab, asked)
        oracle_lab, _ = teachers_lib.teacher_label(k_lab, teachers_lib.TeacherParams(), asked.a.reward, asked.b.reward)
        room = jnp.arange(q) < (config.budget - c.queries_used)  # never exceed the budget
        keep = jnp.logical_and(jnp.logical_and(answered, asked.weight > 0), room)
        slot = jnp.where(keep, c.stored + jnp.cumsum(keep) - 1, config.budget)  # out of range = dropped
        new = asked.replace(label=lab, weight=jnp.ones(q))
        store = jax.tree.map(lambda s, x: s.at[slot].set(x, mode="drop"), c.store, new)
        stored = c.stored + keep.sum()
        used = c.queries_used + jnp.sum(room & (asked.weight > 0))  # pairs shown to the teacher (skips count)

        def one(state, k):
            k_i, k_u = jax.random.split(k)
            i = jax.random.randint(k_i, (config.reward_batch,), 0, jnp.maximum(stored, 1))
            batch = take(store, i)
            batch = batch.replace(weight=(i < stored).astype(jnp.float32))
            return rm.update(state, batch)
        rm_state, m = jax.lax.scan(one, c.rm, jax.random.split(k_upd, config.reward_updates))
        sample = buffer.sample(buf, k_norm, 4096)
        rm_state = rm.fit_normalizer(rm_state, sample.obs, sample.action, sample.next_obs)

        held = sample_pairs(buf, k_held, config.heldout_pairs)  # fresh pairs, never trained on
        held_lab, _ = teachers_lib.teacher_label(k_held, teachers_lib.TeacherParams(), held.a.reward, held.b.reward)
        ra, rb = rm.segment_returns(rm_state, held.a).mean(0), rm.segment_returns(rm_state, held.b).mean(0)
        decided = jnp.logical_and(held.weight > 0, held.a.reward.sum(-1) != held.b.reward.sum(-1))
        held_acc = jnp.sum(((ra > rb) == (held_lab > 0.5)) * decided) / jnp.maximum(decided.sum(), 1)
        learned = rm.reward(rm_state, sample.obs, sample.action, sample.next_obs)
        corr = jnp.corrcoef(learned, sample.reward)[0, 1]
        valid_asked = (asked.weight > 0).astype(jnp.float32)
        metrics = {"reward_loss": m["preference_loss"].mean(), "reward_train_accuracy": m["preference_accuracy"][-1],
                   "heldout_accuracy": held_acc, "labeller_agreement": teachers_lib.agreement(lab, oracle_lab,
                                                                                               valid_asked),
                   "reward_correlation": jnp.nan_to_num(corr), "answered_fraction": keep.mean()}
        return rm_state, store, stored, used, metrics

    def step(c: PrefCarry):
        key, k_act, k_rand, k_fb, k_upd = jax.random.split(c.key, 5)
        pol = sac.act(c.sac, c.env.obs, k_act)
        rnd = jax.random.uniform(k_rand, pol.shape, minval=spec.action_low, maxval=spec.action_high)
        action = jnp.where(c.iteration < config.warmup_steps, rnd, pol)
        env_state, tr, info = env.step(c.env, action)
        buf = buffer.add(c.buffer, tr, info.episode_step)

        # The schedule depends on the iteration only (the same in every vmapped run, see
        # rl_core.sweep.vmap_runs): round r asks min(q, budget - r q) queries, so rounds >= `rounds` ask none.
        since = c.iteration - config.warmup_steps
        due = jnp.logical_and(jnp.logical_and(since >= 0, since % config.feedback_every == 0),
                              since // config.feedback_every < rounds)
        if config.true_reward:
            due = jnp.zeros((), bool)
        rm_state, store, stored, used, fb = jax.lax.cond(
            due, lambda: feedback_round(c, buf, k_fb),
            lambda: (c.rm, c.store, c.stored, c.queries_used, c.feedback))

        def learn(sac_state):
            def one(s, k):
                batch = buffer.sample(buf, k, config.sac_batch_size)
                if not config.true_reward:
                    batch = batch.replace(reward=rm.reward(rm_state, batch.obs, batch.action, batch.next_obs))
                return sac.update(s, batch)
            s, m = jax.lax.scan(one, sac_state, jax.random.split(k_upd, config.updates_per_step))
            return s, m["critic_loss"].mean()
        ready = c.iteration >= config.warmup_steps + (0 if config.true_reward else 1)  # after the first feedback
        sac_state, critic_loss = jax.lax.cond(ready, learn, lambda s: (s, jnp.float32(0.0)), c.sac)

        r_hat = rm.reward(rm_state, tr.obs, tr.action, tr.next_obs)
        ep_learned = c.learned_return + r_hat
        last_return = jnp.where(info.done, info.episode_return, c.last_return)
        last_learned = jnp.where(info.done, ep_learned, c.last_learned_return)
        metrics = {"true_return": last_return.mean(), "learned_return": last_learned.mean(),
                   "critic_loss": critic_loss, "queries_used_total": used.astype(jnp.float32),
                   "labels_stored_total": stored.astype(jnp.float32),
                   "env_steps_total": ((c.iteration + 1) * config.num_envs).astype(jnp.float32), **fb}
        return PrefCarry(sac=sac_state, rm=rm_state, env=env_state, buffer=buf, store=store, stored=stored,
                         queries_used=used, key=key, iteration=c.iteration + 1, last_return=last_return,
                         learned_return=jnp.where(info.done, 0.0, ep_learned), last_learned_return=last_learned,
                         feedback=fb), metrics

    return init, step, env, rm


def make_teacher(name: str, typical_segment_return: float = 1.0) -> teachers_lib.TeacherParams:
    """A B-Pref preset; skip/equal thresholds are set relative to a typical segment return."""
    params = teachers_lib.make_teacher(name)
    return teachers_lib.scaled_thresholds(params, name, typical_segment_return)


def train_ai_labeller(config: PrefLoopConfig, args) -> tuple[teachers_lib.Labeller, dict]:
    """RLAIF's "stronger model": the same loop run first with the oracle and a budget of `--ai-labels`
    (5x the ensemble, queries spread over the whole run); its reward model labels the real run."""
    iterations = config.buffer_rows
    rounds = -(-args.ai_labels // config.queries_per_round)
    ai_config = config._replace(budget=args.ai_labels, ensemble_size=5,
                                feedback_every=max(1, (iterations - config.warmup_steps) // rounds))
    init, step, _, rm = make_preference_rl(ai_config, teachers_lib.TeacherParams())
    carry = jax.jit(init)(jax.random.PRNGKey(args.seed + 1000))
    res = driver.run(step, carry, driver.DriverConfig(num_iterations=iterations, chunk_size=max(1, iterations // 10),
                                                      progress=not args.no_progress))
    last = res.history[-1]
    summary = {"oracle_labels": int(last["labels_stored_total"]), "heldout_accuracy": last["heldout_accuracy"],
               "reward_correlation": last["reward_correlation"], "true_return": last["true_return"]}
    print(f"AI labeller trained on {summary['oracle_labels']} oracle labels: held-out accuracy "
          f"{summary['heldout_accuracy']:.3f}", flush=True)
    return teachers_lib.reward_model_labeller(rm, res.carry.rm), summary


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="hopper", choices=envs.available())
    p.add_argument("--backend", default="mjx")
    p.add_argument("--steps", type=int, default=200_000, help="environment steps in total (all envs)")
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--budget", type=int, default=1000)
    p.add_argument("--queries-per-round", type=int, default=50)
    p.add_argument("--feedback-every", type=int, default=None, help="iterations; default spreads the budget over "
                                                                   "the first half of training")
    p.add_argument("--segment-length", type=int, default=50)
    p.add_argument("--selection", default="disagreement", choices=("uniform", "disagreement", "entropy"))
    p.add_argument("--teacher", default="oracle", choices=TEACHER_NAMES,
                   help="a B-Pref teacher, or 'ai': RLAIF with a labeller trained first on --ai-labels oracle labels")
    p.add_argument("--ai-labels", type=int, default=10_000, help="oracle labels the AI labeller is trained on")
    p.add_argument("--true-reward", action="store_true", help="baseline: SAC on the environment's reward, no queries")
    p.add_argument("--typical-segment-return", type=float, default=None,
                   help="scale of the skip/equal teachers' thresholds (default: segment_length)")
    p.add_argument("--updates-per-step", type=int, default=4)
    p.add_argument("--reward-updates", type=int, default=100)
    p.add_argument("--warmup", type=int, default=None, help="vector steps of random actions (default 5k env steps)")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--chunk", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-dir", default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    iterations = max(1, args.steps // args.num_envs)
    warmup = args.warmup if args.warmup is not None else max(1, 5000 // args.num_envs)
    rounds = -(-args.budget // args.queries_per_round)
    feedback_every = args.feedback_every or max(1, (iterations // 2 - warmup) // rounds)
    config = PrefLoopConfig(env=args.env, backend=args.backend, num_envs=args.num_envs, buffer_rows=iterations,
                            warmup_steps=warmup, updates_per_step=args.updates_per_step, sac_hidden=tuple(args.hidden),
                            segment_length=args.segment_length, feedback_every=feedback_every,
                            queries_per_round=args.queries_per_round, budget=args.budget, selection=args.selection,
                            reward_updates=args.reward_updates, teacher=args.teacher, true_reward=args.true_reward)
    labeller, ai_summary = None, None
    if args.teacher == "ai" and not args.true_reward:
        labeller, ai_summary = train_ai_labeller(config, args)
        teacher = None
    else:
        teacher = make_teacher(args.teacher, args.typical_segment_return or float(args.segment_length))
    init, step, _, _ = make_preference_rl(config, teacher, labeller)
    log_dir = args.log_dir or os.path.join("runs", f"pref-{args.env}-" + ("true-reward" if args.true_reward else
                                                                      f"{args.teacher}-{args.selection}-{args.budget}"))
    carry = jax.jit(init)(jax.random.PRNGKey(args.seed))
    chunk = args.chunk or max(1, iterations // 20)
    result = driver.run(step, carry, driver.DriverConfig(num_iterations=iterations, chunk_size=chunk, log_dir=log_dir,
                                                         resume=args.resume, progress=not args.no_progress),
                        params_of=lambda c: (c.sac.actor_params, c.rm.params))
    final = result.history[-1]
    summary = {"env": args.env, "teacher": args.teacher, "selection": args.selection, "budget": args.budget,
               "ai_labeller": ai_summary,
               "env_steps": iterations * args.num_envs, "final": final, "compiled_step_traces": result.trace_count,
               "device": jax.devices()[0].device_kind}
    os.makedirs(log_dir, exist_ok=True)
    with open(os.path.join(log_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    print(f"{args.env} preferences ({args.teacher}, {args.selection}, {int(final['queries_used_total'])} queries): "
          f"true return {final['true_return']:.1f}, held-out accuracy {final['heldout_accuracy']:.2f}, "
          f"reward correlation {final['reward_correlation']:.2f}")
    return summary


if __name__ == "__main__":
    main()
