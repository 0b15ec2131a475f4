"""Small, pure loss functions with the maths in the docstring, rlax style.

Each function is written for the arrays it names; callers vmap or batch as they need. Tests check
each one against a hand computation on tiny arrays.
"""
from __future__ import annotations

import chex
import jax
import jax.numpy as jnp


def cql_importance_sampled_logsumexp(q_random: jax.Array, q_policy: jax.Array, q_next_policy: jax.Array,
                                     logp_policy: jax.Array, logp_next_policy: jax.Array, action_dim: int,
                                     temperature: float | jax.Array = 1.0) -> jax.Array:
    """CQL(H)'s estimate of log ∫ exp Q(s, a) da from 3N importance samples (Kumar et al. 2020, app. F).

        τ · logsumexp_j ( (Q(s, a_j) - log μ(a_j)) / τ )

    over a_j ∈ {N uniform actions with log μ = action_dim · log(1/2) on [-1, 1]^d,
                N actions from π(·|s) with log μ = log π(a|s),
                N actions from π(·|s') with log μ = log π(a|s')}.
    Inputs are [..., N]; returns [...]. (The constant log(3N) of the normalised estimator is
    omitted, as in the reference implementation: it does not change gradients.)
    """
    chex.assert_equal_shape([q_random, q_policy, q_next_policy])
    chex.assert_equal_shape([logp_policy, logp_next_policy])
    log_uniform = action_dim * jnp.log(0.5)
    cat = jnp.concatenate([q_random - log_uniform, q_next_policy - logp_next_policy, q_policy - logp_policy], axis=-1)
    return temperature * jax.nn.logsumexp(cat / temperature, axis=-1)


def cql_sampled_logsumexp(q_data: jax.Array, q_random: jax.Array, q_policy: jax.Array, q_next_policy: jax.Array,
                          temperature: float | jax.Array = 1.0) -> jax.Array:
    """The penalty's logsumexp without importance weights: τ · logsumexp_j (Q(s, a_j) / τ) over the
    dataset action, N uniform actions, N actions from π(·|s) and N from π(·|s').

    This is the authors' code's other setting (its `min_q_version` 2; 3 is
    `cql_importance_sampled_logsumexp`). Every sample counts once, whatever its density, so the
    actions of a concentrated policy are pushed down as hard as uniform ones. The importance-sampled
    estimate divides each sample by its density instead, and a policy of entropy H < 0 has
    log π ≈ -H > 0, so at equal Q its samples weigh exp(H - d log 2) of a uniform sample.
    q_data: [...]; the others [..., N]. Returns [...].
    """
    chex.assert_equal_shape([q_random, q_policy, q_next_policy])
    cat = jnp.concatenate([q_random, q_data[..., None], q_next_policy, q_policy], axis=-1)
    return temperature * jax.nn.logsumexp(cat / temperature, axis=-1)


def cql_discrete_penalty(q_values: jax.Array, action: jax.Array, temperature: float | jax.Array = 1.0) -> jax.Array:
    """Closed-form discrete CQL(H) penalty for one state: τ logsumexp_a (Q(s, a)/τ) - Q(s, a_data).

    q_values: [num_actions]; action: [] int. Returns [].
    """
    chex.assert_rank(q_values, 1)
    return temperature * jax.nn.logsumexp(q_values / temperature) - q_values[action]


def lagrange_alpha_prime_loss(log_alpha_prime: jax.Array, penalty: jax.Array, target_action_gap: jax.Array,
                              cql_alpha: jax.Array, max_alpha_prime: float = 1e6) -> jax.Array:
    """Dual loss for CQL-Lagrange: −α' · cql_alpha · (penalty − target_action_gap), α' = clip(exp(log α')).

    Minimising it raises α' while the conservative gap (penalty) exceeds target_action_gap and lowers
    it otherwise, so the gap is driven toward the target (Kumar et al. 2020, eq. 30).
    """
    alpha_prime = jnp.clip(jnp.exp(log_alpha_prime), 0.0, max_alpha_prime)
    return -alpha_prime * cql_alpha * (jax.lax.stop_gradient(penalty) - target_action_gap)


def expectile_loss(diff: jax.Array, expectile: float | jax.Array) -> jax.Array:
    """Asymmetric squared loss |τ - 1(u < 0)| u² of u = target - prediction (IQL, Kostrikov et al. 2021, eq. 5)."""
    weight = jnp.where(diff > 0, expectile, 1.0 - expectile)
    return weight * diff**2


def advantage_weights(advantage: jax.Array, beta: float | jax.Array, max_weight: float = 100.0) -> jax.Array:
    """exp(β · A) clipped at `max_weight`: the advantage-weighted regression weights of IQL's policy step."""
    return jnp.minimum(jnp.exp(beta * advantage), max_weight)


def sigmoid_bce(logits: jax.Array, labels: jax.Array) -> jax.Array:
    """Binary cross-entropy of soft labels y ∈ [0, 1] from logits: -y log σ(z) - (1 - y) log σ(-z)."""
    return -(labels * jax.nn.log_sigmoid(logits) + (1.0 - labels) * jax.nn.log_sigmoid(-logits))


def smooth_labels(labels: jax.Array, smoothing: float | jax.Array) -> jax.Array:
    """Label smoothing for binary labels: y ← y (1 - ε) + ε / 2."""
    return labels * (1.0 - smoothing) + 0.5 * smoothing


def mixup(key: jax.Array, x: jax.Array, y: jax.Array, alpha: float | jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mixup (Zhang et al. 2018): x̃ = λ x + (1 - λ) x[perm], ỹ likewise, λ ~ Beta(α, α) per example.

    α = 0 returns the inputs unchanged (λ = 1), so α can be a traced sweep value that switches it off.
    """
    k_lam, k_perm = jax.random.split(key)
    safe = jnp.maximum(alpha, 1e-3)
    lam = jnp.where(alpha > 0, jax.random.beta(k_lam, safe, safe, (x.shape[0],)), 1.0)
    perm = jax.random.permutation(k_perm, x.shape[0])
    return lam[:, None] * x + (1 - lam[:, None]) * x[perm], lam * y + (1 - lam) * y[perm]


def bradley_terry_loss(return_a: jax.Array, return_b: jax.Array, label: jax.Array,
                       smoothing: float | jax.Array = 0.0) -> jax.Array:
    """Bradley-Terry negative log-likelihood of a preference between two segments.

        P(a ≻ b) = σ(R(a) - R(b)),   loss = -y log P(a ≻ b) - (1 - y) log P(b ≻ a)

    with y = 1 when a is preferred, 0 when b is, 0.5 for a tie; label smoothing maps
    y ← y (1 - ε) + ε / 2. Inputs share a shape; returns the per-pair loss.
    """
    return sigmoid_bce(return_a - return_b, smooth_labels(label, smoothing))


def plackett_luce_loss(returns: jax.Array) -> jax.Array:
    """Plackett-Luce negative log-likelihood of a full ranking, `returns` [..., k] ordered best first.

        P(σ) = Π_i exp R_σ(i) / Σ_{j ≥ i} exp R_σ(j),   loss = -Σ_i [R_σ(i) - logsumexp_{j ≥ i} R_σ(j)]

    For k = 2 it equals the Bradley-Terry loss with label 1.
    """
    # suffix logsumexp: logsumexp over j >= i, computed by a reversed cumulative logaddexp
    suffix = jax.lax.cumlogsumexp(returns, axis=returns.ndim - 1, reverse=True)
    return -jnp.sum(returns - suffix, axis=-1)


def ranking_to_pairs(k: int) -> tuple[jax.Array, jax.Array]:
    """The k(k-1)/2 ordered pairs of a ranking of k items, best first: (winner, loser) positions.

    Position i beats position j for every i < j, so with a ranking `order` (item indices, best
    first) the pairs are (order[w], order[l]) and each carries label 1.
    """
    w, l = jnp.triu_indices(k, 1)
    return w.astype(jnp.int32), l.astype(jnp.int32)
