"""A functional replay buffer that lives on the device (brax-style init / insert / sample).

Transitions are stored time-major as ``[T, N, ...]``: ``N`` streams (the parallel
environments) and ``T = capacity // N`` time slots used as a ring. Every insert writes
``S`` consecutive slots for all streams, so writes never mix streams and the ``N`` axis
can be sharded across devices (each device writes only its own environments); a sample
draws ``(slot, stream)`` pairs uniformly over the filled part.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayBuffer:
    data: Any  # pytree of [T, N, ...] arrays
    position: jax.Array  # int32: the next time slot to write
    size: jax.Array  # int32: filled time slots (<= T)

    @property
    def slots(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[0]

    @property
    def streams(self) -> int:
        return jax.tree.leaves(self.data)[0].shape[1]


def init(example: Any, capacity: int, streams: int) -> ReplayBuffer:
    """An empty buffer for ``capacity`` transitions shaped like ``example`` (one transition)."""
    slots = capacity // streams
    if slots < 1:
        raise ValueError(f"capacity {capacity} is smaller than the number of streams {streams}")
    data = jax.tree.map(lambda x: jnp.zeros((slots, streams) + jnp.shape(x), jnp.asarray(x).dtype), example)
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def insert(buffer: ReplayBuffer, batch: Any) -> ReplayBuffer:
    """Write ``batch`` (leaves ``[S, N, ...]``, ``S <= T``) at the ring position."""
    steps = jax.tree.leaves(batch)[0].shape[0]
    if steps > buffer.slots:
        raise ValueError(f"cannot insert {steps} steps into a ring of {buffer.slots} slots")
    index = (buffer.position + jnp.arange(steps)) % buffer.slots
    data = jax.tree.map(lambda old, new: old.at[index].set(new.astype(old.dtype)), buffer.data, batch)
    return buffer.replace(
        data=data,
        position=(buffer.position + steps) % buffer.slots,
        size=jnp.minimum(buffer.size + steps, buffer.slots),
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Any:
    """``batch_size`` transitions drawn uniformly (with replacement) from the filled slots."""
    k_slot, k_stream = jax.random.split(key)
    slot = jax.random.randint(k_slot, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    stream = jax.random.randint(k_stream, (batch_size,), 0, buffer.streams)
    return jax.tree.map(lambda x: x[slot, stream], buffer.data)


def sample_segments(buffer: ReplayBuffer, key: jax.Array, batch_size: int, length: int) -> Any:
    """``batch_size`` runs of ``length`` consecutive time slots of one stream each (leaves
    ``[B, length, ...]``), their starts drawn uniformly (with replacement) over the filled part
    such that the whole run lies in it, oldest to newest, never across the ring's write head.

    A run may still cross an episode end (an auto-reset inside the stream): the transitions
    say where (the learner cuts there). Needs ``buffer.size >= length`` to be exact; earlier
    runs would read unwritten slots (the training config keeps ``length <= collect_steps``).
    """
    k_slot, k_stream = jax.random.split(key)
    start = jax.random.randint(k_slot, (batch_size,), 0, jnp.maximum(buffer.size - length + 1, 1))
    oldest = (buffer.position - buffer.size) % buffer.slots
    slot = (oldest + start[:, None] + jnp.arange(length)) % buffer.slots  # [B, length]
    stream = jax.random.randint(k_stream, (batch_size, 1), 0, buffer.streams)
    return jax.tree.map(lambda x: x[slot, stream], buffer.data)
