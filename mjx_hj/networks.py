"""The HJ safety actor and twin critics (flax linen).

Both take a representation ``z`` of any size and any leading dims: GT observations
(robot state, object poses, constraint multi-hot) or pooled VL latents; nothing here
knows where ``z`` came from. Defaults follow the paper's table (GT path): MLP hidden
size 512, depth 4, ``log sigma`` clipped to [-5, 2].
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0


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


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy: returns ``(mu, log_sigma)`` of the pre-tanh Gaussian."""

    action_size: int
    hidden_size: int = 512
    depth: int = 4

    @nn.compact
    def __call__(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden_size, self.depth, 2 * self.action_size, name="mlp")(z)
        mu, log_std = jnp.split(out, 2, axis=-1)
        return mu, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class TwinCritic(nn.Module):
    """``n_critics`` independent Q-heads ``Q_i(z, a)`` (params stacked on a leading axis,
    evaluated as one batched MLP); returns ``[..., n_critics]``."""

    hidden_size: int = 512
    depth: int = 4
    n_critics: int = 2

    @nn.compact
    def __call__(self, z: jax.Array, action: jax.Array) -> jax.Array:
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
