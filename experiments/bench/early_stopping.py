"""Does early stopping on a small validation split keep a worse reward model? Stopping rules compared.

    python -m experiments.bench.early_stopping --env halfcheetah --data-dir data --dataset medium-replay \\
        --teachers oracle mistake --train-pairs 180 --val-sizes 20 50 100 500 --splits 6 --updates 1200

`experiments.offline_preferences` holds out `--reward-val-fraction` (0.1) of its labelled pairs and keeps
the reward model's parameters of the lowest validation loss. With 200 queries that is 20 pairs, and on
halfcheetah (benchmark notes, forty-third to forty-fifth sessions) it kept update 100 of 3,000 for the
mistake teacher's labels, whose CQL scores fell clearly below the oracle's, while training the same
labels to the end recovered most of the gap. This benchmark asks why, without CQL: for each split (a
seed: fresh training, validation and held-out pairs), one Bradley-Terry ensemble (the command's model)
trains on `--train-pairs` teacher-labelled pairs, and every `--eval-every` updates it records
  - its validation loss on nested validation sets of each `--val-sizes` size, once with the teacher's
    labels (what the command stops on) and once with the oracle's labels of the same pairs (a clean
    validation set, which no real run has);
    and its accuracy on the same validation sets (both labellings);
  - its accuracy on `--heldout` fresh oracle-labelled pairs (as the command's held-out accuracy).
A stopping rule is a choice of checkpoint along that one training run: the last update, the lowest
teacher-labelled or oracle-labelled validation loss at each size, the highest validation accuracy at
each size (a small split's accuracy moves in steps of 1/m, so checkpoints tie: one rule keeps the
latest of the tied ones, another the first), and the best held-out accuracy (an upper bound no rule
can know). The validation pairs are extra labels here: the training set is the same
for every rule, so the rules differ only in the checkpoint they keep (a run with `--reward-val-fraction
0` would also train on the 20 pairs the command holds out; that is not measured). Splits are vmapped
in one compiled program per teacher. Results go to `<out>/early_stopping.json`.
"""
from __future__ import annotations

import argparse
import os

import jax
import jax.numpy as jnp
import numpy as np

import envs
from agents.preference import PreferenceConfig, PreferenceHparams, make_reward_model, true_order_accuracy
from envs import teachers as teachers_lib
from experiments.offline_preferences import critic_labeller_from_file, fit_with_checkpoints, synthesise_preferences
from rl_core import datasets
from rl_core.logging import write_json
from rl_core.types import PreferenceBatch


def split_pairs(ds, teacher_name: str, labeller, train_pairs: int, val_pairs: int, heldout: int, length: int, key):
    """(train, val_teacher, val_oracle, held) of one split: teacher-labelled training and validation pairs,
    the validation pairs again with the oracle's labels, and fresh oracle-labelled held-out pairs."""
    k_train, k_val, k_held, k_oracle = jax.random.split(key, 4)
    teacher = None if labeller is not None else teachers_lib.make_teacher(teacher_name)
    train = synthesise_preferences(ds, train_pairs, length, teacher, k_train, labeller)
    val = synthesise_preferences(ds, val_pairs, length, teacher, k_val, labeller)
    oracle_label, _ = teachers_lib.teacher_label(k_oracle, teachers_lib.TeacherParams(), val.a.reward, val.b.reward)
    clean = PreferenceBatch(a=val.a, b=val.b, label=oracle_label, weight=jnp.ones_like(val.weight))
    held = synthesise_preferences(ds, heldout, length, teachers_lib.TeacherParams(), k_held)
    return train, val, clean, held


def make_trace(rm, obs_dim: int, action_dim: int, updates: int, batch: int, eval_every: int, val_sizes):
    """`trace(key, train, val_teacher, val_oracle, held) -> (teacher_losses [C, V], oracle_losses [C, V],
    heldout_accuracy [C], teacher_accuracy [C, V], oracle_accuracy [C, V])` at each of the
    C = updates / eval_every checkpoints, for one split (the last two: accuracy on each validation prefix)."""
    chunks = updates // eval_every

    def trace(key, train, val_teacher, val_oracle, held):
        k_init, k_steps = jax.random.split(key)
        state = rm.init(k_init, obs_dim, action_dim, PreferenceHparams(reward_shift=0.0))

        def metrics(s, val):  # the command's validation loss (weighted by the answered pairs) and accuracy, per prefix
            ev = [rm.evaluate(s, jax.tree.map(lambda x: x[:m], val)) for m in val_sizes]
            return (jnp.stack([e["preference_loss"] for e in ev]), jnp.stack([e["preference_accuracy"] for e in ev]))

        def probe(s, aux):
            (tl, ta), (ol, oa) = metrics(s, val_teacher), metrics(s, val_oracle)
            return aux, (tl, ol, true_order_accuracy(rm, s, held.a, held.b), ta, oa)

        # the command's own training loop (`train_reward_model`'s), probed at every checkpoint
        keys = jax.random.split(k_steps, chunks * eval_every)
        return fit_with_checkpoints(rm, state, train, keys, batch, eval_every, probe, ())[3]
    return trace


def summarise(teacher_losses, oracle_losses, accuracy, val_sizes, eval_every: int, teacher_accuracy=None,
              oracle_accuracy=None) -> dict:
    """Per stopping rule: the kept update and the held-out accuracy there, per split, and their means.
    Losses and validation accuracies are [splits, checkpoints, validation sizes]; `accuracy` (held out)
    is [splits, checkpoints]. The accuracy rules come only with the validation accuracies."""
    s, c = accuracy.shape
    rules = {"last update": np.full(s, c - 1), "best held-out accuracy (upper bound)": accuracy.argmax(1)}
    for j, m in enumerate(val_sizes):
        rules[f"lowest validation loss, {m} teacher-labelled pairs"] = teacher_losses[:, :, j].argmin(1)
        rules[f"lowest validation loss, {m} oracle-labelled pairs"] = oracle_losses[:, :, j].argmin(1)
        for labels, acc in (("teacher", teacher_accuracy), ("oracle", oracle_accuracy)):
            if acc is not None:
                a = np.asarray(acc)[:, :, j]
                rules[f"highest validation accuracy, {m} {labels}-labelled pairs (latest of ties)"] = \
                    c - 1 - a[:, ::-1].argmax(1)
                rules[f"highest validation accuracy, {m} {labels}-labelled pairs (first of ties)"] = a.argmax(1)
    last = accuracy[:, -1]
    out = {}
    for name, idx in rules.items():
        acc = accuracy[np.arange(s), idx]
        out[name] = {"kept_update": ((idx + 1) * eval_every).tolist(), "heldout_accuracy": acc.tolist(),
                     "mean_accuracy": float(acc.mean()), "std_accuracy": float(acc.std()),
                     "mean_gain_over_last": float((acc - last).mean()),
                     "splits_better_than_last": int((acc > last).sum()),
                     "splits_worse_than_last": int((acc < last).sum())}
    return out


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="halfcheetah", choices=envs.available())
    p.add_argument("--backend", default="positional")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--dataset", default="medium-replay")
    p.add_argument("--teachers", nargs="+", default=["oracle", "mistake"],
                   help="B-Pref teachers (envs.teachers), or 'critic' (the expert agent beside the datasets)")
    p.add_argument("--train-pairs", type=int, default=180, help="the command's 200 queries less its 10%% split")
    p.add_argument("--val-sizes", type=int, nargs="+", default=[20, 50, 100, 500])
    p.add_argument("--heldout", type=int, default=2000)
    p.add_argument("--splits", type=int, default=6)
    p.add_argument("--updates", type=int, default=1200)
    p.add_argument("--eval-every", type=int, default=50)
    p.add_argument("--batch", type=int, default=128, help="as --reward-batch")
    p.add_argument("--hidden", type=int, nargs="+", default=[256, 256, 256], help="as the command's reward model")
    p.add_argument("--segment-length", type=int, default=25)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/bench_early_stopping")
    args = p.parse_args(argv)
    for name in ("train_pairs", "heldout", "splits", "updates", "eval_every", "batch", "segment_length"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if min(args.val_sizes) < 1:
        p.error(f"--val-sizes must be at least 1, got {args.val_sizes}")
    if args.updates % args.eval_every:
        p.error(f"--updates {args.updates} must be a multiple of --eval-every {args.eval_every}")
    unknown = sorted(set(args.teachers) - set(teachers_lib.TEACHERS) - {"critic"})
    if unknown:
        p.error(f"unknown teachers {unknown}; choose from {sorted(teachers_lib.TEACHERS) + ['critic']}")
    val_sizes = tuple(sorted(set(args.val_sizes)))
    spec = envs.make(args.env, 1, backend=args.backend).spec
    ds = datasets.load(os.path.join(args.data_dir, f"{args.env}-{args.dataset}.h5"), spec)
    rm = make_reward_model(PreferenceConfig(hidden_sizes=tuple(args.hidden)))
    trace = jax.jit(jax.vmap(make_trace(rm, spec.observation_size, spec.action_size, args.updates, args.batch,
                                        args.eval_every, val_sizes)))
    result = {"env": args.env, "dataset": args.dataset, "train_pairs": args.train_pairs, "val_sizes": list(val_sizes),
              "heldout": args.heldout, "splits": args.splits, "updates": args.updates, "eval_every": args.eval_every,
              "hidden": args.hidden, "batch": args.batch, "device": jax.devices()[0].device_kind, "teachers": {}}
    for name in args.teachers:
        labeller = None
        if name == "critic":
            labeller, _ = critic_labeller_from_file(os.path.join(args.data_dir, f"{args.env}-expert-sac.msgpack"),
                                                    spec, args.env, "reward", jax.random.PRNGKey(args.seed + 23))
        splits = [split_pairs(ds, name, labeller, args.train_pairs, val_sizes[-1], args.heldout, args.segment_length,
                              jax.random.PRNGKey(1000 * args.seed + s)) for s in range(args.splits)]
        batched = jax.tree.map(lambda *x: jnp.stack(x), *splits)
        keys = jnp.stack([jax.random.PRNGKey(args.seed * 1000 + 500 + s) for s in range(args.splits)])
        teacher_losses, oracle_losses, accuracy, teacher_acc, oracle_acc = (
            np.asarray(x, np.float64) for x in trace(keys, *batched))
        train_agreement = float(np.mean([np.mean(np.asarray(t.label) == np.asarray(
            teachers_lib.teacher_label(jax.random.PRNGKey(0), teachers_lib.TeacherParams(), t.a.reward,
                                       t.b.reward)[0])) for t, *_ in splits]))
        rules = summarise(teacher_losses, oracle_losses, accuracy, val_sizes, args.eval_every, teacher_acc, oracle_acc)
        result["teachers"][name] = {"train_label_agreement_with_oracle": train_agreement, "rules": rules,
                                    "heldout_accuracy_curve_mean": accuracy.mean(0).tolist()}
        print(f"{name}: training labels agree with the oracle on {train_agreement:.3f}; held-out accuracy by "
              f"checkpoint (mean of {args.splits} splits, every {args.eval_every} updates): "
              + ", ".join(f"{a:.3f}" for a in accuracy.mean(0)), flush=True)
        for rule, r in rules.items():
            print(f"  {rule}: kept update {np.mean(r['kept_update']):.0f} (per split {r['kept_update']}), "
                  f"held-out accuracy {r['mean_accuracy']:.3f} ± {r['std_accuracy']:.3f} "
                  f"({r['mean_gain_over_last']:+.3f} against the last update; better on "
                  f"{r['splits_better_than_last']}, worse on {r['splits_worse_than_last']} of {args.splits})",
                  flush=True)
    write_json(os.path.join(args.out, "early_stopping.json"), result)
    return result


if __name__ == "__main__":
    main()
