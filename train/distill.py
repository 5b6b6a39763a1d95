"""Distillation of a GT filter into a VL filter on cached latents (a baseline beyond the paper).

The student (the VL actor and twin critic, on ``z`` of the latents) regresses the teacher (a
trained GT filter, on the same rows' GT observations ``o``) instead of the HJ target. The teacher
is a General filter or a GT Single set, composed as the runtime filter composes it: the value of
a constraint is the lowest of its named slots' filters' values (``teacher_q``), the policy that of
the named filter with the lowest value (``teacher_policy``). On the ``gt`` encoder's latents
(``z = o``) a General student of a Single set is a General filter trained to act as the set;
everything else (epochs, sampling, excluded rows, checkpoints, logs, the saved filter) is
:mod:`mjx_hj.train.offline`'s. Where the teacher is right, the student needs no bootstrapping
through its own (noisier) values; where it is wrong, the student is too: compare with SAC-HJ
on the same latents.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
import optax

from mjx_hj.envs.base import Env
from mjx_hj.networks import Actor, TwinCritic, mean_action, sample_action
from mjx_hj.safety_filter import member_views, pass_through
from mjx_hj.train.config import Hyper
from mjx_hj.train.sac_hj import TrainingState, optimizer_step, optimizers
from mjx_hj.trained import TrainedFilter, load


def load_teacher(path: str | os.PathLike, env: Env, task: str) -> TrainedFilter:
    """The GT General filter or GT Single set at ``path``, for ``task`` and ``env``'s sizes
    (load's errors name each difference; a Single set has one filter per constraint slot)."""
    teacher = load(path, task=task, obs_mode="gt", obs_size=env.observation_size, action_size=env.action_size)
    if teacher.spec.kind == "single" and teacher.spec.n_filters != env.constraint_size:
        raise ValueError(f"the Single set at {path} has {teacher.spec.n_filters} filters; composing it for "
                         f"{task} needs one per constraint slot ({env.constraint_size})")
    return teacher


def _members(teacher: TrainedFilter, obs: jax.Array) -> tuple[list[TrainedFilter], list[jax.Array], jax.Array]:
    """A Single set's filters, what each reads of ``obs`` [B, O] and which slots ``obs`` names [K, B]."""
    k = teacher.spec.n_filters
    named = jnp.moveaxis(obs[..., -k:] > 0.5, -1, 0)
    return [teacher.single(i) for i in range(k)], member_views(obs, k), named


def teacher_q(teacher: TrainedFilter, obs: jax.Array, actions: jax.Array) -> jax.Array:
    """``Q_T(o, a)`` [..., B] for ``actions`` [..., B, A]: a General teacher's conservative twin; a
    Single set's lowest over the slots ``o`` names (``min_{k: c_k = 1} Q_k(o_k, a)``, ``o_k`` with
    ``one_hot(k)`` as the code: what each filter of the composition reads)."""
    if teacher.spec.kind == "general":
        return teacher.q(obs, actions)
    members, views, named = _members(teacher, obs)
    q = jnp.stack([m.q(v, actions) for m, v in zip(members, views)])  # [K, ..., B]
    named = named.reshape(named.shape[:1] + (1,) * (q.ndim - 2) + named.shape[1:])  # [K, 1.., B]
    return jnp.min(jnp.where(named, q, jnp.inf), axis=0)


def teacher_policy(teacher: TrainedFilter, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(mu, log_std)`` [B, A] of the teacher's actor: a Single set's named filter whose value
    ``V_k(o_k) = Q_k(o_k, tanh mu_k)`` is lowest (the constraint that binds most)."""
    if teacher.spec.kind == "general":
        return teacher.spec.actor().apply(teacher.actor_params, obs)
    members, views, named = _members(teacher, obs)
    policies = [m.spec.actor().apply(m.actor_params, v) for m, v in zip(members, views)]
    values = jnp.stack([m.q(v, mean_action(mu)) for m, v, (mu, _) in zip(members, views, policies)])  # [K, B]
    chosen = jnp.argmin(jnp.where(named, values, jnp.inf), axis=0)  # [B]
    pick = lambda xs: jnp.take_along_axis(jnp.stack(xs), chosen[None, :, None], axis=0)[0]  # noqa: E731
    return pick([p[0] for p in policies]), pick([p[1] for p in policies])


SQUARED_ERROR_EXPECTILE = 0.5  # the tau whose L_tau is the plain squared error (the default)


def check_expectile(expectile: float) -> None:
    """Raise ``ValueError`` unless ``expectile`` lies in the open interval (0, 1)."""
    if not 0.0 < expectile < 1.0:
        raise ValueError(f"--distill-expectile {expectile} must lie in (0, 1) "
                         f"({SQUARED_ERROR_EXPECTILE}: squared error)")


def expectile_weight(error: jax.Array, expectile: float) -> jax.Array:
    """``2 |tau - 1(u < 0)|`` for ``u = target - q``: an overestimate (``u < 0``) weighs
    ``2 (1 - tau)``, an underestimate ``2 tau``; ``tau = 0.5`` weighs both 1 (plain squared error)."""
    return 2.0 * jnp.where(error < 0, 1.0 - expectile, expectile)


def make_distill_losses(actor: Actor, critic: TwinCritic, passthrough: tuple[int, ...] = (),
                        expectile: float = SQUARED_ERROR_EXPECTILE):
    """The two distillation losses as closures over the student networks. ``expectile`` (tau in
    (0, 1)) is the critic's regression expectile: 0.5 regresses the mean of ``Q_T`` given ``z``;
    below 0.5 a lower expectile, for a student whose ``z`` cannot tell states apart that the
    teacher's ``o`` can (the safe and the unsafe side of an obstacle's margin look alike): the
    filter's threshold then errs on the safe side."""
    check_expectile(expectile)

    def critic_loss(critic_params, batch: Any, key: jax.Array):
        """Twin expectile regression of the teacher's conservative value, on dataset and teacher actions::

            L_Q = sum_i E[L_tau(Q_T(o, a) - Q_i(z, a)) + L_tau(Q_T(o, a_T) - Q_i(z, a_T))],
            L_tau(u) = 2 |tau - 1(u < 0)| u^2   (tau = 0.5: the squared error),
            a: the dataset's action, a_T ~ pi_T(. | o) (pass-through entries from a_nom),
            Q_T = min_j Q_T,j (the teacher's twin minimum, as its filter uses it; a Single set's
            lowest over the named slots, ``teacher_q``).

        Returns ``(loss, (q, target))`` on the dataset actions."""
        t, teacher = batch.transition, batch.teacher
        mu_t, log_std_t = teacher_policy(teacher, batch.gt_obs)
        teacher_action, _ = sample_action(mu_t, log_std_t, key)
        teacher_action = pass_through(teacher_action, t.nominal, passthrough)
        actions = jnp.stack([t.action, teacher_action])  # [2, B, A]
        target = jax.lax.stop_gradient(teacher_q(teacher, batch.gt_obs, actions))  # [2, B]
        q = critic.apply(critic_params, t.obs, actions)  # [2, B, n_critics]
        error = target[..., None] - q
        loss = jnp.sum(jnp.mean(expectile_weight(error, expectile) * error ** 2, axis=(0, 1)))
        return loss, (q[0], target[0])

    def actor_loss(actor_params, batch: Any):
        """The teacher's policy on the entries the filter steers (``S``: all but pass-through)::

            L_pi = E[sum_{j in S} (tanh mu_j(z) - tanh mu_T,j(o))^2 + (log sigma_j(z) - log sigma_T,j(o))^2]

        (the spread too, so the student's samples, the filter's candidates, spread like the teacher's)."""
        mu, log_std = actor.apply(actor_params, batch.transition.obs)
        mu_t, log_std_t = jax.lax.stop_gradient(teacher_policy(batch.teacher, batch.gt_obs))
        steer = jnp.ones(mu.shape[-1]).at[jnp.asarray(passthrough, jnp.int32)].set(0.0) if passthrough \
            else jnp.ones(mu.shape[-1])
        error = (jnp.tanh(mu) - jnp.tanh(mu_t)) ** 2 + (log_std - log_std_t) ** 2
        return jnp.mean(jnp.sum(error * steer, axis=-1))

    return critic_loss, actor_loss


def make_distill_update(actor: Actor, critic: TwinCritic, passthrough: tuple[int, ...] = (),
                        expectile: float = SQUARED_ERROR_EXPECTILE):
    """One step with :func:`mjx_hj.train.sac_hj.make_update`'s signature and metrics: critic,
    then actor, then the target critics (kept, so the state is a plain ``TrainingState``);
    ``log alpha`` stays (no entropy term)."""
    critic_loss, actor_loss = make_distill_losses(actor, critic, passthrough, expectile)
    critic_grad = jax.value_and_grad(critic_loss, has_aux=True)
    actor_grad = jax.value_and_grad(actor_loss)

    def update(state: TrainingState, batch: Any, gamma, hyper: Hyper, key):
        actor_opt, critic_opt, _ = optimizers(hyper)
        (c_loss, (q, target)), grads = critic_grad(state.critic_params, batch, key)
        critic_params, critic_opt_state = optimizer_step(critic_opt, grads, state.critic_opt_state, state.critic_params)
        a_loss, grads = actor_grad(state.actor_params, batch)
        actor_params, actor_opt_state = optimizer_step(actor_opt, grads, state.actor_opt_state, state.actor_params)
        state = state.replace(
            actor_params=actor_params, critic_params=critic_params,
            target_critic_params=optax.incremental_update(critic_params, state.target_critic_params, hyper.tau),
            actor_opt_state=actor_opt_state, critic_opt_state=critic_opt_state, grad_steps=state.grad_steps + 1,
        )
        metrics = {
            "critic_loss": c_loss,
            "actor_loss": a_loss,
            "alpha_loss": jnp.zeros(()),
            "alpha": jnp.exp(state.log_alpha),
            "q_mean": jnp.mean(q),
            "target_mean": jnp.mean(target),
            "teacher_q_error": jnp.mean(jnp.abs(jnp.min(q, -1) - target)),
        }
        return state, metrics

    return update
