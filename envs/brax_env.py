"""Run any mjx-hj env as a ``brax.envs.Env``, so brax's wrappers and training agents (PPO: tested) run on it.

``BraxEnv(env)`` maps our ``State`` onto brax's ``State(pipeline_state, obs, reward, done,
metrics, info)``; ``wrap_for_training`` is brax's training wrapper with the checks that keep
our time limit and brax's in step::

    import functools
    from brax.training.agents.ppo import networks as ppo_networks, train as ppo
    from mjx_hj.envs import make
    from mjx_hj.envs.brax_env import BraxEnv, wrap_for_training

    env = BraxEnv(make("toy"))
    make_policy, params, metrics = ppo.train(
        environment=env, wrap_env_fn=wrap_for_training, episode_length=env.episode_length,
        num_timesteps=400_000, num_envs=64, batch_size=64, num_minibatches=4, unroll_length=10,
        learning_rate=3e-3, discounting=0.97, entropy_cost=1e-3, normalize_observations=True,
        num_evals=5, deterministic_eval=True, num_eval_envs=512,
        network_factory=functools.partial(ppo_networks.make_ppo_networks,
                                          policy_hidden_layer_sizes=(32, 32)))
    metrics["eval/episode_unsafe"]  # steps per episode with h < 0

Measured with exactly this (2 shared CPU cores, about 2 minutes): ``eval/episode_unsafe`` went
2.59 (untrained) -> 1.67 -> 1.63 -> 1.39 -> 1.41 over the 400k steps; for scale, the scripted
nominal (which ignores the rocks) scores 4.7 and steering straight 3.0 (4000 resets), and only
2% of start states are doomed (``DriftingBoat.true_safe``), so the floor is near 0: PPO learns,
slowly, on this sparse reward (``num_resets_per_eval=4``, fresh start states: 1.90, 1.13, 1.27,
1.44, no clearer).

The mapping:

- ``pipeline_state`` is our whole ``State`` (``data``, ``obs``, ``h``, ``done``, ``info``): brax's
  ``AutoResetWrapper`` swaps it for the episode's first state when an episode ends, so our
  per-episode info (the toy env's ``failed`` latch, a task's score) restarts with it. That
  wrapper restarts each of the ``num_envs`` slots from *its own* first state every time (brax's
  design), so training sees only ``num_envs`` start states unless ``ppo.train`` redraws them
  (``num_resets_per_eval``); our ``reset_where_done`` draws fresh keys instead.
- ``obs`` is our ``obs``; ``info`` holds our env's ``info`` flags of the step, plus
  ``truncation`` and ``time_out`` (both our ``info["truncated"]``: brax's names for a time-limit
  end, read by PPO's GAE and by ``bootstrap_on_timeout``).
- ``reward`` is ``reward_fn(previous, current)`` over our States; the default
  :func:`safety_reward` is the step's gain in ``info["task_score"]`` (tasks that report one:
  the Panda tasks) minus 1 per step with ``h < 0`` (a non-finite ``h`` counts as ``h < 0``), so
  on the toy env (no score) an episode's return is minus its steps inside designated rocks
  and PPO's progress shows directly as ``eval/episode_reward`` rising toward 0.
- ``metrics`` (summed over an episode by brax's wrappers, reported as ``eval/episode_<key>``):
  ``unsafe`` (1 per step with ``h < 0``) and ``task_score`` (the step's gain; the episode sum
  is the final score) when the task reports one, beside our env's own metrics.
- ``done`` is our ``done`` *without* time-limit ends: our envs end episodes themselves at
  ``episode_length`` (``done`` with ``info["truncated"]``), but brax's ``EpisodeWrapper`` ends
  them by its own step count and computes ``truncation = 1 - done`` there, so a ``done`` at
  the time limit would read to PPO as a terminal end (no bootstrap). With the time-limit
  ``done`` left to brax, and brax's ``episode_length`` equal to ours (``wrap_for_training``
  checks it), brax's ``done`` and ``truncation`` equal our ``done`` and ``info["truncated"]``
  at every step (tests/test_brax.py checks it).

What brax cannot get: ``sys`` (brax's ``System``): our envs step their own MJX model (or no
model: the toy env), so brax's domain randomisation, which swaps ``sys``, would change nothing;
``sys`` raises instead, and so does ``wrap_for_training`` given a ``randomization_fn``.
``backend`` is ``"mjx-hj"``: the env steps itself, through none of brax's pipelines.
"""

from __future__ import annotations

from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs.wrappers import training as brax_training

from mjx_hj.envs.base import Env, State


def _restore_device_put_replicated() -> None:
    """Put ``jax.device_put_replicated`` back where jax removed it (jax 0.10.0).

    brax 0.14.2 (the newest) still calls it to replicate its training state over devices in
    every agent (PPO, SAC, APG; ``brax.training.pmap``), so on jax >= 0.10 they stop with an
    AttributeError before the first step. jax keeps the implementation (``jax._src.api``);
    this exposes it again, and only when the public name is gone.
    """
    try:
        jax.device_put_replicated  # noqa: B018 (jax < 0.10 has it)
    except AttributeError:
        from jax._src import api as jax_api

        jax.device_put_replicated = jax_api.device_put_replicated


_restore_device_put_replicated()

RewardFn = Callable[[State, State], jax.Array]  # (previous, current) -> scalar reward


def unsafe(state: State) -> jax.Array:
    """1.0 where the state is in the failure set (``h < 0``) or ``h`` is not finite (fail closed)."""
    return (~(state.h >= 0.0)).astype(jnp.float32)


def task_score_gain(previous: State, current: State) -> jax.Array:
    """The step's gain in ``info["task_score"]``; 0 for envs that report no score (the toy env)."""
    if "task_score" not in current.info:
        return jnp.zeros((), jnp.float32)
    return (current.info["task_score"] - previous.info["task_score"]).astype(jnp.float32)


def safety_reward(previous: State, current: State, unsafe_penalty: float = 1.0) -> jax.Array:
    """Default reward: the task-score gain minus ``unsafe_penalty`` per step with ``h < 0``.

    A different penalty: ``functools.partial(safety_reward, unsafe_penalty=5.0)``.
    """
    return task_score_gain(previous, current) - unsafe_penalty * unsafe(current)


class BraxEnv(brax_base.Env):
    """An mjx-hj env as a ``brax.envs.Env`` (see the module docstring for the mapping)."""

    def __init__(self, env: Env, reward_fn: RewardFn = safety_reward):
        self.env = env
        self.reward_fn = reward_fn

    # --- brax.envs.Env -------------------------------------------------------------------

    def reset(self, rng: jax.Array) -> brax_base.State:
        state = self.env.reset(rng)
        zero = jnp.zeros((), jnp.float32)
        metrics = {key: jnp.zeros_like(value) for key, value in self._metrics(state, state).items()}
        return brax_base.State(
            pipeline_state=state,
            obs=state.obs,
            reward=zero,
            done=self._terminal(state),
            metrics=metrics,
            info=self._info({}, state),
        )

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        previous: State = state.pipeline_state
        current = self.env.step(previous, action)
        return state.replace(
            pipeline_state=current,
            obs=current.obs,
            reward=self._reward(previous, current),
            done=self._terminal(current),
            metrics={**state.metrics, **self._metrics(previous, current)},  # wrapper keys kept
            info=self._info(state.info, current),
        )

    @property
    def observation_size(self) -> int:
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        """Not one of brax's pipelines: the wrapped env steps its own simulator."""
        return "mjx-hj"

    @property
    def sys(self) -> Any:
        raise AttributeError(
            f"BraxEnv({self.env.name}) has no brax System (sys): the env steps its own MJX model "
            "(or none, for the toy env), so brax's sys-based features (domain randomisation, "
            "brax rendering) would not act on it; randomise through the env's config instead"
        )

    # --- mjx-hj -------------------------------------------------------------------------

    @property
    def episode_length(self) -> int:
        """Our env's time limit: pass it as brax's ``episode_length``."""
        return self.env.episode_length

    def _reward(self, previous: State, current: State) -> jax.Array:
        reward = jnp.asarray(self.reward_fn(previous, current), jnp.float32)
        if reward.shape != ():  # static: fails on the first trace, before any training
            raise ValueError(f"reward_fn must return one scalar per env (shape ()), got shape {reward.shape}")
        return reward

    @staticmethod
    def _terminal(state: State) -> jax.Array:
        """Our ``done`` without time-limit ends (brax's EpisodeWrapper ends those)."""
        return (state.done * (1.0 - state.info["truncated"])).astype(jnp.float32)

    def _metrics(self, previous: State, current: State) -> dict[str, jax.Array]:
        metrics = dict(current.metrics, unsafe=unsafe(current))
        if "task_score" in current.info:  # the Panda tasks report one, the toy env does not
            metrics["task_score"] = task_score_gain(previous, current)
        return metrics

    @staticmethod
    def _info(brax_info: dict[str, Any], state: State) -> dict[str, Any]:
        """brax's info (wrapper keys kept) with our env's flags of this step and the time-limit flag."""
        truncated = state.info["truncated"].astype(jnp.float32)
        return {**brax_info, **state.info, "truncation": truncated, "time_out": truncated}


def wrap_for_training(
    env: BraxEnv,
    episode_length: int,
    action_repeat: int = 1,
    randomization_fn: Optional[Callable[..., Any]] = None,
) -> brax_base.Wrapper:
    """brax's ``envs.training.wrap`` after checking it keeps our time limit (``ppo.train(wrap_env_fn=)``).

    brax ends episodes every ``episode_length`` steps; they must end exactly at our env's time
    limit, or brax would step our episodes past it (or cut them short without our
    ``truncated`` flag). Raises ValueError otherwise, and for ``action_repeat != 1`` or a
    ``randomization_fn`` (see the module docstring).
    """
    if not isinstance(env, BraxEnv):
        raise ValueError(f"wrap_for_training wraps a BraxEnv, got {type(env).__name__}")
    if randomization_fn is not None:
        raise ValueError(
            "randomization_fn is not supported: it randomises brax's sys, which mjx-hj envs do not "
            "step; randomise through the env's config instead"
        )
    if episode_length != env.episode_length:
        raise ValueError(
            f"episode_length {episode_length} differs from the env's time limit "
            f"{env.episode_length}; pass episode_length={env.episode_length}"
        )
    if action_repeat != 1:
        raise ValueError(
            f"action_repeat {action_repeat} is not supported (accepted: 1): a repeated step could "
            "run past an episode's end inside brax's scan; our envs set their control rate in "
            "their config"
        )
    return brax_training.wrap(env, episode_length=episode_length, action_repeat=action_repeat)
