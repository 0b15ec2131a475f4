"""Conservative Q-Learning for continuous actions (Kumar et al. 2020), extending SAC (agents/sac.py).

Critic objective, per ensemble member i:
    L_i = E_D[(Q_i(s,a) - y)^2] + α_cql · ( E_s[ τ log Σ_j exp((Q_i(s,a_j) - log μ(a_j))/τ) ] - E_D[Q_i(s,a)] )
with the importance-sampled logsumexp over N uniform, N π(·|s) and N π(·|s') actions
(`rl_core.losses.cql_importance_sampled_logsumexp`). As in the authors' code, the π(·|s') actions
are scored at Q(s, ·) by default (`next_action_scoring="current"`): they are simply extra proposals
for the integral over actions at s. `"next"` scores them at Q(s', ·) instead, which pushes down
values at next states rather than at s.

`importance_sampling=False` drops the densities: the logsumexp runs over the raw Q values of the
dataset action and the 3N samples (`rl_core.losses.cql_sampled_logsumexp`, the authors' code's
other setting). The importance-sampled estimate gives a concentrated policy's samples little
weight (their log-density is large), so once SAC's entropy has fallen the penalty mostly pushes on
the uniform actions; without the weights it pushes on the policy's actions as hard. On
halfcheetah at reduced scale (experiments/bench/NOTES.md, twenty-eighth session) that loss of hold
let the whole Q level rise past the policy's return. Turning the weights off kept Q below the
return and the score up on all three datasets measured there (raising SAC's entropy target instead
helped on medium only). The defaults stay the paper's.

Lagrange mode (`lagrange=True`) multiplies the penalty by α' = clip(exp(log α'), 0, 1e6), trained
by dual descent to hold the gap near `target_action_gap`. The gap's scale depends on N, the action
size d and the estimator. With importance sampling even a critic that is constant over actions has
a gap of log(N·2^d + Σ_j 1/π(a_j)) over the 2N policy samples: from log N + d·log 2 for a
concentrated policy to about log 3N + d·log 2 for a broad one (3.5 to 4.6 on hopper with N = 4).
Without it the constant critic's gap is log(3N + 1). So a target means something only next to the
gap a fixed-α run logs (`cql_gap`). On hopper medium-replay at reduced scale
(experiments/bench/NOTES.md, thirty-third session) the fixed-α run's gap sat at 4.5 to 4.7. In
40k updates a target of 4 drove α' to 2e4 to 4e4, and targets of 5 and 10 let it fall to 0.1 and
1e-4 (no penalty left: offline SAC). Evaluated (thirty-fourth session), a target of 4.6 kept Q
below the return and scored above the fixed α at 40k updates, while at 4.8 and 5 one seed of two
collapsed with Q at 3 to 5 times its return. On hopper medium the fixed-α gap falls from 4.3 to
3.8 over training; targets of 3.8 and 4 sat below it early, α' climbed into the thousands and the
scores fell below behaviour cloning's, while 4.3, the early gap, let α' fall to 0.03 once the gap
drifted below it, and one seed of two collapsed. All of those runs moved log α' with Adam at
`alpha_prime_lr` = 3e-4 (the critic's rate, as in CQL's reference code). At 1e-4 (thirty-fifth
session) no seed collapsed at any target tried: 216 to 218 on medium at targets 4 and 4.3, the
fixed α's level on medium-replay at 4.6 and 4.8, and 172 over six seeds at 5 there (none below 0;
the fixed α has 50.6 at 40k), and 105 to 204 on medium-expert at 2 and 3. At 1e-5 to 3e-5, α'
barely leaves 1 and the runs match the fixed α. So how fast α' moves matters as much as the target.
The fixed α and the reference's 3e-4 stay the defaults until larger runs decide.

Speed (experiments/bench/cql_speed.py measures each choice):
- All Q evaluations of one update at s (dataset action plus 3N samples) go through the ensemble in
  one call on [B, 1+3N] actions, so the critics' pass over all sampled actions is one set of
  batched matmuls. The state enters that call once per state, not once per action: the first layer
  computes s·W_s once and adds it to a·W_a (`rl_core.networks.ConcatDense`).
- `fused_update=True` (default): critic, actor and temperature losses are differentiated in one
  backward pass at the pre-update parameters, so the actor's objective uses the critic from before
  this step's critic update. That is the order of the authors' code (its policy loss is computed
  before the Q-function step) and of JaxCQL. `fused_update=False` keeps the sequential order (actor
  against the freshly updated critic), which costs a second dependent pass per update.
- `merged_actor_pass=True` (fused update only; not yet timed on a GPU, so off by default): the
  actor's Q(s, π(s)) is one more column of that same critic call instead of a call of its own. Its
  rows are gated out of the critics' weight gradients (`rl_core.networks.gated_matmul`), so the
  update is the same function; a test checks it against the default.
- `critic_dtype="bfloat16"` runs the critics' matmuls and activations in bf16 with float32
  parameters and losses. The output layer takes bf16 operands but accumulates, adds its bias and
  returns Q in float32 (since the sixtieth session): bf16 keeps 8 significant bits, so a bf16 Q near
  240 (hopper's discounted returns) sits on whole numbers, a rounding error of up to 0.5 in every TD
  target and penalty term. Measured with the float32 output at 6 seeds a side in one call (H200,
  hopper medium-replay, 100k updates; `experiments/bench/results/2026-12-24o_*`): bf16 61.8 ± 19.7
  against float32's 62.8 ± 18.6 (Welch p = 0.94), both Q(s0) at or below their returns, and its
  speed as before (3,413 updates/s for one seed, 11,233 for 32). The earlier 3-seed gap (40.6
  against 67.1, `2026-12-24j_*`) had the bf16 output, so these runs do not say whether the output
  or seed noise made it; its three seeds (41, 50, 31) lie inside float32's 6-seed spread (31 to 85),
  and on the CPU the output's rounding adds only about 0.1 RMS to bf16's 0.5 in Q near 145, whose
  parameter gradients have cosine 0.99 or more with float32's (`experiments/bench/bf16_critic_error.py`).
  Measured on hopper medium-replay only.

Defaults (`CQLConfig`, `CQLHparams`) follow the paper's MuJoCo settings (Kumar et al. 2020, app. F)
and the authors' released code: 3x256 networks, batch 256, actor lr 1e-4, critic lr 3e-4,
tau 5e-3, α_cql 5.0, N = 10, no entropy term in the backup, min-Q backup.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import optax
from flax import struct

from agents import sac
from rl_core import hparams as hp_lib
from rl_core import optim
from rl_core.losses import cql_importance_sampled_logsumexp, cql_sampled_logsumexp, lagrange_alpha_prime_loss
from rl_core.networks import sample_tanh_gaussian, tanh_gaussian_log_prob
from rl_core.types import Agent, EnvSpec, Transition


@struct.dataclass
class CQLHparams:
    """Traced hyperparameters (SAC's plus CQL's)."""

    actor_lr: float = 1e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    discount: float = 0.99
    tau: float = 5e-3
    target_entropy_scale: float = 1.0
    init_alpha: float = 1.0
    reward_scale: float = 1.0
    cql_alpha: float = 5.0
    cql_temperature: float = 1.0
    target_action_gap: float = 5.0  # Lagrange mode only
    alpha_prime_lr: float = 3e-4  # Lagrange mode only
    init_alpha_prime: float = 1.0


# The hyperparameters that act only when CQLConfig.lagrange is on (experiments refuse them otherwise).
LAGRANGE_ONLY_HPARAMS = ("target_action_gap", "alpha_prime_lr", "init_alpha_prime")


class CQLConfig(NamedTuple):
    hidden_sizes: Sequence[int] = (256, 256, 256)
    num_critics: int = 2
    layer_norm: bool = False
    orthogonal: bool = False
    num_sampled_actions: int = 10
    importance_sampling: bool = True  # False: unweighted logsumexp over the data action and the samples
    lagrange: bool = False
    max_backup: bool = False  # back up max over N sampled a' of min_i Q̄_i(s', a')
    backup_entropy: bool = False
    bc_steps: int = 0  # behaviour-cloning warm start of the policy for this many updates
    next_action_scoring: str = "current"  # "current": Q(s, a'~π(s')); "next": Q(s', a'~π(s'))
    autotune_alpha: bool = True
    critic_dtype: str | None = None  # "bfloat16" runs the critics' matmuls in bf16 (speed; measure learning)
    fused_update: bool = True  # one backward pass for critic, actor and temperature (see the module doc)
    flat_optimizer: bool = False  # sac.SACConfig.flat_optimizer: Adam over one vector per parameter tree
    merged_actor_pass: bool = False  # fused update only: the actor's Q(s, π(s)) rides in the critic loss's pass
    critic_weight_grad_split: int = 1  # sac.SACConfig.critic_weight_grad_split (speed; the same update up to rounding)


@struct.dataclass
class CQLState(sac.SACState):
    log_alpha_prime: jax.Array = None
    alpha_prime_opt: optax.OptState = None


def validate_hparams(hp: CQLHparams) -> None:
    """Host-side checks with the field named; traced values are skipped."""
    hp_lib.check_positive(hp, "actor_lr", "critic_lr", "alpha_lr", "alpha_prime_lr", "cql_temperature",
                          "init_alpha", "init_alpha_prime")
    hp_lib.check_range(hp, "cql_alpha", 0.0, float("inf"))
    hp_lib.check_range(hp, "discount", 0.0, 1.0)
    hp_lib.check_range(hp, "tau", 0.0, 1.0)


def sac_config(config: CQLConfig) -> sac.SACConfig:
    return sac.SACConfig(hidden_sizes=tuple(config.hidden_sizes), num_critics=config.num_critics,
                         layer_norm=config.layer_norm, orthogonal=config.orthogonal,
                         backup_entropy=config.backup_entropy, autotune_alpha=config.autotune_alpha,
                         critic_dtype=config.critic_dtype, flat_optimizer=config.flat_optimizer,
                         critic_weight_grad_split=config.critic_weight_grad_split)


def _sample_n(key, mean, log_std, n, spec):
    """n reparameterised samples per row: actions [B, n, d], log-densities [B, n]."""
    mean_n = jnp.broadcast_to(mean[:, None], (mean.shape[0], n, mean.shape[1]))
    std_n = jnp.broadcast_to(log_std[:, None], mean_n.shape)
    return sample_tanh_gaussian(key, mean_n, std_n, spec.action_low, spec.action_high)


def make_cql(config: CQLConfig = CQLConfig()) -> Agent:
    """CQL as an `Agent` of pure functions closed over the static `config`."""
    if config.next_action_scoring not in ("current", "next"):
        raise ValueError(f"next_action_scoring must be 'current' or 'next', got {config.next_action_scoring!r}")
    if config.num_sampled_actions <= 0:
        raise ValueError(f"num_sampled_actions must be positive, got {config.num_sampled_actions}")
    if config.critic_weight_grad_split < 1:
        raise ValueError(f"critic_weight_grad_split must be at least 1, got {config.critic_weight_grad_split}")
    if config.merged_actor_pass and not config.fused_update:
        raise ValueError("merged_actor_pass needs fused_update=True (the actor must see the pre-update critic)")
    if config.merged_actor_pass and config.layer_norm:
        raise ValueError("merged_actor_pass is not supported with layer_norm")
    sconf = sac_config(config)
    n = config.num_sampled_actions

    def init(key, spec: EnvSpec, hparams: CQLHparams = CQLHparams()) -> CQLState:
        validate_hparams(hparams)
        nets = sac.make_networks(sconf, spec.action_size)
        base = sac.init_state(nets, key, spec, hparams)
        log_ap = jnp.log(jnp.asarray(hparams.init_alpha_prime, jnp.float32))
        return CQLState(**{f: getattr(base, f) for f in base.__dataclass_fields__},
                        log_alpha_prime=log_ap, alpha_prime_opt=nets.tx.init(log_ap))

    def critic_loss(critic_params, state: CQLState, batch: Transition, target, samples, actor_action=None):
        """The critics' loss. With `actor_action` [B, d] (`merged_actor_pass`), that action is scored
        in the same pass as one more column whose rows do not count in the critics' gradients
        (`networks.gated_matmul`); its Q values [K, B] come back in the aux as `q_actor`."""
        nets = sac.make_networks(sconf, state.spec.action_size)
        hp = state.hparams
        rand_a, pi_a, pi_logp, next_a, next_logp = samples
        at_s = [batch.action[:, None], rand_a, pi_a] + ([next_a] if config.next_action_scoring == "current" else [])
        gate = None
        if actor_action is not None:
            cols = sum(x.shape[1] for x in at_s)
            at_s = at_s + [actor_action[:, None]]
            gate = jnp.concatenate([jnp.ones(cols), jnp.zeros(1)])
        actions = jnp.concatenate(at_s, axis=1)  # [B, 1+2N(+N)(+1), d]
        q_all = nets.critic.apply(critic_params, batch.obs[:, None], actions, gate)  # [K, B, 1+...]
        q_data, q_rand, q_pi = q_all[..., 0], q_all[..., 1:1 + n], q_all[..., 1 + n:1 + 2 * n]
        if config.next_action_scoring == "current":
            q_next = q_all[..., 1 + 2 * n:1 + 3 * n]
        else:
            q_next = nets.critic.apply(critic_params, batch.next_obs[:, None], next_a)
        td = jnp.mean((q_data - target[None]) ** 2, axis=1)  # [K]
        if config.importance_sampling:
            lse = cql_importance_sampled_logsumexp(q_rand, q_pi, q_next, pi_logp[None], next_logp[None],
                                                   state.spec.action_size, hp.cql_temperature)  # [K, B]
        else:
            lse = cql_sampled_logsumexp(q_data, q_rand, q_pi, q_next, hp.cql_temperature)  # [K, B]
        gap = jnp.mean(lse - q_data, axis=1)  # [K]
        if config.lagrange:
            alpha_prime = jnp.clip(jnp.exp(state.log_alpha_prime), 0.0, 1e6)
            penalty = alpha_prime * hp.cql_alpha * (gap - hp.target_action_gap)
        else:
            penalty = hp.cql_alpha * gap
        loss = jnp.sum(td + penalty)
        aux = {"td_loss": td.sum(), "cql_gap": gap.mean(), "q_data": q_data.mean(), "q_random": q_rand.mean(),
               "q_policy": q_pi.mean(), "gap_per_critic": gap}
        if actor_action is not None:
            aux["q_actor"] = q_all[..., -1]
        return loss, aux

    def update(state: CQLState, batch: Transition):
        nets = sac.make_networks(sconf, state.spec.action_size)
        hp, spec = state.hparams, state.spec
        key, k_rand, k_pi, k_next, k_tgt, k_actor = jax.random.split(state.key, 6)
        b, d = batch.action.shape

        rand_a = jax.random.uniform(k_rand, (b, n, d), minval=spec.action_low, maxval=spec.action_high)
        alpha = jnp.exp(state.log_alpha)
        target_entropy = -hp.target_entropy_scale * d

        def proposals_and_target(mean, log_std):
            """Policy proposals at s and s' and the backup target, from the actor's outputs on [s; s']."""
            mean, log_std = jax.lax.stop_gradient(mean), jax.lax.stop_gradient(log_std)
            pi_a, pi_logp = _sample_n(k_pi, mean[:b], log_std[:b], n, spec)
            next_a, next_logp = _sample_n(k_next, mean[b:], log_std[b:], n, spec)
            # Backup: min over critics; optionally max over the N proposals at s' (max-backup).
            if config.max_backup:
                tq = nets.critic.apply(state.target_critic_params, batch.next_obs[:, None], next_a).min(axis=0)
                best = jnp.argmax(tq, axis=-1)  # tq: [B, N]
                next_q = jnp.take_along_axis(tq, best[:, None], -1)[:, 0]
                nlogp = jnp.take_along_axis(next_logp, best[:, None], -1)[:, 0]
            else:
                a1, nlogp = sample_tanh_gaussian(k_tgt, mean[b:], log_std[b:], spec.action_low, spec.action_high)
                next_q = nets.critic.apply(state.target_critic_params, batch.next_obs, a1).min(axis=0)
            if config.backup_entropy:
                next_q = next_q - alpha * nlogp
            target = jax.lax.stop_gradient(hp.reward_scale * batch.reward + hp.discount * batch.discount_mask * next_q)
            return (rand_a, pi_a, pi_logp, next_a, next_logp), target

        # Actor: behaviour cloning for the first bc_steps updates, then the SAC objective.
        def actor_sample(m, ls):
            return sample_tanh_gaussian(k_actor, m, ls, spec.action_low, spec.action_high)

        def actor_loss_from(m, ls, critic_params, sample=None, q=None):
            """`sample` and `q` (min over critics of Q(s, a)) when already computed (merged pass)."""
            a, logp = actor_sample(m, ls) if sample is None else sample
            if q is None:
                q = nets.critic.apply(critic_params, batch.obs, a).min(axis=0)
            sac_loss = jnp.mean(alpha * logp - q)
            bc_loss = jnp.mean(alpha * logp - tanh_gaussian_log_prob(batch.action, m, ls, spec.action_low,
                                                                     spec.action_high))
            return jnp.where(state.step < config.bc_steps, bc_loss, sac_loss), logp

        both_obs = jnp.concatenate([batch.obs, batch.next_obs])
        if config.fused_update:
            # One backward pass for every loss, all at the pre-update parameters (the actor sees the
            # critic before this step's critic update, as in the authors' code and JaxCQL). One actor
            # pass over [s; s'] gives the proposals (without gradient) and the actor loss at s.
            def total_loss(params):
                actor_p, critic_p, log_alpha = params
                mean, log_std = nets.actor.apply(actor_p, both_obs)
                samples, target = proposals_and_target(mean, log_std)
                if config.merged_actor_pass:  # Q(s, π(s)) scored in the critic loss's pass, gated out of its grads
                    sample = actor_sample(mean[:b], log_std[:b])
                    c_loss, aux = critic_loss(critic_p, state, batch, target, samples, actor_action=sample[0])
                    a_loss, logp = actor_loss_from(mean[:b], log_std[:b], None, sample, aux.pop("q_actor").min(axis=0))
                else:
                    c_loss, aux = critic_loss(critic_p, state, batch, target, samples)
                    a_loss, logp = actor_loss_from(mean[:b], log_std[:b], jax.lax.stop_gradient(critic_p))
                t_loss = sac.alpha_loss(log_alpha, logp, target_entropy) if config.autotune_alpha else 0.0
                return c_loss + a_loss + t_loss, (c_loss, a_loss, logp, aux)

            grads, (c_loss, a_loss, logp, aux) = jax.grad(total_loss, has_aux=True)(
                (state.actor_params, state.critic_params, state.log_alpha))
            a_grads, c_grads, g_alpha = grads
        else:
            # The actor and temperature step after the critic step, against the updated critic.
            samples, target = proposals_and_target(*nets.actor.apply(state.actor_params, both_obs))
            (c_loss, aux), c_grads = jax.value_and_grad(critic_loss, has_aux=True)(
                state.critic_params, state, batch, target, samples)
        critic_params, critic_opt = optim.apply_updates(nets.tx, c_grads, state.critic_opt, state.critic_params,
                                                        hp.critic_lr)
        log_ap, ap_opt = state.log_alpha_prime, state.alpha_prime_opt
        if config.lagrange:
            ap_grad = jax.grad(lambda la: lagrange_alpha_prime_loss(la, aux["gap_per_critic"], hp.target_action_gap,
                                                                    hp.cql_alpha).sum())(log_ap)
            log_ap, ap_opt = optim.apply_updates(nets.tx, ap_grad, ap_opt, log_ap, hp.alpha_prime_lr)
            log_ap = jnp.clip(log_ap, -10.0, jnp.log(1e6))
        if not config.fused_update:
            (a_loss, logp), a_grads = jax.value_and_grad(
                lambda p: actor_loss_from(*nets.actor.apply(p, batch.obs), critic_params), has_aux=True)(
                state.actor_params)
            g_alpha = jax.grad(sac.alpha_loss)(state.log_alpha, logp, target_entropy)
        actor_params, actor_opt = optim.apply_updates(nets.tx, a_grads, state.actor_opt, state.actor_params,
                                                      hp.actor_lr)
        log_alpha, alpha_opt = state.log_alpha, state.alpha_opt
        if config.autotune_alpha:
            log_alpha, alpha_opt = optim.apply_updates(nets.tx, g_alpha, alpha_opt, log_alpha, hp.alpha_lr)
        state = state.replace(
            critic_params=critic_params, critic_opt=critic_opt, log_alpha_prime=log_ap, alpha_prime_opt=ap_opt,
            actor_params=actor_params, actor_opt=actor_opt, log_alpha=log_alpha, alpha_opt=alpha_opt,
            target_critic_params=optim.polyak(state.target_critic_params, critic_params, hp.tau),
            key=key, step=state.step + 1)
        aux.pop("gap_per_critic")
        metrics = {"critic_loss": c_loss, "actor_loss": a_loss, "alpha": jnp.exp(log_alpha),
                   "alpha_prime": jnp.exp(log_ap), "entropy": -logp.mean(), **aux}
        return state, metrics

    # Acting is SAC's: same actor network and parameters.
    return Agent(init=init, update=update, act=sac.make_sac(sconf).act)

