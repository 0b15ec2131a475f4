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
   That reward is standardised on visited states plus `--reward-shift` (see
   `PreferenceHparams.reward_shift`: on tasks that end early the constant changes the optimum).

Metrics: true return and learned-reward return of finished episodes, reward-model accuracy on
fresh oracle-labelled pairs (never trained on), the Pearson correlation of learned and true
per-step rewards on a buffer sample, and queries used. Host work happens only between chunks.
`--reward-val-fraction f` (default 0) holds every 1/f-th answered query (every 1/f-th ranking) out of
the reward model's training and logs the Bradley-Terry loss and accuracy on them each round: a
measure against the teacher's own labels, which needs no true reward (a person's labels). The
training minibatches are drawn from the whole store and the held-out rows get weight 0, so a
minibatch carries about (1 - f) of `reward_batch` pairs.

With `--ranking-k k` (k >= 2) a query is instead a ranking of k rollouts of the current policy,
`segment_length` steps each, reset from one shared key (so from the same initial state) and made
different only by their action noise (std growing from 0 to `--ranking-noise`). A pool of
`pool_factor` times the round's rankings is rolled out, the most informative are selected by the
mean score of their pairs, the teacher ranks them (`envs.teachers.teacher_rank`: Boltzmann with
the teacher's beta and gamma; the skip/equal/mistake settings apply to pairs only), and each
ranking is stored as its k(k-1)/2 pairs. The budget counts pairs.

Teachers come from `envs.teachers` (oracle, stochastic, myopic, mistake, skip, equal), or are an
AI labeller (`--teacher ai`: a reward model first trained on `--ai-labels` oracle labels, i.e.
RLAIF, whose agreement with the oracle is logged; its parameters are saved in the log dir as
`ai_labeller.msgpack` before the real run starts, and `--resume` reuses them rather than training
it again), or an expert's critic (`--teacher critic
--critic-path FILE`: the SAC agent `experiments.collect` saves, scoring a segment by the reward its
critic implies, as `experiments.offline_preferences --teacher critic` does; online the buffer's
termination flags are not passed to it, so d_t = 0 on every step), or a person (`--teacher human`:
see `run_human` and the README). Deliberately left out: PEBBLE's unsupervised
exploration pre-training.
"""
from __future__ import annotations

import argparse
import json
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs
import envs.registry
from agents.preference import (SELECTIONS, PreferenceConfig, PreferenceHparams, make_reward_model, rankings_to_pairs,
                               select_queries, select_rankings, take, true_order_accuracy)
from envs.collection import same_start_rollouts
from agents.sac import SACConfig, SACHparams, load_critic, make_sac
from envs import teachers as teachers_lib
from rl_core import driver, params_io
from rl_core.buffer import make_trajectory_buffer
from rl_core.logging import write_json
from rl_core.types import PreferenceBatch, RankingBatch, Segment

TEACHER_NAMES = tuple(teachers_lib.TEACHERS) + ("ai", "critic", "human")
ONLINE_SHIFT_ON_FAILURE = 1.0  # per step, in std of the learned reward (`default_reward_shift`)
# a preference model at chance, the metrics' value before there is anything to measure them on
CHANCE_LOSS, CHANCE_ACCURACY = float(np.log(2.0)), 0.5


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
    reward_output: str = "tanh"  # per-step output of the reward model: "tanh" (bounded, PEBBLE) or "linear"
    heldout_pairs: int = 256
    val_fraction: float = 0.0  # share of the answered queries kept out of training, to validate on (no true reward)
    teacher: str = "oracle"
    ranking_k: int = 0  # 0: pairs of buffer segments; k >= 2: rankings of k rollouts from one start state
    ranking_noise: float = 0.5  # rollout j of a ranking adds Gaussian action noise of std j/(k-1) * this
    true_reward: bool = False  # baseline: SAC on the environment's reward, no queries (same loop, same budget)


@struct.dataclass
class PrefCarry:
    sac: object
    rm: object
    env: object
    buffer: object
    store: PreferenceBatch  # [budget] answered queries; weight 0 past `stored`
    store_val: jax.Array  # [budget] bool: the row is a validation query (never trained on)
    stored: jax.Array  # [] rows written
    queries_used: jax.Array  # [] queries asked (answered or skipped)
    key: jax.Array
    iteration: jax.Array
    last_return: jax.Array  # [num_envs] true return of each env's last finished episode
    learned_return: jax.Array  # [num_envs] learned-reward return of the current episode
    last_learned_return: jax.Array  # [num_envs]
    feedback: dict  # metrics of the last feedback round
    render: jax.Array | None = None  # [buffer_rows, num_envs, D] states to draw frames from (human teacher only)
    rounds_done: jax.Array | None = None  # [] feedback rounds learned from via `ingest` (human teacher only)
    # the synthetic teacher's parameters, when `init` was given them (a teacher ablation vmapped in one
    # program); None: the teacher `make_preference_loop` was built with
    teacher: teachers_lib.CarriedTeacher | None = None
    # [] int32 index into agents.preference.SELECTIONS, when `init` was given one (a query-selection
    # ablation vmapped in one program); None: `config.selection`
    selection: jax.Array | None = None


def _segments_of(seg_batch) -> Segment:
    d = seg_batch.data
    return Segment(obs=d.obs, action=d.action, next_obs=d.next_obs, reward=d.reward)


class PrefLoop(NamedTuple):
    """The loop's pure functions. `propose` and `ingest` are the two halves of a feedback round, for
    a teacher outside the compiled loop (a person): `propose(carry, round) -> (queries, render_a,
    render_b)` selects the round's queries without changing the carry, and `ingest(carry, round,
    shown, answered) -> carry` stores the answered ones and retrains the reward model."""

    init: object
    step: object
    env: object
    reward_model: object
    propose: object
    ingest: object
    pairs_per_round: int


def make_preference_rl(config: PrefLoopConfig, teacher: teachers_lib.TeacherParams | None = None,
                       labeller: teachers_lib.Labeller | None = None):
    """(init(key, sac_hp, rm_hp) -> carry, step(carry) -> (carry, metrics), env, reward_model)."""
    return make_preference_loop(config, teacher, labeller)[:4]


def make_preference_loop(config: PrefLoopConfig, teacher: teachers_lib.TeacherParams | None = None,
                         labeller: teachers_lib.Labeller | None = None) -> PrefLoop:
    """All of the loop's functions; with `config.teacher == "human"` the step runs no feedback rounds
    (the host calls `propose` and `ingest` between chunks) and stores render states for the clips."""
    for f in ("num_envs", "segment_length", "feedback_every", "queries_per_round", "budget", "reward_updates",
              "reward_batch", "pool_factor", "buffer_rows"):
        if getattr(config, f) <= 0:
            raise ValueError(f"{f} must be positive, got {getattr(config, f)}")
    if config.queries_per_round > config.budget:
        raise ValueError(f"queries_per_round ({config.queries_per_round}) exceeds budget ({config.budget})")
    if not 0.0 <= config.val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {config.val_fraction}")
    if config.segment_length > config.buffer_rows:
        raise ValueError(f"segment_length ({config.segment_length}) exceeds buffer_rows ({config.buffer_rows})")
    teacher = teacher if teacher is not None else teachers_lib.TeacherParams()
    env = envs.make(config.env, config.num_envs, backend=config.backend, max_episode_steps=config.episode_length)
    spec = env.spec
    sac = make_sac(SACConfig(hidden_sizes=config.sac_hidden))
    if config.reward_output not in ("tanh", "linear"):
        raise ValueError(f"reward_output must be 'tanh' or 'linear', got {config.reward_output!r}")
    rm = make_reward_model(PreferenceConfig(hidden_sizes=config.reward_hidden, ensemble_size=config.ensemble_size,
                                            inputs=config.reward_inputs,
                                            output_activation=None if config.reward_output == "linear" else "tanh"))
    buffer = make_trajectory_buffer(config.buffer_rows, config.num_envs)
    h = config.segment_length
    ranking = config.ranking_k > 0
    if ranking:
        if config.ranking_k < 2:
            raise ValueError(f"ranking_k must be 0 (pairs) or at least 2, got {config.ranking_k}")
        if labeller is not None:
            raise ValueError("ranking queries take a synthetic or human teacher, not an AI labeller")
        pairs_per_ranking = config.ranking_k * (config.ranking_k - 1) // 2
        groups = config.queries_per_round // pairs_per_ranking
        if groups < 1:
            raise ValueError(f"queries_per_round ({config.queries_per_round}) is smaller than the "
                             f"{pairs_per_ranking} pairs one ranking of {config.ranking_k} gives")
        q = groups * pairs_per_ranking  # pairs per round: every ranking counts as its k(k-1)/2 pairs
        unit = pairs_per_ranking  # a ranking's pairs go to training or validation together
        fns = envs.registry.make_fns(config.env, config.backend)
        noise = config.ranking_noise * jnp.arange(config.ranking_k) / (config.ranking_k - 1)
    else:
        q = config.queries_per_round
        unit = 1
    rounds = -(-config.budget // q)
    human = config.teacher == "human" and not config.true_reward
    if human:
        from envs import render as render_lib
        render_states = render_lib.batched_render_states(config.env)
        render_states_one = render_lib.render_state_fn(config.env)
        render_size = render_lib.render_state_size(config.env)

    def empty_store():
        def seg():
            return Segment(obs=jnp.zeros((config.budget, h, spec.observation_size)),
                           action=jnp.zeros((config.budget, h, spec.action_size)),
                           next_obs=jnp.zeros((config.budget, h, spec.observation_size)),
                           reward=jnp.zeros((config.budget, h)))
        return PreferenceBatch(a=seg(), b=seg(), label=jnp.zeros(config.budget), weight=jnp.zeros(config.budget))

    def init(key, sac_hp=SACHparams(), rm_hp=None, teacher_params=None, selection=None) -> PrefCarry:
        """rm_hp=None: PreferenceHparams with the environment's default shift (`default_reward_shift`).
        `teacher_params` (TeacherParams, traced): this run's synthetic teacher, carried, so that runs
        vmapped over a stack of them ask different teachers in one program; None: the loop's own.
        `selection` (an index into SELECTIONS, traced, or a name): this run's query selection, carried
        likewise; None: `config.selection`."""
        if teacher_params is not None and (labeller is not None or human):
            raise ValueError("teacher_params sets a synthetic teacher: this loop asks an AI labeller or a person")
        if isinstance(selection, str) and selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS} (or an index into them), got {selection!r}")
        if rm_hp is None:
            rm_hp = PreferenceHparams(reward_shift=default_reward_shift(config.env))
        k_sac, k_rm, k_env, key = jax.random.split(key, 4)
        env_state = env.reset(k_env)
        example = jax.tree.map(lambda x: x[0], env.step(env_state, jnp.zeros((config.num_envs, spec.action_size)))[1])
        zeros = jnp.zeros(config.num_envs)
        feedback = {"reward_loss": jnp.float32(0.0), "reward_train_accuracy": jnp.float32(0.0),
                    "heldout_accuracy": jnp.float32(CHANCE_ACCURACY), "labeller_agreement": jnp.float32(1.0),
                    "reward_correlation": jnp.float32(0.0), "answered_fraction": jnp.float32(0.0)}
        if config.val_fraction > 0:  # chance level until the first validation query is stored
            feedback.update(reward_val_loss=jnp.float32(CHANCE_LOSS), reward_val_accuracy=jnp.float32(CHANCE_ACCURACY),
                            val_labels_total=jnp.float32(0.0))
        return PrefCarry(sac=sac.init(k_sac, spec, sac_hp), rm=rm.init(k_rm, spec.observation_size, spec.action_size,
                                                                        rm_hp),
                         env=env_state, buffer=buffer.init(example), store=empty_store(),
                         store_val=jnp.zeros((config.budget,), bool),
                         stored=jnp.zeros((), jnp.int32), queries_used=jnp.zeros((), jnp.int32), key=key,
                         iteration=jnp.zeros((), jnp.int32), last_return=zeros, learned_return=zeros,
                         last_learned_return=zeros, feedback=feedback,
                         render=(jnp.zeros((config.buffer_rows, config.num_envs, render_size))
                                 if human and not ranking else None),  # rankings draw their own rollouts
                         rounds_done=jnp.zeros((), jnp.int32) if human else None,
                         teacher=None if teacher_params is None else teachers_lib.carry_teacher(teacher_params),
                         selection=None if selection is None else jnp.asarray(
                             SELECTIONS.index(selection) if isinstance(selection, str) else selection, jnp.int32))

    def sample_pairs(buf, key, n, with_rows=False):
        k_a, k_b = jax.random.split(key)
        sa = buffer.sample_episode_segments(buf, k_a, n, h)
        sb = buffer.sample_episode_segments(buf, k_b, n, h)
        valid = jnp.logical_and(sa.valid, sb.valid).astype(jnp.float32)
        pairs = PreferenceBatch(a=_segments_of(sa), b=_segments_of(sb), label=jnp.zeros(n), weight=valid)
        if with_rows:
            return pairs, (sa.start_row, sa.env_index), (sb.start_row, sb.env_index)
        return pairs

    def selection_of(c: PrefCarry):
        return config.selection if c.selection is None else c.selection

    def teacher_of(c: PrefCarry) -> teachers_lib.TeacherParams:
        return teacher if c.teacher is None else c.teacher.params()

    def label(key, pairs: PreferenceBatch, params: teachers_lib.TeacherParams):
        if labeller is not None:
            return labeller.label(key, pairs.a, pairs.b)
        return teachers_lib.teacher_label(key, params, pairs.a.reward, pairs.b.reward)

    def select(c: PrefCarry, buf, key, with_rows=False):
        k_pool, k_sel = jax.random.split(key)
        pool, rows_a, rows_b = sample_pairs(buf, k_pool, q * config.pool_factor, with_rows=True)
        idx = select_queries(rm, c.rm, k_sel, pool, q, selection_of(c))
        return take(pool, idx), take(rows_a, idx), take(rows_b, idx)

    def validation_queries(c: PrefCarry, n: int) -> jax.Array:
        """[n] bool: which of a round's n asked pairs are validation queries. Query number i of the
        run (counted in rankings for ranking queries, so that a ranking's pairs stay together) is one
        when floor((i + 1) f) > floor(i f): every 1/f-th query, spread evenly over rounds and over the
        selection order, `val_fraction` of them in all."""
        if config.val_fraction == 0:
            return jnp.zeros((n,), bool)
        i = (c.queries_used // unit + jnp.arange(n) // unit).astype(jnp.float32)
        return jnp.floor((i + 1) * config.val_fraction) > jnp.floor(i * config.val_fraction)

    def learn_from(c: PrefCarry, buf, key, asked: PreferenceBatch, lab, answered):
        """Store the answered queries of one round and retrain the reward model on the store's
        training rows (every row but the `val_fraction` held out as validation queries)."""
        k_upd, k_held, k_norm = jax.random.split(key, 3)
        oracle_lab, _ = teachers_lib.teacher_label(k_held, teachers_lib.TeacherParams(), asked.a.reward,
                                                   asked.b.reward)
        n = asked.label.shape[0]
        room = jnp.arange(n) < (config.budget - c.queries_used)  # never exceed the budget
        keep = jnp.logical_and(jnp.logical_and(answered, asked.weight > 0), room)
        slot = jnp.where(keep, c.stored + jnp.cumsum(keep) - 1, config.budget)  # out of range = dropped
        new = asked.replace(label=lab, weight=jnp.ones(n))
        store = jax.tree.map(lambda s, x: s.at[slot].set(x, mode="drop"), c.store, new)
        store_val = c.store_val.at[slot].set(validation_queries(c, n), mode="drop")
        stored = c.stored + keep.sum()
        used = c.queries_used + jnp.sum(room & (asked.weight > 0))  # pairs shown to the teacher (skips count)

        def one(state, k):
            k_i, k_u = jax.random.split(k)
            i = jax.random.randint(k_i, (config.reward_batch,), 0, jnp.maximum(stored, 1))
            batch = take(store, i)
            batch = batch.replace(weight=jnp.logical_and(i < stored, ~store_val[i]).astype(jnp.float32))
            return rm.update(state, batch)
        rm_state, m = jax.lax.scan(one, c.rm, jax.random.split(k_upd, config.reward_updates))
        sample = buffer.sample(buf, k_norm, 4096)
        rm_state = rm.fit_normalizer(rm_state, sample.obs, sample.action, sample.next_obs)

        held = sample_pairs(buf, k_held, config.heldout_pairs)  # fresh pairs, never trained on
        held_acc = true_order_accuracy(rm, rm_state, held.a, held.b, held.weight)
        learned = rm.reward(rm_state, sample.obs, sample.action, sample.next_obs)
        corr = jnp.corrcoef(learned, sample.reward)[0, 1]
        shown = jnp.logical_and(asked.weight > 0, answered).astype(jnp.float32)
        metrics = {"reward_loss": m["preference_loss"].mean(), "reward_train_accuracy": m["preference_accuracy"][-1],
                   "heldout_accuracy": held_acc, "labeller_agreement": teachers_lib.agreement(lab, oracle_lab, shown),
                   "reward_correlation": jnp.nan_to_num(corr), "answered_fraction": keep.mean()}
        if config.val_fraction > 0:  # the teacher's own held-out labels: a measure that needs no true reward
            is_val = jnp.logical_and(jnp.arange(config.budget) < stored, store_val)
            ev = rm.evaluate(rm_state, store.replace(weight=is_val.astype(jnp.float32)))
            any_val = is_val.any()
            val_loss = jnp.where(any_val, ev["preference_loss"], CHANCE_LOSS)
            val_acc = jnp.where(any_val, ev["preference_accuracy"], CHANCE_ACCURACY)
            metrics.update(reward_val_loss=val_loss.astype(jnp.float32),
                           reward_val_accuracy=val_acc.astype(jnp.float32),
                           val_labels_total=is_val.sum().astype(jnp.float32))
        return rm_state, store, store_val, stored, used, metrics

    def select_ranked(c: PrefCarry, key, with_render=False):
        """`groups` ranking queries (RankingBatch, order unset) chosen from a pool of fresh same-start
        rollouts of the current policy, and their render states (or None)."""
        k_roll, k_sel = jax.random.split(key)
        segs, drawn = same_start_rollouts(fns, lambda o, kk: sac.act(c.sac, o, kk), k_roll,
                                          groups * config.pool_factor, config.ranking_k, h, noise,
                                          render_states_one if with_render else None)
        pool = RankingBatch(segments=segs, order=jnp.broadcast_to(jnp.arange(config.ranking_k), segs.reward.shape[:2]),
                            weight=jnp.ones(segs.reward.shape[0]))
        idx = select_rankings(rm, c.rm, k_sel, pool, groups, selection_of(c))
        return take(pool, idx), (drawn[idx] if drawn is not None else None)

    def feedback_round(c: PrefCarry, buf, key):
        k_sel, k_lab, k_learn = jax.random.split(key, 3)
        if ranking:
            asked, _ = select_ranked(c, k_sel)
            order = teachers_lib.teacher_rank(k_lab, teacher_of(c), asked.segments.reward)
            pairs = rankings_to_pairs(asked.replace(order=order))
            return learn_from(c, buf, k_learn, pairs, pairs.label, pairs.weight > 0)
        asked, _, _ = select(c, buf, k_sel)
        lab, answered = label(k_lab, asked, teacher_of(c))
        return learn_from(c, buf, k_learn, asked, lab, jnp.logical_and(answered, asked.weight > 0))

    def round_key(c: PrefCarry, r, salt):
        return jax.random.fold_in(jax.random.fold_in(c.key, salt), r)

    def propose(c: PrefCarry, r):
        """Round r's queries and their render states: pairs (PreferenceBatch [q], [q, H, D] for a,
        [q, H, D] for b), or rankings (RankingBatch [groups, k], [groups, k, H, D], None)."""
        if ranking:
            asked, drawn = select_ranked(c, round_key(c, r, 1), with_render=human)
            return asked, drawn, None
        asked, (row_a, env_a), (row_b, env_b) = select(c, c.buffer, round_key(c, r, 1))
        steps = jnp.arange(h)

        def states(row, env):
            return c.render[(row[:, None] + steps[None]) % config.buffer_rows, env[:, None]]
        render = (states(row_a, env_a), states(row_b, env_b)) if c.render is not None else (None, None)
        return asked, render[0], render[1]

    def ingest(c: PrefCarry, r, shown: PreferenceBatch, answered: jax.Array) -> PrefCarry:
        """Learn from round r's answers: `shown` holds the pairs put to the person (weight 1; padding
        rows 0) with their labels, `answered` [q] is False for unanswered and "can't tell" ones.
        Rankings come in as their k(k-1)/2 pairs each (`agents.preference.rankings_to_pairs`)."""
        rm_state, store, store_val, stored, used, fb = learn_from(c, c.buffer, round_key(c, r, 2), shown, shown.label,
                                                                  jnp.logical_and(answered, shown.weight > 0))
        return c.replace(rm=rm_state, store=store, store_val=store_val, stored=stored, queries_used=used, feedback=fb,
                         rounds_done=None if c.rounds_done is None else c.rounds_done + 1)

    def step(c: PrefCarry):
        key, k_act, k_rand, k_fb, k_upd = jax.random.split(c.key, 5)
        pol = sac.act(c.sac, c.env.obs, k_act)
        rnd = jax.random.uniform(k_rand, pol.shape, minval=spec.action_low, maxval=spec.action_high)
        action = jnp.where(c.iteration < config.warmup_steps, rnd, pol)
        render = c.render
        if render is not None:  # the state each stored obs was observed in, for drawing its frame
            render = jax.lax.dynamic_update_index_in_dim(render, render_states(c.env.inner), c.buffer.insert_row, 0)
        env_state, tr, info = env.step(c.env, action)
        buf = buffer.add(c.buffer, tr, info.episode_step)

        # The schedule depends on the iteration only (the same in every vmapped run, see
        # rl_core.sweep.vmap_runs): round r asks min(q, budget - r q) queries, so rounds >= `rounds` ask none.
        since = c.iteration - config.warmup_steps
        due = jnp.logical_and(jnp.logical_and(since >= 0, since % config.feedback_every == 0),
                              since // config.feedback_every < rounds)
        if config.true_reward or human:  # a person's rounds run between chunks (propose / ingest)
            due = jnp.zeros((), bool)
        rm_state, store, store_val, stored, used, fb = jax.lax.cond(
            due, lambda: feedback_round(c, buf, k_fb),
            lambda: (c.rm, c.store, c.store_val, c.stored, c.queries_used, c.feedback))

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
        return PrefCarry(sac=sac_state, rm=rm_state, env=env_state, buffer=buf, store=store, store_val=store_val,
                         stored=stored,
                         queries_used=used, key=key, iteration=c.iteration + 1, last_return=last_return,
                         learned_return=jnp.where(info.done, 0.0, ep_learned), last_learned_return=last_learned,
                         feedback=fb, render=render, rounds_done=c.rounds_done, teacher=c.teacher,
                         selection=c.selection), metrics

    return PrefLoop(init, step, env, rm, propose, ingest, q)


def default_reward_shift(env: str) -> float:
    """+1 (one standard deviation of the learned reward per step) where episodes end only on failure,
    0 elsewhere. On hopper the loop's 1,000-query run went from 0.30 to 1.25 of the true-reward
    return with it (H100, 2026-12-15, experiments/bench/NOTES.md)."""
    return envs.registry.failure_reward_shift(env, ONLINE_SHIFT_ON_FAILURE)


def make_teacher(name: str, typical_segment_return: float | None = None) -> teachers_lib.TeacherParams:
    """A B-Pref preset. The skip/equal thresholds follow each labelled batch's returns
    (`envs.teachers`), or are fixed fractions of `typical_segment_return` when it is given."""
    params = teachers_lib.make_teacher(name)
    if typical_segment_return is None:
        return params
    return teachers_lib.scaled_thresholds(params, name, typical_segment_return)


AI_LABELLER_FILE = "ai_labeller.msgpack"  # in the log dir: the labeller's parameters, so --resume reuses them


def _ai_labeller_loop_config(config: PrefLoopConfig, args) -> PrefLoopConfig:
    """The labeller's loop: the real run's, with `--ai-labels` oracle queries spread over the whole run."""
    rounds = -(-args.ai_labels // config.queries_per_round)
    return config._replace(budget=args.ai_labels, ensemble_size=5, val_fraction=0.0,  # trains on every label
                           feedback_every=max(1, (config.buffer_rows - config.warmup_steps) // rounds))


def _ai_labeller_loop(config: PrefLoopConfig, args):
    """The labeller's own run: (its loop config, step, reward model, its carry at the start)."""
    ai_config = _ai_labeller_loop_config(config, args)
    init, step, _, rm = make_preference_rl(ai_config, teachers_lib.TeacherParams())
    return ai_config, step, rm, jax.jit(init)(jax.random.PRNGKey(args.seed + 1000))


def _ai_labeller_meta(config: PrefLoopConfig, args) -> dict:
    """What a saved labeller must have been trained with to serve this command: its seed and every
    setting of its loop (`loop.<field>`, so a mismatch names the field)."""
    loop = json.loads(json.dumps(_ai_labeller_loop_config(config, args)._asdict(), default=str))
    return {"kind": "preferences-ai-labeller", "ai_labels": args.ai_labels, "seed": args.seed,
            **{f"loop.{k}": v for k, v in loop.items()}}


def train_ai_labeller(config: PrefLoopConfig, args, save_to: str | None = None) -> tuple[teachers_lib.Labeller, dict]:
    """RLAIF's "stronger model": the same loop run first with the oracle and a budget of `--ai-labels`
    (5x the ensemble, queries spread over the whole run); its reward model labels the real run. With
    `save_to`, its parameters and summary are written there (atomically) for `load_ai_labeller`."""
    ai_config, step, rm, carry = _ai_labeller_loop(config, args)
    res = driver.run(step, carry, driver.DriverConfig(num_iterations=ai_config.buffer_rows,
                                                      chunk_size=max(1, ai_config.buffer_rows // 10),
                                                      progress=not args.no_progress))
    last = res.history[-1]
    summary = {"oracle_labels": int(last["labels_stored_total"]), "heldout_accuracy": last["heldout_accuracy"],
               "reward_correlation": last["reward_correlation"], "true_return": last["true_return"]}
    print(f"AI labeller trained on {summary['oracle_labels']} oracle labels: held-out accuracy "
          f"{summary['heldout_accuracy']:.3f}", flush=True)
    if save_to is not None:
        params_io.save_params(save_to, res.carry.rm.params, {**_ai_labeller_meta(config, args), "summary": summary})
    return teachers_lib.reward_model_labeller(rm, res.carry.rm), summary


def load_ai_labeller(config: PrefLoopConfig, args, path: str) -> tuple[teachers_lib.Labeller, dict]:
    """The labeller `train_ai_labeller(..., save_to=path)` wrote; ValueError naming the file and the field
    when it was trained with other settings than this command's."""
    # The template is the reward model's own initial state (the labeller reads only its parameters), not
    # the labeller loop's whole carry, whose compiled init (environments, buffers, SAC) it would discard; it
    # compiles nothing, so `load_params` checks the metadata itself, no earlier `check_meta` is needed.
    _, _, env, rm = make_preference_rl(_ai_labeller_loop_config(config, args), teachers_lib.TeacherParams())
    template = rm.init(jax.random.PRNGKey(args.seed + 1000), env.spec.observation_size, env.spec.action_size)
    params, meta = params_io.load_params(path, template.params, expect=_ai_labeller_meta(config, args))
    print(f"AI labeller restored from {path} (trained on {meta['summary']['oracle_labels']} oracle labels)", flush=True)
    return teachers_lib.reward_model_labeller(rm, template.replace(params=params)), meta["summary"]


def ai_labeller(config: PrefLoopConfig, args, log_dir: str) -> tuple[teachers_lib.Labeller, dict]:
    """--teacher ai: the labeller saved in `log_dir` when resuming, else a new one, saved there before the
    real run starts. A fresh run is refused where an earlier run's labeller lies, before any training."""
    path = os.path.join(log_dir, AI_LABELLER_FILE)
    if not args.resume:
        driver.refuse_earlier_run(log_dir)  # before the labeller's training, not after it
    if os.path.exists(path):
        if not args.resume:
            raise ValueError(f"{path} holds the AI labeller of an earlier run: pass --resume to continue it, or "
                             "choose another --log-dir")
        return load_ai_labeller(config, args, path)
    if args.resume:  # interrupted while the labeller trained, or a run from before labellers were saved
        print(f"--resume: no AI labeller saved in {log_dir}; training it again (the same seed gives the same "
              "labeller on the same device)", flush=True)
    os.makedirs(log_dir, exist_ok=True)
    return train_ai_labeller(config, args, save_to=path)


def default_log_dir(args) -> str:
    return args.log_dir or os.path.join("runs", f"pref-{args.env}-" + (
        "true-reward" if args.true_reward else f"{args.teacher}-{args.selection}-{args.budget}"))


def round_paths(log_dir: str, r: int) -> dict[str, str]:
    """The files of human feedback round r: queries, answer log, and the exported preferences."""
    base = os.path.join(log_dir, "queries", f"round_{r:03d}")
    return {"queries": base + ".h5", "answers": base + ".h5.answers.jsonl", "preferences": base + ".preferences.h5"}


def write_round_queries(path: str, config: PrefLoopConfig, r: int, asked, render_a, render_b,
                        clip_size=(240, 180)) -> int:
    """Render round r's queries to GIF clips and write the query file; returns their count. Pairs:
    `asked` is a PreferenceBatch (invalid pairs are left out), render_a/b [q, H, D]; rankings: a
    RankingBatch with render_a [groups, k, H, D]."""
    from envs.render import SegmentRenderer, frame_rate, to_gif
    from rl_core import preference_queries as pq
    asked = jax.device_get(asked)
    fps = frame_rate(config.env)
    meta = {"env": config.env, "segment_length": config.segment_length, "round": r, "selection": config.selection,
            "frames_per_second": fps}
    with SegmentRenderer(config.env, width=clip_size[0], height=clip_size[1]) as renderer:
        def gif(states):
            return to_gif(renderer.frames(states), fps)
        if isinstance(asked, RankingBatch):
            drawn = np.asarray(render_a)
            clips = [[gif(drawn[i, j]) for j in range(drawn.shape[1])] for i in range(drawn.shape[0])]
            ids = r * config.queries_per_round + np.arange(drawn.shape[0])
            pq.save_queries(path, asked, clips, render=drawn, query_ids=ids, metadata={**meta, "k": drawn.shape[1]})
            return drawn.shape[0]
        keep = np.flatnonzero(np.asarray(asked.weight) > 0)
        batch = take(asked, keep)
        ra, rb = np.asarray(render_a)[keep], np.asarray(render_b)[keep]
        clips = [[gif(ra[i]), gif(rb[i])] for i in range(len(keep))]
    pq.save_queries(path, batch, clips, render=(ra, rb), query_ids=r * config.queries_per_round + keep,
                    metadata=meta)
    return len(keep)


def answers_as_pairs(queries, answers, num_pairs: int):
    """(shown pairs [num_pairs], answered [num_pairs]) from a round's query set and its answers;
    rankings become their k(k-1)/2 pairs, and rows past the round's queries are padding (weight 0)."""
    from rl_core import preference_queries as pq
    labelled = pq.to_preferences(queries, answers)
    if queries.kind == "rankings":
        pairs = rankings_to_pairs(labelled.replace(weight=jnp.ones_like(labelled.weight)))
        answered = rankings_to_pairs(labelled).weight > 0
    else:
        pairs, answered = labelled.replace(weight=jnp.ones_like(labelled.weight)), labelled.weight > 0
    pad = num_pairs - pairs.label.shape[0]

    def padded(x):
        return jnp.concatenate([x, jnp.zeros((pad,) + x.shape[1:], x.dtype)])
    return jax.tree.map(padded, pairs), padded(answered)


def run_human(config: PrefLoopConfig, args, iterations: int) -> dict:
    """Human-in-the-loop training (`--teacher human`), resumable round by round.

    The loop runs, compiled, up to the next feedback round and checkpoints. The round's queries are
    selected on the device, rendered and written to `<log-dir>/queries/round_NNN.h5`, and the
    command exits (or waits, with `--wait-for-labels`) until `python -m experiments.label` has
    collected the answers. Running the same command again restores the checkpoint, learns from the
    answers and goes on to the next round. Round r happens after `warmup + r * feedback_every`
    iterations, rounded up to whole chunks.
    """
    import math
    import time

    from rl_core import preference_queries as pq
    chunk = args.chunk or max(1, config.feedback_every // 4)
    warmup = math.ceil(config.warmup_steps / chunk) * chunk
    every = math.ceil(config.feedback_every / chunk) * chunk
    config = config._replace(warmup_steps=warmup, feedback_every=every)
    loop = make_preference_loop(config)
    rounds = -(-config.budget // loop.pairs_per_round)
    boundaries = [b for b in (warmup + r * every for r in range(rounds)) if b < iterations]
    log_dir = default_log_dir(args)
    propose = jax.jit(loop.propose)
    ingest = jax.jit(loop.ingest)
    carry = jax.jit(lambda k: loop.init(k, SACHparams(), PreferenceHparams(reward_shift=args.reward_shift)))(
        jax.random.PRNGKey(args.seed))

    def run_to(carry, n, start=None):
        """Advance to iteration n: from the newest checkpoint (start=None), or from `carry` at `start`."""
        res = driver.run(loop.step, carry, driver.DriverConfig(num_iterations=n, chunk_size=chunk, log_dir=log_dir,
                                                               resume=start is None, progress=not args.no_progress,
                                                               settings=driver.command_settings(args),
                                                               settings_defaults=driver.flag_defaults(args)),
                         params_of=lambda c: (c.sac.actor_params, c.rm.params), start_iteration=start)
        return res.carry, res.history

    print(f"human feedback: {len(boundaries)} rounds of up to {config.queries_per_round} queries, at iterations "
          f"{boundaries} (chunks of {chunk}); files in {os.path.join(log_dir, 'queries')}", flush=True)
    # Checkpoints are taken at round boundaries before the round's answers are learned from
    # (`rounds_done` in the carry says which rounds are in), so a restart redoes exactly the missing work.
    carry, history = run_to(carry, boundaries[0] if boundaries else iterations)
    it = int(carry.iteration)
    for r, boundary in enumerate(boundaries):
        if int(carry.rounds_done) > r:
            continue
        if it < boundary:
            carry, h = run_to(carry, boundary, start=it)
            history, it = history + h, boundary
        paths = round_paths(log_dir, r)
        if not os.path.exists(paths["queries"]):
            asked, ra, rb = propose(carry, r)
            n = write_round_queries(paths["queries"], config, r, asked, ra, rb, tuple(args.clip_size))
            print(f"round {r}: wrote {n} queries to {paths['queries']}", flush=True)
        queries = pq.load_queries(paths["queries"])
        while True:
            answers = pq.read_answers(paths["answers"], queries)
            if len(answers) == len(queries) or (args.accept_partial and answers):
                break
            if not args.wait_for_labels:
                print(f"round {r}: {len(answers)} of {len(queries)} queries answered. Label them with\n"
                      f"    python -m experiments.label --queries {paths['queries']}\n"
                      "then run this command again to go on training.", flush=True)
                return {"status": "waiting_for_labels", "round": r, "queries": paths["queries"],
                        "answered": len(answers), "total": len(queries)}
            time.sleep(2.0)
        shown, answered = answers_as_pairs(queries, answers, loop.pairs_per_round)
        carry = ingest(carry, r, shown, answered)
        print(f"round {r}: learned from {int(answered.sum())} answered pairs of {len(queries)} queries "
              f"(held-out accuracy against the true reward {float(carry.feedback['heldout_accuracy']):.2f}"
              + (f", on your own {int(carry.feedback['val_labels_total'])} validation labels "
                 f"{float(carry.feedback['reward_val_accuracy']):.2f}" if "reward_val_accuracy" in carry.feedback
                 else "") + ")", flush=True)
    if it < iterations:
        carry, h = run_to(carry, iterations, start=it)
        history = history + h
    final = history[-1] if history else {}
    summary = {"status": "finished", "env": config.env, "teacher": "human", "rounds": len(boundaries),
               "env_steps": iterations * config.num_envs, "final": final,
               "device": jax.devices()[0].device_kind}
    write_json(os.path.join(log_dir, "summary.json"), summary)
    print(f"{config.env} preferences (human, {int(final.get('queries_used_total', 0))} queries): true return "
          f"{final.get('true_return', float('nan')):.1f}", flush=True)
    return summary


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
    p.add_argument("--ranking-k", type=int, default=0,
                   help="0: pairs of buffer segments; k >= 2: each query ranks k rollouts of the current policy "
                        "from one start state (with growing action noise), giving k(k-1)/2 pairs")
    p.add_argument("--ranking-noise", type=float, default=0.5, help="largest extra action-noise std in a ranking")
    p.add_argument("--teacher", default="oracle", choices=TEACHER_NAMES,
                   help="a B-Pref teacher; 'ai': RLAIF with a labeller trained first on --ai-labels oracle labels; "
                        "'critic': RLAIF from a saved SAC agent's critic (--critic-path)")
    p.add_argument("--ai-labels", type=int, default=10_000, help="oracle labels the AI labeller is trained on")
    p.add_argument("--critic-path", default=None,
                   help="--teacher critic: a SAC agent file (experiments.collect's <env>-expert-sac.msgpack)")
    p.add_argument("--critic-score", default="reward", choices=teachers_lib.CRITIC_SCORES,
                   help="--teacher critic: the implied reward sum Q(s,a) - gamma V(s') or the advantage "
                        "sum Q(s,a) - V(s)")
    p.add_argument("--wait-for-labels", action="store_true",
                   help="--teacher human: wait for the round's answers instead of exiting after writing its queries")
    p.add_argument("--accept-partial", action="store_true",
                   help="--teacher human: train on the answers given so far even if some queries are unanswered")
    p.add_argument("--clip-size", type=int, nargs=2, default=[240, 180], metavar=("W", "H"))
    p.add_argument("--true-reward", action="store_true", help="baseline: SAC on the environment's reward, no queries")
    p.add_argument("--typical-segment-return", type=float, default=None,
                   help="fix the skip/equal teachers' thresholds at a tenth of this return (default: a tenth "
                        "of each labelled batch's return range)")
    p.add_argument("--updates-per-step", type=int, default=4)
    p.add_argument("--reward-shift", type=float, default=None,
                   help="constant added to the standardised learned reward (PreferenceHparams.reward_shift): "
                        "preferences cannot set it, and it decides whether ending an episode early pays. "
                        "Default: 1 where episodes end only on failure (hopper, walker2d, ...), else 0")
    p.add_argument("--reward-updates", type=int, default=100)
    p.add_argument("--reward-val-fraction", type=float, default=0.0,
                   help="share of the answered queries (whole rankings, with --ranking-k) kept out of the reward "
                        "model's training; its loss and accuracy on them are logged every round (reward_val_loss, "
                        "reward_val_accuracy). Needs no true reward, so it measures a model trained on human labels")
    p.add_argument("--reward-output", default="tanh", choices=("tanh", "linear"),
                   help="the reward model's per-step output: tanh-bounded (PEBBLE's choice) or unbounded")
    p.add_argument("--warmup", type=int, default=None, help="vector steps of random actions (default 5k env steps)")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--chunk", type=int, default=None)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-dir", default=None)
    p.add_argument("--resume", action="store_true")
    driver.add_checkpoint_flag(p)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    driver.check_flags(p, args, at_least={
        "steps": 1, "num_envs": 1, "budget": 1, "queries_per_round": 1, "feedback_every": 1, "segment_length": 1,
        "ranking_k": 0, "ranking_noise": 0, "ai_labels": 1, "clip_size": 1, "updates_per_step": 1,
        "reward_updates": 1, "warmup": 0, "hidden": 1, "chunk": 1})
    if args.ranking_k == 1:
        p.error("--ranking-k must be 0 (pairs) or at least 2 (rankings of k), got 1")
    if not 0.0 <= args.reward_val_fraction < 1.0:
        p.error(f"--reward-val-fraction must be in [0, 1), got {args.reward_val_fraction}")
    named = ([f"--teacher {args.teacher}"] if args.teacher != p.get_default("teacher") else []) \
        + (["--critic-path"] if args.critic_path is not None else [])
    if args.true_reward and named:
        p.error(f"--true-reward asks no teacher: drop {' and '.join(named)}")
    if (args.teacher == "critic") != (args.critic_path is not None):
        p.error("--teacher critic needs --critic-path (and --critic-path needs --teacher critic)")
    if args.reward_shift is None:
        args.reward_shift = default_reward_shift(args.env)
    iterations = max(1, args.steps // args.num_envs)
    warmup = args.warmup if args.warmup is not None else max(1, 5000 // args.num_envs)
    per_round = args.queries_per_round
    if args.ranking_k >= 2:  # a round asks whole rankings of k(k-1)/2 pairs each
        pairs = args.ranking_k * (args.ranking_k - 1) // 2
        per_round = max(1, args.queries_per_round // pairs) * pairs
    rounds = -(-args.budget // per_round)
    feedback_every = args.feedback_every or max(1, (iterations // 2 - warmup) // rounds)
    config = PrefLoopConfig(env=args.env, backend=args.backend, num_envs=args.num_envs, buffer_rows=iterations,
                            warmup_steps=warmup, updates_per_step=args.updates_per_step, sac_hidden=tuple(args.hidden),
                            segment_length=args.segment_length, feedback_every=feedback_every,
                            queries_per_round=args.queries_per_round, budget=args.budget, selection=args.selection,
                            reward_updates=args.reward_updates, reward_output=args.reward_output,
                            val_fraction=args.reward_val_fraction, teacher=args.teacher,
                            true_reward=args.true_reward, ranking_k=args.ranking_k, ranking_noise=args.ranking_noise)
    if args.teacher == "human" and not args.true_reward:
        return run_human(config, args, iterations)
    labeller, ai_summary = None, None
    log_dir = default_log_dir(args)
    if args.true_reward:
        teacher = teachers_lib.TeacherParams()  # no query is asked
    elif args.teacher == "ai":
        labeller, ai_summary = ai_labeller(config, args, log_dir)
        teacher = None
    elif args.teacher == "critic":
        spec = envs.make(args.env, 1, backend=args.backend).spec
        q_fn, v_fn, info = load_critic(args.critic_path, spec, args.env, jax.random.PRNGKey(args.seed + 2000))
        labeller = teachers_lib.critic_labeller(q_fn, v_fn, discount=info["discount"], score=args.critic_score)
        ai_summary = {"kind": "critic", "score": args.critic_score, **info}
        teacher = None
    else:
        teacher = make_teacher(args.teacher, args.typical_segment_return)
    init, step, _, _ = make_preference_rl(config, teacher, labeller)
    rm_hp = PreferenceHparams(reward_shift=args.reward_shift)
    carry = jax.jit(lambda k: init(k, SACHparams(), rm_hp))(jax.random.PRNGKey(args.seed))
    chunk = args.chunk or max(1, iterations // 20)
    result = driver.run(step, carry, driver.DriverConfig(num_iterations=iterations, chunk_size=chunk, log_dir=log_dir,
                                                         resume=args.resume, progress=not args.no_progress,
                                                         checkpoint_every_s=60 * args.checkpoint_minutes,
                                                         settings=driver.command_settings(args),
                                                         settings_defaults=driver.flag_defaults(args)),
                        params_of=lambda c: (c.sac.actor_params, c.rm.params))
    final = result.history[-1]
    summary = {"env": args.env, "teacher": None if args.true_reward else args.teacher,  # the baseline asks none
               "selection": args.selection, "budget": args.budget,
               "reward_shift": args.reward_shift, "ai_labeller": ai_summary,
               "env_steps": int(final["iteration"]) * args.num_envs,  # whole chunks: may pass `iterations`
               "final": final, "compiled_step_traces": result.trace_count,
               "device": jax.devices()[0].device_kind}
    os.makedirs(log_dir, exist_ok=True)
    write_json(os.path.join(log_dir, "summary.json"), summary)
    print(f"{args.env} preferences ({args.teacher}, {args.selection}, {int(final['queries_used_total'])} queries): "
          f"true return {final['true_return']:.1f}, held-out accuracy {final['heldout_accuracy']:.2f}, "
          f"reward correlation {final['reward_correlation']:.2f}"
          + (f", validation accuracy {final['reward_val_accuracy']:.2f} on {int(final['val_labels_total'])} "
             "held-out labels" if "reward_val_accuracy" in final else ""))
    return summary


if __name__ == "__main__":
    main()
