"""SAC-HJ: soft actor-critic trained on the discounted HJ Bellman target (paper Eq. 1).

Critic (each of the twins ``Q_1, Q_2``), over transitions ``(s, a, s')`` of the buffer::

    L(theta) = E[(Q_theta(s, a) - y)^2],
    y = (1 - gamma) c h(s) + gamma min(c h(s), V(s')),
    V(s') = w min_i Qbar_i(s', a') + (1 - w) mean_i Qbar_i(s', a'),   a' ~ pi(. | s')

with ``c`` the cost scale (0.1) and ``Qbar`` the Polyak-averaged target critics
(``tau`` 0.005). ``w`` (``twin_min_weight``) is 1 in the paper and in SAC (the conservative
twin); a smaller ``w`` counters the min's low bias, which the HJ recursion compounds over
``1 / (1 - gamma)`` steps (:func:`twin_bootstrap`). Episode ends:

- time-limit ends (``info["truncated"]``) are not ends of the dynamics: bootstrap as usual;
- other ends (success, finished) are *absorbing*: the end state ``s'`` keeps its margin
  forever, so ``V(s') = c h(s')`` (a collision at the last step still counts);
- an end whose ``h(s')`` is not finite (physics blow-up) has no usable successor:
  the target is ``y = c h(s)`` (:func:`mjx_hj.hj.hj_target` with ``terminal``).

*Multi-step targets* (``n_step = n > 1``, issue 16's "faster HJ propagation"): the batch is
``segment_length >= n`` consecutive transitions of one stream
(:func:`mjx_hj.train.replay.sample_segments`), cut at the first episode end or after ``n``
steps, ``k*`` (:func:`mjx_hj.hj.multi_step_target`: the one-step target backed up through
the behaviour's own steps ``k* .. 0``, bootstrapped at ``s_{t+k*+1}``). That is the value of the behaviour's actions followed by the learned
policy: a lower bound of the optimal value (deterministic dynamics), so with exact critics it
never exceeds the one-step target. The target is therefore (optimality tightening, He et al.
2017, ``rho`` = ``n_step_tightening``)::

    y = rho max(y_1, y_n) + (1 - rho) y_n

where the one-step ``y_1`` is low (a critic pessimistic where data is thin), a safe
behaviour segment lifts it ``n`` steps at a time instead of one backup per target update.

For a *reach* task (``objective="reach"``, :func:`mjx_hj.hj.reach_target`) the ``min``
becomes a ``max``: ``y = (1 - gamma) c h(s) + gamma max(c h(s), V(s'))``; the rest is the same.

Entropy: as in SAC the actor maximises ``E[min_i Q_i(s, a) - alpha log pi(a | s)]`` and
``alpha`` is tuned automatically towards the target entropy (``log alpha >= -8``). The
entropy bonus is *not* added to the critic target: Q keeps the units of ``c h``, so its
zero level set stays the learned safe-set boundary.

Pass-through entries (``Env.filter_passthrough``, the gripper of the 7-D tasks): the runtime
filter takes them from ``a_nom``, so the learner does too wherever the actor acts, in the
target's ``a'`` (with ``a_nom(s')``) and in the actor loss (with ``a_nom(s)``). The value then
describes the policy the filter can really run: it cannot open the gripper to drop a block.

Every optimiser is AdamW (lr 3e-4) behind global-norm clipping (10), applied to each
network's parameters flattened into one vector (fewer, larger kernels). Optimisers are built
from the traced :class:`~mjx_hj.train.config.Hyper`, so population members (sweeps,
Single filters) may use different learning rates in one vmapped program.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjx_hj.safety_filter import pass_through
from mjx_hj.hj import bellman_target, multi_step_target
from mjx_hj.networks import Actor, TwinCritic, sample_action
from mjx_hj.train import replay
from mjx_hj.train.config import Hyper


@struct.dataclass
class Transition:
    obs: jax.Array  # z_t
    action: jax.Array  # a_t
    h: jax.Array  # h(s_t), unscaled
    next_obs: jax.Array  # z_{t+1} (before any auto-reset)
    next_h: jax.Array  # h(s_{t+1}), unscaled
    terminal: jax.Array  # 1.0: the episode ended at s_{t+1} other than by the time limit
    # a_nom at s_t and s_{t+1}: only kept where the env has pass-through action entries
    nominal: Any = None
    next_nominal: Any = None
    # 1.0: the episode ended at s_{t+1} for any reason (the time limit too): a multi-step
    # segment is cut there. Only kept for multi-step targets (segment_length > 1)
    ended: Any = None


@struct.dataclass
class TrainingState:
    actor_params: Any
    critic_params: Any
    target_critic_params: Any
    log_alpha: jax.Array
    actor_opt_state: Any
    critic_opt_state: Any
    alpha_opt_state: Any
    grad_steps: jax.Array


def optimizers(hyper: Hyper) -> tuple[optax.GradientTransformation, ...]:
    """(actor, critic, alpha) optimisers: clip by global norm, then AdamW."""

    def make(lr):
        return optax.flatten(optax.chain(
            optax.clip_by_global_norm(hyper.grad_clip_norm),
            optax.adamw(lr, weight_decay=hyper.weight_decay),
        ))

    return make(hyper.actor_lr), make(hyper.critic_lr), make(hyper.alpha_lr)


def optimizer_step(opt: optax.GradientTransformation, grads: Any, opt_state: Any, params: Any) -> tuple[Any, Any]:
    """One optimiser update of ``params``: returns ``(params, opt_state)``."""
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def init_training_state(
    actor: Actor, critic: TwinCritic, obs_size: int | tuple[int, ...], hyper: Hyper, key: jax.Array
) -> TrainingState:
    """Fresh networks and optimisers; ``obs_size``: the size of ``z``, or its shape (an
    attention-pooled VL filter's ``(T, D + 1)``)."""
    k_actor, k_critic = jax.random.split(key)
    z = jnp.zeros((obs_size,) if isinstance(obs_size, int) else tuple(obs_size), jnp.float32)
    actor_params = actor.init(k_actor, z)
    critic_params = critic.init(k_critic, z, jnp.zeros((actor.action_size,), jnp.float32))
    log_alpha = jnp.log(hyper.init_alpha)
    actor_opt, critic_opt, alpha_opt = optimizers(hyper)
    return TrainingState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_critic_params=critic_params,
        log_alpha=log_alpha,
        actor_opt_state=actor_opt.init(actor_params),
        critic_opt_state=critic_opt.init(critic_params),
        alpha_opt_state=alpha_opt.init(log_alpha),
        grad_steps=jnp.zeros((), jnp.int32),
    )


def twin_bootstrap(q: jax.Array, min_weight: jax.Array) -> jax.Array:
    """``w min_i q_i + (1 - w) mean_i q_i`` over the twins (last axis of ``q``).

    Why not always the min: with twins of spread ``sigma`` the min sits ~``0.56 sigma`` below
    their mean at every backup, and ``V = (1 - gamma) h + gamma (V' - b)`` settles ``gamma b /
    (1 - gamma)`` below the true value: at gamma 0.99 a bias of 4e-4 drags a safe state's
    ``c h = 0.03`` to zero (issue 16: Safe Grab's critic at the goal).
    """
    return min_weight * jnp.min(q, -1) + (1.0 - min_weight) * jnp.mean(q, -1)


def first(segments: Transition) -> Transition:
    """The first transition of each segment (``[B, n, ...] -> [B, ...]``)."""
    return jax.tree.map(lambda x: x[:, 0], segments)


def make_losses(actor: Actor, critic: TwinCritic, passthrough: tuple[int, ...] = (), objective: str = "avoid",
                segment_length: int = 1):
    """The three SAC-HJ losses as closures over the networks (brax style).

    ``segment_length > 1``: the critic loss takes segments ``[B, segment_length, ...]`` and
    backs up through ``hyper.n_step`` of them (the multi-step target)."""
    target_fn = bellman_target(objective)

    def bootstrap_value(state: TrainingState, next_obs, next_nominal, hyper: Hyper, key):
        """``V(s') = twin_bootstrap(Qbar(s', a'))``, ``a' ~ pi(. | s')`` (pass-through from ``a_nom(s')``)."""
        mu, log_std = actor.apply(state.actor_params, next_obs)
        next_action, _ = sample_action(mu, log_std, key)
        next_action = pass_through(next_action, next_nominal, passthrough)
        return twin_bootstrap(critic.apply(state.target_critic_params, next_obs, next_action), hyper.twin_min_weight)

    def successor_value(state: TrainingState, batch: Transition, hyper: Hyper, key):
        """``(V(s'), unusable)``: an absorbing end keeps its margin, others bootstrap."""
        next_h = hyper.cost_scale * batch.next_h
        ended = batch.terminal > 0.5
        known = jnp.isfinite(next_h)
        bootstrap = bootstrap_value(state, batch.next_obs, batch.next_nominal, hyper, key)
        return jnp.where(ended, jnp.where(known, next_h, 0.0), bootstrap), ended & ~known

    def one_step_target(state: TrainingState, batch: Transition, gamma, hyper: Hyper, key):
        """Eq. 1 (or its reach form) on transitions ``[B, ...]``."""
        next_value, unusable = successor_value(state, batch, hyper, key)
        return target_fn(hyper.cost_scale * batch.h, next_value, gamma, unusable)

    def segment_target(state: TrainingState, segments: Transition, gamma, hyper: Hyper, key):
        """``rho max(y_1, y_n) + (1 - rho) y_n`` on segments ``[B, n, ...]`` (module docstring)."""
        k_one, k_stop = jax.random.split(key)
        one = one_step_target(state, first(segments), gamma, hyper, k_one)
        # n_step <= segment_length (TrainConfig), so every row has a cut: the first end, else n - 1
        cut = (segments.ended > 0.5) | (jnp.arange(segment_length) + 1 >= hyper.n_step)
        stop = jnp.argmax(cut, axis=1)
        rows = jnp.arange(stop.shape[0])
        stop_value, stop_unknown = successor_value(state, jax.tree.map(lambda x: x[rows, stop], segments), hyper, k_stop)
        many = multi_step_target(target_fn, hyper.cost_scale * segments.h, gamma, stop, stop_value, stop_unknown)
        rho = hyper.n_step_tightening
        return rho * jnp.maximum(one, many) + (1.0 - rho) * many

    def critic_loss(critic_params, state: TrainingState, batch: Transition, gamma, hyper: Hyper, key):
        """Eq. 1 (or its reach form, or the multi-step target) summed over the twins; returns
        ``(loss, (q, target))``."""
        if segment_length == 1:
            target, start = one_step_target(state, batch, gamma, hyper, key), batch
        else:
            target, start = segment_target(state, batch, gamma, hyper, key), first(batch)
        target = jax.lax.stop_gradient(target)
        q = critic.apply(critic_params, start.obs, start.action)  # [B, 2]
        loss = jnp.sum(jnp.mean((q - target[:, None]) ** 2, axis=0))
        return loss, (q, target)

    def actor_loss(actor_params, critic_params, log_alpha, obs, key, nominal=None):
        """``E[alpha log pi(a|z) - min_i Q_i(z, a)]``, ``a ~ pi``; returns ``(loss, log_prob)``."""
        mu, log_std = actor.apply(actor_params, obs)
        action, log_prob = sample_action(mu, log_std, key)
        action = pass_through(action, nominal, passthrough)
        q = jnp.min(critic.apply(critic_params, obs, action), -1)
        alpha = jnp.exp(jax.lax.stop_gradient(log_alpha))
        return jnp.mean(alpha * log_prob - q), log_prob

    def alpha_loss(log_alpha, log_prob, target_entropy):
        """``-log alpha E[log pi + target entropy]``: alpha grows when entropy is too low."""
        return -log_alpha * jnp.mean(jax.lax.stop_gradient(log_prob) + target_entropy)

    return critic_loss, actor_loss, alpha_loss


def make_update(actor: Actor, critic: TwinCritic, passthrough: tuple[int, ...] = (), objective: str = "avoid",
                segment_length: int = 1):
    """One gradient step: critic, then actor (on the new critic), then alpha, then targets.
    ``segment_length > 1``: ``batch`` holds segments ``[B, segment_length, ...]``; the actor
    trains on their first states."""
    critic_loss, actor_loss, alpha_loss = make_losses(actor, critic, passthrough, objective, segment_length)
    critic_grad = jax.value_and_grad(critic_loss, has_aux=True)
    actor_grad = jax.value_and_grad(actor_loss, has_aux=True)
    alpha_grad = jax.value_and_grad(alpha_loss)

    def update(state: TrainingState, batch: Transition, gamma, hyper: Hyper, key):
        k_critic, k_actor = jax.random.split(key)
        actor_opt, critic_opt, alpha_opt = optimizers(hyper)
        (c_loss, (q, target)), grads = critic_grad(state.critic_params, state, batch, gamma, hyper, k_critic)
        critic_params, critic_opt_state = optimizer_step(critic_opt, grads, state.critic_opt_state, state.critic_params)
        start = batch if segment_length == 1 else first(batch)
        (a_loss, log_prob), grads = actor_grad(
            state.actor_params, critic_params, state.log_alpha, start.obs, k_actor, start.nominal
        )
        actor_params, actor_opt_state = optimizer_step(actor_opt, grads, state.actor_opt_state, state.actor_params)
        al_loss, grads = alpha_grad(state.log_alpha, log_prob, hyper.target_entropy)
        log_alpha, alpha_opt_state = optimizer_step(alpha_opt, grads, state.alpha_opt_state, state.log_alpha)
        log_alpha = jnp.maximum(log_alpha, hyper.log_alpha_min)
        target_critic_params = optax.incremental_update(
            critic_params, state.target_critic_params, hyper.tau
        )
        state = state.replace(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target_critic_params,
            log_alpha=log_alpha,
            actor_opt_state=actor_opt_state,
            critic_opt_state=critic_opt_state,
            alpha_opt_state=alpha_opt_state,
            grad_steps=state.grad_steps + 1,
        )
        metrics = {
            "critic_loss": c_loss,
            "actor_loss": a_loss,
            "alpha_loss": al_loss,
            "alpha": jnp.exp(log_alpha),
            "entropy": -jnp.mean(log_prob),
            "q_mean": jnp.mean(q),
            "target_mean": jnp.mean(target),
        }
        return state, metrics

    return update


def make_learn(actor: Actor, critic: TwinCritic, steps: int, batch_size: int,
               constrain: Callable[[Any], Any] = lambda batch: batch, passthrough: tuple[int, ...] = (),
               objective: str = "avoid", segment_length: int = 1):
    """``steps`` gradient steps in a ``lax.scan``, each on a fresh uniform batch (of
    segments of ``segment_length`` transitions when that is > 1).

    ``constrain`` places each sampled batch (e.g. shards it along the data axis so the
    gradient is computed data-parallel and averaged across devices).
    """
    update = make_update(actor, critic, passthrough, objective, segment_length)

    def learn(state: TrainingState, buffer: replay.ReplayBuffer, gamma, hyper: Hyper, key):
        def body(state, key):
            k_sample, k_update = jax.random.split(key)
            if segment_length == 1:
                batch = replay.sample(buffer, k_sample, batch_size)
            else:
                batch = replay.sample_segments(buffer, k_sample, batch_size, segment_length)
            batch = constrain(batch)
            return update(state, batch, gamma, hyper, k_update)

        state, metrics = jax.lax.scan(body, state, jax.random.split(key, steps))
        return state, jax.tree.map(jnp.mean, metrics)

    return learn
