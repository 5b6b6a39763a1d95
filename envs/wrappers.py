"""Wrappers of the env protocol (:class:`mjx_hj.envs.base.Wrapper` subclasses)."""

from __future__ import annotations

import jax

from mjx_hj.envs.base import ConstrainedEnv, State, Wrapper


class WithConstraint(Wrapper):
    """``env`` whose every reset (auto-resets in training too) uses the constraint ``code``.

    A Single filter's member trains on it: ``reset(rng)`` is ``env.reset_with_constraint(rng,
    code)``, so :func:`~mjx_hj.envs.base.reset_where_done` restarts finished episodes under the
    same constraint. ``code`` may be a tracer (one code per vmapped population member).
    """

    def __init__(self, env: ConstrainedEnv, code: jax.Array):
        super().__init__(env)
        self.code = code

    def reset(self, rng: jax.Array) -> State:
        return self.env.reset_with_constraint(rng, self.code)
