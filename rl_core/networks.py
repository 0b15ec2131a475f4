"""Flax networks: MLP, critic ensembles built with `nn.vmap`, tanh-squashed Gaussian policy.

The tanh-Gaussian log-density uses the numerically stable correction
`log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))` (Haarnoja et al. 2018, appendix C).
Deliberately left out: recurrent and convolutional encoders.
"""
from __future__ import annotations

from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def orthogonal_init(scale: float = jnp.sqrt(2.0)):
    """Orthogonal kernel initialiser with the given gain."""
    return nn.initializers.orthogonal(scale)


class ConcatDense(nn.Module):
    """`Dense` over the concatenation of `parts`, without materialising it.

    `concat(parts) @ W + b` is computed as `Σ_i part_i @ W_i + b` with `W_i` the matching rows of one
    kernel, and the parts broadcast against each other. A critic scoring n actions per state then
    multiplies the state by its rows of W once per state instead of once per action: obs [B, 1, d_s]
    with actions [B, n, d_a] costs a [B, d_s] and a [B·n, d_a] matmul, not a [B·n, d_s + d_a] one.
    The parameters (`kernel` [Σ d_i, features], `bias`) are those of `nn.Dense` on the concatenation.
    """

    features: int
    kernel_init: Callable = nn.initializers.lecun_normal()
    dtype: Any = None

    @nn.compact
    def __call__(self, parts: Sequence[jax.Array]) -> jax.Array:
        sizes = [p.shape[-1] for p in parts]
        kernel = self.param("kernel", self.kernel_init, (sum(sizes), self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        dtype = self.dtype or jnp.result_type(*parts, jnp.float32)
        out, start = bias.astype(dtype), 0
        for part, size in zip(parts, sizes):
            out = out + part.astype(dtype) @ kernel[start:start + size].astype(dtype)
            start += size
        return out


class MLP(nn.Module):
    """Dense layers with an activation between them and optional LayerNorm after each hidden one.

    The input is an array, or a tuple of arrays that the first layer treats as their (broadcast)
    concatenation without building it (`ConcatDense`).
    """

    hidden_sizes: Sequence[int]
    output_size: int | None = None
    activation: Callable = nn.relu
    layer_norm: bool = False
    orthogonal: bool = False
    final_scale: float = 1.0
    dtype: Any = None  # compute dtype of the matmuls (e.g. jnp.bfloat16); parameters stay float32

    @nn.compact
    def __call__(self, x) -> jax.Array:
        kinit = orthogonal_init() if self.orthogonal else nn.initializers.lecun_normal()
        sizes = list(self.hidden_sizes) + ([self.output_size] if self.output_size is not None else [])
        for i, size in enumerate(sizes):
            if i == len(self.hidden_sizes):  # the output layer
                kinit = orthogonal_init(self.final_scale) if self.orthogonal else nn.initializers.lecun_normal()
            if isinstance(x, (tuple, list)):
                x = ConcatDense(size, kernel_init=kinit, dtype=self.dtype, name=f"Dense_{i}")(x)
            else:
                x = nn.Dense(size, kernel_init=kinit, dtype=self.dtype, name=f"Dense_{i}")(x)
            if i < len(self.hidden_sizes):
                if self.layer_norm:
                    x = nn.LayerNorm(dtype=self.dtype, name=f"LayerNorm_{i}")(x)
                x = self.activation(x)
        return x.astype(jnp.float32) if self.dtype is not None else x


class QNetwork(nn.Module):
    """Q(s, a) for continuous actions: an MLP over the concatenation [s, a], returning a scalar.

    `obs` [..., d_s] and `action` [..., d_a] broadcast against each other: obs [B, 1, d_s] with
    action [B, n, d_a] scores n actions per state and returns [B, n].
    """

    hidden_sizes: Sequence[int]
    layer_norm: bool = False
    orthogonal: bool = False
    dtype: Any = None

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        # obs may have size-1 axes where action has several (one state, many actions): then the first
        # layer broadcasts s·W_s instead of copying the state per action. Same function and parameters.
        x = (obs, action) if obs.shape[:-1] != action.shape[:-1] else jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden_sizes, 1, layer_norm=self.layer_norm, orthogonal=self.orthogonal,
                   final_scale=1e-2 if self.orthogonal else 1.0, dtype=self.dtype)(x)[..., 0]


class CriticEnsemble(nn.Module):
    """`num_critics` independent Q networks evaluated in one batched pass.

    Returns q_values of shape [num_critics, *batch]. Parameters get a leading ensemble axis,
    so every member is one slice of the same matmuls rather than a separate kernel launch.
    """

    hidden_sizes: Sequence[int]
    num_critics: int = 2
    layer_norm: bool = False
    orthogonal: bool = False
    dtype: Any = None  # compute dtype of the critics' matmuls; None = float32

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return ensemble(self.hidden_sizes, self.layer_norm, self.orthogonal, self.dtype)(obs, action)


class DiscreteQNetwork(nn.Module):
    """Q(s, ·) for discrete actions: an MLP from s to one value per action."""

    hidden_sizes: Sequence[int]
    num_actions: int
    layer_norm: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden_sizes, self.num_actions, layer_norm=self.layer_norm)(obs)


class TanhGaussianPolicy(nn.Module):
    """π(a|s) = tanh(N(μ(s), σ(s))), rescaled to [action_low, action_high].

    Returns (mean, log_std) of the pre-tanh Gaussian; use `sample_tanh_gaussian` and
    `deterministic_action` to get actions.
    """

    hidden_sizes: Sequence[int]
    action_size: int
    layer_norm: bool = False
    orthogonal: bool = False

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = MLP(self.hidden_sizes, layer_norm=self.layer_norm, orthogonal=self.orthogonal)(obs)
        kinit = orthogonal_init(1e-2) if self.orthogonal else nn.initializers.lecun_normal()
        mean = nn.Dense(self.action_size, kernel_init=kinit)(x)
        log_std = nn.Dense(self.action_size, kernel_init=kinit)(x)
        # Soft clamp keeps gradients alive at the bounds, unlike a hard clip.
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1.0)
        return mean, log_std


def gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of a diagonal Gaussian, summed over the last axis."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def tanh_log_det_jacobian(u: jax.Array) -> jax.Array:
    """Σ log(1 - tanh(u)^2), in the stable form 2 (log 2 - u - softplus(-2u))."""
    return jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def _rescale(a: jax.Array, low: float, high: float) -> jax.Array:
    return low + 0.5 * (a + 1.0) * (high - low)


def sample_tanh_gaussian(key: jax.Array, mean: jax.Array, log_std: jax.Array,
                         low: float = -1.0, high: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample a = rescale(tanh(u)) and its log-density log π(a|s).

    The affine rescale to [low, high] adds -Σ log((high-low)/2) to the log-density.
    """
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    log_prob = gaussian_log_prob(u, mean, log_std) - tanh_log_det_jacobian(u)
    scale = 0.5 * (high - low)
    log_prob = log_prob - mean.shape[-1] * jnp.log(scale)
    return _rescale(jnp.tanh(u), low, high), log_prob


def tanh_gaussian_log_prob(action: jax.Array, mean: jax.Array, log_std: jax.Array,
                           low: float = -1.0, high: float = 1.0, eps: float = 1e-6) -> jax.Array:
    """log π(a|s) of a given action in [low, high]; used for behaviour cloning on dataset actions."""
    scale = 0.5 * (high - low)
    y = jnp.clip((action - low) / scale - 1.0, -1.0 + eps, 1.0 - eps)
    u = jnp.arctanh(y)
    return gaussian_log_prob(u, mean, log_std) - tanh_log_det_jacobian(u) - mean.shape[-1] * jnp.log(scale)


def deterministic_action(mean: jax.Array, low: float = -1.0, high: float = 1.0) -> jax.Array:
    """The policy's mode-like action rescale(tanh(μ)), used for evaluation."""
    return _rescale(jnp.tanh(mean), low, high)


def policy_action(actor: nn.Module, actor_params, obs: jax.Array, key: jax.Array, low: float, high: float,
                  deterministic: bool = False) -> jax.Array:
    """The action of a `TanhGaussianPolicy`: a sample, or rescale(tanh(μ)) when deterministic."""
    mean, log_std = actor.apply(actor_params, obs)
    if deterministic:
        return deterministic_action(mean, low, high)
    return sample_tanh_gaussian(key, mean, log_std, low, high)[0]
