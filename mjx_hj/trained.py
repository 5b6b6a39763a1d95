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

Integrity: ``save`` records a sha256 of the parameters as stored (:func:`params_sha256`) in
``spec.json`` (``params_sha256``); ``load`` recomputes it after the restore and refuses a
mismatch (orbax/TensorStore do not notice flipped bytes: a damaged Safe Grab filter loaded with
values up to 6e4 and NaNs, and evaluated as perfect), and refuses parameters that are not all
finite. A spec without the hash (filters saved before it existed) loads with an
:class:`UnverifiedFilterWarning`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import numbers
import os
import re
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from flax import struct

from mjx_hj import outputs, validation
from mjx_hj.errors import drop_failed_reads, one_line, storage_error
from mjx_hj.hj import OBJECTIVES
from mjx_hj.networks import Actor, TwinCritic, mean_action, sample_action
from mjx_hj.safety_filter import FILTER_KINDS

OBS_MODES = ("gt", "vl", "toy")
STORAGE_DTYPES = ("float32", "float16")  # on disk; always float32 in memory
HASH_SCHEME = b"mjx-hj params sha256 v1\n"  # bump if what params_sha256 covers changes
_SHA256_HEX = re.compile(r"[0-9a-f]{64}")


class UnverifiedFilterWarning(UserWarning):
    """A filter was loaded whose spec.json records no params hash, so damage goes unnoticed."""


def params_sha256(params: Any) -> str:
    """The sha256 (hex) of a parameter pytree as stored: every leaf in tree-path order, each
    as its path, dtype and shape followed by its little-endian bytes.

    Hash the arrays in the storage dtype (what ``save`` writes and ``load`` restores), so
    the value identifies the bytes on disk, independent of how orbax lays them out.
    """
    digest = hashlib.sha256(HASH_SCHEME)
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        array = np.ascontiguousarray(jax.device_get(leaf))
        array = array.astype(array.dtype.newbyteorder("<"), copy=False)
        header = json.dumps([jax.tree_util.keystr(path), array.dtype.name, list(array.shape)])
        data = array.tobytes()
        for chunk in (header.encode(), data):
            digest.update(len(chunk).to_bytes(8, "little"))
            digest.update(chunk)
    return digest.hexdigest()


def nonfinite_leaves(params: Any) -> list[str]:
    """``"<path>: <n> of <size>"`` for every leaf with non-finite values."""
    found = []
    for path, leaf in jax.tree_util.tree_leaves_with_path(params):
        bad = int(np.size(leaf) - np.count_nonzero(np.isfinite(np.asarray(leaf))))
        if bad:
            found.append(f"{jax.tree_util.keystr(path)}: {bad} of {np.size(leaf)}")
    return found


def _count(name: str, value: Any, low: int) -> int:
    """An integer spec field (numpy integers accepted) ``>= low``, as a Python int."""
    if isinstance(value, numbers.Integral) and not isinstance(value, bool):
        value = int(value)
    return validation.integer(name, value, low)


def _strings(name: str, value: Any) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{name}={value!r} must be a list of strings")
    return tuple(value)


@dataclasses.dataclass(frozen=True)
class VLSpec:
    """What a VL filter's input ``z`` depends on (recorded in its spec; a VL filter refuses
    another encoder, pooling or render setting, because its ``z`` would mean something else)."""

    encoder: str  # the spec make_encoder was given: "default", "gt", "hf:<dir>"
    encoder_id: str  # Encoder.encoder_id
    encoder_weights_hash: str  # Encoder.weights_hash
    pooling: str  # mjx_hj.vl.pooling.POOLINGS: "mean" (z = masked mean), "modality" (a mean per segment) or "attention" (tokens in)
    image_size: int  # views rendered square at this size
    multisamples: int  # the views' MSAA samples (0: off)
    views: tuple[str, ...]  # cameras, in encoder order (envs.render.FILTER_VIEWS)
    token_dim: int  # D
    num_tokens: int  # T for len(views) views
    # modality pooling only: the encoder's token count per modality (Encoder.token_segments),
    # summing to num_tokens; () for the other poolings (so older records read the same)
    segments: tuple[int, ...] = ()

    def __post_init__(self):
        for name in ("encoder", "encoder_id", "encoder_weights_hash", "pooling"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"vl.{name}={getattr(self, name)!r} must be a non-empty string")
        from mjx_hj.vl.pooling import POOLINGS  # flax only: no torch

        if self.pooling not in POOLINGS:
            raise ValueError(f"vl.pooling {self.pooling!r} is not one of {list(POOLINGS)}")
        for name in ("image_size", "token_dim", "num_tokens"):
            object.__setattr__(self, name, _count(f"vl.{name}", getattr(self, name), 1))
        object.__setattr__(self, "multisamples", _count("vl.multisamples", self.multisamples, 0))
        object.__setattr__(self, "views", _strings("vl.views", self.views))
        if isinstance(self.segments, (str, bytes)) or not isinstance(self.segments, (list, tuple)):
            raise ValueError(f"vl.segments={self.segments!r} must be a list of token counts")
        object.__setattr__(self, "segments", tuple(_count("vl.segments", c, 1) for c in self.segments))
        if (self.pooling == "modality") != bool(self.segments):
            raise ValueError(f"vl.segments={list(self.segments)} with pooling {self.pooling!r}: modality pooling "
                             "(and only it) records the encoder's token count per modality")
        if self.segments and sum(self.segments) != self.num_tokens:
            raise ValueError(f"vl.segments={list(self.segments)} must sum to vl.num_tokens={self.num_tokens}")

    @property
    def pooled_width(self) -> int:
        """The width of a pooled ``z`` (``obs_size`` of the filter): D, or S * D for modality pooling."""
        return self.token_dim * max(1, len(self.segments))

    def differences(self, other: "VLSpec") -> list[str]:
        """Fields where ``other`` (e.g. the encoder at hand) differs from this record."""
        return [f"{f.name}: filter {getattr(self, f.name)!r}, given {getattr(other, f.name)!r}"
                for f in dataclasses.fields(self) if getattr(self, f.name) != getattr(other, f.name)]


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
    vl: VLSpec | None = None  # obs_mode "vl": the encoder, pooling and views its z comes from
    # sha256 of the stored params (params_sha256); None: unrecorded (unverified on load). Not
    # part of equality or the hash: it describes the params, not the static networks, so two
    # filters of one spec share jit caches.
    params_sha256: str | None = dataclasses.field(default=None, compare=False)

    def __post_init__(self):
        for name in ("obs_size", "action_size", "hidden_size", "depth", "n_filters"):
            object.__setattr__(self, name, _count(name, getattr(self, name), 1))
        for name in ("task", "obs_mode", "kind", "config_json", "storage_dtype", "objective"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"{name}={getattr(self, name)!r} must be a string")
        if not self.task:
            raise ValueError("task must be a non-empty string")
        if self.params_sha256 is not None and not (
            isinstance(self.params_sha256, str) and _SHA256_HEX.fullmatch(self.params_sha256)
        ):
            raise ValueError(f"params_sha256={self.params_sha256!r} must be 64 lowercase hex digits or null")
        if self.obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode {self.obs_mode!r} is not one of {list(OBS_MODES)}")
        if isinstance(self.vl, dict):
            object.__setattr__(self, "vl", VLSpec(**self.vl))
        if (self.obs_mode == "vl") != (self.vl is not None):
            raise ValueError(f"obs_mode {self.obs_mode!r} with vl={self.vl!r}: a VL filter (and only a VL "
                             "filter) records its encoder, pooling and views in 'vl'")
        if self.vl is not None and self.obs_size != self.vl.pooled_width:
            raise ValueError(f"obs_size={self.obs_size} of a VL filter must be its pooled latents' width "
                             f"{self.vl.pooled_width} (vl.token_dim={self.vl.token_dim}, {self.vl.pooling} pooling)")
        if self.kind not in FILTER_KINDS:
            raise ValueError(f"kind {self.kind!r} is not one of {list(FILTER_KINDS)}")
        if self.storage_dtype not in STORAGE_DTYPES:
            raise ValueError(f"storage_dtype {self.storage_dtype!r} is not one of {list(STORAGE_DTYPES)}")
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective {self.objective!r} is not one of {list(OBJECTIVES)}")
        if self.n_filters < 1 or (self.kind == "general" and self.n_filters != 1):
            raise ValueError(
                f"n_filters={self.n_filters}: a general filter has exactly 1, a single set >= 1"
            )
        object.__setattr__(self, "vocabulary", _strings("vocabulary", self.vocabulary))
        if not isinstance(self.passthrough_dims, (list, tuple)):
            raise ValueError(f"passthrough_dims={self.passthrough_dims!r} must be a list of action indices")
        dims = tuple(_count("passthrough_dims entry", i, 0) for i in self.passthrough_dims)
        object.__setattr__(self, "passthrough_dims", dims)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> "FilterSpec":
        if not isinstance(values, dict):
            raise ValueError(f"a filter spec is a JSON object, got {type(values).__name__}")
        fields = dataclasses.fields(cls)
        names = {f.name for f in fields}
        optional = {
            f.name for f in fields
            if f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
        }
        missing = sorted(names - set(values) - optional)
        unknown = sorted(set(values) - names)
        if missing or unknown:
            raise ValueError(f"filter spec has missing fields {missing} / unknown fields {unknown}")
        return cls(**values)

    @property
    def network_pooling(self) -> str | None:
        """The networks' own pooling: ``"attention"`` for an attention-pooled VL filter, else None."""
        return "attention" if self.vl is not None and self.vl.pooling == "attention" else None

    @property
    def input_shape(self) -> tuple[int, ...]:
        """The shape of one input ``z`` (no batch dims): ``(obs_size,)``, or for attention pooling
        :func:`mjx_hj.vl.pooling.filter_input`'s ``(num_tokens, token_dim + 1)`` (``obs_size`` is
        then the attention's output width, ``token_dim``)."""
        if self.network_pooling == "attention":
            return (self.vl.num_tokens, self.vl.token_dim + 1)
        return (self.obs_size,)

    def actor(self) -> Actor:
        return Actor(self.action_size, self.hidden_size, self.depth, pooling=self.network_pooling)

    def critic(self) -> TwinCritic:
        return TwinCritic(self.hidden_size, self.depth, pooling=self.network_pooling)


def check_encoder(spec: FilterSpec, given: VLSpec, where: str = "this filter") -> None:
    """Refuse to feed a VL filter latents of another encoder, pooling or render setting.

    ``given`` describes the encoder at hand (e.g. built from the latents' metadata or the
    deployed encoder); raises a ValueError naming both encoders and every differing field.
    """
    if spec.vl is None:
        raise ValueError(f"{where} is a {spec.obs_mode} filter: it takes no encoder latents "
                         f"(given encoder {given.encoder!r})")
    differ = spec.vl.differences(given)
    if differ:
        raise ValueError(
            f"{where} was trained on encoder {spec.vl.encoder!r} ({spec.vl.encoder_id}, pooling "
            f"{spec.vl.pooling}, {spec.vl.image_size} px), not on the given encoder {given.encoder!r} "
            f"({given.encoder_id}, pooling {given.pooling}, {given.image_size} px): " + "; ".join(differ)
        )


def init_params(spec: FilterSpec, key: jax.Array) -> tuple[Any, Any]:
    """Fresh (actor, critic) parameters of one filter for ``spec``."""
    ka, kc = jax.random.split(key)
    z = jnp.zeros(spec.input_shape, jnp.float32)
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
            # the stack's hash does not describe one member's params
            dataclasses.replace(self.spec, n_filters=1, params_sha256=None),
        )

    def save(self, path: str | os.PathLike) -> None:
        """Write ``params/`` (orbax) with ``spec.json``, ``config.json``, ``vocabulary.json``.

        Parameters are stored in ``spec.storage_dtype`` (float16 halves the files that ship);
        ``spec.json`` records their :func:`params_sha256`, which :func:`load` checks.
        """
        path = os.path.abspath(os.fspath(path))
        os.makedirs(path, exist_ok=True)
        dtype = jnp.dtype(self.spec.storage_dtype)
        params = jax.tree.map(lambda x: jnp.asarray(x).astype(dtype),
                              {"actor": self.actor_params, "critic": self.critic_params})
        spec = dataclasses.replace(self.spec, params_sha256=params_sha256(params))
        with ocp.StandardCheckpointer() as checkpointer:
            checkpointer.save(os.path.join(path, "params"), params, force=True)
            checkpointer.wait_until_finished()
        outputs.write_text_atomic(os.path.join(path, "config.json"), self.spec.config_json)
        outputs.write_text_atomic(os.path.join(path, "vocabulary.json"), json.dumps(list(self.spec.vocabulary)))
        outputs.write_text_atomic(os.path.join(path, "spec.json"), spec.to_json())  # last: marks completeness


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
    obs_mode="gt")``). Raises ``FileNotFoundError`` for a missing directory,
    ``NotADirectoryError`` for a path that is a file, and a one-line ``ValueError`` naming the
    problem for partial or corrupt files, for parameters that do not match the stored spec or
    their recorded hash or are not all finite, and for spec fields that differ from
    ``expected``. A spec without a hash loads with an :class:`UnverifiedFilterWarning`.
    """
    path = os.path.abspath(os.fspath(path))
    spec = read_spec(path)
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
    params = read_stored_params(path, spec)
    _verify(path, spec, params)
    params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), params)
    return TrainedFilter(params["actor"], params["critic"], spec)


def as_gt_filter(filt: TrainedFilter) -> TrainedFilter:
    """A VL filter on the ``gt`` encoder with mean pooling, as the GT filter it is.

    That encoder's one token is the env's GT observation, so the networks of such a filter (a
    student distilled on ``gt`` latents, :mod:`mjx_hj.train.distill`) read exactly what a GT
    filter's read, and the GT path (``eval --filter general``, warm starts, latent recoveries,
    the demo) can take it. Refuses a GT filter and any other encoder or pooling, naming them.
    """
    vl = filt.spec.vl
    if vl is None:
        raise ValueError(f"this is already a {filt.spec.obs_mode} filter (no encoder to drop)")
    if (vl.encoder, vl.pooling, vl.num_tokens) != ("gt", "mean", 1):
        raise ValueError(
            f"only a filter of the gt encoder with mean pooling over its one token reads the GT observation; "
            f"this one has encoder {vl.encoder!r}, pooling {vl.pooling!r}, {vl.num_tokens} tokens"
        )
    return TrainedFilter(filt.actor_params, filt.critic_params,
                         dataclasses.replace(filt.spec, obs_mode="gt", vl=None, params_sha256=None))


def read_spec(path: str | os.PathLike) -> FilterSpec:
    """The :class:`FilterSpec` in ``path/spec.json``, after checking ``path`` is a complete
    filter directory (the errors of :func:`load`)."""
    path = os.path.abspath(os.fspath(path))
    if os.path.exists(path) and not os.path.isdir(path):
        raise NotADirectoryError(
            f"{path} is a file, not a trained filter: give the directory that holds spec.json and params/"
        )
    if not os.path.isdir(path):
        raise FileNotFoundError(f"no trained filter at {path} (directory missing)")
    missing = [n for n in ("spec.json", "params") if not os.path.exists(os.path.join(path, n))]
    if missing:
        raise ValueError(f"trained filter at {path} is incomplete: {missing} missing")
    try:
        with open(os.path.join(path, "spec.json"), encoding="utf-8") as f:
            return FilterSpec.from_dict(json.load(f))
    except (TypeError, ValueError) as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ValueError(f"trained filter at {path}: spec.json is corrupt ({one_line(err)})") from None


def read_stored_params(path: str | os.PathLike, spec: FilterSpec) -> dict[str, Any]:
    """The ``{"actor", "critic"}`` parameters in ``path/params`` exactly as stored (in
    ``spec.storage_dtype``), checked against the shapes ``spec`` implies but *not* verified
    against the recorded hash (:func:`load` does that)."""
    path = os.path.abspath(os.fspath(path))
    target = abstract_params(spec)
    params_dir = os.path.join(path, "params")
    with ocp.StandardCheckpointer() as checkpointer:
        try:
            stored = checkpointer.metadata(params_dir).item_metadata
        except Exception as err:  # orbax raises several types for damaged checkpoints
            raise ValueError(f"trained filter at {path}: params are corrupt ({storage_error(err)})") from None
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
            return checkpointer.restore(params_dir, target)
        except Exception as err:
            message = storage_error(err)
            drop_failed_reads()
            raise ValueError(f"trained filter at {path}: params are corrupt ({message})") from None


def _verify(path: str, spec: FilterSpec, params: Any) -> None:
    """Refuse restored params (storage dtype) that differ from their recorded hash or are
    not all finite; warn where no hash is recorded."""
    if spec.params_sha256 is None:
        warnings.warn(
            f"trained filter at {path}: spec.json records no params_sha256, so damaged params "
            "would go unnoticed (unverified); re-save the filter to record one",
            UnverifiedFilterWarning,
            stacklevel=3,
        )
    elif params_sha256(params) != spec.params_sha256:
        raise ValueError(
            f"trained filter at {path}: params do not match their recorded hash: the file is "
            "damaged; re-train or re-copy the filter"
        )
    bad = nonfinite_leaves(params)
    if bad:
        raise ValueError(
            f"trained filter at {path}: params are not all finite ({'; '.join(bad[:4])}); "
            "the filter is unusable (its training diverged): re-train it"
        )
