"""A success classifier over observations, as pure functions: the learned reward of goal-example RL.

    clf = make_goal_classifier(ClassifierConfig())
    state = clf.init(key, obs_dim, ClassifierHparams())
    state, metrics = clf.update(state, positives, negatives)   # any pool sizes; batches are 50/50
    r = clf.reward(state, obs)                                 # log D(s) (VICE) or the logit

Loss: binary cross-entropy over batches that are always half positives (success examples) and
half negatives (policy or initial states), whatever the sizes of the two pools; each half is
sampled uniformly with replacement from its own pool (`balanced_batch`). Regularisers, each with
a traced weight so sweeps vmap, each off at weight 0: weight decay (AdamW), mixup (α), label
smoothing (ε), a gradient penalty λ E‖∇ₓ logit‖² on the mixed batch, and dropout (rate; static,
since it changes the network). `balanced=False` draws the batch from the union of the two pools
instead, so the share of positives follows the pool sizes (200 success examples against every
state the policy has visited, in the compiled loop): the ablation the goal-classifier experiment
reports.

The training modes (naive, adversarial, VICE-RAQ) live in the compiled SAC loop of
`experiments/goal_classifier.py`, which calls this module's `update` and `reward`.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from rl_core import hparams as hp_lib
from rl_core import optim
from rl_core.losses import mixup, sigmoid_bce, smooth_labels


@struct.dataclass
class ClassifierHparams:
    # Weight decay, mixup and label smoothing are on by default. The gradient penalty is off: it
    # acts on d logit / d obs, so its strength depends on the observation scale, and at 1e-3 it
    # flattened the classifier on both goal tasks (distances of a few cm), which lowered true
    # success on reacher (0.08 against 0.14 at 0, one seed on the CPU) and on point_mass
    # (experiments/bench/NOTES.md, 2026-12-14, fifth session). Sweep it with `goal_compare --sweep`.
    lr: float = 3e-4
    weight_decay: float = 1e-3
    mixup_alpha: float = 0.2
    label_smoothing: float = 0.05
    grad_penalty: float = 0.0


class ClassifierConfig(NamedTuple):
    hidden_sizes: Sequence[int] = (256, 256)
    batch_size: int = 256  # half positives, half negatives
    dropout: float = 0.0
    balanced: bool = True
    reward: str = "log_d"  # "log_d": log σ(logit) (VICE); "logit": the logit itself


class ClassifierNet(nn.Module):
    hidden_sizes: Sequence[int]
    dropout: float = 0.0

    @nn.compact
    def __call__(self, obs, train: bool = False):
        x = obs
        for size in self.hidden_sizes:
            x = nn.relu(nn.Dense(size)(x))
            if self.dropout > 0:
                x = nn.Dropout(self.dropout, deterministic=not train)(x)
        return nn.Dense(1)(x)[..., 0]


@struct.dataclass
class ClassifierState:
    params: dict
    opt: optax.OptState
    hparams: ClassifierHparams
    key: jax.Array
    step: jax.Array
    obs_dim: int = struct.field(pytree_node=False)


class GoalClassifier(NamedTuple):
    init: callable
    update: callable
    reward: callable
    logits: callable


def balanced_batch(key, positives: jax.Array, negatives: jax.Array, batch_size: int, balanced: bool = True,
                   num_positives: jax.Array | None = None, num_negatives: jax.Array | None = None,
                   negative_pool_size: jax.Array | None = None):
    """A batch of observations and 0/1 labels: exactly batch_size/2 of each class when balanced.

    Pools may be fixed-size arrays of which only the first `num_positives` / `num_negatives` rows
    are valid (pools that grow inside a compiled loop). Unbalanced, each item is a positive with
    probability n_pos / (n_pos + n_neg_pool), so labels follow the pool sizes, as a uniform draw
    from the union of the two pools would. `negative_pool_size` is the size of the pool that
    `negatives` is itself a uniform sample of (the compiled loop hands over a batch-sized sample of
    every visited state); by default it is the valid rows of `negatives`. `balanced` may be a traced
    boolean: the batch is then the one that value would draw (from the same key).
    """
    if not isinstance(balanced, bool):  # traced (runs of one program that differ in it): both batches, one kept
        xb, yb = balanced_batch(key, positives, negatives, batch_size, True, num_positives, num_negatives,
                                negative_pool_size)
        xu, yu = balanced_batch(key, positives, negatives, batch_size, False, num_positives, num_negatives,
                                negative_pool_size)
        return jnp.where(balanced, xb, xu), jnp.where(balanced, yb, yu)
    k_pos, k_neg, k_all = jax.random.split(key, 3)
    n_pos = positives.shape[0] if num_positives is None else jnp.maximum(num_positives, 1)
    n_neg = negatives.shape[0] if num_negatives is None else jnp.maximum(num_negatives, 1)
    if balanced:
        half = batch_size // 2
        pos = positives[jax.random.randint(k_pos, (half,), 0, n_pos)]
        neg = negatives[jax.random.randint(k_neg, (batch_size - half,), 0, n_neg)]
        return jnp.concatenate([pos, neg]), jnp.concatenate([jnp.ones(half), jnp.zeros(batch_size - half)])
    n_pool = n_neg if negative_pool_size is None else jnp.maximum(negative_pool_size, 1)
    p_pos = jnp.asarray(n_pos, jnp.float32) / (jnp.asarray(n_pos, jnp.float32) + jnp.asarray(n_pool, jnp.float32))
    is_pos = jax.random.uniform(k_all, (batch_size,)) < p_pos
    pos = positives[jax.random.randint(k_pos, (batch_size,), 0, n_pos)]
    neg = negatives[jax.random.randint(k_neg, (batch_size,), 0, n_neg)]
    return jnp.where(is_pos[:, None], pos, neg), is_pos.astype(jnp.float32)


def check_examples(examples, obs_dim: int, name: str = "success_examples") -> None:
    """Host-side check of a pool of observations; raises ValueError naming the problem."""
    shape = getattr(examples, "shape", None)
    if shape is None or len(shape) != 2:
        raise ValueError(f"{name} must be an array [num_examples, obs_dim], got shape {shape}")
    if shape[0] == 0:
        raise ValueError(f"{name} is empty: the classifier needs at least one example")
    if shape[1] != obs_dim:
        raise ValueError(f"{name} have observation size {shape[1]} but the environment observes {obs_dim}")
    if not isinstance(examples, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(examples))):
        raise ValueError(f"{name} contain NaN or inf")


def make_goal_classifier(config: ClassifierConfig = ClassifierConfig()) -> GoalClassifier:
    """The success classifier as pure init / update / reward functions."""
    if config.reward not in ("log_d", "logit"):
        raise ValueError(f"reward must be 'log_d' or 'logit', got {config.reward!r}")
    if config.batch_size < 2:
        raise ValueError(f"batch_size must be at least 2 (one of each class), got {config.batch_size}")
    if not 0.0 <= config.dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {config.dropout}")
    net = ClassifierNet(tuple(config.hidden_sizes), config.dropout)

    def tx(hp):
        return optim.adam(weight_decay=hp.weight_decay)

    def init(key, obs_dim: int, hparams: ClassifierHparams = ClassifierHparams()) -> ClassifierState:
        hp_lib.check_positive(hparams, "lr")
        for f in ("weight_decay", "mixup_alpha", "grad_penalty"):
            hp_lib.check_range(hparams, f, 0.0, float("inf"))
        hp_lib.check_range(hparams, "label_smoothing", 0.0, 1.0)
        k, key = jax.random.split(key)
        params = net.init(k, jnp.zeros((1, obs_dim)))
        hp = hp_lib.as_traced(hparams)
        return ClassifierState(params, tx(hp).init(params), hp, key, jnp.zeros((), jnp.int32), obs_dim)

    def loss_fn(params, state, x, y, k_drop):
        hp = state.hparams
        logit_fn = lambda xi: net.apply(params, xi[None], train=True, rngs={"dropout": k_drop})[0]
        logits = net.apply(params, x, train=True, rngs={"dropout": k_drop})
        bce = jnp.mean(sigmoid_bce(logits, smooth_labels(y, hp.label_smoothing)))
        grads = jax.vmap(jax.grad(logit_fn))(x)
        gp = jnp.mean(jnp.sum(grads**2, axis=-1))
        return bce + hp.grad_penalty * gp, {"bce": bce, "grad_penalty": gp, "logits": logits}

    def update(state: ClassifierState, positives: jax.Array, negatives: jax.Array,
               num_positives: jax.Array | None = None, num_negatives: jax.Array | None = None,
               negative_pool_size: jax.Array | None = None, balanced: jax.Array | None = None):
        """One step on a (balanced) batch drawn from the two pools (optionally only their first rows;
        `negative_pool_size`: see `balanced_batch`, used only when unbalanced). `balanced`, a traced
        boolean, overrides `config.balanced` (runs of one program that differ in it)."""
        key, k_batch, k_mix, k_drop = jax.random.split(state.key, 4)
        x, y = balanced_batch(k_batch, positives, negatives, config.batch_size,
                              config.balanced if balanced is None else balanced,
                              num_positives, num_negatives, negative_pool_size)
        xm, ym = mixup(k_mix, x, y, state.hparams.mixup_alpha)
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state, xm, ym, k_drop)
        t = tx(state.hparams)
        opt = state.opt._replace(hyperparams={**state.opt.hyperparams, "weight_decay": state.hparams.weight_decay})
        params, opt = optim.apply_updates(t, grads, opt, state.params, state.hparams.lr)
        clean = net.apply(params, x)
        acc = jnp.mean((clean > 0) == (y > 0.5))
        metrics = {"loss": loss, "bce": aux["bce"], "grad_penalty": aux["grad_penalty"], "batch_accuracy": acc,
                   "positive_fraction": y.mean()}
        return state.replace(params=params, opt=opt, key=key, step=state.step + 1), metrics

    def logits(state: ClassifierState, obs: jax.Array) -> jax.Array:
        return net.apply(state.params, obs)

    def reward(state: ClassifierState, obs: jax.Array) -> jax.Array:
        """log D(s) = log σ(logit) (VICE's choice, ≤ 0) or the raw logit."""
        z = logits(state, obs)
        return jax.nn.log_sigmoid(z) if config.reward == "log_d" else z

    return GoalClassifier(init=init, update=update, reward=reward, logits=logits)
