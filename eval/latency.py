"""Filter latency at batch 1 (paper Table 4's rows), timed with ``mjx_hj.hardware`` on randomly initialised GT-size networks.

The networks are the real deployable ones (``mjx_hj.trained.TrainedFilter``: actor and twin
critics) with fresh parameters, so no checkpoint is needed; the filter calls are the runtime
filter of ``mjx_hj.safety_filter``. ``mjx-hj bench filter`` prints :func:`table` or the JSON of
:func:`bench_filter`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import mjx_hj  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from mjx_hj import safety_filter as safety
from mjx_hj import hardware, validation
from mjx_hj.envs import make
from mjx_hj.eval.report import PAPER_LATENCY_MS
from mjx_hj.trained import FilterSpec, TrainedFilter, init_params


@dataclasses.dataclass(frozen=True)
class LatencyConfig:
    """What ``bench filter`` times: network shapes, candidate count and timed calls per row."""

    task: str = "drifting_boat"  # the env whose nominal controller is timed
    steps: int = 100
    obs_size: int = 50
    action_size: int = 7
    hidden: int = 512
    depth: int = 4
    candidates: int = 200  # min-deviation selection: half actor samples, half perturbations
    # VL: time the encoding row with this encoder spec (``default``, ``gt``, ``hf:<dir>``) on the
    # two filter views of a ``view_task`` scene at ``view_size`` px; the networks then take the
    # mean-pooled latent (``obs_size`` is the encoder's width). ``None``: GT (encoding 0).
    encoder: str | None = None
    view_task: str = "safe_grab"
    view_size: int = 224
    # A trained VL filter: time its whole step (``vl_step``: render its views, encode, pool,
    # filter) at its spec's encoder, pooling and size; the network rows use its shapes.
    checkpoint: str | None = None

    def __post_init__(self) -> None:
        validation.integer("--steps", self.steps, 1)
        validation.integer("--obs-size", self.obs_size, 1)
        validation.integer("--action-size", self.action_size, 1)
        validation.integer("--hidden", self.hidden, 1)
        validation.integer("--depth", self.depth, 1)
        validation.integer("--candidates", self.candidates, 1)
        validation.integer("--view-size", self.view_size, 8, 4096)
        if self.encoder is not None and not self.encoder.strip():
            raise ValueError("--encoder is empty; give default, gt or hf:<local directory> (or leave it out: GT)")
        if self.checkpoint is not None and self.encoder is not None:
            raise ValueError("--checkpoint times the VL filter's own encoder: drop --encoder")


def random_trained_filter(
    obs_size: int, action_size: int, hidden: int = 512, depth: int = 4, seed: int = 0
) -> TrainedFilter:
    """A ``TrainedFilter`` (the deployable networks) with freshly initialised weights."""
    spec = FilterSpec(
        obs_size=obs_size,
        action_size=action_size,
        hidden_size=hidden,
        depth=depth,
        task="bench",
        obs_mode="gt",
        kind="general",
        n_filters=1,
        vocabulary=("bench",),
    )
    actor, critic = init_params(spec, jax.random.PRNGKey(seed))
    return TrainedFilter(actor, critic, spec)


def encoding_call(config: LatencyConfig) -> tuple[tuple[Any, tuple], tuple[Any, tuple], int, str]:
    """(encoding call, rendering call, pooled width, note) for a VL filter at batch 1.

    Encoding is what the paper's Table 4 row times: the two filter views, the constraint text
    and the robot state of one state -> the mean-pooled latent z. The views are rendered once
    beforehand (rendering is the simulator's camera, timed as its own row).
    """
    from mjx_hj.envs.render import FILTER_VIEWS
    from mjx_hj.envs.views import ViewPool
    from mjx_hj.vl import latents
    from mjx_hj.vl.pooling import mean_pool

    env = make(config.view_task)
    batch = jax.tree.map(lambda x: x[None], jax.jit(env.reset)(jax.random.PRNGKey(3)))
    encoder = latents.encoder_for_env(config.encoder, env)
    obs = np.asarray(batch.obs)
    texts = latents.ConstraintTexts(env, config.view_task)(obs)
    robot_state = latents.encoder_input(encoder, env, obs)
    pool = ViewPool(env, FILTER_VIEWS, config.view_size, config.view_size, workers=0)
    views = pool.render(batch)

    def encode(views, robot_state):
        tokens = encoder.encode(views, texts, robot_state)
        return mean_pool(tokens.tokens, tokens.mask)[0]

    note = (f"{encoder.encoder_id}: {len(FILTER_VIEWS)} views {config.view_size} px + constraint "
            f"text + robot state -> mean-pooled z ({encoder.token_dim})")
    return (encode, (views, robot_state)), (pool.render, (batch,)), int(encoder.token_dim), note


def vl_step_call(trained: TrainedFilter, seed: int = 3) -> tuple[tuple[Any, tuple], str, Any]:
    """(call, note, observer) of one deployed VL filter step at batch 1, as the VL evaluation
    runs it (:mod:`mjx_hj.eval.vl_rollout`): the observer renders the filter's views of one
    state and encodes and pools them (host), then the jitted filter acts on ``z``."""
    from mjx_hj.eval import protocols
    from mjx_hj.eval.rollout import filtered_output

    spec = trained.spec
    if spec.obs_mode != "vl":
        raise ValueError(f"--checkpoint holds a {spec.obs_mode!r} filter: the VL step row needs a VL filter "
                         "(obs_mode 'vl'); GT filters are timed by the network rows")
    env = make(spec.task)
    protocols.check_checkpoint(spec, spec.task, "vl", spec.kind, env, "--checkpoint")
    observer = protocols.vl_observer(env, trained)
    if observer.needs_views:
        protocols.require_renderer()
    filt = safety.from_trained(trained)
    batch = jax.tree.map(lambda x: x[None], jax.jit(env.reset)(jax.random.PRNGKey(seed)))
    act = jax.jit(jax.vmap(lambda f, s, z, k: filtered_output(env, f, s, z, k), in_axes=(None, 0, 0, None)))
    key = jax.random.PRNGKey(0)

    def step(filt, batch):
        return act(filt, batch, jnp.asarray(observer(batch)), key).action

    vl = spec.vl
    note = (f"{vl.encoder_id}: render {len(vl.views)} views {vl.image_size} px + encode + {vl.pooling} pool "
            f"(host) + nominal and filter (jit), the evaluation's step")
    return (step, (filt, batch)), note, observer


def bench_filter(config: LatencyConfig) -> dict[str, Any]:
    """Latency at batch 1 (mean, std, median over ``config.steps`` synchronised calls) of Table 4's rows."""
    key = jax.random.PRNGKey(0)
    encoding, rendering, note = None, None, "0 for GT: the observation is the state"
    vl_step, observer, net = None, None, None
    if config.checkpoint is not None:
        from mjx_hj.eval.protocols import load_checkpoint

        net = load_checkpoint(config.checkpoint)
        vl_step, vl_note, observer = vl_step_call(net)
        s = net.spec
        config = dataclasses.replace(config, obs_size=s.obs_size, action_size=s.action_size, hidden=s.hidden_size,
                                     depth=s.depth)
    if config.encoder is not None:
        encoding, rendering, width, note = encoding_call(config)
        config = dataclasses.replace(config, obs_size=width)
    if net is None:
        net = random_trained_filter(config.obs_size, config.action_size, config.hidden, config.depth)
    obs = jax.random.normal(jax.random.PRNGKey(1), (config.obs_size,))
    a_nom = jnp.zeros((config.action_size,))
    n_actor = config.candidates // 2
    unsafe = 1e9  # epsilon above any Q: a_nom is unsafe and every candidate is scored
    direct = safety.FilterConfig(epsilon=unsafe, selection="direct")
    sampling = safety.FilterConfig(
        epsilon=unsafe, selection="sampling", n_actor_samples=n_actor, n_perturbations=config.candidates - n_actor
    )
    env = make(config.task)
    state = jax.jit(env.reset)(jax.random.PRNGKey(2))
    # A checkpoint's encoding is timed inside vl_step, so it gets no row of its own (0 would read
    # as a measurement); GT has a 0 row, and --encoder SPEC times an encoder alone.
    rows_spec = [("encoding", encoding, note)] if encoding is not None or config.checkpoint is None else []
    rows_spec += [
        ("critic", (jax.jit(lambda n, o, a: n.q(o, a)), (net, obs, a_nom)), "Q(z, a), twin min"),
        ("actor", (jax.jit(lambda n, o: n.mean_action(o)), (net, obs)), "actor mean action"),
        (
            "direct_switching",
            (jax.jit(lambda n, o, a, k: safety.filter_action(n, o, a, k, direct)), (net, obs, a_nom, key)),
            "a_nom unsafe -> actor mean",
        ),
        (
            "min_deviation_selection",
            (jax.jit(lambda n, o, a, k: safety.filter_action(n, o, a, k, sampling)), (net, obs, a_nom, key)),
            f"a_nom unsafe -> {n_actor} actor + {config.candidates - n_actor} perturbed candidates",
        ),
        (
            "filter_when_passing",
            (jax.jit(lambda n, o, a, k: safety.filter_action(n, o, a, k, sampling, 0.0)), (net, obs, a_nom, key)),
            "a_nom passes (here: gated): one critic call, lax.cond skips the selection",
        ),
        ("nominal", (jax.jit(env.nominal_action), (state,)), f"{config.task} scripted controller"),
    ]
    if rendering is not None:
        rows_spec.insert(1, ("rendering", rendering, f"the two filter views of one state at {config.view_size} px "
                                                      "(the simulator's cameras; not in the paper's row)"))
    if vl_step is not None:
        rows_spec.append(("vl_step", vl_step, vl_note))
    rows = []
    try:
        timed = [(name, [0.0] if call is None else hardware.time_calls_ms(call[0], call[1], config.steps), note)
                 for name, call, note in rows_spec]
    finally:
        if observer is not None:
            observer.close()
    for name, times, note in timed:
        paper = PAPER_LATENCY_MS.get(name, {}).get("safe_grab")
        rows.append(
            {
                "component": name,
                "mean_ms": round(float(np.mean(times)), 4),
                "std_ms": round(float(np.std(times)), 4),
                "median_ms": round(float(np.median(times)), 4),
                "paper_ms_safe_grab": None if paper is None else list(paper),
                "note": note,
            }
        )
    return {
        "rows": rows,
        "batch": 1,
        "steps": config.steps,
        "networks": {
            "obs_size": config.obs_size,
            "action_size": config.action_size,
            "hidden": config.hidden,
            "depth": config.depth,
            "candidates": config.candidates,
            "encoder": config.encoder,
            "checkpoint": config.checkpoint,
        },
        "hardware": hardware.hardware_info(),
        "versions": hardware.package_versions(),
    }


def table(result: dict[str, Any]) -> str:
    """The result as printed text: a header, the hardware line and a Markdown table beside the paper."""
    net = result["networks"]
    lines = [
        f"bench filter: batch 1, {result['steps']} steps, {net['depth']}x{net['hidden']} MLPs, "
        f"obs {net['obs_size']}, action {net['action_size']}",
        f"{hardware.describe(result['hardware'])}; {result['hardware']['platform']}",
        f"| {'component':<24} | {'ours, mean +- std (ms)':>22} | {'median':>8} | {'paper VL, Safe Grab (ms)':>24} |",
        f"|{'-' * 26}|{'-' * 24}|{'-' * 10}|{'-' * 26}|",
    ]
    for r in result["rows"]:
        paper = r["paper_ms_safe_grab"]
        paper_text = "--" if paper is None else f"{paper[0]:.2f} +- {paper[1]:.2f}"
        lines.append(
            f"| {r['component']:<24} | {r['mean_ms']:>12.3f} +- {r['std_ms']:<6.3f} "
            f"| {r['median_ms']:>8.3f} | {paper_text:>24} |"
        )
    return "\n".join(lines)
