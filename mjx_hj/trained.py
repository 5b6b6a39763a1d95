"""The deployable filter: trained actor and twin-critic parameters plus a static spec.

A :class:`TrainedFilter` is a jit-able pytree. Its critic values are in the units the
critic was trained in, ``cost_scale * h`` (paper: cost scale 0.1), so a zero level set
is the learned safe-set boundary and a threshold ``eps`` applies to that scale.

A *Single* filter set (``kind="single"``, ``n_filters = K``) stacks K filters along a
leading parameter axis; filter ``k`` guards ``vocabulary[k]`` and was trained on
observations whose constraint code is ``one_hot(k)``. Take ``.single(k)`` or
``jax.vmap`` over the set (``jax.vmap(lambda f: f.value(z))(stack)``) to query it.

On disk (``save`` / :func:`load`): ``params/`` (orbax), ``spec.json``, ``config.json``
(the training config) and ``vocabulary.json`` side by side.
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Any

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
from flax import struct

from mjx_hj.hj import OBJECTIVES
from mjx_hj.networks import Actor, TwinCritic, mean_action, sample_action

OBS_MODES = ("gt", "vl", "toy")
KINDS = ("general", "single")
STORAGE_DTYPES = ("float32", "float16")  # on disk; always float32 in memory


@dataclasses.dataclass(frozen=True)
class FilterSpec:
    """Everything static about a trained filter (hashable, so jit treats it as static)."""

    obs_size: int
    action_size: int
    hidden_size: int
    depth: int
    task: str
    obs_mode: str
    kind: str
    n_filters: int
    vocabulary: tuple[str, ...]
    config_json: str = "{}"
    storage_dtype: str = "float32"
    passthrough_dims: tuple[int, ...] = ()  # action entries the filter takes from a_nom
    objective: str = "avoid"  # the HJ value its critic learned (mjx_hj.hj.OBJECTIVES)

    def __post_init__(self):
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode {self.obs_mode!r} is not one of {list(OBS_MODES)}")
        if self.kind not in KINDS:
            raise ValueError(f"kind {self.kind!r} is not one of {list(KINDS)}")
        if self.storage_dtype not in STORAGE_DTYPES:
            raise ValueError(f"storage_dtype {self.storage_dtype!r} is not one of {list(STORAGE_DTYPES)}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective {self.objective!r} is not one of {list(OBJECTIVES)}")
        if self.n_filters < 1 or (self.kind == "general" and self.n_filters != 1):
            raise ValueError(
                f"n_filters={self.n_filters}: a general filter has exactly 1, a single set >= 1"
            )
        object.__setattr__(self, "vocabulary", tuple(self.vocabulary))
        object.__setattr__(self, "passthrough_dims", tuple(int(i) for i in self.passthrough_dims))

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "FilterSpec":
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(names - set(values) - {"config_json", "storage_dtype", "passthrough_dims", "objective"})
        unknown = sorted(set(values) - names)
        if missing or unknown:
            raise ValueError(f"filter spec has missing fields {missing} / unknown fields {unknown}")
        return cls(**values)

    def actor(self) -> Actor:
        return Actor(self.action_size, self.hidden_size, self.depth)

    def critic(self) -> TwinCritic:
        return TwinCritic(self.hidden_size, self.depth)


def init_params(spec: FilterSpec, key: jax.Array) -> tuple[Any, Any]:
    """Fresh (actor, critic) parameters of one filter for ``spec``."""
    ka, kc = jax.random.split(key)
    z = jnp.zeros((spec.obs_size,), jnp.float32)
    a = jnp.zeros((spec.action_size,), jnp.float32)
    return spec.actor().init(ka, z), spec.critic().init(kc, z, a)


@struct.dataclass
class TrainedFilter:
    actor_params: Any  # leading axis K when several Single filters are stacked
    critic_params: Any
    spec: FilterSpec = struct.field(pytree_node=False)

    def _check_unstacked(self) -> None:
        kernel = self.actor_params["params"]["mlp"]["out"]["kernel"]
        if kernel.ndim != 2:
            raise ValueError(
                f"this is a stack of {self.spec.n_filters} Single filters: take .single(k) "
                "or jax.vmap over the stack before querying it"
            )

    def q(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``min_i Q_i(z, a)`` (the conservative twin), broadcasting leading dims: ``[...]``."""
        self._check_unstacked()
        return jnp.min(self.spec.critic().apply(self.critic_params, obs, action), axis=-1)

    def _policy(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        self._check_unstacked()
        return self.spec.actor().apply(self.actor_params, obs)

    def mean_action(self, obs: jax.Array) -> jax.Array:
        """The actor's deterministic action ``tanh(mu(z))``: ``[..., A]``."""
        return mean_action(self._policy(obs)[0])

    def value(self, obs: jax.Array) -> jax.Array:
        """``V(z) = Q(z, mean_action(z))``, the actor standing in for ``max_a``: ``[...]``."""
        return self.q(obs, self.mean_action(obs))

    def sample_actions(self, obs: jax.Array, key: jax.Array, n: int) -> jax.Array:
        """``n`` actions from the stochastic actor: ``[n, ..., A]``."""
        mu, log_std = self._policy(obs)
        return sample_action(mu, log_std, key, (n,))[0]

    def single(self, k: int) -> "TrainedFilter":
        """The ``k``-th filter of a stacked Single set (it guards ``vocabulary[k]``)."""
        if self.spec.n_filters == 1:
            if k != 0:
                raise ValueError(f"filter index {k} out of range: this filter is not a stack")
            return self
        if not 0 <= k < self.spec.n_filters:
            raise ValueError(f"filter index {k} out of range [0, {self.spec.n_filters})")
        take = lambda x: x[k]  # noqa: E731
        return TrainedFilter(
            jax.tree.map(take, self.actor_params),
            jax.tree.map(take, self.critic_params),
            dataclasses.replace(self.spec, n_filters=1),
        )

    def save(self, path: str | os.PathLike) -> None:
        """Write ``params/`` (orbax) with ``spec.json``, ``config.json``, ``vocabulary.json``.

        Parameters are stored in ``spec.storage_dtype`` (float16 halves the files that ship).
        """
        path = os.path.abspath(os.fspath(path))
        os.makedirs(path, exist_ok=True)
        dtype = jnp.dtype(self.spec.storage_dtype)
        params = jax.tree.map(lambda x: jnp.asarray(x).astype(dtype),
                              {"actor": self.actor_params, "critic": self.critic_params})
        with ocp.StandardCheckpointer() as checkpointer:
            checkpointer.save(os.path.join(path, "params"), params, force=True)
            checkpointer.wait_until_finished()
        _write(os.path.join(path, "config.json"), self.spec.config_json)
        _write(os.path.join(path, "vocabulary.json"), json.dumps(list(self.spec.vocabulary)))
        _write(os.path.join(path, "spec.json"), self.spec.to_json())  # last: marks completeness


def _write(path: str, text: str) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)


def abstract_params(spec: FilterSpec) -> dict[str, Any]:
    """Shapes of the stored ``{"actor", "critic"}`` parameters that ``spec`` implies
    (stacked if K > 1, in ``spec.storage_dtype``)."""
    actor, critic = jax.eval_shape(lambda: init_params(spec, jax.random.key(0)))
    lead = (spec.n_filters,) if spec.n_filters > 1 else ()
    dtype = jnp.dtype(spec.storage_dtype)
    as_stored = lambda s: jax.ShapeDtypeStruct(lead + s.shape, dtype)  # noqa: E731
    return jax.tree.map(as_stored, {"actor": actor, "critic": critic})


def _differences(stored: Any, expected: Any) -> list[str]:
    """Human-readable list of leaves whose presence or shape differ."""
    flat_stored = {jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_leaves_with_path(stored)}
    flat_expected = {
        jax.tree_util.keystr(p): x for p, x in jax.tree_util.tree_leaves_with_path(expected)
    }
    lines = [f"{k} missing" for k in sorted(set(flat_expected) - set(flat_stored))]
    lines += [f"{k} unexpected" for k in sorted(set(flat_stored) - set(flat_expected))]
    for k in sorted(set(flat_stored) & set(flat_expected)):
        s, e = tuple(flat_stored[k].shape), tuple(flat_expected[k].shape)
        if s != e:
            lines.append(f"{k} stored {s}, spec implies {e}")
    return lines


def load(path: str | os.PathLike, **expected: Any) -> TrainedFilter:
    """Load a filter written by :meth:`TrainedFilter.save`.

    Keyword arguments name spec fields the caller requires (``load(p, task="safe_grab",
    obs_mode="gt")``). Raises ``FileNotFoundError`` for a missing directory and
    ``ValueError`` naming the problem for partial or corrupt files, for parameters that
    do not match the stored spec, and for spec fields that differ from ``expected``.
    """
    path = os.path.abspath(os.fspath(path))
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no trained filter at {path} (directory missing)")
    missing = [n for n in ("spec.json", "params") if not os.path.exists(os.path.join(path, n))]
    if missing:
        raise ValueError(f"trained filter at {path} is incomplete: {missing} missing")
    try:
        with open(os.path.join(path, "spec.json")) as f:
            spec = FilterSpec.from_dict(json.load(f))
    except (json.JSONDecodeError, TypeError, ValueError) as err:
        raise ValueError(f"trained filter at {path}: spec.json is corrupt ({err})") from None
    unknown = sorted(set(expected) - {f.name for f in dataclasses.fields(FilterSpec)})
    if unknown:
        raise ValueError(f"load(): unknown spec fields {unknown}")
    differ = [
        f"{k}: stored {getattr(spec, k)!r}, expected {v!r}"
        for k, v in expected.items()
        if getattr(spec, k) != (tuple(v) if isinstance(v, list) else v)
    ]
    if differ:
        raise ValueError(f"trained filter at {path} does not match: " + "; ".join(differ))
    target = abstract_params(spec)
    params_dir = os.path.join(path, "params")
    with ocp.StandardCheckpointer() as checkpointer:
        try:
            stored = checkpointer.metadata(params_dir).item_metadata
        except Exception as err:  # orbax raises several types for damaged checkpoints
            raise ValueError(f"trained filter at {path}: params are corrupt ({err})") from None
        if stored is None:
            raise ValueError(f"trained filter at {path}: params are corrupt (no readable metadata)")
        stored = stored.tree
        differ = _differences(stored, target)
        if differ:
            raise ValueError(
                f"trained filter at {path}: parameters do not match spec.json "
                f"(hidden_size={spec.hidden_size}, depth={spec.depth}, obs_size={spec.obs_size}, "
                f"action_size={spec.action_size}, n_filters={spec.n_filters}): " + "; ".join(differ[:8])
            )
        # Restore onto this process's default device: the stored sharding names the device that
        # saved it (a GPU for the shipped filters), which orbax refuses to map onto a CPU.
        device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        target = jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device), target)
        try:
            params = checkpointer.restore(params_dir, target)
        except Exception as err:
            raise ValueError(f"trained filter at {path}: params are corrupt ({err})") from None
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    return TrainedFilter(params["actor"], params["critic"], spec)
