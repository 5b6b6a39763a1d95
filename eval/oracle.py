"""The lookahead oracle: the runtime filter with the simulator as its critic, a reference for learned ones.

The oracle scores an action by stepping the true simulator: ``Q(s, a) = c * h(step(s, a))``
(``c`` the learner's cost scale, so ``epsilon`` keeps its meaning): exact knowledge of the next
state's margin, which no learned critic has. Everything else is the runtime filter itself
(:func:`mjx_hj.safety_filter.filter_action`: threshold, minimum-deviation selection over the
same perturbations, pass-through entries, fail-closed fallback), so the oracle separates what a
critic's errors cost from what the minimum-deviation rule costs. An exact HJ critic,
``Q = min(h(s), V(s')) <= h(s')``, qualifies a subset of the oracle's candidates in each state:
where the oracle finds no way forward (the deadlock of a nominal pushed straight at an obstacle,
RESULTS.md "Safe Grab"), neither does it.

It is one step deep, not an HJ value: its fallback, the hold action (zero motion), does not stop
the arm within a step, so it can still collide (Safe Grab: CR 0.08 at the preset's sigma 0.2,
0.22 at sigma 0.6), and a scene that drifts (the toy boat) defeats it. It scores ``h`` of the
next state only, not ``min(h(s), h(s'))``: from a state already in failure it can still pick the
step out. Its "actor" samples are uniform in ``[-1, 1]^A`` and its "actor mean" is the hold
action. GT only: it reads the simulator, not an observation (``mjx-hj eval --filter oracle``).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from mjx_hj import safety_filter as safety
from mjx_hj import validation
from mjx_hj.envs.base import Env, State
from mjx_hj.eval.rollout import filtered_output
from mjx_hj.safety_filter import FilterOutput
from mjx_hj.train.config import TrainConfig

ORACLE_KIND = "oracle"  # the results row's "filter" value
DEFAULT_COST_SCALE: float = TrainConfig.cost_scale  # the learner's default critic units (paper: 0.1)


@dataclasses.dataclass(frozen=True)
class LookaheadOracle:
    """The oracle's settings: the runtime filter's config and the critic units (cost scale)."""

    config: safety.FilterConfig
    cost_scale: float = DEFAULT_COST_SCALE

    def __post_init__(self) -> None:
        validation.in_range("cost_scale", self.cost_scale, 0.0, low_open=True)  # the critic's units


def lookahead_critic(env: Env, state: State, cost_scale: float) -> safety.FunctionCritic:
    """A :class:`~mjx_hj.safety_filter.SafetyCritic` of one ``state``: ``c * h(step(state, a))``.

    Its observation argument is ignored (the state is the oracle's observation); actions of
    any leading shape are stepped in one vmapped call.
    """

    def q(obs: jax.Array, action: jax.Array) -> jax.Array:
        del obs
        flat = action.reshape(-1, action.shape[-1])
        h_next = jax.vmap(lambda a: env.step(state, a).h)(flat)
        return (cost_scale * h_next).reshape(action.shape[:-1])

    def mean(obs: jax.Array) -> jax.Array:
        return jnp.zeros(obs.shape[:-1] + (env.action_size,), jnp.float32)

    def sample(obs: jax.Array, key: jax.Array, n: int) -> jax.Array:
        return jax.random.uniform(key, (n,) + obs.shape[:-1] + (env.action_size,), jnp.float32, -1.0, 1.0)

    return safety.FunctionCritic(q, mean, sample)


@struct.dataclass
class OraclePolicy:
    """The nominal passed through the lookahead oracle (a :class:`mjx_hj.eval.rollout.Policy`)."""

    env: Env = struct.field(pytree_node=False)
    oracle: LookaheadOracle = struct.field(pytree_node=False)

    def __call__(self, state: State, key: jax.Array) -> FilterOutput:
        critic = lookahead_critic(self.env, state, self.oracle.cost_scale)
        return filtered_output(self.env, safety.general_filter(critic, self.oracle.config), state, state.obs, key)
