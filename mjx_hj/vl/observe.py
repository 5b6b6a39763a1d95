"""The VL filter's observation of MJX states: views -> encoder -> filter input.

:class:`VLObserver` is the one place that turns env States into a VL filter's input ``z``:
the two filter views (:data:`mjx_hj.envs.render.FILTER_VIEWS`, rendered by a
:class:`mjx_hj.envs.views.ViewPool`), the constraint text of each row's multi-hot
(:class:`mjx_hj.vl.latents.ConstraintTexts`) and its robot state
(:func:`mjx_hj.vl.latents.encoder_input`) go through ``encoder.encode``, and
:func:`mjx_hj.vl.pooling.filter_input` makes the filter's input. Latent builds
(``mjx_hj.vl.latents._build_shard``) call the same :meth:`VLObserver.encode` and
:meth:`VLObserver.filter_input`, so the latents a VL filter is trained on and the observations
it is deployed on come from one piece of code.

An encoder that reads no views (``gt``: the GT observation as one token) renders nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mjx_hj import validation


def _unwrapped(env: Any) -> Any:
    """The task under wrappers (TouchProbe, WithConstraint): robot-state scales are the task's."""
    from mjx_hj.envs.base import Wrapper

    return env.unwrapped if isinstance(env, Wrapper) else env


def task_name(env: Any) -> str:
    """The registry name of ``env``'s task (the constraint vocabulary's key)."""
    from mjx_hj.envs import TASKS

    cls = type(_unwrapped(env)).__name__
    names = [n for n, t in TASKS.items() if t.env_class == cls]
    if not names:
        raise ValueError(f"{cls} is not a registered task; registered: {sorted(TASKS)}")
    return names[0]


class VLObserver:
    """Env States -> float32 filter input ``z`` of a VL filter (see the module docstring).

    ``encoder``: an :class:`~mjx_hj.vl.encoders.Encoder` or its spec (``default``, ``gt``,
    ``hf:<dir>``; built by :func:`mjx_hj.vl.latents.encoder_for_env`); ``spec`` names the
    spec of a given Encoder object (what :meth:`vl_spec` records). ``pooling``: one of
    :data:`mjx_hj.vl.pooling.POOLINGS`. ``workers``: the view pool's processes (0: render in
    this process; the pool starts on the first call and stays up until :meth:`close`).
    ``single_members``: 0 for a General filter's input; K for a VL Single set of K filters,
    whose input is :meth:`member_inputs` (each filter's own constraint as the text).
    """

    def __init__(
        self,
        env: Any,
        encoder: Any,
        pooling: str = "mean",
        image_size: int | None = None,
        multisamples: int | None = None,
        views: Sequence[str] | None = None,
        workers: int | None = 0,
        *,
        task: str | None = None,
        spec: str | None = None,
        single_members: int = 0,
    ):
        from mjx_hj.envs import render
        from mjx_hj.envs.views import DEFAULT_SIZE, MAX_IMAGE_SIZE
        from mjx_hj.vl import latents
        from mjx_hj.vl.pooling import POOLINGS

        if pooling not in POOLINGS:
            raise ValueError(f"pooling={pooling!r} is not one of {list(POOLINGS)}")
        self.env = env
        self.task_env = _unwrapped(env)
        if self.task_env.mj_model is None:
            raise ValueError(f"{env.name} has no MuJoCo model to render: VL filters need a Panda task")
        if isinstance(encoder, str):
            spec, encoder = encoder, latents.encoder_for_env(encoder, self.task_env)
        self.encoder, self.encoder_spec, self.pooling = encoder, spec, pooling
        self.image_size = validation.integer(
            "image_size", DEFAULT_SIZE if image_size is None else image_size, 1, MAX_IMAGE_SIZE)
        self.multisamples = validation.integer(
            "multisamples", render.VIEW_MULTISAMPLES if multisamples is None else multisamples, 0,
            render.MAX_MULTISAMPLES)
        self.views = tuple(render.FILTER_VIEWS if views is None else views)
        self.workers = workers
        self.task = task_name(env) if task is None else task
        self._texts = latents.ConstraintTexts(self.task_env, self.task)
        self.single_members = validation.integer("single_members", single_members, 0)
        if self.single_members and self.single_members != self.task_env.constraint_size:
            raise ValueError(f"a VL Single set of {self.single_members} filters for {self.task}, whose "
                             f"constraints have {self.task_env.constraint_size} slots (one filter each)")
        self._pool = None

    # ---- the steps -------------------------------------------------------------------------

    @property
    def needs_views(self) -> bool:
        return bool(self.encoder.needs_views)

    def render(self, states: Any) -> np.ndarray | None:
        """uint8 ``[B, V, H, W, 3]`` views of a batch of States (``None`` for an encoder that
        reads none)."""
        if not self.needs_views:
            return None
        if self._pool is None:
            from mjx_hj.envs.views import ViewPool

            self._pool = ViewPool(self.task_env, self.views, self.image_size, self.image_size,
                                  workers=self.workers, multisamples=self.multisamples)
        return self._pool.render(states)

    def encode(self, views: np.ndarray | None, obs: np.ndarray) -> Any:
        """Token latents of rows with these ``views`` and GT observations ``obs`` (the
        constraint text and the robot state come from ``obs``)."""
        from mjx_hj.vl.latents import encoder_input

        obs = np.asarray(obs, np.float32)
        texts = self._texts(obs) if self.needs_views else None
        return self.encoder.encode(views, texts, encoder_input(self.encoder, self.task_env, obs))

    @property
    def segments(self) -> tuple[int, ...]:
        """The encoder's token count per modality for these views (``modality`` pooling's)."""
        return tuple(count for _, count in self.encoder.token_segments(len(self.views)))

    def filter_input(self, latents: Any) -> np.ndarray:
        """The filter's input of token latents: :func:`mjx_hj.vl.pooling.filter_input`."""
        from mjx_hj.vl.pooling import filter_input

        return np.asarray(filter_input(latents.tokens, latents.mask, self.pooling, self.segments), np.float32)

    def member_inputs(self, views: np.ndarray | None, obs: np.ndarray) -> np.ndarray:
        """A VL Single set's input, float32 ``[B, K * D + K]``: ``z_k`` for every filter ``k``
        (the rows' views and robot state, encoded with ``one_hot(k)``'s constraint as the text:
        what filter ``k`` was trained on: ``mjx_hj.train.offline``'s member rows), then
        the rows' own multi-hot, which says which filters are active
        (:func:`mjx_hj.safety_filter.member_views` reads it back). The K texts go through one
        ``encoder.encode_texts`` call, so an encoder whose image tokens do not read the text
        encodes the views once, not K times."""
        from mjx_hj.safety_filter import single_filter_observation  # the GT sets' view of filter k
        from mjx_hj.vl.latents import encoder_input

        obs = np.asarray(obs, np.float32)
        size = self.task_env.constraint_size
        members = [np.asarray(single_filter_observation(obs, k, size)) for k in range(size)]
        if self.needs_views:  # the robot state reads the observation's robot prefix, not its code
            latents = self.encoder.encode_texts(views, [self._texts(member) for member in members],
                                                encoder_input(self.encoder, self.task_env, obs))
        else:  # gt: the member observation itself is the encoder's input
            latents = [self.encode(views, member) for member in members]
        return np.concatenate([self.filter_input(z) for z in latents] + [obs[:, -size:]], axis=1)

    def __call__(self, states: Any) -> np.ndarray:
        """float32 filter input for a batch of env States (leading batch axis)."""
        views, obs = self.render(states), np.asarray(states.obs)
        if self.single_members:
            return self.member_inputs(views, obs)
        return self.filter_input(self.encode(views, obs))

    # ---- records and checks ------------------------------------------------------------------

    def vl_spec(self) -> Any:
        """The :class:`mjx_hj.trained.VLSpec` of this observer (what a VL filter records)."""
        from mjx_hj.trained import VLSpec

        if self.encoder_spec is None:
            raise ValueError("this observer was given an Encoder object without spec=: "
                             "its VLSpec needs the encoder spec (default, gt, hf:<dir>)")
        return VLSpec(
            encoder=self.encoder_spec, encoder_id=self.encoder.encoder_id,
            encoder_weights_hash=self.encoder.weights_hash, pooling=self.pooling,
            image_size=self.image_size, multisamples=self.multisamples, views=self.views,
            token_dim=int(self.encoder.token_dim), num_tokens=int(self.encoder.num_tokens(len(self.views))),
            segments=self.segments if self.pooling == "modality" else (),
        )

    @classmethod
    def for_filter(cls, env: Any, trained: Any, workers: int | None = 0) -> "VLObserver":
        """The observer a VL filter was trained for: its encoder (``spec.vl.encoder``), pooling
        and views. An encoder that cannot be made here, or whose id or weights differ from the
        filter's record, is a ValueError naming both."""
        spec = trained.spec
        if spec.obs_mode != "vl" or spec.vl is None:
            raise ValueError(f"a {spec.obs_mode!r} filter has no VL encoder record: VLObserver.for_filter "
                             "takes a VL filter (obs_mode 'vl')")
        vl = spec.vl
        from mjx_hj.vl import latents

        try:
            encoder = latents.encoder_for_env(vl.encoder, _unwrapped(env))
        except (OSError, ImportError) as err:
            raise ValueError(f"the VL filter's encoder {vl.encoder!r} ({vl.encoder_id}) is not available "
                             f"here: {err}") from err
        observer = cls(env, encoder, vl.pooling, vl.image_size, vl.multisamples, vl.views, workers,
                       task=spec.task, spec=vl.encoder,
                       single_members=int(spec.n_filters) if spec.kind == "single" else 0)
        differ = vl.differences(observer.vl_spec())
        if differ:
            raise ValueError(f"the VL filter was trained on encoder {vl.encoder!r} (id {vl.encoder_id}, weights "
                             f"{vl.encoder_weights_hash[:12]}), but the encoder here is {encoder.encoder_id} "
                             f"(weights {encoder.weights_hash[:12]}): {'; '.join(differ)}")
        return observer

    def close(self) -> None:
        """Stop the view pool (if one started)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __enter__(self) -> "VLObserver":
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()
