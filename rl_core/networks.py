"""Flax networks: MLP, critic ensembles built with `nn.vmap`, tanh-squashed Gaussian policy.

The tanh-Gaussian log-density uses the numerically stable correction
`log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))` (Haarnoja et al. 2018, appendix C).
Deliberately left out: recurrent and convolutional encoders.
"""
from __future__ import annotations

import functools
import math
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


def orthogonal_init(scale: float = math.sqrt(2.0)):
    """Orthogonal kernel initialiser with the given gain."""
    return nn.initializers.orthogonal(scale)


def _sum_to(x: jax.Array, shape: tuple) -> jax.Array:
    """Sum `x` down to `shape` (the reverse of broadcasting it from `shape`)."""
    lead = x.ndim - len(shape)
    x = jnp.sum(x, axis=tuple(range(lead))) if lead else x
    axes = tuple(i for i, n in enumerate(shape) if n == 1 and x.shape[i] != 1)
    return jnp.sum(x, axis=axes, keepdims=True) if axes else x


def gated_matmul(x: jax.Array, w: jax.Array, gate: jax.Array, out_dtype: Any = None, weight_grad_split: int = 1) -> jax.Array:
    """`x @ w` whose gradient w.r.t. `w` counts only the output rows where `gate` is 1.

    The gradient w.r.t. `x` is the ordinary one. The output's rows are `x`'s rows broadcast against
    `gate` (e.g. x [B, 1, d] with gate [n] gives [B, n, features]: one state row serving n actions,
    as in `ConcatDense`). One forward pass then serves two losses: one that trains the weights, and
    one that needs only the input gradient, through weights it treats as constants (the actor's
    loss through the critic, `CQLConfig.merged_actor_pass`). `out_dtype` (e.g. float32 for bf16
    operands) is the accumulation and output dtype; the gradients are computed in the operands' dtype.
    `weight_grad_split`: see `weight_grad`.
    """
    return _gated_matmul(x, w, gate, None if out_dtype is None else jnp.dtype(out_dtype), weight_grad_split)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _gated_matmul(x, w, gate, out_dtype, split):
    return _gated_fwd(x, w, gate, out_dtype, split)[0]


def _gated_fwd(x, w, gate, out_dtype, split):
    rows = jnp.broadcast_shapes(x.shape[:-1], gate.shape)
    return jnp.broadcast_to(_plain_matmul(x, w, out_dtype), rows + w.shape[-1:]), (x, w, gate)


def _gated_bwd(out_dtype, split, res, g):
    x, w, gate = res
    if out_dtype is not None:  # the cotangent back in the operands' dtype, as for an ordinary matmul
        g = g.astype(jnp.result_type(x, w))
    out_shape = x.shape[:-1] + w.shape[-1:]
    dx = (_sum_to(g, out_shape) @ w.T.astype(g.dtype)).astype(x.dtype)
    gg = _sum_to(g * gate[..., None].astype(g.dtype), out_shape)
    return dx, weight_grad(x.astype(gg.dtype), gg, split).astype(w.dtype), jnp.zeros_like(gate)


_gated_matmul.defvjp(_gated_fwd, _gated_bwd)


def weight_grad(x: jax.Array, g: jax.Array, split: int = 1) -> jax.Array:
    """`x^T g` over every leading axis: the weight gradient of `x @ w` for the output cotangent `g`.

    A critic scoring 1 + 3N actions for each of B states has K = B (1 + 3N) rows (7,936 at B 256,
    N 10) and a [256, 256] weight: one GEMM with a long contraction and an output of few tiles,
    which leaves most of a GPU's multiprocessors idle unless the compiler splits the contraction.
    `split` > 1 splits it by hand: the rows become `split` groups, one batched GEMM gives `split`
    partial products (in the operands' dtype, as the unsplit product is: XLA's CPU backend has no
    batched bf16 x bf16 = f32 dot) and a float32 sum adds them. The same function up to rounding;
    used only where K divides by `split` and each group keeps at least 64 rows, else the plain product.
    Measured (`experiments/bench/cql_speed.py --weight-grad-split`, H200, 2026-12-25): no gain worth the
    name (3,333 updates/s unsplit, 3,369 / 3,419 / 3,481 at 4 / 8 / 16, one seed; 11,321 and 11,459 at
    32 seeds, split 8), because XLA's GPU compiler already splits these products 16 ways (the compiled
    HLO's gemm fusions contract [2, 16, 496, 256] operands). Kept as an option, off by default.
    """
    k = math.prod(x.shape[:-1])
    if split <= 1 or k % split or k // split < 64:
        return jnp.einsum("...i,...j->ij", x, g)
    xs, gs = x.reshape(split, k // split, x.shape[-1]), g.reshape(split, k // split, g.shape[-1])
    partial = jnp.einsum("cki,ckj->cij", xs, gs)
    return jnp.sum(partial.astype(jnp.float32), axis=0).astype(jnp.result_type(x, g))


def split_grad_matmul(x: jax.Array, w: jax.Array, out_dtype: Any = None, weight_grad_split: int = 1) -> jax.Array:
    """`x @ w` (as `_plain_matmul`) whose weight gradient is `weight_grad(x, g, weight_grad_split)`."""
    return _split_matmul(x, w, None if out_dtype is None else jnp.dtype(out_dtype), weight_grad_split)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _split_matmul(x, w, out_dtype, split):
    return _plain_matmul(x, w, out_dtype)


def _split_fwd(x, w, out_dtype, split):
    return _plain_matmul(x, w, out_dtype), (x, w)


def _split_bwd(out_dtype, split, res, g):
    x, w = res
    g = g.astype(jnp.result_type(x, w))  # the cotangent in the operands' dtype, as for an ordinary matmul
    dx = (g @ w.T.astype(g.dtype)).astype(x.dtype)
    return dx, weight_grad(x.astype(g.dtype), g, split).astype(w.dtype)


_split_matmul.defvjp(_split_fwd, _split_bwd)


def _plain_matmul(x: jax.Array, w: jax.Array, out_dtype: Any = None) -> jax.Array:
    """`x @ w`, accumulated and returned in `out_dtype` when it is given."""
    return x @ w if out_dtype is None else jnp.matmul(x, w, preferred_element_type=out_dtype)


def _matmul(x: jax.Array, w: jax.Array, gate: jax.Array | None, out_dtype: Any = None, split: int = 1) -> jax.Array:
    """`x @ w`, gated (see `gated_matmul`) unless `gate` is None; `out_dtype`: accumulate and return in it;
    `split` > 1: the weight gradient split as in `weight_grad`."""
    if gate is not None:
        return gated_matmul(x, w, gate, out_dtype, split)
    return _plain_matmul(x, w, out_dtype) if split <= 1 else split_grad_matmul(x, w, out_dtype, split)


@jax.custom_vjp
def _add_gated_bias(y: jax.Array, bias: jax.Array, gate: jax.Array) -> jax.Array:
    """`y + bias`, the bias's gradient summed over the rows where `gate` is 1 only."""
    return y + bias


def _add_gated_bias_fwd(y, bias, gate):
    return y + bias, gate


def _add_gated_bias_bwd(gate, g):
    db = jnp.sum(g * gate[..., None].astype(g.dtype), axis=tuple(range(g.ndim - 1)))
    return g, db, jnp.zeros_like(gate)


_add_gated_bias.defvjp(_add_gated_bias_fwd, _add_gated_bias_bwd)


def _add_bias(y: jax.Array, bias: jax.Array, gate: jax.Array | None) -> jax.Array:
    return y + bias if gate is None else _add_gated_bias(y, bias, gate)


class GatedDense(nn.Module):
    """`nn.Dense` (same parameters) with an optional `param_grad_gate`: see `gated_matmul`.

    `out_dtype` (e.g. float32 under a bf16 `dtype`): the matmul's operands are in `dtype`, its
    accumulation, output and bias add in `out_dtype`.
    """

    features: int
    kernel_init: Callable = nn.initializers.lecun_normal()
    dtype: Any = None
    out_dtype: Any = None
    weight_grad_split: int = 1  # see `weight_grad`

    @nn.compact
    def __call__(self, x: jax.Array, param_grad_gate: jax.Array | None = None) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        dtype = self.dtype or jnp.result_type(x, jnp.float32)
        y = _matmul(x.astype(dtype), kernel.astype(dtype), param_grad_gate, self.out_dtype, self.weight_grad_split)
        return _add_bias(y, bias.astype(self.out_dtype or dtype), param_grad_gate)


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
    out_dtype: Any = None  # as in `GatedDense`
    weight_grad_split: int = 1  # as in `GatedDense`

    @nn.compact
    def __call__(self, parts: Sequence[jax.Array], param_grad_gate: jax.Array | None = None) -> jax.Array:
        sizes = [p.shape[-1] for p in parts]
        kernel = self.param("kernel", self.kernel_init, (sum(sizes), self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        dtype = self.dtype or jnp.result_type(*parts, jnp.float32)
        out_dtype = self.out_dtype or dtype
        out, start = (bias.astype(out_dtype) if param_grad_gate is None else None), 0
        for part, size in zip(parts, sizes):
            term = _matmul(part.astype(dtype), kernel[start:start + size].astype(dtype), param_grad_gate,
                           self.out_dtype, self.weight_grad_split)
            out = term if out is None else out + term
            start += size
        return out if param_grad_gate is None else _add_bias(out, bias.astype(out_dtype), param_grad_gate)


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
    # compute dtype of the matmuls (e.g. jnp.bfloat16); parameters stay float32. The output layer
    # takes its operands in this dtype but accumulates, adds its bias and returns in float32: a bf16
    # output would round a Q value near 240 to a whole number (bf16 keeps 8 significant bits), an
    # error of up to 0.5 in every TD target (sixtieth session; see agents/cql.py)
    dtype: Any = None
    weight_grad_split: int = 1  # split each layer's weight-gradient contraction (`weight_grad`; a GPU speed knob)

    @nn.compact
    def __call__(self, x, param_grad_gate: jax.Array | None = None) -> jax.Array:
        """`param_grad_gate` (rows the weights' gradients count, see `gated_matmul`): None for all."""
        if param_grad_gate is not None and self.layer_norm:
            raise ValueError("param_grad_gate is not supported with layer_norm (LayerNorm's own parameters "
                             "would still get every row's gradient)")
        kinit = orthogonal_init() if self.orthogonal else nn.initializers.lecun_normal()
        sizes = list(self.hidden_sizes) + ([self.output_size] if self.output_size is not None else [])
        for i, size in enumerate(sizes):
            output_layer = i == len(self.hidden_sizes)
            if output_layer:
                kinit = orthogonal_init(self.final_scale) if self.orthogonal else nn.initializers.lecun_normal()
            out_dtype = jnp.float32 if output_layer and self.dtype is not None else None  # see `dtype`
            split = self.weight_grad_split
            if isinstance(x, (tuple, list)):
                x = ConcatDense(size, kernel_init=kinit, dtype=self.dtype, out_dtype=out_dtype,
                                weight_grad_split=split, name=f"Dense_{i}")(x, param_grad_gate)
            elif param_grad_gate is not None or out_dtype is not None or split > 1:  # same parameters as nn.Dense
                x = GatedDense(size, kernel_init=kinit, dtype=self.dtype, out_dtype=out_dtype,
                               weight_grad_split=split, name=f"Dense_{i}")(x, param_grad_gate)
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
    weight_grad_split: int = 1  # see `MLP`

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, param_grad_gate: jax.Array | None = None) -> jax.Array:
        # obs may have size-1 axes where action has several (one state, many actions): then the first
        # layer broadcasts s·W_s instead of copying the state per action. Same function and parameters.
        x = (obs, action) if obs.shape[:-1] != action.shape[:-1] else jnp.concatenate([obs, action], axis=-1)
        return MLP(self.hidden_sizes, 1, layer_norm=self.layer_norm, orthogonal=self.orthogonal,
                   final_scale=1e-2 if self.orthogonal else 1.0, dtype=self.dtype,
                   weight_grad_split=self.weight_grad_split)(x, param_grad_gate)[..., 0]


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
    weight_grad_split: int = 1  # see `MLP`

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, param_grad_gate: jax.Array | None = None) -> jax.Array:
        """`param_grad_gate`: see `gated_matmul` (same for every member)."""
        ensemble = nn.vmap(
            QNetwork,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        return ensemble(self.hidden_sizes, self.layer_norm, self.orthogonal, self.dtype,
                        self.weight_grad_split)(obs, action, param_grad_gate)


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
