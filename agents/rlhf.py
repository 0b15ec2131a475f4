"""RLHF for a small language model as pure functions: LM training, a transformer reward model, PPO with KL.

Sequences are token arrays [B, T] laid out `BOS prompt response EOS PAD...`; the prompt occupies
positions 1..P, so "response positions" are the tokens after it, up to and including EOS.

- `lm_update`: next-token cross-entropy on the non-PAD targets (pre-training and SFT). An optional
  `loss_from` position restricts the loss to the response (SFT on demonstrations).
- Reward model: the transformer's scalar head read at the sequence's last real token; trained with
  the Bradley-Terry loss from `rl_core.losses` (shared with agents/preference.py) on
  (winner, loser) pairs, e.g. the k(k-1)/2 pairs of a ranking of k samples per prompt.
- PPO (Ziegler et al. 2019; Ouyang et al. 2022): per-token reward r_t = -β (log π(a_t) - log π_ref(a_t))
  on every response token plus the reward model's score on the last one; GAE(γ, λ) with the policy's
  value head; the clipped surrogate, a clipped value loss and an entropy bonus, over minibatch
  epochs. β is fixed or adapted to a KL target: β ← β (1 + k_β · clip((KL - target) / target, ±0.2)).
  `ppo_iteration` (generate, score, advantages, epochs) is one pure function, jitted whole.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from agents.transformer import Transformer, generate, token_logprobs
from rl_core import hparams as hp_lib
from rl_core import optim
from rl_core.losses import bradley_terry_loss

PAD, EOS = 0, 2


# ---------------------------------------------------------------- language modelling (pre-training, SFT)

@struct.dataclass
class LMState:
    params: dict
    opt: optax.OptState
    step: jax.Array


def make_lm_optimizer(lr: float, warmup: int = 100, total: int = 10_000, clip: float = 1.0):
    sched = optax.warmup_cosine_decay_schedule(0.0, lr, max(1, warmup), max(total, warmup + 1), lr * 0.1)
    return optax.chain(optax.clip_by_global_norm(clip), optax.adamw(sched, weight_decay=0.01))


def lm_loss(model: Transformer, params, seqs, loss_from: int = 0):
    """Mean next-token cross-entropy over non-PAD targets at positions >= loss_from (of the target)."""
    logp, _, _ = token_logprobs(model, params, seqs)  # [B, T-1], target t+1
    target_pos = jnp.arange(1, seqs.shape[1])[None]
    mask = (seqs[:, 1:] != PAD) & (target_pos >= loss_from)
    return -jnp.sum(logp * mask) / jnp.maximum(mask.sum(), 1)


def lm_update(model: Transformer, tx, state: LMState, seqs, loss_from: int = 0):
    loss, grads = jax.value_and_grad(lambda p: lm_loss(model, p, seqs, loss_from))(state.params)
    updates, opt = tx.update(grads, state.opt, state.params)
    return LMState(optax.apply_updates(state.params, updates), opt, state.step + 1), {"lm_loss": loss}


# ---------------------------------------------------------------- the reward model

def last_token_index(seqs):
    """Index of the last non-PAD token of each sequence (the EOS, or the last position)."""
    real = seqs != PAD
    return jnp.maximum(jnp.sum(real, axis=1) - 1, 0)


def reward_scores(model: Transformer, params, seqs):
    """The reward model's scalar head at each sequence's last real token, [B]."""
    _, scalar, _ = model.apply(params, seqs)
    return jnp.take_along_axis(scalar, last_token_index(seqs)[:, None], axis=1)[:, 0]


def rm_update(model: Transformer, tx, state: LMState, winners, losers, labels=None):
    """One Bradley-Terry step on pairs (winner ≻ loser unless `labels` says otherwise)."""
    def loss_fn(p):
        rw, rl = reward_scores(model, p, winners), reward_scores(model, p, losers)
        y = jnp.ones_like(rw) if labels is None else labels
        return bradley_terry_loss(rw, rl, y).mean(), (rw > rl).mean()
    (loss, acc), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt = tx.update(grads, state.opt, state.params)
    return LMState(optax.apply_updates(state.params, updates), opt, state.step + 1), {"rm_loss": loss,
                                                                                      "rm_accuracy": acc}


# ---------------------------------------------------------------- PPO with a KL penalty

@struct.dataclass
class PPOHparams:
    lr: float = 1e-5
    kl_coef: float = 0.1  # initial β
    kl_target: float = 6.0  # nats per sequence, adaptive mode only
    kl_horizon: float = 0.1  # k_β of the adaptive controller
    gamma: float = 1.0
    lam: float = 0.95
    clip_eps: float = 0.2
    value_clip: float = 0.2
    value_coef: float = 0.5
    entropy_coef: float = 0.0
    temperature: float = 1.0


class PPOConfig(NamedTuple):
    batch_size: int = 64  # prompts per iteration
    epochs: int = 4
    minibatches: int = 4
    adaptive_kl: bool = False
    max_new: int = 11


@struct.dataclass
class PPOState:
    params: dict  # policy (LM + value head)
    opt: optax.OptState
    ref_params: dict  # frozen SFT reference
    kl_coef: jax.Array
    hparams: PPOHparams
    key: jax.Array
    step: jax.Array
    reward_params: Any = ()  # what `reward_fn` scores with (a frozen reward model); () when it needs nothing


def kl_penalty_rewards(logp, ref_logp, mask, score, kl_coef):
    """Per-token rewards r_t = -β (logp_t - ref_logp_t) on response tokens, plus `score` on the last one.

    logp, ref_logp, mask: [B, R]; score: [B]. Returns (rewards [B, R], per-sequence KL [B])."""
    kl = (logp - ref_logp) * mask
    last = jnp.maximum(jnp.sum(mask, axis=1) - 1, 0).astype(jnp.int32)
    bonus = jax.nn.one_hot(last, mask.shape[1]) * score[:, None]
    return -kl_coef * kl + bonus * mask, kl.sum(axis=1)


def gae(rewards, values, mask, gamma, lam):
    """Generalised advantage estimation over response tokens [B, R]; the value after the last is 0.

    δ_t = r_t + γ V_{t+1} - V_t,  A_t = δ_t + γλ A_{t+1}. Returns (advantages, returns = A + V)."""
    next_values = jnp.concatenate([values[:, 1:], jnp.zeros_like(values[:, :1])], axis=1) * \
        jnp.concatenate([mask[:, 1:], jnp.zeros_like(mask[:, :1])], axis=1)
    deltas = (rewards + gamma * next_values - values) * mask

    def back(adv_next, x):
        delta, m = x
        adv = delta + gamma * lam * adv_next * m
        return adv, adv
    _, adv = jax.lax.scan(back, jnp.zeros(rewards.shape[0]), (deltas.T, mask.T), reverse=True)
    adv = adv.T * mask
    return adv, adv + values * mask


def ppo_clip_loss(logp, old_logp, adv, mask, clip_eps):
    """-E[min(ρ A, clip(ρ, 1-ε, 1+ε) A)] over masked tokens, ρ = exp(logp - old_logp)."""
    ratio = jnp.exp(logp - old_logp)
    surr = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - clip_eps, 1 + clip_eps) * adv)
    return -jnp.sum(surr * mask) / jnp.maximum(mask.sum(), 1)


def validate_ppo_hparams(hp: PPOHparams) -> None:
    hp_lib.check_positive(hp, "lr", "kl_target", "clip_eps", "temperature")
    hp_lib.check_range(hp, "kl_coef", 0.0, float("inf"))
    hp_lib.check_range(hp, "gamma", 0.0, 1.0)
    hp_lib.check_range(hp, "lam", 0.0, 1.0)


def adapt_kl(kl_coef, kl, target, horizon):
    err = jnp.clip((kl - target) / target, -0.2, 0.2)
    return kl_coef * (1.0 + horizon * err)


def make_ppo(model: Transformer, reward_fn: Callable, prompt_fn: Callable, prefix_len: int, config: PPOConfig):
    """PPO against `reward_fn(reward_params, seqs) -> [B]` on prompts from `prompt_fn(key, B) -> prefix [B, prefix_len]`.

    Returns (init(key, sft_params, hparams, reward_params=()) -> PPOState, iteration(state) -> (state,
    metrics, seqs)); one iteration is one pure function. The frozen reward model's parameters
    travel in the state (`PPOState.reward_params`), not in a closure, so runs against different
    reward models of one shape share one compiled iteration.
    """
    if config.batch_size % config.minibatches:
        raise ValueError(f"batch_size ({config.batch_size}) must be divisible by minibatches ({config.minibatches})")
    resp_start = prefix_len  # the first generated token's position in the sequence
    tx = ppo_optimizer()

    def init(key, sft_params, hparams: PPOHparams = PPOHparams(), reward_params: Any = ()) -> PPOState:
        validate_ppo_hparams(hparams)
        hparams = hp_lib.as_traced(hparams)
        return PPOState(params=sft_params, opt=tx.init(sft_params), ref_params=sft_params,
                        kl_coef=jnp.asarray(hparams.kl_coef, jnp.float32), hparams=hparams, key=key,
                        step=jnp.zeros((), jnp.int32), reward_params=reward_params)

    def response_view(x):  # [B, T-1] indexed by target position t+1 -> the response targets
        return x[:, resp_start - 1:resp_start - 1 + config.max_new]

    def iteration(state: PPOState):
        hp = state.hparams
        key, k_prompt, k_gen, k_perm = jax.random.split(state.key, 4)
        prefix = prompt_fn(k_prompt, config.batch_size)
        seqs = generate(model, state.params, k_gen, prefix, config.max_new, hp.temperature)
        resp = seqs[:, resp_start:resp_start + config.max_new]
        # a response token counts up to and including the first EOS
        ended_before = jnp.cumsum(resp == EOS, axis=1) - (resp == EOS)
        mask = ((resp != PAD) & (ended_before == 0)).astype(jnp.float32)
        score = reward_fn(state.reward_params, seqs)
        logp_all, values_all, _ = token_logprobs(model, state.params, seqs)
        ref_all, _, _ = token_logprobs(model, state.ref_params, seqs)
        old_logp, ref_logp = response_view(logp_all), response_view(ref_all)
        old_values = values_all[:, resp_start - 1:resp_start - 1 + config.max_new] * mask  # V at the state before a_t
        rewards, kl = kl_penalty_rewards(old_logp, ref_logp, mask, score, state.kl_coef)
        adv, returns = gae(rewards, old_values, mask, hp.gamma, hp.lam)
        mean = jnp.sum(adv) / jnp.maximum(mask.sum(), 1)
        std = jnp.sqrt(jnp.sum(((adv - mean) * mask) ** 2) / jnp.maximum(mask.sum(), 1))
        adv_n = (adv - mean) / (std + 1e-8) * mask

        def loss_fn(params, mb):
            s, m, a, olp, ov, ret = mb
            logp, values, ent = token_logprobs(model, params, s)
            logp, ent = response_view(logp), response_view(ent)
            v = values[:, resp_start - 1:resp_start - 1 + config.max_new]
            pg = ppo_clip_loss(logp, olp, a, m, hp.clip_eps)
            v_clipped = ov + jnp.clip(v - ov, -hp.value_clip, hp.value_clip)
            vl = 0.5 * jnp.maximum((v - ret) ** 2, (v_clipped - ret) ** 2)
            vloss = jnp.sum(vl * m) / jnp.maximum(m.sum(), 1)
            entropy = jnp.sum(ent * m) / jnp.maximum(m.sum(), 1)
            return pg + hp.value_coef * vloss - hp.entropy_coef * entropy, (pg, vloss, entropy)

        data = (seqs, mask, adv_n, old_logp, old_values, returns)
        mb_size = config.batch_size // config.minibatches

        def epoch(carry, k):
            params, opt = carry
            perm = jax.random.permutation(k, config.batch_size).reshape(config.minibatches, mb_size)

            def minibatch(carry, idx):
                params, opt = carry
                mb = jax.tree.map(lambda x: x[idx], data)
                (_, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, mb)
                opt = _set_lr(opt, hp.lr)
                updates, opt = tx.update(grads, opt, params)
                return (optax.apply_updates(params, updates), opt), aux
            return jax.lax.scan(minibatch, (params, opt), perm)

        (params, opt), (pg, vloss, ent) = jax.lax.scan(epoch, (state.params, state.opt),
                                                       jax.random.split(k_perm, config.epochs))
        kl_mean = kl.mean()
        kl_coef = adapt_kl(state.kl_coef, kl_mean, hp.kl_target, hp.kl_horizon) if config.adaptive_kl else state.kl_coef
        metrics = {"rm_score": score.mean(), "kl": kl_mean, "kl_coef": state.kl_coef, "policy_loss": pg.mean(),
                   "value_loss": vloss.mean(), "entropy": ent.mean(), "response_length": mask.sum(1).mean()}
        new = state.replace(params=params, opt=opt, kl_coef=kl_coef, key=key, step=state.step + 1)
        return new, metrics, seqs

    return init, iteration


def _set_lr(opt, lr):
    clip_state, inj = opt  # the state of ppo_optimizer's chain
    return (clip_state, optim.set_learning_rate(inj, lr))


def ppo_optimizer(clip: float = 1.0):
    """Adam with the learning rate injected, so `PPOHparams.lr` (traced) sets it every step."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.inject_hyperparams(optax.adam)(learning_rate=1e-5))
