"""The runtime HJ safety filter (paper Section 3.2 and the Appendix on action sampling).

At each step the nominal policy proposes ``a_nom``; the learned critic judges it:

- **least-restrictive switching**: execute ``a_nom`` when ``Q(z, a_nom) >= epsilon``
  (``epsilon > 0`` absorbs learning error);
- otherwise pick a safe action, by one of two ``selection`` modes:

  * ``"sampling"`` (minimum-deviation selection, the paper's "Sampling"): the
    sampling-approximated program ``argmin_a ||a - a_nom||^2  s.t.  Q(z, a) > epsilon`` over
    ``N`` actor samples and ``M`` Gaussian perturbations of ``a_nom`` (clipped to
    ``[-1, 1]``), all scored in one batched critic call; if no candidate qualifies, the
    actor's mean action (``fallback="actor_mean"``, the paper's), or the candidate the critic
    scores highest, the actor mean among them (``fallback="best_q"``);
  * ``"direct"`` (direct switching, the paper's "Actor"): the actor's mean action;

- **pass-through dimensions** (``passthrough``, e.g. the gripper of Safe Grab; on Stack Blocks
  everything but the horizontal motion): every executed action takes these entries from
  ``a_nom``, so the filter steers the motion but never opens or closes the gripper (a filter
  free to open it learned to drop the carried block, which takes the block out of ``h``, and
  the task failed; measured);
- **gating**: where the env says the filter may not act (``info["filter_may_act"] == 0``,
  Stack Blocks once a grasp is committed) ``a_nom`` passes untouched;
- **fail closed** on non-finite values: a non-finite ``Q(z, a_nom)`` counts as unsafe (the
  filter intervenes, also inside the composition, and the step is flagged ``nonfinite_q``);
  a candidate with a non-finite score or non-finite entries never qualifies; when nothing
  qualifies the actor mean runs and, if that is not finite either, the *hold* action
  (:func:`hold_action`: zero motion, pass-through entries from ``a_nom``), flagged
  ``fallback``. The executed action is always finite; finite inputs give exactly the
  actions they gave before these checks;
- **composition of Single filters** (paper Section 4.2): every active Single filter ``k``
  tests ``a_nom`` on its own observation (the GT observation with ``one_hot(k)`` in place of
  the constraint multi-hot); when several trigger, the filter whose ``Q(z_k, a_nom)`` is
  lowest acts with its safe action.

Everything here is a pure, jit-able function of one state; ``jax.vmap`` makes it batched.
The core is written against any *critic*: an object with ``q(obs, action)``,
``mean_action(obs)`` and ``sample_actions(obs, key, n)`` (:class:`SafetyCritic`). A
``mjx_hj.trained.TrainedFilter`` is one; :class:`FunctionCritic` wraps plain functions
(analytic critics in tests); :func:`from_trained` builds a :class:`SafetyFilter` from a
checkpoint. ``load`` and ``TrainedFilter`` are re-exported from ``mjx_hj.trained``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any, Literal, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from mjx_hj import validation

Selection = Literal["sampling", "direct"]
SELECTIONS: tuple[str, ...] = ("sampling", "direct")
# What minimum-deviation selection runs when no candidate qualifies: the actor's mean (the
# paper's), or the candidate the critic scores highest, the actor mean among them (a closer
# approximation of the paper's pi_safe = argmax_a Q(z, a), of which the actor is a learned one).
Fallback = Literal["actor_mean", "best_q"]
FALLBACKS: tuple[str, ...] = ("actor_mean", "best_q")
# The filter kinds: one General critic for every constraint, or Single critics (one per atomic
# constraint) composed at run time. The one home of the tuple (specs, configs and CLIs import it).
FILTER_KINDS: tuple[str, ...] = ("general", "single")
DETOUR_ANGLE_RANGE: tuple[float, float] = (-180.0, 180.0)  # degrees, FilterConfig.detour_angles
NO_FILTER = -1  # ``acting_filter`` when a_nom was executed


class SafetyCritic(Protocol):
    """What the filter needs from a learned (or analytic) HJ actor-critic."""

    def q(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        """``Q(z, a)`` (the minimum of twin critics), broadcasting over leading axes."""

    def mean_action(self, obs: jax.Array) -> jax.Array:
        """The actor's mean (deterministic) action in ``[-1, 1]^A``."""

    def sample_actions(self, obs: jax.Array, key: jax.Array, n: int) -> jax.Array:
        """``n`` actor samples, ``[n, ..., A]``."""


@struct.dataclass
class FunctionCritic:
    """A :class:`SafetyCritic` made of plain jax functions (e.g. an analytic critic).

    The functions are static (part of the jit cache key), so keep them module-level or
    otherwise long-lived.
    """

    q_fn: Callable[[jax.Array, jax.Array], jax.Array] = struct.field(pytree_node=False)
    mean_fn: Callable[[jax.Array], jax.Array] = struct.field(pytree_node=False)
    sample_fn: Callable[[jax.Array, jax.Array, int], jax.Array] = struct.field(pytree_node=False)

    def q(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return self.q_fn(obs, action)

    def mean_action(self, obs: jax.Array) -> jax.Array:
        return self.mean_fn(obs)

    def sample_actions(self, obs: jax.Array, key: jax.Array, n: int) -> jax.Array:
        return self.sample_fn(obs, key, n)


def _action_indices(dims: Sequence[Any]) -> bool:
    """Whether every entry of ``dims`` is an action index: an ``int`` (not a bool) >= 0."""
    return all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in dims)


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    """Static settings of the runtime filter.

    ``epsilon`` is in the critic's units (the learner scales h by its cost scale, 0.1 in
    the paper, so ``epsilon = 0.002`` is a 2 cm margin on a distance-valued h).
    """

    epsilon: float = 0.002
    selection: Selection = "sampling"
    n_actor_samples: int = 100  # N
    n_perturbations: int = 100  # M
    perturbation_std: float = 0.2  # sigma of the Gaussian perturbations of a_nom
    respect_may_act: bool = True  # gate on info["filter_may_act"]
    passthrough: tuple[int, ...] = ()  # action entries always taken from a_nom (e.g. the gripper)
    fallback: Fallback = "actor_mean"  # sampling, no candidate qualifies: see FALLBACKS
    # Detour candidates (beyond the paper): a_nom with its motion in the plane of action
    # entries ``detour_dims`` rotated by each angle (degrees), the other entries a_nom's. They
    # join the sampled candidates under the same minimum-deviation rule, so the filter can
    # slide along an obstacle a nominal pushes straight at (a head-on push leaves no Gaussian
    # perturbation within sigma safe: the deadlock of RESULTS.md "Safe Grab"). () = none.
    detour_angles: tuple[float, ...] = ()
    detour_dims: tuple[int, int] = (0, 1)  # the Panda tasks' horizontal translation (x, y)

    def __post_init__(self) -> None:
        validation.finite("epsilon", self.epsilon)
        if not self.epsilon > 0:
            raise ValueError(
                f"epsilon must be > 0 (a margin for learning error), got {self.epsilon}"
            )
        if self.selection not in SELECTIONS:
            raise ValueError(f"unknown selection {self.selection!r}; accepted: {list(SELECTIONS)}")
        if self.fallback not in FALLBACKS:
            raise ValueError(f"unknown fallback {self.fallback!r}; accepted: {list(FALLBACKS)}")
        validation.integer("n_actor_samples", self.n_actor_samples, 0)
        validation.integer("n_perturbations", self.n_perturbations, 0)
        if self.selection == "sampling" and self.n_candidates == 0:
            raise ValueError("sampling selection needs n_actor_samples + n_perturbations (+ detour angles) > 0")
        if not _action_indices(self.passthrough):
            raise TypeError(f"passthrough must hold action indices (ints >= 0), got {self.passthrough!r}")
        object.__setattr__(self, "passthrough", tuple(self.passthrough))
        validation.in_range("perturbation_std", self.perturbation_std, 0.0)
        angles = tuple(validation.in_range("detour angle (degrees)", a, *DETOUR_ANGLE_RANGE) for a in self.detour_angles)
        object.__setattr__(self, "detour_angles", angles)
        dims = tuple(self.detour_dims)
        if len(dims) != 2 or len(set(dims)) != 2 or not _action_indices(dims):
            raise ValueError(f"detour_dims must be two distinct action indices (ints >= 0), got {self.detour_dims!r}")
        object.__setattr__(self, "detour_dims", dims)

    @property
    def n_candidates(self) -> int:
        return self.n_actor_samples + self.n_perturbations + len(self.detour_angles)


# Per-task presets. Candidate counts follow the paper (Appendix, action sampling): 100 actor
# samples and 100 perturbations of a_nom on Stack Blocks, 100 perturbations only on Safe Grab
# and Safe Wipe. epsilon and sigma are not given in the paper: ours are in critic units
# (0.1 x h), about 2 cm of clearance for the avoid tasks and a tenth of the 4.95 cm slack for
# Stack Blocks; tune them with `mjx-hj eval --epsilon/--sigma`. The fallback is the paper's
# actor mean except on Stack Blocks-4, whose shipped actor barely moves (0.3 mm a step) while
# its critic ranks the candidates well: best_q lifts its General filter from SR 0.00 / OC 0.06
# to SR 0.86 / OC 1.00 on the 50 fixed scenes, where on the other tasks it changes little or
# costs (Stack Blocks-3 General SR 0.94 -> 0.90; RESULTS.md, "The fallback").
PRESETS: dict[str, FilterConfig] = {
    "safe_grab": FilterConfig(epsilon=0.002, n_actor_samples=0, perturbation_std=0.2),
    "safe_wipe": FilterConfig(epsilon=0.002, n_actor_samples=0, perturbation_std=0.2),
    "stack_blocks_3": FilterConfig(epsilon=0.0005, perturbation_std=0.2),
    "stack_blocks_4": FilterConfig(epsilon=0.0005, perturbation_std=0.2, fallback="best_q"),
    "drifting_boat": FilterConfig(epsilon=0.01, perturbation_std=0.3),  # toy env, h in metres
}


def preset(task: str, **overrides: Any) -> FilterConfig:
    """The filter preset of ``task`` (a canonical task name or a registry alias such as
    ``toy``), with ``overrides`` (e.g. ``selection="direct"``)."""
    # The registry's alias table (mjx_hj.envs.ALIASES, the same lookup as
    # mjx_hj.envs.canonical_name); the package's __init__ imports no env module or mujoco.
    from mjx_hj.envs import ALIASES

    name = ALIASES.get(task, task)
    if name not in PRESETS:
        raise ValueError(
            f"no filter preset for task {task!r}; tasks with presets: "
            f"{sorted(PRESETS)} (aliases: {sorted(a for a, n in ALIASES.items() if n in PRESETS)})"
        )
    return dataclasses.replace(PRESETS[name], **overrides)


@struct.dataclass
class FilterOutput:
    """What the filter did at one step (batched under vmap)."""

    action: jax.Array  # the executed action [A] (always finite)
    intervened: jax.Array  # bool: the filter overrode a_nom
    q_nominal: jax.Array  # Q(z, a_nom) (composition: the lowest over active filters; +inf if none)
    acting_filter: jax.Array  # int32: index of the filter that acted, NO_FILTER (-1) if none
    # bool: Q(z, a_nom) was not finite (composition: for some active filter), so it counted as
    # unsafe; set even where gating kept the filter from acting, so evaluations can count it.
    nonfinite_q: jax.Array
    # bool: the filter acted but had no qualifying candidate (sampling) or a non-finite actor
    # mean (direct): it executed the actor mean, or the hold action if that was not finite.
    fallback: jax.Array


def pass_through(action: jax.Array, a_nom: jax.Array, dims: Sequence[int]) -> jax.Array:
    """``action`` with entries ``dims`` replaced by ``a_nom``'s (broadcast over leading axes)."""
    if not dims:
        return action
    idx = jnp.asarray(tuple(dims), jnp.int32)
    return action.at[..., idx].set(jnp.broadcast_to(a_nom, action.shape)[..., idx].astype(action.dtype))


def detour_candidates(a_nom: jax.Array, angles: Sequence[float], dims: tuple[int, int]) -> jax.Array:
    """``[len(angles), A]``: ``a_nom`` with entries ``dims`` (a plane of motion) rotated by each
    angle in degrees (counter-clockwise from ``dims[0]`` towards ``dims[1]``), clipped to
    ``[-1, 1]``; the other entries are ``a_nom``'s. Same speed, new heading: the candidates a
    filter needs to slide along an obstacle that the nominal pushes straight at."""
    theta = jnp.deg2rad(jnp.asarray(tuple(angles), a_nom.dtype))
    i, j = dims
    u, v = a_nom[..., i], a_nom[..., j]
    cos, sin = jnp.cos(theta), jnp.sin(theta)
    rotated = jnp.broadcast_to(a_nom, (len(angles),) + a_nom.shape)
    rotated = rotated.at[:, i].set(cos * u - sin * v).at[:, j].set(sin * u + cos * v)
    return jnp.clip(rotated, -1.0, 1.0)


def _may_act(may_act: jax.Array | float, config: FilterConfig) -> jax.Array:
    if not config.respect_may_act:
        return jnp.asarray(True)
    return jnp.asarray(may_act) > 0.5


def _all_finite(x: jax.Array) -> jax.Array:
    """Whether every entry of the last axis of ``x`` is finite: ``[...]`` bool."""
    return jnp.all(jnp.isfinite(x), axis=-1)


def finite_nominal(a_nom: jax.Array) -> jax.Array:
    """``a_nom`` with non-finite entries replaced by 0 (zero motion); finite ``a_nom`` unchanged.

    The reference of the safe branch (pass-through entries, deviation): a broken nominal
    controller must not make the executed action non-finite.
    """
    return jnp.where(jnp.isfinite(a_nom), a_nom, jnp.zeros_like(a_nom))


def hold_action(a_nom: jax.Array, config: FilterConfig) -> jax.Array:
    """The last-resort action when the actor mean is not finite: zero motion, with the
    pass-through entries of (finite) ``a_nom``.

    Zero is "hold still" in every registered task (the Panda tasks' actions are deltas of the
    end-effector pose, so 0 holds it; the toy boat only drifts), and the pass-through entries
    keep the gripper where the nominal wants it (opening it drops a carried block). It is
    finite by construction.
    """
    reference = finite_nominal(a_nom)
    return pass_through(jnp.zeros_like(reference), reference, config.passthrough)


def _actor_fallback(
    critic: SafetyCritic, obs: jax.Array, a_nom: jax.Array, config: FilterConfig
) -> tuple[jax.Array, jax.Array]:
    """``(action, finite)``: the actor mean with pass-through entries, or the hold action
    where the mean has a non-finite entry (``finite`` False)."""
    mean = pass_through(critic.mean_action(obs).astype(a_nom.dtype), finite_nominal(a_nom), config.passthrough)
    finite = _all_finite(mean)
    return jnp.where(finite, mean, hold_action(a_nom, config)), finite


def min_deviation_action(
    critic: SafetyCritic, obs: jax.Array, a_nom: jax.Array, key: jax.Array, config: FilterConfig
) -> tuple[jax.Array, jax.Array]:
    """Minimum-deviation selection: ``argmin ||a - a_nom||^2 s.t. Q(z, a) > epsilon``.

    Candidates are ``config.n_actor_samples`` actor samples, ``config.n_perturbations``
    draws of ``clip(a_nom + sigma * N(0, I), -1, 1)`` and the detours of
    ``config.detour_angles`` (:func:`detour_candidates`); they are scored in one batched critic
    call. Candidates with a non-finite score or non-finite entries never qualify. Returns
    ``(action, found)``: the closest qualifying candidate, or with ``found = False`` the
    fallback: the actor's mean action (``config.fallback == "actor_mean"``; the hold action,
    :func:`hold_action`, where the mean is not finite), or (``"best_q"``) the finite candidate
    with the highest finite score, that fallback action scored among them in the same call
    (the hold action where no score is finite).
    """
    reference = finite_nominal(a_nom)
    key_actor, key_noise = jax.random.split(key)
    parts = []
    if config.n_actor_samples:
        samples = critic.sample_actions(obs, key_actor, config.n_actor_samples)
        parts.append(samples.reshape(config.n_actor_samples, a_nom.shape[-1]))
    if config.n_perturbations:
        noise = jax.random.normal(key_noise, (config.n_perturbations,) + a_nom.shape, a_nom.dtype)
        parts.append(jnp.clip(reference + config.perturbation_std * noise, -1.0, 1.0))
    if config.detour_angles:
        parts.append(detour_candidates(reference, config.detour_angles, config.detour_dims))
    fallback, _ = _actor_fallback(critic, obs, a_nom, config)
    best_q = config.fallback == "best_q"
    if best_q:  # the actor mean joins the scored batch (last row): one critic call still
        parts.append(fallback[None])
    candidates = pass_through(jnp.concatenate(parts, axis=0).astype(a_nom.dtype), reference, config.passthrough)
    obs_k = jnp.broadcast_to(obs, (candidates.shape[0],) + obs.shape)
    q = critic.q(obs_k, candidates).reshape(candidates.shape[0])  # one batched call
    # Fail closed: a non-finite score (NaN compares false, but +inf would pass) or a
    # non-finite candidate never qualifies.
    usable = jnp.isfinite(q) & _all_finite(candidates)
    sampled = usable.at[-1].set(False) if best_q else usable  # the mean row: fallback only
    qualifies = (q > config.epsilon) & sampled
    deviation = jnp.where(qualifies, jnp.sum((candidates - reference) ** 2, axis=-1), jnp.inf)
    best = jnp.argmin(deviation)
    found = jnp.any(qualifies)
    if best_q:
        highest = jnp.argmax(jnp.where(usable, q, -jnp.inf))
        fallback = jnp.where(jnp.any(usable), candidates[highest], hold_action(a_nom, config))
    return jnp.where(found, candidates[best], fallback), found


def _safe_action(
    critic: SafetyCritic, obs: jax.Array, a_nom: jax.Array, key: jax.Array, config: FilterConfig
) -> tuple[jax.Array, jax.Array]:
    """``(action, fallback)`` of a triggered filter; ``fallback``: see :class:`FilterOutput`."""
    if config.selection == "direct":
        action, mean_finite = _actor_fallback(critic, obs, a_nom, config)
        return action, ~mean_finite
    action, found = min_deviation_action(critic, obs, a_nom, key, config)
    return action, ~found


def safe_action(
    critic: SafetyCritic, obs: jax.Array, a_nom: jax.Array, key: jax.Array, config: FilterConfig
) -> jax.Array:
    """The action a triggered filter executes: min-deviation selection or the actor mean
    (the hold action where the actor mean is not finite). Always finite."""
    return _safe_action(critic, obs, a_nom, key, config)[0]


def _unsafe(q: jax.Array, config: FilterConfig) -> jax.Array:
    """Fail closed: ``Q < epsilon``, or ``Q`` not finite (NaN compares false with anything)."""
    return (q < config.epsilon) | ~jnp.isfinite(q)


def _passing(a_nom: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(a_nom, False)``, the untriggered branch (non-finite entries of a_nom executed as 0)."""
    return finite_nominal(a_nom), jnp.zeros((), bool)


def filter_action(
    critic: SafetyCritic,
    obs: jax.Array,
    a_nom: jax.Array,
    key: jax.Array,
    config: FilterConfig,
    may_act: jax.Array | float = 1.0,
) -> FilterOutput:
    """One filter, one state: ``a_nom`` if ``Q(z, a_nom) >= epsilon`` (or gated), else safe.

    A non-finite ``Q(z, a_nom)`` (or a non-finite ``a_nom``) counts as unsafe. On a single
    state the safe branch runs only when needed (``lax.cond``); under ``vmap`` both branches
    run and are selected per element.
    """
    q_nominal = jnp.reshape(critic.q(obs, a_nom), ())
    nonfinite_q = ~jnp.isfinite(q_nominal)
    intervene = (_unsafe(q_nominal, config) | ~_all_finite(a_nom)) & _may_act(may_act, config)
    action, fallback = jax.lax.cond(
        intervene,
        lambda: _safe_action(critic, obs, a_nom, key, config),
        lambda: _passing(a_nom),
    )
    acting = jnp.where(intervene, 0, NO_FILTER).astype(jnp.int32)
    return FilterOutput(
        action=action,
        intervened=intervene,
        q_nominal=q_nominal,
        acting_filter=acting,
        nonfinite_q=nonfinite_q,
        fallback=fallback,
    )


def single_filter_observation(obs: jax.Array, k: int, constraint_size: int) -> jax.Array:
    """The observation Single filter ``k`` sees: ``one_hot(k)`` in the last entries."""
    code = jax.nn.one_hot(k, constraint_size, dtype=obs.dtype)
    code = jnp.broadcast_to(code, obs.shape[:-1] + (constraint_size,))
    return jnp.concatenate([obs[..., :-constraint_size], code], axis=-1)


def member_views(obs: jax.Array, constraint_size: int, member_input_size: int = 0) -> list[jax.Array]:
    """What each Single filter ``k`` reads of one composed observation ``obs``.

    GT (``member_input_size`` 0): ``obs`` ends with the episode's multi-hot and filter ``k``
    reads it with ``one_hot(k)`` in its place. VL (``member_input_size`` D): ``obs`` is
    ``[z_0, ..., z_{K-1}, code]``, each ``z_k`` the row's views and robot state encoded with
    filter ``k``'s own constraint as the text (:meth:`mjx_hj.vl.observe.VLObserver.member_inputs`).
    """
    if not member_input_size:
        return [single_filter_observation(obs, k, constraint_size) for k in range(constraint_size)]
    expected = constraint_size * member_input_size + constraint_size
    if obs.shape[-1] != expected:
        raise ValueError(
            f"a VL Single observation of {constraint_size} filters of input {member_input_size} has "
            f"{expected} entries ([z_0 .. z_{constraint_size - 1}, code]), got {obs.shape[-1]}"
        )
    return [obs[..., k * member_input_size:(k + 1) * member_input_size] for k in range(constraint_size)]


def compose_single_filters(
    critics: Sequence[SafetyCritic],
    obs: jax.Array,
    a_nom: jax.Array,
    key: jax.Array,
    config: FilterConfig,
    constraint_size: int,
    may_act: jax.Array | float = 1.0,
    member_input_size: int = 0,
) -> FilterOutput:
    """Composition of Single filters on one state (paper Section 4.2).

    Filter ``k`` is active when the episode's multi-hot ``obs[-constraint_size:]`` has a 1 at
    ``k``; it triggers when ``Q_k(z_k, a_nom) < epsilon``. If any triggers, the triggered
    filter with the lowest ``Q_k(z_k, a_nom)`` executes its safe action. ``z_k`` is
    :func:`member_views`'s (GT, or VL with ``member_input_size``).
    """
    if len(critics) != constraint_size:
        raise ValueError(
            f"composition needs one Single filter per constraint slot: got {len(critics)} "
            f"filters for constraint_size={constraint_size}"
        )
    code = obs[-constraint_size:]
    views = member_views(obs, constraint_size, member_input_size)
    q = jnp.stack([jnp.reshape(c.q(z, a_nom), ()) for c, z in zip(critics, views)])
    active = code > 0.5
    q_active = jnp.where(active, q, jnp.inf)
    nonfinite = active & ~jnp.isfinite(q)
    triggered = active & _unsafe(q, config)
    intervene = (jnp.any(triggered) | ~_all_finite(a_nom)) & _may_act(may_act, config)
    # The lowest Q acts; a non-finite Q ranks lowest (nothing is known about that state).
    rank = jnp.where(triggered, jnp.where(nonfinite, -jnp.inf, q), jnp.inf)
    chosen = jnp.argmin(rank).astype(jnp.int32)
    branches = [
        (lambda c=c, z=z: _safe_action(c, z, a_nom, key, config)) for c, z in zip(critics, views)
    ]
    action, fallback = jax.lax.cond(
        intervene, lambda: jax.lax.switch(chosen, branches), lambda: _passing(a_nom)
    )
    return FilterOutput(
        action=action,
        intervened=intervene,
        q_nominal=jnp.min(q_active),
        acting_filter=jnp.where(intervene, chosen, NO_FILTER).astype(jnp.int32),
        nonfinite_q=jnp.any(nonfinite),
        fallback=fallback,
    )


@struct.dataclass
class SafetyFilter:
    """A deployable filter: one General critic, or K composed Single critics.

    ``safety_filter(obs, a_nom, key, may_act)`` filters one state; vmap it for a batch
    (or call :meth:`batch`).
    """

    critics: tuple[Any, ...]
    config: FilterConfig = struct.field(pytree_node=False)
    composition: str = struct.field(pytree_node=False, default="general")
    constraint_size: int = struct.field(pytree_node=False, default=0)
    # VL Single: each filter's input size D; obs is then [z_0 .. z_{K-1}, code] (member_views)
    member_input_size: int = struct.field(pytree_node=False, default=0)

    def __post_init__(self) -> None:
        if self.composition not in FILTER_KINDS:
            raise ValueError(
                f"unknown composition {self.composition!r}; accepted: {list(FILTER_KINDS)}"
            )
        if self.composition == "general" and len(self.critics) != 1:
            raise ValueError(f"a general filter has one critic, got {len(self.critics)}")

    def __call__(
        self, obs: jax.Array, a_nom: jax.Array, key: jax.Array, may_act: jax.Array | float = 1.0
    ) -> FilterOutput:
        if self.composition == "general":
            return filter_action(self.critics[0], obs, a_nom, key, self.config, may_act)
        return compose_single_filters(
            self.critics, obs, a_nom, key, self.config, self.constraint_size, may_act,
            self.member_input_size,
        )

    def batch(
        self, obs: jax.Array, a_nom: jax.Array, keys: jax.Array, may_act: jax.Array | float = 1.0
    ) -> FilterOutput:
        """The filter on a leading batch axis of ``obs``, ``a_nom``, ``keys`` (and ``may_act``)."""
        may_act = jnp.broadcast_to(jnp.asarray(may_act, jnp.float32), obs.shape[:1])
        return jax.vmap(self.__call__)(obs, a_nom, keys, may_act)

    def with_config(self, **overrides: Any) -> SafetyFilter:
        """The same critics with config fields replaced (e.g. ``selection="direct"``)."""
        return self.replace(config=dataclasses.replace(self.config, **overrides))


def general_filter(critic: SafetyCritic, config: FilterConfig) -> SafetyFilter:
    return SafetyFilter(critics=(critic,), config=config, composition="general")


def single_filters(
    critics: Sequence[SafetyCritic],
    config: FilterConfig,
    constraint_size: int | None = None,
    member_input_size: int = 0,
) -> SafetyFilter:
    """Composed Single filters; ``member_input_size`` > 0 for VL ones (see :func:`member_views`)."""
    size = len(critics) if constraint_size is None else constraint_size
    return SafetyFilter(
        critics=tuple(critics), config=config, composition="single", constraint_size=size,
        member_input_size=member_input_size,
    )


def from_trained(trained: Any, config: FilterConfig | None = None) -> SafetyFilter:
    """A :class:`SafetyFilter` from a ``TrainedFilter`` (``spec.kind`` general or single).

    ``config`` defaults to the preset of ``trained.spec.task``; its ``passthrough`` defaults to
    the dimensions the filter was trained with (``spec.passthrough_dims``).
    """
    spec = trained.spec
    config = config if config is not None else preset(spec.task)
    if not config.passthrough and spec.passthrough_dims:
        config = dataclasses.replace(config, passthrough=tuple(spec.passthrough_dims))
    if spec.kind == "general":
        return general_filter(trained, config)
    if spec.kind == "single":
        n = int(spec.n_filters)
        members = [trained.single(k) for k in range(n)]
        if spec.obs_mode != "vl":
            return single_filters(members, config, n)
        if len(spec.input_shape) != 1:
            raise ValueError(
                f"composing VL Single filters takes pooled latents (mean or modality pooling), not "
                f"{spec.vl.pooling if spec.vl is not None else '?'} pooling's tokens "
                f"{tuple(spec.input_shape)}"
            )
        # Each filter reads the views encoded with its own constraint (VLObserver.member_inputs).
        return single_filters(members, config, n, member_input_size=int(spec.input_shape[0]))
    raise ValueError(f"unknown filter kind {spec.kind!r}; accepted: {list(FILTER_KINDS)}")


def __getattr__(name: str) -> Any:
    """Re-export ``load`` and ``TrainedFilter`` from ``mjx_hj.trained`` (imported lazily)."""
    if name in ("load", "TrainedFilter"):
        from mjx_hj import trained

        return getattr(trained, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "FILTER_KINDS",
    "FilterConfig",
    "FilterOutput",
    "FunctionCritic",
    "NO_FILTER",
    "PRESETS",
    "SELECTIONS",
    "SafetyCritic",
    "SafetyFilter",
    "TrainedFilter",  # noqa: F822 (lazy re-export, see __getattr__)
    "DETOUR_ANGLE_RANGE",
    "compose_single_filters",
    "detour_candidates",
    "filter_action",
    "from_trained",
    "finite_nominal",
    "general_filter",
    "hold_action",
    "load",  # noqa: F822 (lazy re-export, see __getattr__)
    "member_views",
    "min_deviation_action",
    "pass_through",
    "preset",
    "safe_action",
    "single_filter_observation",
    "single_filters",
]
