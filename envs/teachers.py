"""Who answers preference queries: synthetic B-Pref teachers, rankings, and AI labellers (RLAIF).

A synthetic teacher is a pure JAX function of the hidden true per-step rewards of two segments,
    label, answered = teacher_label(key, params, rewards_a [B, H], rewards_b [B, H]),
with `label` the P(a ≻ b) target in {0, 0.5, 1} and `answered` False where the teacher skipped.
`TeacherParams` is a pytree of traced values, so teacher ablations vmap. It follows B-Pref (Lee et
al. 2021) in this order:
1. myopic: returns are Σ_t γ^(H-1-t) r_t, so late steps weigh more (γ = 1: not myopic);
2. skip: no answer when both segments' (discounted) returns are below `skip_threshold`;
3. equal: a tie (0.5) when |R_a - R_b| < `equal_threshold` (every teacher ties exactly equal returns);
4. Boltzmann-rational: P(a ≻ b) = σ(β (R_a - R_b)), sampled; β = inf is the oracle (a ≻ b iff R_a > R_b);
5. mistake: a decided label is flipped with probability ε.
The presets in `TEACHERS` are B-Pref's six. The skip and equal presets set their thresholds from the
returns of the batch being labelled (`skip_fraction`, `equal_fraction` > 0). With lo the batch's
lowest segment return and scale = mean - lo its typical return above the worst, the teacher skips
when both returns are below lo + skip_fraction * scale and ties within equal_fraction * scale.
B-Pref uses the agent's mean reward times the segment length as the scale, measured from 0, which
assumes positive rewards (on a task whose returns are all negative its skip teacher skips every
query). Where the worst segments return about 0, as early in locomotion, the two agree.
Absolute thresholds are still available: `make_teacher(name, skip_threshold=...)` or
`scaled_thresholds` (from a typical segment return), which turn the fraction off.

Rankings: `teacher_rank` orders k segments by Boltzmann-perturbed returns (Gumbel noise with scale
1/β, which samples the Plackett-Luce model), best first; β = inf is the exact sort.

AI labellers: `reward_model_labeller` labels from a learned reward model's predicted returns (for
example one trained on many oracle labels), `critic_labeller` from an expert's critic (the reward
or the advantage it implies, summed over the segment). Neither reads the hidden reward; `agreement`
measures how often they match the oracle.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class TeacherParams:
    beta: float = float("inf")  # rationality; inf = deterministic oracle
    gamma: float = 1.0  # myopic discount over the segment
    eps: float = 0.0  # mistake probability
    skip_threshold: float = -float("inf")  # skip when max(R_a, R_b) < this (when skip_fraction == 0)
    equal_threshold: float = 0.0  # tie when |R_a - R_b| < this (when equal_fraction == 0)
    skip_fraction: float = 0.0  # > 0: skip_threshold = lo + skip_fraction * (mean - lo) of the batch's returns
    equal_fraction: float = 0.0  # > 0: equal_threshold = equal_fraction * (mean - lo) of the batch's returns


TEACHERS = {
    "oracle": TeacherParams(),
    "stochastic": TeacherParams(beta=1.0),
    "myopic": TeacherParams(gamma=0.9),
    "mistake": TeacherParams(eps=0.1),
    "skip": TeacherParams(skip_fraction=0.1),  # B-Pref's 0.1, relative to the batch's returns
    "equal": TeacherParams(equal_fraction=0.1),  # likewise
}


def make_teacher(name: str, **overrides) -> TeacherParams:
    """A B-Pref preset by name, with fields overridden. An absolute `skip_threshold` or
    `equal_threshold` override turns the preset's batch-relative fraction off."""
    if name not in TEACHERS:
        raise ValueError(f"unknown teacher {name!r}; available: {', '.join(TEACHERS)}")
    unknown = set(overrides) - {f.name for f in dataclasses.fields(TeacherParams)}
    if unknown:
        raise ValueError(f"unknown teacher field(s) {sorted(unknown)}; TeacherParams has "
                         f"{[f.name for f in dataclasses.fields(TeacherParams)]}")
    for kind in ("skip", "equal"):
        if f"{kind}_threshold" in overrides:
            overrides.setdefault(f"{kind}_fraction", 0.0)
    for field in ("skip_fraction", "equal_fraction"):
        if field in overrides and not 0.0 <= float(overrides[field]) <= 1.0:
            raise ValueError(f"{field} must be in [0, 1], got {overrides[field]}")
    return TEACHERS[name].replace(**overrides)


def scaled_thresholds(params: TeacherParams, name: str, typical_return: float, skip_fraction: float = 0.1,
                      equal_fraction: float = 0.1) -> TeacherParams:
    """B-Pref's relative thresholds: skip below `skip_fraction` and tie within `equal_fraction` of a
    typical (for example the mean absolute) segment return."""
    scale = abs(float(typical_return))
    if name == "skip":
        return params.replace(skip_threshold=skip_fraction * scale, skip_fraction=0.0)
    if name == "equal":
        return params.replace(equal_threshold=equal_fraction * scale, equal_fraction=0.0)
    return params


def discounted_returns(rewards: jax.Array, gamma) -> jax.Array:
    """Σ_t γ^(H-1-t) r_t over the last axis (the myopic teacher's return)."""
    h = rewards.shape[-1]
    w = jnp.asarray(gamma, rewards.dtype) ** jnp.arange(h - 1, -1, -1, dtype=rewards.dtype)
    return jnp.sum(rewards * w, axis=-1)


@struct.dataclass
class CarriedTeacher:
    """TeacherParams as finite numbers, for a loop's carry (whose finiteness the driver checks after
    every chunk): each field's value with its infinities as 0, and where it was +inf or -inf (1.0/0.0).
    The oracle's beta = inf and the default skip_threshold = -inf come back exactly; a NaN stays NaN."""
    value: TeacherParams
    pos_inf: TeacherParams
    neg_inf: TeacherParams

    def params(self) -> TeacherParams:
        return jax.tree.map(lambda v, p, n: jnp.where(p > 0, jnp.inf, jnp.where(n > 0, -jnp.inf, v)),
                            self.value, self.pos_inf, self.neg_inf)


def carry_teacher(params: TeacherParams) -> CarriedTeacher:
    """`params` (float or [runs] leaves) as a CarriedTeacher of float32 arrays."""
    x = jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), params)
    return CarriedTeacher(value=jax.tree.map(lambda v: jnp.where(jnp.isinf(v), 0.0, v), x),
                          pos_inf=jax.tree.map(lambda v: (v == jnp.inf).astype(jnp.float32), x),
                          neg_inf=jax.tree.map(lambda v: (v == -jnp.inf).astype(jnp.float32), x))


def label_from_returns(key: jax.Array, params: TeacherParams, ret_a: jax.Array, ret_b: jax.Array):
    """(label, answered) for segment returns, steps 2-5 of the module docstring."""
    k_pref, k_flip = jax.random.split(key)
    both = jnp.concatenate([jnp.ravel(ret_a), jnp.ravel(ret_b)])
    lo = jnp.min(both)
    span = jnp.mean(both) - lo
    skip_fraction, equal_fraction = jnp.asarray(params.skip_fraction), jnp.asarray(params.equal_fraction)
    skip_threshold = jnp.where(skip_fraction > 0, lo + skip_fraction * span, params.skip_threshold)
    equal_threshold = jnp.where(equal_fraction > 0, equal_fraction * span, params.equal_threshold)
    answered = jnp.maximum(ret_a, ret_b) >= skip_threshold
    diff = ret_a - ret_b
    beta = jnp.asarray(params.beta, jnp.float32)
    rational = jnp.isinf(beta)
    p = jax.nn.sigmoid(jnp.where(rational, 0.0, beta) * diff)
    sampled = (jax.random.uniform(k_pref, diff.shape) < p).astype(jnp.float32)
    decided = jnp.where(rational, (diff > 0).astype(jnp.float32), sampled)
    flip = jax.random.uniform(k_flip, diff.shape) < params.eps
    decided = jnp.where(flip, 1.0 - decided, decided)
    tie = jnp.logical_or(jnp.abs(diff) < equal_threshold, diff == 0)  # exactly equal returns tie
    label = jnp.where(tie, 0.5, decided)
    return label, answered


def teacher_label(key: jax.Array, params: TeacherParams, rewards_a: jax.Array, rewards_b: jax.Array):
    """Label pairs from hidden per-step rewards [B, H]: returns (label [B], answered [B] bool)."""
    return label_from_returns(key, params, discounted_returns(rewards_a, params.gamma),
                              discounted_returns(rewards_b, params.gamma))


def teacher_rank(key: jax.Array, params: TeacherParams, rewards: jax.Array) -> jax.Array:
    """Rank k segments per query from hidden rewards [B, k, H]: indices [B, k], best first."""
    ret = discounted_returns(rewards, params.gamma)
    beta = jnp.asarray(params.beta, jnp.float32)
    gumbel = jax.random.gumbel(key, ret.shape)
    noisy = jnp.where(jnp.isinf(beta), ret, ret + gumbel / jnp.where(jnp.isinf(beta), 1.0, beta))
    return jnp.argsort(-noisy, axis=-1).astype(jnp.int32)


def agreement(label: jax.Array, oracle_label: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """Fraction of pairs where two labellers agree (ties count as agreement only with ties)."""
    same = (label == oracle_label).astype(jnp.float32)
    if mask is None:
        return same.mean()
    return jnp.sum(same * mask) / jnp.maximum(mask.sum(), 1)


class Labeller(NamedTuple):
    """An AI labeller: `label(key, seg_a, seg_b, terminal_a=None, terminal_b=None) -> (label, answered)`
    from model predictions only. `terminal_*` [B, H] mark steps that end their episode in a termination,
    where the caller knows them (offline datasets do); labellers that score steps alone ignore them."""

    label: Callable


def returns_labeller(segment_return: Callable, beta: float = float("inf")) -> Labeller:
    """A labeller from any function of a segment (no hidden reward), e.g. a model's predicted return."""
    params = TeacherParams(beta=beta)

    def label(key, seg_a, seg_b, terminal_a=None, terminal_b=None):
        del terminal_a, terminal_b  # a per-step score needs no episode ends
        return label_from_returns(key, params, segment_return(seg_a), segment_return(seg_b))
    return Labeller(label)


def reward_model_labeller(model, state, beta: float = float("inf")) -> Labeller:
    """RLAIF: label with a (stronger) reward model's ensemble-mean predicted segment return."""
    return returns_labeller(lambda seg: model.segment_returns(state, seg).mean(0), beta)


CRITIC_SCORES = ("reward", "advantage")


def implied_reward(q_fn: Callable, v_fn: Callable, obs, action, next_obs, discount: float, terminal=None):
    """Q(s, a) - γ (1 - d) V(s'): the per-step reward a critic implies (its Bellman equation read
    backwards), over leading axes; `terminal` None means no step ends in a termination."""
    q = q_fn(obs, action)
    not_done = 1.0 if terminal is None else 1.0 - jnp.asarray(terminal).astype(q.dtype)
    return q - discount * not_done * v_fn(next_obs)


def critic_labeller(q_fn: Callable, v_fn: Callable, discount: float = 0.99, score: str = "reward",
                    beta: float = float("inf")) -> Labeller:
    """RLAIF from an expert's critic (q_fn(obs, action), v_fn(obs) over leading axes; e.g.
    `agents.sac.critic_functions`). A segment is scored by
      score="reward":    Σ_t [Q(s_t, a_t) - γ (1 - d_t) V(s_{t+1})], the reward the critic implies (the
                         Bellman equation read backwards), so the labeller estimates the segments' returns;
      score="advantage": Σ_t [Q(s_t, a_t) - V(s_t)], how much better than the expert's own the segment's
                         actions are judged (it ignores how good the states are).
    `label(key, a, b, terminal_a=None, terminal_b=None)`: d_t = terminal_t [B, H] where the caller knows the
    segment ends in a termination (the critic was never fitted beyond one); None means no step does."""
    if score not in CRITIC_SCORES:
        raise ValueError(f"critic labeller score must be one of {CRITIC_SCORES}, got {score!r}")
    params = TeacherParams(beta=beta)

    def segment_score(seg, terminal):
        if score == "advantage":
            return jnp.sum(q_fn(seg.obs, seg.action) - v_fn(seg.obs), axis=-1)
        return jnp.sum(implied_reward(q_fn, v_fn, seg.obs, seg.action, seg.next_obs, discount, terminal), axis=-1)

    def label(key, seg_a, seg_b, terminal_a=None, terminal_b=None):
        return label_from_returns(key, params, segment_score(seg_a, terminal_a), segment_score(seg_b, terminal_b))
    return Labeller(label)
