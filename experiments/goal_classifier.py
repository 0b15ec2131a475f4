"""RL from goal examples: SAC on a learned success classifier's reward, in one compiled loop.

    python -m experiments.goal_classifier --task point_mass --mode adversarial --iterations 3000

Every iteration (one `lax.scan` step) does, in order: one vectorised step of N environments under
the current policy; buffer writes; every `classifier_every` iterations, `classifier_steps`
classifier updates with positives from the success examples and negatives from the states the
policy visited (balanced 50/50; ablated, the share of positives follows the pool sizes, the
success examples against every visited state or the negative window); with active queries, the
highest-reward states of this step are checked with the task's true predicate under a query
budget and true successes join the positives; then SAC updates whose reward is recomputed by the
current classifier on each batch (minus `action_cost` times the batch action's squared norm, when
that is set: off by default, as in VICE).

Modes: "oracle" (SAC on the environment's own reward), "naive" (classifier pre-trained on success
examples against initial states, then frozen), "adversarial", "raq" (adversarial + active
queries, VICE-RAQ). Every mode starts from the same pre-trained classifier.

The comparison over all modes and ablations (plot, table, target checks) is
`experiments/goal_compare.py`; the loop's speed benchmark is `experiments/bench/goal_speed.py`.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
from typing import NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

import envs
from agents.goal_classifier import (ClassifierConfig, ClassifierHparams, GoalClassifier, check_examples,
                                    make_goal_classifier)
from agents.sac import SACConfig, SACHparams, make_sac
from envs.goals import OBS_DIMS, VELOCITY_DIMS, make_goal_task
from rl_core import driver
from rl_core.buffer import make_trajectory_buffer
from rl_core.logging import write_json

MODES = ("oracle", "naive", "adversarial", "raq")
# every mode's code in one program; each run's `GoalVariant` (in its carry) picks its mode and batch balancing
MIXED = "mixed"


@struct.dataclass
class GoalVariant:
    """What a run of a "mixed" program is: `mode`, an index into MODES, and `balanced`, its classifier's
    batches (both traced, so runs of every mode vmap together and each computes what its own mode's
    program would: the classifier trains in every run and is kept in adversarial and raq runs only,
    only raq runs spend queries, and oracle runs learn from the environment's reward)."""
    mode: jax.Array
    balanced: jax.Array


def goal_variant(mode: str, balanced: bool = True) -> GoalVariant:
    if mode not in MODES:
        raise ValueError(f"a run's mode must be one of {MODES}, got {mode!r}")
    return GoalVariant(mode=jnp.asarray(MODES.index(mode), jnp.int32), balanced=jnp.asarray(bool(balanced)))


class GoalConfig(NamedTuple):
    task: str = "point_mass"
    backend: str = "mjx"
    mode: str = "adversarial"
    num_envs: int = 16
    episode_length: int | None = None
    num_success_examples: int = 200
    buffer_rows: int = 20_000
    warmup_steps: int = 50
    sac_batch_size: int = 256
    updates_per_step: int = 1
    hidden_sizes: tuple = (256, 256)
    classifier_hidden: tuple = (256, 256)
    classifier_batch_size: int = 256
    classifier_dropout: float = 0.0  # the classifier's dropout rate (static: changing it compiles a new program)
    # observation dimensions the classifier does not see (zeroed at its input, for positives,
    # negatives, rewards and queries alike); e.g. reacher's fingertip velocity (6, 7), which the
    # success examples hold near zero (`experiments/bench/classifier_probe.py`)
    classifier_ignore: tuple = ()
    classifier_every: int = 10
    classifier_steps: int = 10
    pretrain_steps: int = 200
    balanced: bool = True
    # negatives for the classifier: 0 draws from every visited state in the buffer (VICE's replay);
    # W > 0 from the last W vector steps only (W * num_envs states), the current policy's states
    negative_window: int = 0
    classifier_reward: str = "log_d"  # SAC's reward: "log_d", log D(s) (VICE), or "logit" (AIRL's log D - log(1-D))
    # a control cost on the classifier's reward: SAC's reward is that reward - action_cost * |a|^2 (0: none, VICE's
    # choice). The oracle ignores it: the environment's own reward has its own control cost (Brax reacher 1,
    # pusher 0.1), which the classifier's does not, so classifier policies may act with large actions
    action_cost: float = 0.0
    query_every: int = 50
    queries_per_round: int = 4
    query_budget: int = 100
    autoreset: str = "full"  # fresh initial state and goal for every episode (cached would reuse num_envs goals)


@struct.dataclass
class GoalCarry:
    sac: object
    clf: object
    env: object
    buffer: object
    positives: jax.Array  # [num_success_examples + query_budget, obs_dim]
    num_positives: jax.Array
    queries_used: jax.Array
    key: jax.Array
    iteration: jax.Array
    clf_metrics: dict  # metrics of the last classifier training round (logged every step)
    variant: GoalVariant | None = None  # a "mixed" program's run: its mode and balancing (else None)


def check_ignored(dims: tuple, obs_dim: int, field: str = "classifier_ignore") -> None:
    """Dimensions to hide must be distinct, inside the observation, and leave the classifier something."""
    if len(set(dims)) != len(dims) or any(not 0 <= d < obs_dim for d in dims):
        raise ValueError(f"{field} must be distinct observation dimensions in [0, {obs_dim}), got {dims}")
    if len(dims) == obs_dim:
        raise ValueError(f"{field} hides all {obs_dim} observation dimensions from the classifier")


def ignoring(clf: GoalClassifier, dims, obs_dim: int) -> GoalClassifier:
    """`clf` with observation dimensions `dims` zeroed wherever it reads observations."""
    dims = tuple(int(d) for d in dims)
    check_ignored(dims, obs_dim)
    if not dims:
        return clf
    keep = jnp.ones(obs_dim).at[jnp.asarray(dims)].set(0.0)
    return GoalClassifier(init=clf.init,
                          update=lambda s, pos, neg, *a, **kw: clf.update(s, pos * keep, neg * keep, *a, **kw),
                          reward=lambda s, obs: clf.reward(s, obs * keep),
                          logits=lambda s, obs: clf.logits(s, obs * keep))


def ignore_dims(values, task: str, field: str = "classifier_ignore") -> tuple:
    """`--classifier-ignore` values as observation dimensions: integers, or `velocity` for the task's
    velocity dimensions (`envs.goals.VELOCITY_DIMS`). For a task in `envs.goals.OBS_DIMS` they are
    checked here (`check_ignored`), before any env is built. Errors name `field`."""
    dims = []
    for v in values:
        if str(v) == "velocity":
            if task not in VELOCITY_DIMS:
                raise ValueError(f"{field}: task {task!r} names no velocity dimensions; give the "
                                 f"dimensions as integers")
            dims.extend(VELOCITY_DIMS[task])
        else:
            try:
                dims.append(int(v))
            except ValueError:
                raise ValueError(f"{field}: {v!r} is neither an observation dimension nor 'velocity'") from None
    dims = tuple(dims)
    if task in OBS_DIMS:
        check_ignored(dims, OBS_DIMS[task], field)
    return dims


def ignore_arg(parser, values, task: str) -> tuple:
    """`ignore_dims` for a command line: a bad `--classifier-ignore` ends in `parser.error`, not a traceback."""
    try:
        return ignore_dims(values, task, field="--classifier-ignore")
    except ValueError as e:
        parser.error(str(e))


def loop_classifier(config: GoalConfig, obs_dim: int) -> GoalClassifier:
    """The success classifier that `make_goal_rl(config)` trains (for reading its `carry.clf` afterwards)."""
    clf = make_goal_classifier(ClassifierConfig(hidden_sizes=config.classifier_hidden,
                                                batch_size=config.classifier_batch_size, balanced=config.balanced,
                                                reward=config.classifier_reward, dropout=config.classifier_dropout))
    return ignoring(clf, config.classifier_ignore, obs_dim)


def classifier_sac_reward(config: GoalConfig, clf: GoalClassifier, clf_state, batch) -> jax.Array:
    """SAC's reward in the classifier modes: the classifier's reward of s', minus `action_cost` |a|^2."""
    reward = clf.reward(clf_state, batch.next_obs)
    if config.action_cost:  # 0 leaves the program as it was
        reward = reward - config.action_cost * jnp.sum(jnp.square(batch.action), -1)
    return reward


def query_rounds(config: GoalConfig) -> tuple[int, int]:
    """VICE-RAQ's schedule as `make_goal_rl` compiles it: (queries a round, number of rounds). Rounds run at
    iterations 0, query_every, ... while budget is left; a round asks about at most one state per env."""
    per_round = min(config.queries_per_round, config.num_envs)
    return per_round, -(-config.query_budget // per_round)


def query_schedule_end(config: GoalConfig) -> int:
    """The iteration of VICE-RAQ's last query round."""
    return (query_rounds(config)[1] - 1) * config.query_every


def make_goal_rl(config: GoalConfig):
    """(init(key, sac_hp, clf_hp) -> carry, step(carry) -> (carry, metrics), env, task).

    With `config.mode == MIXED` every mode is compiled in and `init(..., variant=goal_variant(mode,
    balanced))` says what each run is, so runs of different modes vmap into one program; each run's
    values are those of its own mode's program (`config.balanced` is then unused, and raq runs have
    `config.query_budget`)."""
    if config.mode not in MODES + (MIXED,):
        raise ValueError(f"mode must be one of {MODES} (or {MIXED!r}, every mode in one program), got {config.mode!r}")
    mixed = config.mode == MIXED
    for f in ("num_envs", "num_success_examples", "classifier_every", "query_every", "queries_per_round",
              "buffer_rows"):
        if getattr(config, f) <= 0:
            raise ValueError(f"{f} must be positive, got {getattr(config, f)}")
    if not (config.action_cost >= 0 and math.isfinite(config.action_cost)):
        raise ValueError(f"action_cost must be a finite number >= 0, got {config.action_cost}")
    if config.negative_window < 0:
        raise ValueError(f"negative_window must be 0 (every visited state) or positive, got {config.negative_window}")
    if config.negative_window > config.buffer_rows:
        raise ValueError(f"negative_window ({config.negative_window} vector steps) is more than the buffer holds "
                         f"(buffer_rows={config.buffer_rows})")
    task = make_goal_task(config.task, backend=config.backend)
    env = envs.make(task.env_name, config.num_envs, backend=config.backend, max_episode_steps=config.episode_length,
                    autoreset=config.autoreset)
    obs_dim = env.spec.observation_size
    sac = make_sac(SACConfig(hidden_sizes=config.hidden_sizes))
    clf = loop_classifier(config, obs_dim)
    buffer = make_trajectory_buffer(config.buffer_rows, config.num_envs)
    capacity = config.num_success_examples + (config.query_budget if config.mode in ("raq", MIXED) else 0)

    def init(key, sac_hp=SACHparams(), clf_hp=ClassifierHparams(), variant: GoalVariant | None = None) -> GoalCarry:
        if (variant is None) == mixed:
            raise ValueError(f"init's variant= (a GoalVariant) is for mode={MIXED!r} programs, and one of those needs it;"
                             f" this program's mode is {config.mode!r}")
        k_sac, k_clf, k_env, k_ex, k_neg, k_pre, k_held, key = jax.random.split(key, 8)
        examples = task.sample_success_examples(k_ex, config.num_success_examples)
        check_examples(examples, obs_dim)
        positives = jnp.zeros((capacity, obs_dim)).at[:config.num_success_examples].set(examples)
        env_state = env.reset(k_env)
        initial = envs.make(task.env_name, 256, backend=config.backend).reset(k_neg).obs  # initial-state negatives
        clf_state = clf.init(k_clf, obs_dim, clf_hp)
        by = {} if variant is None else {"balanced": variant.balanced}  # the pre-training batches too
        clf_state, _ = jax.lax.scan(lambda c, _: clf.update(c, examples, initial, **by), clf_state, None,
                                    length=config.pretrain_steps)
        tr = jax.tree.map(lambda x: x[0], env.step(env_state, jnp.zeros((config.num_envs, env.spec.action_size)))[1])
        return GoalCarry(sac=sac.init(k_sac, env.spec, sac_hp), clf=clf_state, env=env_state, buffer=buffer.init(tr),
                         positives=positives, num_positives=jnp.asarray(config.num_success_examples, jnp.int32),
                         queries_used=jnp.zeros((), jnp.int32), key=key, iteration=jnp.zeros((), jnp.int32),
                         clf_metrics={"positive_fraction": jnp.float32(0.5), "classifier_loss": jnp.float32(0.0)},
                         variant=variant)

    held_out = task.sample_success_examples(jax.random.PRNGKey(12345), 200)  # fixed, never trained on

    def step(c: GoalCarry):
        key, k_act, k_rand, k_clf, k_q, k_upd = jax.random.split(c.key, 6)
        spec = env.spec
        pol = sac.act(c.sac, c.env.obs, k_act)
        rnd = jax.random.uniform(k_rand, pol.shape, minval=spec.action_low, maxval=spec.action_high)
        action = jnp.where(c.iteration < config.warmup_steps, rnd, pol)
        env_state, tr, info = env.step(c.env, action)
        buf = buffer.add(c.buffer, tr, info.episode_step)
        clf_state, positives, num_pos, used = c.clf, c.positives, c.num_positives, c.queries_used

        clf_metrics = c.clf_metrics
        v = c.variant
        # mixed: a run keeps its retrained classifier, spends queries, learns from the environment's reward
        keeps = None if v is None else (v.mode == MODES.index("adversarial")) | (v.mode == MODES.index("raq"))
        budget = config.query_budget if v is None else jnp.where(v.mode == MODES.index("raq"), config.query_budget, 0)
        if config.mode in ("adversarial", "raq", MIXED):
            def train_clf(state):
                def one(s, k):
                    if config.negative_window:  # the last negative_window vector steps only
                        negatives = buffer.sample_recent(buf, k, config.classifier_batch_size,
                                                         config.negative_window).next_obs
                        pool = jnp.minimum(config.negative_window, buf.rows_filled) * config.num_envs
                    else:  # every visited policy state
                        negatives = buffer.sample(buf, k, config.classifier_batch_size).next_obs
                        pool = buffer.size(buf)
                    # `negatives` is a uniform sample of `pool` states; unbalanced batches label by the pool sizes
                    s, m = clf.update(s, positives, negatives, num_pos, None, pool,
                                      **({} if v is None else {"balanced": v.balanced}))
                    return s, m
                s, m = jax.lax.scan(one, state, jax.random.split(k_clf, config.classifier_steps))
                m = {"positive_fraction": m["positive_fraction"].mean(), "classifier_loss": m["loss"].mean()}
                if keeps is not None:  # a naive or oracle run of a mixed program keeps what it had
                    s, m = jax.tree.map(lambda new, old: jnp.where(keeps, new, old), (s, m), (state, clf_metrics))
                return s, m
            clf_state, clf_metrics = jax.lax.cond(c.iteration % config.classifier_every == 0, train_clf,
                                                  lambda s: (s, clf_metrics), clf_state)

        if config.mode in ("raq", MIXED):  # VICE-RAQ: query the true predicate on the most rewarded visited states
            per_round, rounds = query_rounds(config)
            def query(args):
                positives, num_pos, used = args
                r = clf.reward(clf_state, tr.next_obs)
                _, idx = jax.lax.top_k(r, per_round)
                cand = tr.next_obs[idx]
                allowed = jnp.arange(idx.shape[0]) < (budget - used)
                good = jnp.logical_and(allowed, task.success(cand))
                slot = jnp.where(good, num_pos + jnp.cumsum(good) - 1, capacity)  # out of range = dropped
                positives = positives.at[slot].set(cand, mode="drop")
                return positives, num_pos + good.sum(), used + allowed.sum()
            # iteration-only schedule (shared by vmapped runs): each round spends min(per_round, budget left)
            do_q = jnp.logical_and(c.iteration % config.query_every == 0, c.iteration // config.query_every < rounds)
            positives, num_pos, used = jax.lax.cond(do_q, query, lambda a: a, (positives, num_pos, used))

        def learn(sac_state):
            def one(s, k):
                batch = buffer.sample(buf, k, config.sac_batch_size)
                if config.mode == MIXED:
                    batch = batch.replace(reward=jnp.where(v.mode == MODES.index("oracle"), batch.reward,
                                                           classifier_sac_reward(config, clf, clf_state, batch)))
                elif config.mode != "oracle":
                    batch = batch.replace(reward=classifier_sac_reward(config, clf, clf_state, batch))
                return sac.update(s, batch)
            s, m = jax.lax.scan(one, sac_state, jax.random.split(k_upd, config.updates_per_step))
            return s, m["critic_loss"].mean()
        ready = c.iteration >= config.warmup_steps
        sac_state, critic_loss = jax.lax.cond(ready, learn, lambda s: (s, jnp.float32(0.0)), c.sac)

        logits_policy = clf.logits(clf_state, tr.next_obs)
        true_success = task.success(tr.next_obs)
        metrics = {
            "true_success_rate": true_success.mean(),
            "classifier_reward": clf.reward(clf_state, tr.next_obs).mean(),
            "heldout_positive_accuracy": (clf.logits(clf_state, held_out) > 0).mean(),
            "policy_state_accuracy": ((logits_policy > 0) == true_success).mean(),
            "positives_total": num_pos.astype(jnp.float32), "queries_used_total": used.astype(jnp.float32),
            "critic_loss": critic_loss, "env_reward": tr.reward.mean(),
            # the squared action norm of the acting policy: effort, which reacher's reward charges for
            "action_sq": jnp.sum(jnp.square(action), -1).mean(), **clf_metrics}
        return GoalCarry(sac=sac_state, clf=clf_state, env=env_state, buffer=buf, positives=positives,
                         num_positives=num_pos, queries_used=used, key=key, iteration=c.iteration + 1,
                         clf_metrics=clf_metrics, variant=v), metrics

    return init, step, env, task


def make_goal_eval(config: GoalConfig, num_envs: int = 16):
    """`evaluate(sac_state, key) -> {"success_rate", "final_success"}`: the deterministic policy for one
    full episode in `num_envs` fresh environments (new initial states and goals), scored with the
    task's true predicate. `success_rate` is the fraction of the episode's steps inside the goal
    radius (over all environments); `final_success` the fraction of episodes that end inside it.
    Unlike the training-time `true_success_rate`, neither includes exploration noise. Jittable and
    vmappable over runs."""
    if num_envs <= 0:
        raise ValueError(f"eval num_envs must be positive, got {num_envs}")
    task = make_goal_task(config.task, backend=config.backend)
    env = envs.make(task.env_name, num_envs, backend=config.backend, max_episode_steps=config.episode_length)
    sac = make_sac(SACConfig(hidden_sizes=config.hidden_sizes))

    def evaluate(sac_state, key) -> dict:
        def body(s, _):
            s, tr, _ = env.step(s, sac.act(sac_state, s.obs, key, deterministic=True))
            return s, task.success(tr.next_obs)
        # exactly one episode: the last step is the truncation step, whose next_obs is the true final state
        _, success = jax.lax.scan(body, env.reset(key), None, length=env.max_episode_steps)  # [T, num_envs]
        return {"success_rate": success.mean(), "final_success": success[-1].mean()}

    return evaluate


def make_goal_eval_fn(config: GoalConfig, num_envs: int, vmapped: bool = False):
    """`driver.run`'s host-side `eval_fn(carry)` around `make_goal_eval` (None when num_envs is 0).
    With `vmapped`, the carry holds many runs (iteration shared, `sweep.share`) and every run gets
    its own values. The key depends on the iteration only: every run, and a resumed run, sees the
    same episodes."""
    if num_envs == 0:
        return None
    evaluate = make_goal_eval(config, num_envs)
    evaluate = jax.jit(jax.vmap(evaluate, in_axes=(0, None)) if vmapped else evaluate)
    return lambda c: evaluate(c.sac, jax.random.fold_in(jax.random.PRNGKey(10_000), c.iteration))


NO_REGULARISATION = dict(weight_decay=0.0, mixup_alpha=0.0, label_smoothing=0.0, grad_penalty=0.0)


def unregularised(config: GoalConfig, hparams: ClassifierHparams = ClassifierHparams()
                  ) -> tuple[GoalConfig, ClassifierHparams]:
    """The no-regularisation ablation: every classifier regulariser off, dropout (a static loop
    setting, in `config`) and the rest (traced, in `hparams`) alike."""
    return config._replace(classifier_dropout=0.0), dataclasses.replace(hparams, **NO_REGULARISATION)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="point_mass")
    p.add_argument("--mode", default="adversarial", choices=MODES)
    p.add_argument("--backend", default="mjx")
    p.add_argument("--iterations", type=int, default=3000)
    p.add_argument("--num-envs", type=int, default=16)
    p.add_argument("--no-balance", action="store_true")
    p.add_argument("--no-regularisation", action="store_true")
    p.add_argument("--classifier-reward", default="log_d", choices=("log_d", "logit"),
                   help="SAC's reward: log D(s), VICE's choice and always <= 0, or the logit log D - log(1 - D)")
    p.add_argument("--negative-window", type=int, default=0,
                   help="classifier negatives from the last W vector steps only (0: every visited state)")
    p.add_argument("--action-cost", type=float, default=0.0,
                   help="SAC's reward is the classifier's minus this times |a|^2 (0: none; the oracle mode ignores it)")
    p.add_argument("--classifier-dropout", type=float, default=0.0,
                   help="the classifier's dropout rate (--no-regularisation sets it to 0)")
    p.add_argument("--classifier-ignore", nargs="+", default=[], metavar="DIM",
                   help="observation dimensions the classifier does not see (zeroed), e.g. 6 7 on reacher; "
                        "'velocity' names the task's velocity dimensions")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    p.add_argument("--updates-per-step", type=int, default=8, help="SAC updates per iteration")
    p.add_argument("--classifier-every", type=int, default=10)
    p.add_argument("--classifier-steps", type=int, default=10)
    p.add_argument("--episode-length", type=int, default=None)
    p.add_argument("--chunk", type=int, default=500)
    p.add_argument("--query-every", type=int, default=GoalConfig().query_every,
                   help=f"raq mode: {GoalConfig().queries_per_round} true-success queries every this many iterations "
                        f"until the budget of {GoalConfig().query_budget} is spent")
    p.add_argument("--eval-envs", type=int, default=16,
                   help="fresh episodes of the deterministic policy after every chunk (0: no evaluation)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-dir", default=None)
    p.add_argument("--resume", action="store_true", help="continue the run in --log-dir from its newest checkpoint")
    driver.add_checkpoint_flag(p)
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    driver.check_flags(p, args, at_least={
        "iterations": 1, "num_envs": 1, "negative_window": 0, "classifier_dropout": 0, "hidden": 1,
        "updates_per_step": 1, "classifier_every": 1, "classifier_steps": 1, "episode_length": 1, "chunk": 1,
        "eval_envs": 0, "action_cost": 0, "query_every": 1})
    if not math.isfinite(args.action_cost):
        p.error(f"--action-cost must be a finite number, got {args.action_cost}")
    log_dir = args.log_dir or os.path.join("runs", f"goal-{args.task}-{args.mode}")
    config = GoalConfig(task=args.task, backend=args.backend, mode=args.mode, num_envs=args.num_envs,
                        balanced=not args.no_balance, classifier_reward=args.classifier_reward,
                        negative_window=args.negative_window, action_cost=args.action_cost,
                        query_every=args.query_every, classifier_dropout=args.classifier_dropout,
                        classifier_ignore=ignore_arg(p, args.classifier_ignore, args.task),
                        hidden_sizes=tuple(args.hidden),
                        classifier_hidden=tuple(args.hidden), buffer_rows=max(args.iterations, 1),
                        updates_per_step=args.updates_per_step, classifier_every=args.classifier_every,
                        classifier_steps=args.classifier_steps, episode_length=args.episode_length)
    clf_hp = ClassifierHparams()
    if args.no_regularisation:
        config, clf_hp = unregularised(config, clf_hp)
    init, step, _, _ = make_goal_rl(config)
    carry = jax.jit(init)(jax.random.PRNGKey(args.seed), SACHparams(), clf_hp)
    eval_fn = make_goal_eval_fn(config, args.eval_envs)
    result = driver.run(step, carry, driver.DriverConfig(num_iterations=args.iterations, chunk_size=args.chunk,
                                                         log_dir=log_dir, progress=not args.no_progress,
                                                         eval_every_chunks=int(eval_fn is not None),
                                                         resume=args.resume,
                                                         checkpoint_every_s=60 * args.checkpoint_minutes,
                                                         settings=driver.command_settings(args),
                                                         settings_defaults=driver.flag_defaults(args)),
                        eval_fn=eval_fn, params_of=lambda c: (c.sac.actor_params, c.clf.params))
    summary = {"task": args.task, "mode": args.mode, "final": result.history[-1], "first": result.history[0],
               "compiled_step_traces": result.trace_count, "device": jax.devices()[0].device_kind}
    write_json(os.path.join(log_dir, "summary.json"), summary)
    f_ = summary["final"]
    ev = f" (deterministic evaluation {f_['eval/success_rate']:.2f})" if "eval/success_rate" in f_ else ""
    print(f"{args.task} {args.mode}: true success {f_['true_success_rate']:.2f}{ev}, classifier reward "
          f"{f_['classifier_reward']:.2f}, policy-state accuracy {f_['policy_state_accuracy']:.2f}")
    return summary


if __name__ == "__main__":
    main()
