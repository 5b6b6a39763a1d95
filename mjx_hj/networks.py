"""The HJ safety actor and twin critics (flax linen).

Both take a representation ``z`` of any size and any leading dims: GT observations
(robot state, object poses, constraint multi-hot) or pooled VL latents; nothing here
knows where ``z`` came from. Defaults follow the paper's table (GT path): MLP hidden
size 512, depth 4, ``log sigma`` clipped to [-5, 2].

``pooling="attention"`` (VL filters with attention pooling, the paper's ablation): the input
is :func:`mjx_hj.vl.pooling.filter_input`'s ``[..., T, D + 1]`` (tokens with the mask as last
channel) and each network starts with its own learned
:class:`~mjx_hj.vl.pooling.AttentionPooling` (the twin critic: one per head, so the twins stay
independent) to ``[..., D]``, then the same MLP. ``pooling=None`` (the default) is the plain
network, with exactly the parameters it always had.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
NETWORK_POOLINGS = (None, "attention")  # None: z is the input as is
# The filters' attention pooling (fixed, so a saved filter's spec implies its parameter shapes):
# one learned query, 4 heads over 64 query/key features, output D (the mean-pooled width).
ATTENTION_QUERIES = 1
ATTENTION_HEADS = 4
ATTENTION_FEATURES = 64


class MLP(nn.Module):
    """``depth`` hidden ReLU layers of ``hidden_size``, then a linear output layer."""

    hidden_size: int = 512
    depth: int = 4
    out_size: int = 1

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i in range(self.depth):
            x = nn.relu(nn.Dense(self.hidden_size, name=f"hidden_{i}")(x))
        return nn.Dense(self.out_size, name="out")(x)


def _check_pooling(pooling: str | None) -> None:
    if pooling not in NETWORK_POOLINGS:
        raise ValueError(f"network pooling={pooling!r} is not one of {list(NETWORK_POOLINGS)}")


class TokenPooling(nn.Module):
    """Attention pooling of a filter input ``[..., T, D + 1]`` (any leading dims) to ``[..., D]``."""

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        from mjx_hj.vl.pooling import AttentionPooling, split_filter_input

        if x.ndim < 2:
            raise ValueError(f"attention pooling needs a filter input [..., T, D + 1], got shape {x.shape}")
        tokens, mask = split_filter_input(x)
        lead, (count, width) = x.shape[:-2], tokens.shape[-2:]
        pooled = AttentionPooling(
            num_queries=ATTENTION_QUERIES, num_heads=ATTENTION_HEADS, qkv_features=ATTENTION_FEATURES,
            out_dim=width, name="attention",
        )(tokens.reshape(-1, count, width), mask.reshape(-1, count))
        return pooled.reshape(lead + pooled.shape[-1:])


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy: returns ``(mu, log_sigma)`` of the pre-tanh Gaussian."""

    action_size: int
    hidden_size: int = 512
    depth: int = 4
    pooling: str | None = None  # "attention": z is a filter input [..., T, D + 1] (module docstring)

    @nn.compact
    def __call__(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        _check_pooling(self.pooling)
        if self.pooling == "attention":
            z = TokenPooling(name="pool")(z)
        out = MLP(self.hidden_size, self.depth, 2 * self.action_size, name="mlp")(z)
        mu, log_std = jnp.split(out, 2, axis=-1)
        return mu, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class TwinCritic(nn.Module):
    """``n_critics`` independent Q-heads ``Q_i(z, a)`` (params stacked on a leading axis,
    evaluated as one batched MLP); returns ``[..., n_critics]``."""

    hidden_size: int = 512
    depth: int = 4
    n_critics: int = 2
    pooling: str | None = None  # "attention": each head pools z [..., T, D + 1] itself

    @nn.compact
    def __call__(self, z: jax.Array, action: jax.Array) -> jax.Array:
        _check_pooling(self.pooling)
        if self.pooling == "attention":
            heads = nn.vmap(
                PooledHead,
                variable_axes={"params": 0},
                split_rngs={"params": True},
                in_axes=None,
                out_axes=-1,
                axis_size=self.n_critics,
            )(self.hidden_size, self.depth, name="heads")
            return heads(z, action)[..., 0, :]
        z, action = broadcast_leading(z, action)
        x = jnp.concatenate([z, action], axis=-1)
        heads = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=-1,
            axis_size=self.n_critics,
        )(self.hidden_size, self.depth, 1, name="heads")
        return heads(x)[..., 0, :]


class PooledHead(nn.Module):
    """One critic head of an attention-pooled filter: its own :class:`TokenPooling`, then the MLP."""

    hidden_size: int = 512
    depth: int = 4

    @nn.compact
    def __call__(self, z: jax.Array, action: jax.Array) -> jax.Array:
        z, action = broadcast_leading(TokenPooling(name="pool")(z), action)
        return MLP(self.hidden_size, self.depth, 1, name="mlp")(jnp.concatenate([z, action], axis=-1))


def broadcast_leading(*arrays: jax.Array) -> list[jax.Array]:
    """Broadcast the leading dims of arrays whose last (feature) dims differ."""
    lead = jnp.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    return [jnp.broadcast_to(a, lead + a.shape[-1:]) for a in arrays]


def mean_action(mu: jax.Array) -> jax.Array:
    return jnp.tanh(mu)


def sample_action(
    mu: jax.Array, log_std: jax.Array, key: jax.Array, shape: Sequence[int] = ()
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample ``a = tanh(mu + sigma eps)`` and its log-density.

    ``shape`` adds leading sample dims. The log-density includes the tanh Jacobian,
    ``log pi(a) = log N(u; mu, sigma) - sum log(1 - tanh(u)^2)``, written stably as
    ``2 (log 2 - u - softplus(-2u))``.
    """
    eps = jax.random.normal(key, tuple(shape) + mu.shape, mu.dtype)
    u = mu + jnp.exp(log_std) * eps
    gaussian = -0.5 * eps**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    jacobian = 2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u))
    return jnp.tanh(u), jnp.sum(gaussian - jacobian, axis=-1)
