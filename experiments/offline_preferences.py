"""Offline RL from preferences: learn a reward model from a fixed preference set, relabel, run CQL/IQL.

    python -m experiments.offline_preferences --env hopper --dataset medium-replay --queries 2000 --algo iql

1. The offline dataset is loaded (or generated, as `experiments.cql` does).
2. Preferences: `--preferences FILE` (our "rl-preferences-v1" format, e.g. written by a human
   labelling session), or synthesised here: `--queries` pairs of length-H segments drawn from the
   dataset's episodes (never across an episode boundary), labelled by a B-Pref teacher from the
   hidden rewards, and written to <log-dir>/preferences.h5 so they can be reused.
3. A Bradley-Terry reward-model ensemble is trained on them (one compiled scan). `--reward-val-fraction`
   (default 0.1) of the labelled pairs (whole rankings, for a ranking file) are held out: their loss and
   accuracy are computed every `--reward-eval-every` updates and the parameters of the lowest loss are
   kept (`--reward-stop-on accuracy`: of the highest accuracy, ties to the latest). This needs no true
   reward, so it works for human labels too; `--heldout-queries` fresh pairs labelled by
   the oracle from the dataset's rewards measure the model against the truth where there is one.
   `--reward-only` stops here.
   `--teacher ai` is RLAIF: the queries are labelled not from the hidden rewards but by an AI labeller,
   a 5-member reward-model ensemble trained first on `--ai-labels` oracle-labelled pairs drawn
   independently from the same dataset, or from another one of the task (`--ai-dataset`, e.g. a
   labeller trained on medium labelling medium-replay's queries). Its agreement with the oracle on
   the queries it labelled is reported (summary.json's `ai_labeller`). `--teacher critic` is RLAIF from
   the expert SAC agent that `experiments.collect` saves beside its datasets: a segment is scored by
   the reward its critic implies, Σ_t [Q(s_t, a_t) - γ V(s_{t+1})] (`--critic-score advantage`: the
   advantage of its actions, Σ_t [Q(s_t, a_t) - V(s_t)]); no oracle label is used at all. On hopper
   (CPU, forty-first session) the 200k-step expert's critic agreed with the oracle on only 0.67 of
   medium-replay's queries: its Q errors swamp the per-step reward (`experiments.bench.critic_labeller`).
4. The dataset's rewards are replaced by the model's normalised reward (<log-dir>/relabelled.h5).
5. The chosen algorithm is trained twice with `experiments.cql`, on the relabelled and on the
   true-reward dataset, same seeds and settings; the report gives both normalised scores.

The learned reward is standardised (zero mean, unit std over the dataset). CQL's penalty weight α is
in reward units, so the same α is a much weaker penalty on a unit-std reward than on, say, point_mass's
true reward (std 0.13). `--standardise-true-reward` trains the baseline on the true reward
standardised the same way, so that the two runs differ only in which reward they see; the scores
are always the environment's true normalised return.
On hopper (CPU, reduced scale, benchmark notes of 2026-12-20, shift +1) CQL's default α = 5 on the
standardised rewards scored 180.5 on the true reward and α = 15, the value the reward's scale alone would match to
α = 5 on the raw reward, fell to BC's level: keep α = 5 unless a sweep says otherwise.
IQL on hopper medium fails at a shift of +1 (the default before the thirty-eighth session), on the
standardised true reward as on the learned one (score -16, the hopper falls at once), even with
`--normalize-reward` (passed through to `experiments.cql`), which makes IQL's temperature see the
same return spread whatever the reward's scale; at a shift of +3 the standardised true reward
scores as the raw one does (62.2 against 62.8) and the learned one 46.7 (benchmark notes,
thirty-eighth session). A unit-std reward shifted by 1 is
negative on 15 to 19% of hopper medium's steps, and IQL's advantage-weighted policy takes falling
early from that; the raw reward there (alive bonus 1, std 0.33) is positive on every step. So it is
the offset against the spread, not IQL's β, that has to suit the task.

`--reward-shift` adds a constant per step to the standardised learned reward (and to the
standardised true reward of `--standardise-true-reward`). Bradley-Terry cannot learn the reward's
constant, and with a mean-0 reward a terminal transition (a fall, on hopper) costs nothing. The
default is +3 on tasks whose episodes end only on failure (`envs.registry.ENDS_ON_FAILURE`), 0
elsewhere: prior knowledge about the task class, as the online loop's +1 is. Offline, on hopper
(CPU, 2x64, 40k updates, 3 seeds, thirty-eighth session), +3 against +1 took CQL on the learned
reward from 114.3 to 218.0 on medium and from 55.8 to 127.5 on medium-replay (the standardised true
reward: 180.5 to 218.3, 115.6 to 140.6), and IQL (with `--normalize-reward`) on medium from -16.3
to 46.7.
"""
from __future__ import annotations

import argparse
import dataclasses
import os

import jax
import jax.numpy as jnp
import numpy as np

import envs
import envs.registry
from agents import sac as sac_agent
from agents.preference import (PreferenceConfig, PreferenceHparams, make_reward_model, rankings_to_pairs,
                               true_order_accuracy)
from envs import teachers as teachers_lib
from experiments import cql as cql_cmd
from rl_core import datasets, driver, preference_data
from rl_core.logging import write_json
from rl_core.types import PreferenceBatch, Segment


OFFLINE_SHIFT_ON_FAILURE = 3.0  # per step, in std of the standardised reward (module docstring)


def default_reward_shift(env: str) -> float:
    """`OFFLINE_SHIFT_ON_FAILURE` where episodes end only on failure, 0 elsewhere. Larger than the
    online loop's +1 (`experiments.preferences.default_reward_shift`): a unit-std reward plus 1 is
    negative on 15 to 19% of hopper medium's steps, and the offline learners then learned to fall."""
    return envs.registry.failure_reward_shift(env, OFFLINE_SHIFT_ON_FAILURE)


def segment_starts(ds: datasets.OfflineDataset, length: int) -> np.ndarray:
    """Indices i such that transitions i .. i+length-1 belong to one episode of the dataset."""
    ends = np.logical_or(ds.terminals, ds.timeouts).astype(np.int64)
    # episode id of each transition: episodes end at (and include) a terminal/timeout transition
    episode = np.concatenate([[0], np.cumsum(ends)[:-1]])
    n = ds.size
    if n < length:
        return np.zeros((0,), np.int64)
    starts = np.arange(n - length + 1)
    return starts[episode[starts] == episode[starts + length - 1]]


def synthesise_preferences(ds: datasets.OfflineDataset, num_queries: int, length: int, teacher, key,
                           labeller: teachers_lib.Labeller | None = None) -> PreferenceBatch:
    """`num_queries` pairs of length-`length` segments of `ds`, each inside one episode, labelled by the
    B-Pref `teacher` from the hidden rewards, or by `labeller` (an AI labeller: model predictions only)
    when given. The segments keep their true rewards either way."""
    starts = segment_starts(ds, length)
    if starts.size == 0:
        raise ValueError(f"the dataset has no episode of at least {length} steps; lower --segment-length")
    k_a, k_b, k_lab = jax.random.split(key, 3)
    ia = np.asarray(jax.random.choice(k_a, starts, (num_queries,)))
    ib = np.asarray(jax.random.choice(k_b, starts, (num_queries,)))
    idx = np.arange(length)

    def seg(i):
        rows = i[:, None] + idx[None]
        return Segment(obs=jnp.asarray(ds.observations[rows]), action=jnp.asarray(ds.actions[rows], jnp.float32),
                       next_obs=jnp.asarray(ds.next_observations[rows]), reward=jnp.asarray(ds.rewards[rows]))

    def terminal(i):
        return jnp.asarray(ds.terminals[i[:, None] + idx[None]], jnp.float32)
    a, b = seg(ia), seg(ib)
    if labeller is not None:
        label, answered = labeller.label(k_lab, a, b, terminal(ia), terminal(ib))
    else:
        label, answered = teachers_lib.teacher_label(k_lab, teacher, a.reward, b.reward)
    return PreferenceBatch(a=a, b=b, label=label, weight=answered.astype(jnp.float32))


def split_holdout(prefs, val_fraction: float, key):
    """(train, val): a random `val_fraction` of the labelled items held out for validation (val is None
    at 0). Items are pairs, or whole rankings of k when `prefs` is a RankingBatch, so that no two pairs
    of one ranking fall on both sides."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"--reward-val-fraction must be in [0, 1), got {val_fraction}")
    n = int(prefs.weight.shape[0])
    n_val = int(round(n * val_fraction))
    if val_fraction == 0.0:
        return prefs, None
    if n_val < 1 or n - n_val < 1:
        raise ValueError(f"--reward-val-fraction {val_fraction} of {n} labelled items leaves {n_val} for validation "
                         f"and {n - n_val} for training; each needs at least 1")
    perm = np.asarray(jax.random.permutation(key, n))
    take = lambda idx: jax.tree.map(lambda x: x[idx], prefs)  # noqa: E731
    return take(perm[n_val:]), take(perm[:n_val])


def fit_with_checkpoints(rm, state, prefs: PreferenceBatch, keys, batch: int, eval_every: int, probe, aux):
    """`len(keys)` reward-model updates, each on `batch` random pairs of `prefs` (one key per update),
    with `probe(state, aux) -> (aux, out)` after every `eval_every` updates and after a shorter last
    chunk when `eval_every` does not divide them (see `checkpoint_updates`). `aux` rides along in the
    carry (a best-so-far state, say). Traceable: jit or vmap it around. Returns (state, aux, the
    updates' metrics [updates], the probes' outs [checkpoints])."""
    n = prefs.label.shape[0]

    def one(s, k):
        i = jax.random.randint(k, (batch,), 0, n)
        return rm.update(s, jax.tree.map(lambda x: x[i], prefs))

    def chunk(carry, ks):
        s, a = carry
        s, m = jax.lax.scan(one, s, ks)
        a, out = probe(s, a)
        return (s, a), (m, out)

    n_full, rem = divmod(keys.shape[0], eval_every)
    carry, parts = (state, aux), []
    if n_full:
        full = keys[:n_full * eval_every].reshape((n_full, eval_every) + keys.shape[1:])
        carry, (m, out) = jax.lax.scan(chunk, carry, full)
        parts.append((jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), m), out))
    if rem:
        carry, (m, out) = chunk(carry, keys[n_full * eval_every:])
        parts.append((m, jax.tree.map(lambda x: x[None], out)))
    metrics, outs = (jax.tree.map(lambda *x: jnp.concatenate(x), *[p[i] for p in parts]) for i in (0, 1))
    return carry[0], carry[1], metrics, outs


def checkpoint_updates(updates: int, eval_every: int) -> list[int]:
    """The update counts at which `fit_with_checkpoints` probes."""
    n_full, rem = divmod(updates, eval_every)
    return [eval_every * (i + 1) for i in range(n_full)] + ([updates] if rem else [])


def train_reward_model(prefs: PreferenceBatch, obs_dim: int, action_dim: int, updates: int, batch: int, key,
                       hidden=(256, 256, 256), reward_shift: float = 0.0, val: PreferenceBatch | None = None,
                       eval_every: int = 100, ensemble_size: int = 3, stop_on: str = "loss"):
    """Fit a Bradley-Terry ensemble to `prefs` with `updates` steps of `batch` random pairs, in one compiled
    program. With `val` (held-out pairs), the validation loss and accuracy are computed every `eval_every`
    updates and the parameters of the best checkpoint are returned (early stopping): with `stop_on="loss"`
    the lowest validation loss (the first of ties), with `stop_on="accuracy"` the highest validation
    accuracy, ties going to the latest checkpoint (an accuracy on m pairs moves in steps of 1/m, so ties
    are common; among them the latest has trained most). A checkpoint whose validation loss is not
    finite is never kept. Without `val`, the last parameters. Returns (model, state, metrics)."""
    rm = make_reward_model(PreferenceConfig(hidden_sizes=tuple(hidden), ensemble_size=ensemble_size))
    state = rm.init(key, obs_dim, action_dim, PreferenceHparams(reward_shift=reward_shift))
    if prefs.label.shape[0] == 0:
        raise ValueError("the preference set is empty (every query was skipped?)")
    if eval_every < 1:
        raise ValueError(f"--reward-eval-every must be at least 1, got {eval_every}")
    if stop_on not in STOP_RULES:
        raise ValueError(f"--reward-stop-on must be one of {STOP_RULES}, got {stop_on!r}")
    keys = jax.random.split(jax.random.fold_in(key, 1), updates)

    if val is None:  # one chunk of every update, probed by nothing
        state, _, metrics, _ = jax.jit(lambda s: fit_with_checkpoints(rm, s, prefs, keys, batch, updates,
                                                                      lambda s_, a: (a, ()), ()))(state)
        return rm, state, {k: float(v[-100:].mean()) for k, v in metrics.items()}

    # after every chunk of eval_every updates a validation pass; the best state so far rides in the carry,
    # with its score (lower is better: the loss, or minus the accuracy), its loss and its step
    def probe(state, best):
        ev = rm.evaluate(state, val)
        v, acc = ev["preference_loss"], ev["preference_accuracy"]
        score = v if stop_on == "loss" else -acc
        # the loss keeps the first of ties (NaN never compares lower); the accuracy the latest finite one
        better = score < best[1] if stop_on == "loss" else (score <= best[1]) & jnp.isfinite(v)
        best = (jax.tree.map(lambda a, b: jnp.where(better, a, b), state, best[0]),
                jnp.where(better, score, best[1]), jnp.where(better, v, best[2]), jnp.where(better, state.step, best[3]))
        return best, (v, acc)

    @jax.jit
    def fit(state):
        inf = jnp.asarray(jnp.inf, jnp.float32)
        _, best, metrics, curves = fit_with_checkpoints(rm, state, prefs, keys, batch, eval_every, probe,
                                                        (state, inf, inf, jnp.zeros((), jnp.int32)))
        return best, metrics, curves

    (best_state, _, best_loss, best_step), metrics, (val_curve, val_acc_curve) = fit(state)
    if not np.isfinite(float(best_loss)):  # never improved on inf: every validation loss was NaN or inf
        raise FloatingPointError(f"the reward model's validation loss was never finite ({np.asarray(val_curve)[:5]} "
                                 "...): check the preference data for NaNs, or lower the learning rate")
    val_m = rm.evaluate(best_state, val)
    train_m = rm.evaluate(best_state, prefs)
    return rm, best_state, {**{k: float(v[-100:].mean()) for k, v in metrics.items()},
                            "val_loss": float(best_loss), "val_accuracy": float(val_m["preference_accuracy"]),
                            "train_loss_at_best": float(train_m["preference_loss"]),
                            "train_accuracy_at_best": float(train_m["preference_accuracy"]),
                            "best_update": int(best_step), "val_pairs": int(val.label.shape[0]), "stop_on": stop_on,
                            "val_curve": {"updates": checkpoint_updates(updates, eval_every),
                                          "loss": np.asarray(val_curve).tolist(),
                                          "accuracy": np.asarray(val_acc_curve).tolist()}}


STOP_RULES = ("loss", "accuracy")  # train_reward_model's early-stopping criteria (--reward-stop-on)
AI_LABELLER_ENSEMBLE = 5  # as the online loop's labeller (experiments.preferences.train_ai_labeller)
# below this many validation pairs the command says that early stopping chooses its update on few pairs: on
# halfcheetah with 200 queries (20 validation pairs) it kept update 100 of 3,000 for two noisy labellers
# (benchmark notes, forty-third and forty-fourth sessions); the default split is unchanged
SMALL_VALIDATION_PAIRS = 50


def train_ai_labeller(source: datasets.OfflineDataset, num_labels: int, length: int, updates: int, batch: int, key,
                      hidden=(256, 256, 256), val_fraction: float = 0.1, eval_every: int = 100,
                      heldout_pairs: int = 1000):
    """RLAIF offline: the "stronger model" is a reward-model ensemble of `AI_LABELLER_ENSEMBLE` members
    trained (with the same early stopping) on `num_labels` oracle-labelled segment pairs of `source`,
    drawn independently of the queries it will label. `source` may be another dataset of the same
    task than the one whose queries it labels (`--ai-dataset`), which tests the labeller off its own
    data. Its accuracy on `heldout_pairs` fresh oracle-labelled pairs of `source` is in the summary.
    Returns (labeller, summary)."""
    k_pairs, k_split, k_fit, k_held = jax.random.split(key, 4)
    prefs = synthesise_preferences(source, num_labels, length, teachers_lib.TeacherParams(), k_pairs)
    train, val = split_holdout(prefs, val_fraction, k_split)
    rm, state, metrics = train_reward_model(train, source.observations.shape[1], source.actions.shape[1], updates,
                                            batch, k_fit, hidden=hidden, val=val, eval_every=eval_every,
                                            ensemble_size=AI_LABELLER_ENSEMBLE)
    summary = {"oracle_labels": num_labels,
               "heldout_accuracy_on_source": heldout_accuracy(rm, state, source, heldout_pairs, length, k_held),
               **{k: metrics[k] for k in ("val_accuracy", "best_update", "val_pairs") if k in metrics}}
    return teachers_lib.reward_model_labeller(rm, state), summary


def small_validation_note(metrics: dict, who: str = "") -> str | None:
    """A warning for `train_reward_model`'s metrics (or the AI labeller's summary, `who` naming it) when its
    early stopping chose the kept update on fewer than SMALL_VALIDATION_PAIRS validation pairs, or, where the
    metrics hold `val_rankings` (a ranking file's held-out rankings of k, expanded into pairs), on fewer than
    that many rankings: each ranking's pair accuracy lies in [0, 1], so 0.5 / sqrt(rankings) bounds the
    standard error however its pairs correlate. None without validation or with enough."""
    n_val = metrics.get("val_pairs")
    # the pairs of one ranking share its segments, so a ranking file's independent items are its rankings
    n_items = metrics.get("val_rankings", n_val)
    if n_val is None or n_items >= SMALL_VALIDATION_PAIRS:
        return None
    whose = f"{who}'s " if who else ""
    of = "" if "val_rankings" not in metrics else f" from {n_items} rankings"
    return (f"note: {whose}early stopping chose update {metrics['best_update']} on {n_val} validation pairs{of} "
            f"(fewer than {SMALL_VALIDATION_PAIRS} independent {'rankings' if of else 'pairs'}; an accuracy measured "
            f"on them has a standard error of up to {0.5 / np.sqrt(n_items):.2f}), so the kept update is a noisy "
            "choice. With this few labels, --reward-val-fraction 0 trains on all of them to the last update")


def critic_labeller_from_file(path: str, spec, env_name: str, score: str, key):
    """RLAIF from an expert's critic: the SAC agent `experiments.collect` saves beside its datasets
    (`<env>-expert-sac.msgpack`, or any `agents.sac.save_agent` file), scoring segments by the reward its
    critic implies (or the advantage, `score`; envs.teachers.critic_labeller). Returns (labeller, summary)."""
    q_fn, v_fn, info = sac_agent.load_critic(path, spec, env_name, key)
    return teachers_lib.critic_labeller(q_fn, v_fn, discount=info["discount"], score=score), \
        {"kind": "critic", "score": score, **info}


def labeller_agreement(prefs: PreferenceBatch, key) -> dict:
    """How the labels of `prefs` (e.g. an AI labeller's) compare with the oracle's on the same pairs,
    from the segments' true rewards: agreement over every pair, and over the pairs whose true returns
    differ (where the oracle gives no tie)."""
    oracle, _ = teachers_lib.teacher_label(key, teachers_lib.TeacherParams(), prefs.a.reward, prefs.b.reward)
    strict = (jnp.abs(prefs.a.reward.sum(-1) - prefs.b.reward.sum(-1)) > 0).astype(jnp.float32)
    return {"agreement": float(teachers_lib.agreement(prefs.label, oracle)),
            "agreement_untied": float(teachers_lib.agreement(prefs.label, oracle, strict))}


def heldout_accuracy(rm, state, ds: datasets.OfflineDataset, num_pairs: int, length: int, key) -> float:
    """Accuracy of the ensemble's mean segment return on `num_pairs` fresh segment pairs of the dataset,
    labelled by the oracle teacher from the true rewards (pairs with equal true returns left out).
    The pairs are new draws, never trained on; their segments may overlap the training pairs'."""
    held = synthesise_preferences(ds, num_pairs, length, teachers_lib.TeacherParams(), key)
    return float(true_order_accuracy(rm, state, held.a, held.b))


def relabel(ds: datasets.OfflineDataset, rm, state, chunk: int = 65536) -> datasets.OfflineDataset:
    obs, act, nobs = ds.observations, np.asarray(ds.actions, np.float32), ds.next_observations
    # fit the standardisation on the dataset itself, then relabel every transition in chunks
    sample = np.random.default_rng(0).integers(0, ds.size, min(ds.size, 65536))
    state = rm.fit_normalizer(state, jnp.asarray(obs[sample]), jnp.asarray(act[sample]), jnp.asarray(nobs[sample]))
    r_fn = jax.jit(lambda o, a, no: rm.reward(state, o, a, no))
    rewards = np.concatenate([np.asarray(r_fn(obs[i:i + chunk], act[i:i + chunk], nobs[i:i + chunk]))
                              for i in range(0, ds.size, chunk)]).astype(np.float32)
    meta = {**ds.metadata, "rewards": "learned from preferences (experiments.offline_preferences), standardised, "
                                      f"+ {float(state.hparams.reward_shift):g} per step"}
    return dataclasses.replace(ds, rewards=rewards, metadata=meta)


def standardise_rewards(ds: datasets.OfflineDataset, shift: float = 0.0) -> datasets.OfflineDataset:
    """The dataset with its rewards replaced by (r - mean) / std + shift, the scale `relabel` gives the
    learned reward."""
    r = np.asarray(ds.rewards, np.float64)
    std = r.std()
    if not np.isfinite(std) or std < 1e-8:
        raise ValueError(f"the dataset's rewards have std {std}; they cannot be standardised "
                         "(--standardise-true-reward)")
    meta = {**ds.metadata, "rewards": f"true reward standardised: (r - {r.mean():.6g}) / {std:.6g} + {shift:g}"}
    return dataclasses.replace(ds, rewards=((r - r.mean()) / std + shift).astype(np.float32), metadata=meta)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="hopper", choices=envs.available())
    p.add_argument("--dataset", default="medium-replay")
    p.add_argument("--dataset-path", default=None)
    p.add_argument("--data-dir", default="data")
    p.add_argument("--backend", default="mjx")
    p.add_argument("--preferences", default=None, help="a preference file; default: synthesise --queries pairs")
    p.add_argument("--queries", type=int, default=2000)
    p.add_argument("--segment-length", type=int, default=25)
    p.add_argument("--teacher", default="oracle", choices=list(teachers_lib.TEACHERS) + ["ai", "critic"],
                   help="a B-Pref teacher; 'ai': RLAIF, the queries labelled by a reward model trained first on "
                        "--ai-labels oracle labels of --ai-dataset; 'critic': RLAIF from the expert SAC agent's "
                        "critic (--critic-path)")
    p.add_argument("--critic-path", default=None,
                   help="with --teacher critic: the SAC agent file (experiments.collect writes "
                        "<env>-expert-sac.msgpack beside the datasets); default: that file in the dataset's folder")
    p.add_argument("--critic-score", default=None, choices=teachers_lib.CRITIC_SCORES,
                   help="with --teacher critic: score a segment by the reward the critic implies, "
                        "sum Q(s,a) - gamma V(s') (default), or by the advantage of its actions, sum Q(s,a) - V(s)")
    p.add_argument("--ai-labels", type=int, default=10_000, help="oracle-labelled pairs the AI labeller is trained on")
    p.add_argument("--ai-dataset", default=None,
                   help="the dataset (name in --data-dir) the AI labeller's oracle labels come from; default: the "
                        "dataset whose queries it labels")
    p.add_argument("--ai-dataset-path", default=None, help="a dataset file for the AI labeller instead of --ai-dataset")
    p.add_argument("--heldout-queries", type=int, default=1000,
                   help="fresh segment pairs of the dataset, labelled by the oracle, on which the reward model's "
                        "accuracy is reported (and, with --teacher ai, as many of the labeller's source)")
    p.add_argument("--reward-updates", type=int, default=3000)
    p.add_argument("--reward-batch", type=int, default=128)
    p.add_argument("--reward-val-fraction", type=float, default=0.1,
                   help="fraction of the labelled pairs (or rankings) held out of the reward model's training; its "
                        "parameters at the best validation checkpoint are kept (early stopping, --reward-stop-on). "
                        "0: train on all, keep the last parameters")
    p.add_argument("--reward-only", action="store_true",
                   help="stop after the reward model: write the preferences, the relabelled dataset and the reward "
                        "model's metrics (summary.json), train no offline learner")
    p.add_argument("--reward-eval-every", type=int, default=100, help="reward-model updates between validations")
    p.add_argument("--reward-stop-on", default=None, choices=STOP_RULES,
                   help="which validation checkpoint is kept: the lowest loss (default) or the highest accuracy, "
                        "ties to the latest (on halfcheetah's 200 mistake-teacher queries the loss kept update 250 "
                        "of 1,500 and lost 0.017 of held-out accuracy, the accuracy kept 960 and lost 0.004: "
                        "benchmark notes, forty-seventh session)")
    p.add_argument("--algo", default="iql", choices=("cql", "iql"))
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--eval-every", type=int, default=100_000)
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--log-dir", default=None)
    p.add_argument("--resume", action="store_true",
                   help="continue the offline learners of the run in --log-dir from their checkpoints; the reward "
                        "model is trained again from the same seed, and every flag of this command must match the "
                        "run's (<log-dir>/run_settings.json)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--standardise-true-reward", action="store_true",
                   help="train the true-reward baseline on (r - mean) / std of the dataset's rewards, the scale "
                        "the learned reward has (plus the same --reward-shift)")
    p.add_argument("--reward-shift", type=float, default=None,
                   help="constant added per step to the standardised learned reward; default +3 on tasks that "
                        "end only on failure (envs.registry.ENDS_ON_FAILURE), 0 elsewhere")
    args, extra = p.parse_known_args(argv)
    if not 0.0 <= args.reward_val_fraction < 1.0:
        p.error(f"--reward-val-fraction must be in [0, 1), got {args.reward_val_fraction}")
    if args.resume and args.reward_only:
        p.error("--resume continues the offline learners, and --reward-only trains none: drop one of the two")
    if args.reward_stop_on is not None and args.reward_val_fraction == 0.0:
        p.error("--reward-stop-on chooses a validation checkpoint, and --reward-val-fraction 0 holds out no "
                "validation pairs (the last parameters are kept): drop one of the two")
    args.reward_stop_on = args.reward_stop_on or "loss"
    if args.teacher != "ai" and (args.ai_dataset or args.ai_dataset_path):
        p.error("--ai-dataset and --ai-dataset-path need --teacher ai")
    if args.teacher != "critic" and (args.critic_path or args.critic_score):
        p.error("--critic-path and --critic-score need --teacher critic")
    if args.teacher in ("ai", "critic") and args.preferences:
        p.error(f"--teacher {args.teacher} labels synthesised queries; a --preferences file is already labelled")
    driver.check_flags(p, args, at_least={name: 1 for name in (
        "queries", "heldout_queries", "segment_length", "reward_updates", "reward_batch", "reward_eval_every",
        "ai_labels")})
    shift = args.reward_shift if args.reward_shift is not None else default_reward_shift(args.env)
    if not np.isfinite(shift):
        raise ValueError(f"--reward-shift must be finite, got {shift}")
    log_dir = args.log_dir or os.path.join("runs", f"offline-pref-{args.algo}-{args.env}-{args.dataset}")
    # the learners' flags are parsed (and checked) before anything is recorded or generated
    env1 = envs.make(args.env, 1, backend=args.backend)
    common = ["--env", args.env, "--backend", args.backend, "--data-dir", args.data_dir, "--algo", args.algo,
              "--steps", str(args.steps), "--seeds", str(args.seeds), "--eval-every", str(args.eval_every),
              "--seed", str(args.seed), "--hidden", *map(str, args.hidden)] + (["--no-progress"] if args.no_progress
                                                                             else []) \
        + (["--resume"] if args.resume else []) + extra
    ds_args = cql_cmd.parse(["--dataset", args.dataset] + (["--dataset-path", args.dataset_path] if args.dataset_path
                                                           else []) + common)
    # The learners' own checkpoints cannot show what this command changes (the preferences, the reward model,
    # hence the relabelled rewards under the same file name), so its flags are recorded and checked here too.
    settings = driver.command_settings(args)  # `extra` goes to the learners, whose own records check it
    if not args.resume:
        # an earlier run's offline learners would refuse a fresh one only after its preferences and relabelled
        # dataset had replaced that run's (and --reward-only would replace them without any refusal): refuse first
        for learner in ("learned-reward", "true-reward"):
            driver.refuse_earlier_run(os.path.join(log_dir, learner))
    driver.check_or_record_settings(log_dir, settings, continuing=args.resume, defaults=driver.flag_defaults(args))
    os.makedirs(log_dir, exist_ok=True)
    ds = cql_cmd.load_or_generate(ds_args, env1.spec)
    cql_cmd.check_backend(ds_args, ds)  # before the reward model trains, not in the first CQL call after it
    key = jax.random.PRNGKey(args.seed)
    ai_summary = None  # --teacher ai only
    if args.preferences:
        prefs, meta = preference_data.load(args.preferences, env1.spec.observation_size, env1.spec.action_size)
        source = args.preferences
    else:
        labeller = None
        if args.teacher == "ai":
            ai_ds = ds
            if args.ai_dataset or args.ai_dataset_path:
                ai_args = cql_cmd.parse((["--dataset-path", args.ai_dataset_path] if args.ai_dataset_path
                                         else ["--dataset", args.ai_dataset]) + common)
                ai_ds = cql_cmd.load_or_generate(ai_args, env1.spec)
                cql_cmd.check_backend(ai_args, ai_ds)
            labeller, ai_summary = train_ai_labeller(
                ai_ds, args.ai_labels, args.segment_length, args.reward_updates, args.reward_batch,
                jax.random.fold_in(key, 17), val_fraction=args.reward_val_fraction,
                eval_every=args.reward_eval_every, heldout_pairs=args.heldout_queries)
            ai_summary["source"] = args.ai_dataset_path or args.ai_dataset or args.dataset
        elif args.teacher == "critic":
            folder = os.path.dirname(args.dataset_path) if args.dataset_path else args.data_dir
            labeller, ai_summary = critic_labeller_from_file(
                args.critic_path or os.path.join(folder, f"{args.env}-expert-sac.msgpack"), env1.spec, args.env,
                args.critic_score or "reward", jax.random.fold_in(key, 23))
        # skip/equal: thresholds relative to the batch's returns
        teacher = None if labeller is not None else teachers_lib.make_teacher(args.teacher)
        prefs = synthesise_preferences(ds, args.queries, args.segment_length, teacher, key, labeller)
        if labeller is not None:
            ai_summary.update(labeller_agreement(prefs, jax.random.fold_in(key, 19)))
            what = (f"AI labeller ({ai_summary['oracle_labels']} oracle labels of {ai_summary['source']}): held-out "
                    f"accuracy on its source {ai_summary['heldout_accuracy_on_source']:.3f}" if args.teacher == "ai"
                    else f"critic labeller ({ai_summary['score']}, {ai_summary['critic']})")
            print(f"{what}; agrees with the oracle on {ai_summary['agreement']:.3f} of the {args.queries} queries "
                  f"({ai_summary['agreement_untied']:.3f} where the true returns differ)", flush=True)
            note = small_validation_note(ai_summary, "the AI labeller")  # None for the critic: no validation
            if note:
                print(note, flush=True)
        source = os.path.join(log_dir, "preferences.h5")
        preference_data.save_pairs(source, prefs, {"env": args.env, "dataset": args.dataset, "teacher": args.teacher,
                                                   "segment_length": args.segment_length})
        prefs, _ = preference_data.load(source)  # train on exactly what was written (answered pairs only)
    if int(prefs.weight.shape[0]) == 0:  # e.g. a labelling session whose every answer was "can't tell"
        raise datasets.DatasetError(f"{source}: holds no answered queries, so there is nothing to train the reward "
                                    "model on")
    train_prefs, val_prefs = split_holdout(prefs, args.reward_val_fraction, jax.random.fold_in(key, 13))
    val_rankings = None
    if not isinstance(prefs, PreferenceBatch):  # rankings of k: split whole rankings, then expand to pairs
        val_rankings = None if val_prefs is None else int(val_prefs.order.shape[0])
        train_prefs = rankings_to_pairs(train_prefs)
        val_prefs = None if val_prefs is None else rankings_to_pairs(val_prefs)
    n_pairs = int(train_prefs.label.shape[0]) + (0 if val_prefs is None else int(val_prefs.label.shape[0]))
    rm, rm_state, rm_metrics = train_reward_model(train_prefs, env1.spec.observation_size, env1.spec.action_size,
                                                  args.reward_updates, args.reward_batch, jax.random.fold_in(key, 7),
                                                  reward_shift=shift, val=val_prefs, eval_every=args.reward_eval_every,
                                                  stop_on=args.reward_stop_on)
    if val_rankings is not None:
        rm_metrics["val_rankings"] = val_rankings
    held_acc = heldout_accuracy(rm, rm_state, ds, args.heldout_queries, args.segment_length,
                                jax.random.fold_in(key, 11))
    relabelled = relabel(ds, rm, rm_state)
    corr = float(np.corrcoef(relabelled.rewards, ds.rewards)[0, 1])
    rel_path = os.path.join(log_dir, "relabelled.h5")
    datasets.save(rel_path, relabelled)
    val_text = ("" if val_prefs is None else f", validation accuracy {rm_metrics['val_accuracy']:.3f} on "
                f"{rm_metrics['val_pairs']} held-out labelled pairs"
                + ("" if val_rankings is None else f" (from {val_rankings} rankings)")
                + f" (kept the parameters of update {rm_metrics['best_update']} of {args.reward_updates}, "
                f"{'its lowest validation loss' if args.reward_stop_on == 'loss' else 'its highest validation accuracy'})")
    print(f"reward model: {n_pairs} labelled pairs from {source}, train accuracy (last 100 updates) "
          f"{rm_metrics['preference_accuracy']:.3f}{val_text}, held-out oracle accuracy {held_acc:.3f} "
          f"({args.heldout_queries} fresh pairs); correlation with the true reward {corr:.3f}", flush=True)
    note = small_validation_note(rm_metrics)
    if note:
        print(note, flush=True)
    summary = {"env": args.env, "dataset": args.dataset, "algo": None if args.reward_only else args.algo,
               "pairs": n_pairs,
               "teacher": args.teacher if not args.preferences else "file",
               "reward_model": {**rm_metrics, "heldout_accuracy": held_acc},
               "reward_correlation": corr, "reward_shift": shift, "device": jax.devices()[0].device_kind}
    if ai_summary is not None:
        summary["ai_labeller"] = ai_summary
    if args.reward_only:
        write_json(os.path.join(log_dir, "summary.json"), summary)
        return summary
    learned = cql_cmd.main(["--dataset-path", rel_path, "--log-dir", os.path.join(log_dir, "learned-reward")] + common)
    if args.standardise_true_reward:
        std_path = os.path.join(log_dir, "true-standardised.h5")
        datasets.save(std_path, standardise_rewards(ds, shift))
        true_source = ["--dataset-path", std_path]
    else:
        true_source = ["--dataset", args.dataset] + (["--dataset-path", args.dataset_path] if args.dataset_path else [])
    true = cql_cmd.main(true_source + ["--log-dir", os.path.join(log_dir, "true-reward")] + common)
    score = lambda s: (s["final"].get("normalized_score_mean", float("nan")),  # noqa: E731
                       s["final"].get("normalized_score_std", float("nan")))
    summary.update({"true_reward_baseline": "standardised" if args.standardise_true_reward else "raw",
                    "score_learned_reward": score(learned), "score_true_reward": score(true)})
    write_json(os.path.join(log_dir, "summary.json"), summary)
    (lm, ls), (tm, ts) = summary["score_learned_reward"], summary["score_true_reward"]
    print(f"{args.algo} on {args.env}-{args.dataset}: normalised score {lm:.1f} ± {ls:.1f} with the learned reward "
          f"({summary['pairs']} pairs, {summary['teacher']}) against {tm:.1f} ± {ts:.1f} with the "
          f"{'standardised ' if args.standardise_true_reward else ''}true reward. "
          "(The learned-reward run's Q(s0, π) is in the learned reward's units: do not compare it with its MC return.)")
    return summary


if __name__ == "__main__":
    main()
