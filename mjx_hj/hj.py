"""The discounted Hamilton-Jacobi Bellman target and discount schedules.

The paper (Section 2, Eq. 1; after Fisac et al. 2019, "Bridging HJ reachability and RL")
trains the safety critic towards

    y = (1 - gamma) h(s) + gamma min(h(s), V(s')),

whose fixed point tends to the undiscounted HJ value ``V(s) = min(h(s), max_a V(f(s, a)))``
as ``gamma -> 1``. Training starts at a small gamma (a short, easy horizon) and anneals it
towards 0.99 (paper, Appendix table: 0.5 -> 0.99). A schedule maps training *progress*
(0 at the first epoch, 1 at the last) to gamma; each is a small frozen dataclass, jit-safe,
written as a string spec such as ``"linear:0.5:0.99"`` (see :func:`from_spec`).

Two objectives (:data:`OBJECTIVES`), chosen per task (``Env.hj_objective``):

- ``"avoid"`` (the paper's, Eq. 1): ``V > 0`` where the failure set ``{h < 0}`` can be
  avoided forever; the right value for "avoid the milk box";
- ``"reach"``: ``y = (1 - gamma) h(s) + gamma max(h(s), V(s'))``, ``V > 0`` where the
  target set ``{h >= 0}`` can be reached soon (the discount sets how soon). A "grasp the red
  cube" margin ``h = r - d`` starts negative, and the avoid value of any path that does not
  move away is ``h(s)`` itself: approaching and standing still score alike, so the avoid
  critic gives the actor no pull towards the cube (measured: a flat critic, IR 1.00, OC 0).
  The reach value grows with every step saved, and ``max`` keeps a reached target's value
  when a later stage names a far one.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Protocol, Union

import jax
import jax.numpy as jnp

Scalar = Union[float, jax.Array]


def hj_target(h: jax.Array, next_value: jax.Array, gamma: Scalar, terminal: jax.Array) -> jax.Array:
    """Discounted HJ target (paper Eq. 1): ``(1 - gamma) h + gamma min(h, V(s'))``.

    ``terminal`` (bool or {0, 1}) marks transitions with no successor to bootstrap from:
    there the target is ``h`` itself, as if ``V(s') = +inf`` (nothing after the end can
    fail). All arguments broadcast.
    """
    bootstrapped = (1.0 - gamma) * h + gamma * jnp.minimum(h, next_value)
    return jnp.where(jnp.asarray(terminal) > 0.5, h, bootstrapped)


def reach_target(h: jax.Array, next_value: jax.Array, gamma: Scalar, terminal: jax.Array) -> jax.Array:
    """Discounted HJ reach target: ``(1 - gamma) h + gamma max(h, V(s'))``.

    Its fixed point along a path ``h_0, h_1, ...`` is the best stopping value
    ``max_k [(1 - gamma) sum_{j<k} gamma^j h_j + gamma^k h_k]``: positive only where
    ``{h >= 0}`` is entered before the negative margins on the way outweigh it. ``terminal``
    as in :func:`hj_target` (target ``h``).
    """
    bootstrapped = (1.0 - gamma) * h + gamma * jnp.maximum(h, next_value)
    return jnp.where(jnp.asarray(terminal) > 0.5, h, bootstrapped)


OBJECTIVES: dict[str, Callable[..., jax.Array]] = {"avoid": hj_target, "reach": reach_target}


def multi_step_target(
    target_fn: Callable[..., jax.Array],
    h: jax.Array,
    gamma: Scalar,
    stop: jax.Array,
    stop_value: jax.Array,
    stop_unknown: jax.Array,
) -> jax.Array:
    """The HJ target of a segment's first state, backed up through ``k* + 1`` steps.

    ``h`` ``[..., n]``: the (scaled) margins ``h(s_t), ..., h(s_{t+n-1})`` along one stream;
    ``stop`` ``[...]`` (int): ``k*``, the position after which the segment is cut (the first
    episode end, or ``n - 1``); ``stop_value`` ``[...]``: ``V(s_{t+k*+1})`` (a bootstrap, or
    the absorbing end's margin); ``stop_unknown``: the successor at ``k*`` is unusable (the
    one-step ``terminal`` case). Then::

        y_{k*} = f(h_{k*}, stop_value),   y_k = f(h_k, y_{k+1})  for k < k*,   target = y_0

    with ``f`` the one-step ``target_fn`` (:func:`hj_target` or :func:`reach_target`). At
    ``n = 1`` (or ``k* = 0``) this is the one-step target. Positions after ``k*`` (another
    episode) are ignored.
    """
    n = h.shape[-1]
    stop = jnp.asarray(stop)
    y = stop_value
    for k in reversed(range(n)):
        at_stop = target_fn(h[..., k], stop_value, gamma, stop_unknown)
        inside = target_fn(h[..., k], y, gamma, False)
        y = jnp.where(stop == k, at_stop, jnp.where(k < stop, inside, y))
    return y


def bellman_target(objective: str) -> Callable[..., jax.Array]:
    """The target function of ``objective`` (``"avoid"`` or ``"reach"``)."""
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown HJ objective {objective!r}; accepted: {list(OBJECTIVES)}")
    return OBJECTIVES[objective]


class Schedule(Protocol):
    """Maps training progress in [0, 1] (clipped) to a discount factor."""

    def __call__(self, progress: Scalar) -> jax.Array: ...

    @property
    def spec(self) -> str: ...


def _progress(progress: Scalar, until: float) -> jax.Array:
    """Progress rescaled so that the schedule reaches its end value at ``until``."""
    return jnp.clip(jnp.asarray(progress, jnp.float32) / until, 0.0, 1.0)


def _check_gamma(name: str, value: float) -> None:
    if not 0.0 <= value < 1.0:
        raise ValueError(f"{name}: discount {value} must lie in [0, 1)")


def _check_until(name: str, until: float) -> None:
    if not 0.0 < until <= 1.0:
        raise ValueError(f"{name}: 'until' {until} must lie in (0, 1]")


@dataclasses.dataclass(frozen=True)
class Constant:
    """gamma fixed for the whole run."""

    gamma: float

    def __post_init__(self):
        _check_gamma("constant", self.gamma)

    def __call__(self, progress: Scalar) -> jax.Array:
        return jnp.full(jnp.shape(progress), self.gamma, jnp.float32)

    @property
    def spec(self) -> str:
        return f"constant:{self.gamma:g}"


@dataclasses.dataclass(frozen=True)
class Linear:
    """gamma moves linearly from ``start`` to ``end``, reached at progress ``until``."""

    start: float
    end: float
    until: float = 1.0

    def __post_init__(self):
        _check_gamma("linear", self.start)
        _check_gamma("linear", self.end)
        _check_until("linear", self.until)

    def __call__(self, progress: Scalar) -> jax.Array:
        p = _progress(progress, self.until)
        return self.start + (self.end - self.start) * p

    @property
    def spec(self) -> str:
        return f"linear:{self.start:g}:{self.end:g}" + ("" if self.until == 1.0 else f":{self.until:g}")


@dataclasses.dataclass(frozen=True)
class GeometricToOne:
    """``1 - gamma`` shrinks geometrically from ``1 - start`` to ``1 - end`` (at ``until``).

    The annealing of Fisac et al. (``1 - gamma <- k (1 - gamma)`` every period), in the
    continuous limit: equal progress steps multiply the horizon ``1 / (1 - gamma)`` by
    equal factors, so most of the run is spent at long horizons.
    """

    start: float
    end: float
    until: float = 1.0

    def __post_init__(self):
        _check_gamma("geometric", self.start)
        _check_gamma("geometric", self.end)
        _check_until("geometric", self.until)

    def __call__(self, progress: Scalar) -> jax.Array:
        p = _progress(progress, self.until)
        ratio = (1.0 - self.end) / (1.0 - self.start)
        return 1.0 - (1.0 - self.start) * ratio**p

    @property
    def spec(self) -> str:
        return f"geometric:{self.start:g}:{self.end:g}" + (
            "" if self.until == 1.0 else f":{self.until:g}"
        )


@dataclasses.dataclass(frozen=True)
class Piecewise:
    """Steps: ``values[i]`` from progress ``starts[i]`` on (``starts[0]`` must be 0)."""

    values: tuple[float, ...]
    starts: tuple[float, ...]

    def __post_init__(self):
        if len(self.values) != len(self.starts) or not self.values:
            raise ValueError(
                f"piecewise: need one start per value, got values={self.values} "
                f"starts={self.starts}"
            )
        if self.starts[0] != 0.0 or list(self.starts) != sorted(self.starts):
            raise ValueError(f"piecewise: starts {self.starts} must begin at 0 and increase")
        for v in self.values:
            _check_gamma("piecewise", v)

    def __call__(self, progress: Scalar) -> jax.Array:
        p = jnp.asarray(progress, jnp.float32)
        index = jnp.searchsorted(jnp.asarray(self.starts, jnp.float32), p, side="right") - 1
        return jnp.asarray(self.values, jnp.float32)[jnp.clip(index, 0, len(self.values) - 1)]

    @property
    def spec(self) -> str:
        return "piecewise:" + ":".join(f"{v:g}@{s:g}" for v, s in zip(self.values, self.starts))


SPEC_FORMATS = {
    "constant": "constant:GAMMA",
    "linear": "linear:START:END[:UNTIL]",
    "geometric": "geometric:START:END[:UNTIL]",
    "piecewise": "piecewise:GAMMA@START:GAMMA@START:... (first START is 0)",
}


def from_spec(spec: str) -> Schedule:
    """Parse a schedule spec, e.g. ``"linear:0.5:0.99"``, ``"geometric:0.5:0.99:0.8"``,
    ``"constant:0.99"``, ``"piecewise:0.5@0:0.9@0.3:0.99@0.6"``. ``UNTIL`` is the progress
    at which the end value is reached (default 1, the last epoch)."""
    kind, _, rest = spec.strip().partition(":")
    accepted = "; ".join(SPEC_FORMATS.values())
    if kind not in SPEC_FORMATS:
        raise ValueError(f"unknown discount schedule {kind!r} in {spec!r}; accepted: {accepted}")
    fields = rest.split(":") if rest else []
    try:
        if kind == "piecewise":
            pairs = [f.split("@") for f in fields]
            if not pairs or any(len(p) != 2 for p in pairs):
                raise ValueError("expected GAMMA@START pairs")
            return Piecewise(tuple(float(v) for v, _ in pairs), tuple(float(s) for _, s in pairs))
        numbers = [float(f) for f in fields]
        if kind == "constant" and len(numbers) == 1:
            return Constant(numbers[0])
        if kind in ("linear", "geometric") and len(numbers) in (2, 3):
            return (Linear if kind == "linear" else GeometricToOne)(*numbers)
        raise ValueError(f"wrong number of fields ({len(numbers)})")
    except ValueError as err:
        raise ValueError(
            f"bad discount schedule {spec!r} ({err}); expected {SPEC_FORMATS[kind]}"
        ) from None
