"""Reward models learned from pairwise preferences (Bradley-Terry), as pure functions over pytrees.

    rm = make_reward_model(PreferenceConfig(inputs="sa"))
    state = rm.init(key, obs_dim, action_dim, PreferenceHparams())
    state, metrics = rm.update(state, pairs)          # pairs: PreferenceBatch of two Segment sets
    metrics = rm.evaluate(state, val_pairs)           # loss and accuracy without a step (validation)
    state, metrics = rm.update_rankings(state, ranks) # or: Plackett-Luce over full rankings of k
    r = rm.reward(state, obs, action, next_obs)       # normalised ensemble mean, any batch shape

The model: r_θ(s, a) (or r_θ(s), or r_θ(s, a, s')), an ensemble of M members built with `nn.vmap`
so every member is one slice of the same matmuls. A segment's return is R(σ) = Σ_t r_θ(s_t, a_t),
and P(σ_a ≻ σ_b) = σ(R(σ_a) - R(σ_b)) (Christiano et al. 2017). Each member is trained by maximum
likelihood on the same pairs with its own Poisson(1) bootstrap weights (online bagging), which
keeps the members apart for disagreement-based query selection. Labels are P(a ≻ b) targets:
1 (a preferred), 0 (b preferred), 0.5 (a tie); `weight` 0 drops a pair (a skipped query, an
invalid segment). Optional label smoothing is a traced hyperparameter.

Per-step rewards are bounded by `tanh` by default (PEBBLE's choice), and `reward` returns the
ensemble mean standardised with statistics set by `fit_normalizer` on states the learner visits,
so the RL learner sees a well-scaled reward whatever the model's scale. The standardised reward has
mean 0 on visited states; `PreferenceHparams.reward_shift` (traced) sets that constant instead,
which preferences cannot (see the field).

Query selection (`select_queries`): "uniform", "disagreement" (the standard deviation of P across
members, as PEBBLE's ensemble sampling) or "entropy" (of the ensemble-mean P). Each scores a
candidate pool larger than the number of queries and takes the top ones.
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
from rl_core.losses import bradley_terry_loss, plackett_luce_loss, ranking_to_pairs
from rl_core.networks import MLP
from rl_core.types import PreferenceBatch, RankingBatch, Segment  # noqa: F401  (re-exported)

INPUTS = ("s", "sa", "sas")
SELECTIONS = ("uniform", "disagreement", "entropy")


@struct.dataclass
class PreferenceHparams:
    lr: float = 3e-4
    weight_decay: float = 0.0
    label_smoothing: float = 0.0
    # added to the standardised reward. Bradley-Terry sees only differences of returns of equal-length
    # segments, so the reward's constant is not identified; it matters where episodes end early. A
    # positive shift makes every visited state worth staying in (hopper, walker2d: ending is failing),
    # a negative one makes ending sooner better (tasks that end on success)
    reward_shift: float = 0.0


class PreferenceConfig(NamedTuple):
    hidden_sizes: Sequence[int] = (256, 256, 256)
    ensemble_size: int = 3
    inputs: str = "sa"  # "s": r(s'); "sa": r(s, a); "sas": r(s, a, s')
    output_activation: str | None = "tanh"  # or None for an unbounded per-step reward
    layer_norm: bool = False
    bootstrap: bool = True  # per-member Poisson(1) weights on every pair


class RewardNet(nn.Module):
    hidden_sizes: Sequence[int]
    output_activation: str | None = "tanh"
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        r = MLP(self.hidden_sizes, 1, layer_norm=self.layer_norm)(x)[..., 0]
        return jnp.tanh(r) if self.output_activation == "tanh" else r


class RewardEnsemble(nn.Module):
    """M reward networks in one batched pass; returns [M, *batch]."""

    hidden_sizes: Sequence[int]
    ensemble_size: int = 3
    output_activation: str | None = "tanh"
    layer_norm: bool = False

    @nn.compact
    def __call__(self, x):
        ens = nn.vmap(RewardNet, variable_axes={"params": 0}, split_rngs={"params": True}, in_axes=None,
                      out_axes=0, axis_size=self.ensemble_size)
        return ens(self.hidden_sizes, self.output_activation, self.layer_norm)(x)


@struct.dataclass
class PreferenceState:
    params: dict
    opt: optax.OptState
    hparams: PreferenceHparams
    key: jax.Array
    step: jax.Array
    reward_mean: jax.Array  # [] normalisation of the ensemble-mean per-step reward
    reward_std: jax.Array  # []
    obs_dim: int = struct.field(pytree_node=False)
    action_dim: int = struct.field(pytree_node=False)


class RewardModel(NamedTuple):
    init: callable
    update: callable
    evaluate: callable
    update_rankings: callable
    reward: callable
    member_rewards: callable
    segment_returns: callable
    preference_probs: callable
    fit_normalizer: callable
    config: PreferenceConfig


def validate_hparams(hp: PreferenceHparams) -> None:
    hp_lib.check_positive(hp, "lr")
    hp_lib.check_range(hp, "weight_decay", 0.0, float("inf"))
    hp_lib.check_range(hp, "label_smoothing", 0.0, 1.0)
    hp_lib.check_range(hp, "reward_shift", -1e6, 1e6)  # finite


def make_reward_model(config: PreferenceConfig = PreferenceConfig()) -> RewardModel:
    """A Bradley-Terry reward-model ensemble as pure functions closed over the static `config`."""
    if config.inputs not in INPUTS:
        raise ValueError(f"inputs must be one of {INPUTS}, got {config.inputs!r}")
    if config.ensemble_size <= 0:
        raise ValueError(f"ensemble_size must be positive, got {config.ensemble_size}")
    if config.output_activation not in ("tanh", None):
        raise ValueError(f"output_activation must be 'tanh' or None, got {config.output_activation!r}")
    net = RewardEnsemble(tuple(config.hidden_sizes), config.ensemble_size, config.output_activation,
                         config.layer_norm)
    tx = optim.adam(weight_decay=0.0)  # AdamW with a traced decay: written into the state each step

    def features(obs, action, next_obs):
        if config.inputs == "s":
            return next_obs
        if config.inputs == "sa":
            return jnp.concatenate([obs, action], axis=-1)
        return jnp.concatenate([obs, action, next_obs], axis=-1)

    def init(key, obs_dim: int, action_dim: int, hparams: PreferenceHparams = PreferenceHparams()) -> PreferenceState:
        validate_hparams(hparams)
        k_net, key = jax.random.split(key)
        x = features(jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim)), jnp.zeros((1, obs_dim)))
        params = net.init(k_net, x)
        return PreferenceState(params=params, opt=tx.init(params), hparams=hparams, key=key,
                               step=jnp.zeros((), jnp.int32), reward_mean=jnp.zeros(()), reward_std=jnp.ones(()),
                               obs_dim=obs_dim, action_dim=action_dim)

    def member_rewards_p(params, obs, action, next_obs):
        return net.apply(params, features(obs, action, next_obs))

    def member_rewards(state: PreferenceState, obs, action, next_obs):
        """Raw per-step rewards of every member, [M, *batch]."""
        return member_rewards_p(state.params, obs, action, next_obs)

    def reward(state: PreferenceState, obs, action, next_obs):
        """The RL reward: ensemble-mean per-step reward, standardised by the fitted statistics, plus
        `hparams.reward_shift`."""
        r = member_rewards(state, obs, action, next_obs).mean(0)
        return (r - state.reward_mean) / state.reward_std + state.hparams.reward_shift

    def returns_p(params, seg: Segment):
        return member_rewards_p(params, seg.obs, seg.action, seg.next_obs).sum(-1)  # [M, ...]

    def segment_returns(state: PreferenceState, seg: Segment):
        """Learned segment returns R(σ) of every member, [M, ...]."""
        return returns_p(state.params, seg)

    def preference_probs(state: PreferenceState, a: Segment, b: Segment):
        """P_m(a ≻ b) for every member m, [M, ...]."""
        return jax.nn.sigmoid(segment_returns(state, a) - segment_returns(state, b))

    def _step(state: PreferenceState, loss_fn):
        key, k_boot = jax.random.split(state.key)

        def total(params):
            per_member, acc = loss_fn(params, k_boot)
            return per_member.sum(), (per_member, acc)

        (_, (per_member, acc)), grads = jax.value_and_grad(total, has_aux=True)(state.params)
        opt = state.opt._replace(hyperparams={**state.opt.hyperparams,
                                              "weight_decay": jnp.asarray(state.hparams.weight_decay, jnp.float32)})
        params, opt = optim.apply_updates(tx, grads, opt, state.params, state.hparams.lr)
        metrics = {"preference_loss": per_member.mean(), "preference_accuracy": acc}
        return state.replace(params=params, opt=opt, key=key, step=state.step + 1), metrics

    def _weights(key, base):
        """[M, B] per-member pair weights: the batch's own weights times Poisson(1) bootstrap counts."""
        if not config.bootstrap:
            return jnp.broadcast_to(base, (config.ensemble_size,) + base.shape)
        counts = jax.random.poisson(key, 1.0, (config.ensemble_size,) + base.shape).astype(jnp.float32)
        return counts * base

    def _label_accuracy(ra, rb, batch: PreferenceBatch):
        """How often the ensemble-mean returns ([M, B] each) order a pair as its label does; ties and
        zero-weight pairs left out."""
        decided = jnp.logical_and(batch.weight > 0, batch.label != 0.5)
        pred = (ra.mean(0) > rb.mean(0)) == (batch.label > 0.5)
        return jnp.sum(pred * decided) / jnp.maximum(decided.sum(), 1)

    def update(state: PreferenceState, batch: PreferenceBatch):
        """One gradient step of the Bradley-Terry NLL on `batch` (every member)."""
        def loss_fn(params, k_boot):
            ra, rb = returns_p(params, batch.a), returns_p(params, batch.b)  # [M, B]
            nll = bradley_terry_loss(ra, rb, batch.label[None], state.hparams.label_smoothing)
            w = _weights(k_boot, batch.weight)
            per_member = (w * nll).sum(-1) / jnp.maximum(w.sum(-1), 1.0)
            return per_member, _label_accuracy(ra, rb, batch)
        return _step(state, loss_fn)

    def evaluate(state: PreferenceState, batch: PreferenceBatch):
        """The Bradley-Terry NLL (members' mean, weighted by `batch.weight`, no bootstrap and no label
        smoothing) and the ensemble-mean accuracy on decided pairs, without a gradient step: the
        validation metrics of pairs held out of training."""
        ra, rb = segment_returns(state, batch.a), segment_returns(state, batch.b)  # [M, B]
        nll = bradley_terry_loss(ra, rb, batch.label[None], 0.0).mean(0)
        w = batch.weight
        return {"preference_loss": jnp.sum(w * nll) / jnp.maximum(w.sum(), 1e-8),
                "preference_accuracy": _label_accuracy(ra, rb, batch)}

    def update_rankings(state: PreferenceState, batch: RankingBatch):
        """One gradient step of the Plackett-Luce NLL over full rankings of k segments."""
        def loss_fn(params, k_boot):
            r = returns_p(params, batch.segments)  # [M, B, k]
            ordered = jnp.take_along_axis(r, jnp.broadcast_to(batch.order[None], r.shape), axis=-1)
            nll = plackett_luce_loss(ordered)  # [M, B]
            w = _weights(k_boot, batch.weight)
            per_member = (w * nll).sum(-1) / jnp.maximum(w.sum(-1), 1.0)
            top = jnp.argmax(r.mean(0), axis=-1) == batch.order[:, 0]
            acc = jnp.sum(top * (batch.weight > 0)) / jnp.maximum((batch.weight > 0).sum(), 1)
            return per_member, acc
        return _step(state, loss_fn)

    def fit_normalizer(state: PreferenceState, obs, action, next_obs):
        """Set the reward standardisation from a batch of visited transitions (any batch shape)."""
        r = member_rewards(state, obs, action, next_obs).mean(0)
        return state.replace(reward_mean=r.mean(), reward_std=jnp.maximum(r.std(), 1e-6))

    return RewardModel(init=init, update=update, evaluate=evaluate, update_rankings=update_rankings, reward=reward,
                       member_rewards=member_rewards, segment_returns=segment_returns,
                       preference_probs=preference_probs, fit_normalizer=fit_normalizer, config=config)


def true_order_accuracy(model: RewardModel, state: PreferenceState, a: Segment, b: Segment,
                        mask: jax.Array | None = None) -> jax.Array:
    """How often the ensemble-mean predicted segment return orders a pair as the hidden true rewards
    (`a.reward`, `b.reward`, summed) do: the oracle teacher's accuracy. Pairs whose true returns are
    equal, and pairs where `mask` is 0, are left out."""
    ra, rb = model.segment_returns(state, a).mean(0), model.segment_returns(state, b).mean(0)
    ta, tb = a.reward.sum(-1), b.reward.sum(-1)
    decided = ta != tb if mask is None else jnp.logical_and(mask > 0, ta != tb)
    return jnp.sum(((ra > rb) == (ta > tb)) * decided) / jnp.maximum(decided.sum(), 1)


def rankings_to_pairs(batch: RankingBatch) -> PreferenceBatch:
    """Expand each ranking of k segments into its k(k-1)/2 pairs (winner as `a`, label 1)."""
    k = batch.order.shape[-1]
    w_pos, l_pos = ranking_to_pairs(k)
    winners, losers = batch.order[:, w_pos], batch.order[:, l_pos]  # [B, P] segment indices

    def pick(x, idx):  # x [B, k, ...], idx [B, P] -> [B * P, ...]
        out = jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1)
        return out.reshape((-1,) + x.shape[2:])
    a = jax.tree.map(lambda x: pick(x, winners), batch.segments)
    b = jax.tree.map(lambda x: pick(x, losers), batch.segments)
    n = winners.size
    weight = jnp.repeat(batch.weight, w_pos.shape[0])
    return PreferenceBatch(a=a, b=b, label=jnp.ones((n,)), weight=weight)


def query_scores(model: RewardModel, state: PreferenceState, key: jax.Array, candidates: PreferenceBatch,
                 method="disagreement") -> jax.Array:
    """Scores [n] of candidate pairs, higher = more worth asking (see `select_queries`). `method` is a
    name of SELECTIONS, or an int array indexing SELECTIONS (traced, so runs vmapped over it select
    differently in one program; every method's score is then computed and one is taken, with the
    same values as the named method gives)."""
    n = candidates.label.shape[0]
    u = jax.random.uniform(key, (n,))  # uniform's score, and the others' random tie-break
    named = isinstance(method, str)
    if named and method not in SELECTIONS:
        raise ValueError(f"query selection must be one of {SELECTIONS}, got {method!r}")
    if named and method == "uniform":
        return u
    p = model.preference_probs(state, candidates.a, candidates.b)  # [M, n]
    pm = jnp.clip(p.mean(0), 1e-6, 1 - 1e-6)
    scores = {"uniform": u, "disagreement": p.std(0) + 1e-6 * u,
              "entropy": -(pm * jnp.log(pm) + (1 - pm) * jnp.log(1 - pm)) + 1e-6 * u}
    if named:
        return scores[method]
    return jnp.stack([scores[m] for m in SELECTIONS])[jnp.asarray(method, jnp.int32)]


def select_queries(model: RewardModel, state: PreferenceState, key: jax.Array, candidates: PreferenceBatch,
                   num_queries: int, method="disagreement") -> jax.Array:
    """Indices [num_queries] of the candidate pairs to ask about, best first.

    "uniform": a random subset; "disagreement": largest std over members of P_m(a ≻ b);
    "entropy": largest binary entropy of the ensemble-mean P(a ≻ b). Candidates with weight 0
    (invalid segments) are ranked last.
    """
    n = candidates.label.shape[0]
    if num_queries > n:
        raise ValueError(f"num_queries ({num_queries}) exceeds the candidate pool ({n})")
    score = query_scores(model, state, key, candidates, method)
    score = jnp.where(candidates.weight > 0, score, -jnp.inf)
    return jax.lax.top_k(score, num_queries)[1]


def select_rankings(model: RewardModel, state: PreferenceState, key: jax.Array, candidates: RankingBatch,
                    num_queries: int, method="disagreement") -> jax.Array:
    """Indices [num_queries] of candidate ranking queries (groups of k), by the mean score of their
    k(k-1)/2 pairs under `method`."""
    g, k = candidates.order.shape
    if num_queries > g:
        raise ValueError(f"num_queries ({num_queries}) exceeds the candidate pool ({g})")
    pairs = rankings_to_pairs(candidates.replace(order=jnp.broadcast_to(jnp.arange(k), (g, k))))
    score = query_scores(model, state, key, pairs, method).reshape(g, -1).mean(1)
    score = jnp.where(candidates.weight > 0, score, -jnp.inf)
    return jax.lax.top_k(score, num_queries)[1]


def take(batch, idx):
    """Rows `idx` of every leaf of a batch pytree."""
    return jax.tree.map(lambda x: x[idx], batch)
