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
