"""Pooling token latents [B, T, D] (+ mask [B, T]) into the filter's input z [B, Z].

``mean`` is the paper's main choice; ``attention`` (its ablation) is a cross-attention layer
with learned queries, trained jointly with the HJ actor and critic. Both are flax modules
(``init``/``apply``; mean pooling has no parameters) so the actor and critic take
``pooling.apply(params, tokens, mask)`` as they take the GT observation today.

``modality`` (beyond the paper) is the masked mean of each of the encoder's token segments
(``Encoder.token_segments``: image, text, robot state), concatenated: [B, S * D]. pi0.5's VLM
mixes text and state into every position before the paper mean-pools; an encoder without
cross-modal layers (the default one) does not, and one mean over 128 image tokens, ~10 text
tokens and 1 state token leaves the constraint and the robot state as a 1% shift of the image
channels they share. Per-modality means keep each one whole, still without parameters.

Masked tokens (mask False: padding) never change the output: they are zeroed before use
and get zero weight. A row with no real token at all is a caller bug (every encoder emits
image tokens): :func:`mean_pool` raises ValueError on it when called eagerly; under
``jit`` (no Python control flow on values) both poolings return a NaN-free zero vector
for such a row, so gradients stay finite.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

POOLINGS = ("mean", "attention", "modality")


def _check_shapes(tokens: jax.Array, mask: jax.Array) -> None:
    if tokens.ndim != 3 or mask.shape != tokens.shape[:2]:
        raise ValueError(f"pooling needs tokens [B, T, D] and mask [B, T], got {tokens.shape} and {mask.shape}")


def _check_rows(mask: jax.Array) -> None:
    if isinstance(mask, jax.core.Tracer):
        return  # under jit: all-masked rows pool to zero (see the module docstring)
    empty = np.flatnonzero(~np.any(np.asarray(mask), axis=1))
    if empty.size:
        raise ValueError(f"rows {empty.tolist()} have no unmasked token (mask all False): nothing to pool")


def mean_pool(tokens: jax.Array, mask: jax.Array) -> jax.Array:
    """Masked mean over T: ``sum_t mask*tokens / sum_t mask`` -> [B, D]."""
    tokens, mask = jnp.asarray(tokens), jnp.asarray(mask, dtype=bool)
    _check_shapes(tokens, mask)
    _check_rows(mask)
    weights = mask.astype(tokens.dtype)[..., None]
    total = jnp.sum(jnp.where(mask[..., None], tokens, 0.0), axis=1)
    return total / jnp.maximum(jnp.sum(weights, axis=1), 1.0)


def _segment_counts(segments) -> tuple[int, ...]:
    """Modality pooling's token counts (``Encoder.token_segments``), required."""
    if not segments:
        raise ValueError("modality pooling needs the encoder's token segments (Encoder.token_segments)")
    return tuple(int(c) for c in segments)


def modality_pool(tokens: jax.Array, mask: jax.Array, segments) -> jax.Array:
    """:func:`mean_pool` of each segment of T (``segments``: token counts in order, summing to
    T), concatenated -> [B, len(segments) * D]."""
    tokens, mask = jnp.asarray(tokens), jnp.asarray(mask, dtype=bool)
    _check_shapes(tokens, mask)
    counts = _segment_counts(segments)
    if min(counts) < 1 or sum(counts) != tokens.shape[1]:
        raise ValueError(f"segments {counts} must be positive token counts summing to T={tokens.shape[1]}")
    bounds = np.cumsum([0, *counts])
    return jnp.concatenate([mean_pool(tokens[:, a:b], mask[:, a:b]) for a, b in zip(bounds[:-1], bounds[1:])],
                           axis=1)


class MeanPooling(nn.Module):
    """:func:`mean_pool` as a (parameter-free) flax module: [B, T, D] -> [B, D]."""

    @nn.compact
    def __call__(self, tokens: jax.Array, mask: jax.Array) -> jax.Array:
        return mean_pool(tokens, mask)


class ModalityPooling(nn.Module):
    """:func:`modality_pool` as a (parameter-free) flax module: [B, T, D] -> [B, S * D]."""

    segments: tuple[int, ...]

    @nn.compact
    def __call__(self, tokens: jax.Array, mask: jax.Array) -> jax.Array:
        return modality_pool(tokens, mask, self.segments)


class AttentionPooling(nn.Module):
    """Cross-attention pooling: ``num_queries`` learned queries attend (multi-head) over the
    unmasked tokens; output [B, num_queries * out_dim] (out_dim defaults to D)."""

    num_queries: int = 1
    num_heads: int = 4
    qkv_features: int | None = None  # default: D (must divide by num_heads)
    out_dim: int | None = None

    @nn.compact
    def __call__(self, tokens: jax.Array, mask: jax.Array) -> jax.Array:
        tokens, mask = jnp.asarray(tokens, jnp.float32), jnp.asarray(mask, dtype=bool)
        _check_shapes(tokens, mask)
        batch, _, width = tokens.shape
        features = self.qkv_features or width
        if self.num_queries < 1 or features % self.num_heads:
            raise ValueError(
                f"attention pooling: num_queries={self.num_queries} must be >= 1 and "
                f"qkv_features={features} must divide by num_heads={self.num_heads}"
            )
        out_dim = self.out_dim or width
        queries = self.param("queries", nn.initializers.normal(1.0), (self.num_queries, width))
        queries = jnp.broadcast_to(queries, (batch, self.num_queries, width))
        tokens = jnp.where(mask[..., None], tokens, 0.0)  # padding cannot leak (not even NaN)
        attn_mask = jnp.broadcast_to(mask[:, None, None, :], (batch, 1, self.num_queries, mask.shape[1]))
        pooled = nn.MultiHeadDotProductAttention(
            num_heads=self.num_heads, qkv_features=features, out_features=out_dim
        )(queries, tokens, mask=attn_mask)
        any_token = jnp.any(mask, axis=1)[:, None, None]
        pooled = jnp.where(any_token, pooled, 0.0)
        return pooled.reshape(batch, self.num_queries * out_dim)


def filter_input(tokens, mask, pooling: str, segments=None) -> np.ndarray:
    """The one definition of a VL filter's input from token latents ``[B, T, D]`` + mask
    ``[B, T]`` (used by latent builds, training and deployment alike):

    - ``mean``: the masked mean ``z`` ``[B, D]`` (the paper's; cached as is);
    - ``modality``: :func:`modality_pool` over ``segments`` (the encoder's token counts per
      modality, required), ``[B, S * D]`` (cached as is);
    - ``attention``: the tokens with the mask as one more channel, ``[B, T, D + 1]`` (masked
      tokens zeroed): the filter's own :class:`AttentionPooling` reads them
      (:func:`split_filter_input`), so actor and critic still take one array.
    """
    if pooling == "mean":
        return np.asarray(mean_pool(tokens, mask))
    if pooling == "modality":
        return np.asarray(modality_pool(tokens, mask, segments))
    if pooling == "attention":
        tokens, mask = np.asarray(tokens, np.float32), np.asarray(mask, bool)
        _check_shapes(tokens, mask)
        tokens = np.where(mask[..., None], tokens, 0.0)
        return np.concatenate([tokens, mask[..., None].astype(np.float32)], axis=-1)
    raise ValueError(f"pooling={pooling!r} is not one of {', '.join(POOLINGS)}")


def split_filter_input(x: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``[..., T, D + 1]`` (attention pooling's filter input) -> tokens ``[..., T, D]``, mask ``[..., T]``."""
    return x[..., :-1], x[..., -1] > 0.5


def make_pooling(name: str, *, num_queries: int = 1, num_heads: int = 4, out_dim: int | None = None,
                 segments: tuple[int, ...] | None = None) -> nn.Module:
    """The pooling module called ``name`` (one of :data:`POOLINGS`; ``modality`` takes the
    encoder's ``segments``)."""
    if name == "mean":
        return MeanPooling()
    if name == "modality":
        return ModalityPooling(_segment_counts(segments))
    if name == "attention":
        return AttentionPooling(num_queries=num_queries, num_heads=num_heads, out_dim=out_dim)
    raise ValueError(f"pooling={name!r} is not one of {', '.join(POOLINGS)}")
