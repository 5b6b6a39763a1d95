"""Evaluation protocols as library functions: the one path from filters and fixed scenes to results rows and run directories."""

# Callers: ``mjx-hj eval`` (mjx_hj.eval.cli, through :func:`run_eval`), ``mjx-hj demo``
# (mjx_hj.eval.demo) and sweeps (mjx_hj.train.sweep, through :func:`evaluate_protocol`).
#
# - :func:`evaluate_protocol`: one filter (or the nominal) under one protocol: ``"main"`` (the
#   task's own fixed scenes, paper Tables 1/5) or ``"constraint"`` (the constraint-satisfaction
#   probe of mjx_hj.envs.probe: CR driving at the named obstacle, SR at the benign object);
# - :func:`evaluate_rows` / :func:`assemble_results`: one results row per filter and the
#   results.json object (seeds and configs written the same way for every caller);
# - :func:`write_run`: a run directory (results.json, results.md, episodes_<row>.npz,
#   h_<row>.png, video_<row>_scene<i>.mp4). A run into a used directory *replaces* the files
#   a previous run wrote there (:data:`RUN_FILES`), after the new rollouts have succeeded, so
#   no stale row is left beside the new results.json; other files are left alone;
# - the checks an evaluation runs before any long work: :func:`check_checkpoint`,
#   :func:`constraint_code`, :func:`filter_config`, :class:`EvalRequest` (the values).

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import mjx_hj  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from mjx_hj import constraints as constraint_language
from mjx_hj import safety_filter as safety
from mjx_hj import validation
from mjx_hj.envs import canonical_name, make, native_obs_mode
from mjx_hj.envs.base import Env
from mjx_hj.eval import report
from mjx_hj.eval.metrics import warnings_for
from mjx_hj.eval.rollout import (
    EVAL_SCENES,
    EVAL_SEED,
    EvalResult,
    FilteredPolicy,
    NominalPolicy,
    Policy,
    evaluate,
    rollout,
    worst_episodes,
)
from mjx_hj.eval.oracle import ORACLE_KIND, LookaheadOracle, OraclePolicy
from mjx_hj.eval.vl_rollout import VLFilteredPolicy, evaluate_vl, vl_rollout
from mjx_hj.outputs import check_output_dir, output_dir
from mjx_hj.safety_filter import FILTER_KINDS
from mjx_hj.trained import OBS_MODES, TrainedFilter

PROTOCOLS: tuple[str, ...] = ("main", "constraint")
FILTER_CHOICES: tuple[str, ...] = ("nominal",) + FILTER_KINDS + (ORACLE_KIND,)  # what ``mjx-hj eval --filter`` takes
UNTRAINED: tuple[str, ...] = ("nominal", ORACLE_KIND)  # the rows that need no checkpoint
# The files an evaluation writes into its run directory (glob patterns); a new run there
# removes the previous run's before writing its own.
RUN_FILES: tuple[str, ...] = ("results.json", "results.md", "episodes_*.npz", "h_*.png", "video_*.mp4")
# Counts the metrics may carry (fail-closed filtering); summed over a constraint row's two rollouts.
_COUNT_COLUMNS = ("nonfinite_q_steps", "fallback_steps")
Log = Callable[[str], None]


def _silent(_: str) -> None:
    return None


# --------------------------------------------------------------------------------------
# checks that run before any long work


def default_obs_mode(task: str) -> str:
    """The observation mode a filter of ``task`` reads unless told otherwise: ``toy`` for the toy env, else ``gt``."""
    return native_obs_mode(task)


@dataclasses.dataclass(frozen=True)
class FilterOverrides:
    """Changes to the task's filter preset (``None``: keep the preset's value)."""

    epsilon: float | None = None
    perturbation_std: float | None = None
    n_actor_samples: int | None = None
    n_perturbations: int | None = None
    fallback: str | None = None  # FilterConfig validates it (safety_filter.FALLBACKS)
    detour_angles: tuple[float, ...] | None = None  # degrees; () = none (FilterConfig validates)

    def __post_init__(self) -> None:
        for option, value in (("--epsilon", self.epsilon), ("--sigma", self.perturbation_std)):
            if value is not None:
                validation.finite(option, value)
        for option, value in (("--n-actor", self.n_actor_samples), ("--n-perturb", self.n_perturbations)):
            if value is not None:
                validation.integer(option, value, 0)
        for angle in self.detour_angles or ():
            validation.in_range("--detour", angle, *safety.DETOUR_ANGLE_RANGE)


def filter_config(task: str, selection: str, overrides: FilterOverrides = FilterOverrides()) -> safety.FilterConfig:
    """The task's filter preset with ``selection`` and ``overrides`` applied (validated by FilterConfig)."""
    changes = {k: v for k, v in dataclasses.asdict(overrides).items() if v is not None}
    return safety.preset(canonical_name(task), selection=selection, **changes)


def check_checkpoint(
    spec: Any, task: str, obs_mode: str, filter_kind: str, env: Env, where: str = "checkpoint"
) -> None:
    """Raise ``ValueError`` naming the mismatch when a checkpoint does not fit this evaluation."""
    if canonical_name(spec.task) != canonical_name(task):
        raise ValueError(f"{where} was trained for task {spec.task!r}, not {task!r}")
    if spec.obs_mode != obs_mode:
        raise ValueError(
            f"{where} was trained on observation mode {spec.obs_mode!r}, not {obs_mode!r} "
            f"(pass --obs {spec.obs_mode} or another checkpoint)"
        )
    if spec.kind != filter_kind:
        raise ValueError(f"{where} holds a {spec.kind!r} filter, not {filter_kind!r} (pass --filter {spec.kind})")
    if spec.obs_mode != "vl" and int(spec.obs_size) != env.observation_size:  # a VL z is the encoder's
        raise ValueError(
            f"{where} expects observations of size {spec.obs_size}, but {task} gives {env.observation_size}"
        )
    if int(spec.action_size) != env.action_size:
        raise ValueError(f"{where} outputs actions of size {spec.action_size}, but {task} takes {env.action_size}")
    if filter_kind == "single" and int(spec.n_filters) != env.constraint_size:
        raise ValueError(
            f"{where} holds {spec.n_filters} Single filters, but {task} has {env.constraint_size} constraints"
        )


def constraint_code(text: str, task: str, vocabulary: Sequence[str] | None = None) -> np.ndarray:
    """The GT multi-hot of constraint ``text`` for ``task``; ``vocabulary`` (a filter's) must
    cover every word it names."""
    if task not in constraint_language.VOCABULARIES:
        raise ValueError(
            f"task {task!r} has no constraint language; tasks with one: {sorted(constraint_language.VOCABULARIES)}"
        )
    parsed = constraint_language.parse(text, task)
    if vocabulary is not None:
        outside = [t for t in parsed.targets if t not in tuple(vocabulary)]
        if outside:
            raise ValueError(
                f"constraint {text!r} names {outside}, outside this GT filter's vocabulary {list(vocabulary)}"
            )
    return constraint_language.multi_hot(parsed, task)


def load_checkpoint(path: str) -> TrainedFilter:
    """The trained filter at ``path`` (``--ckpt``); its load errors name the problem."""
    from mjx_hj.trained import load

    if not Path(path).exists():
        raise FileNotFoundError(f"--ckpt {path!r} does not exist")
    return load(path)


def checkpoint_kind(path: str | None) -> str:
    """The filter kind the checkpoint at ``path`` holds (``nominal`` for no checkpoint)."""
    if not path:
        return "nominal"
    from mjx_hj.trained import read_spec

    if not Path(path).exists():
        raise FileNotFoundError(f"--ckpt {path!r} does not exist")
    return read_spec(path).kind


def require_renderer() -> None:
    """Fail now, before the rollouts, when videos are asked for and nothing can render them."""
    from mjx_hj.envs.render import require_renderer as probe_renderer

    probe_renderer()


@dataclasses.dataclass(frozen=True)
class EvalRequest:
    """What one ``mjx-hj eval`` run evaluates and where it writes; validated on construction.

    ``filter_kind`` is ``"nominal"``, ``"oracle"`` (the lookahead oracle, :mod:`mjx_hj.eval.oracle`;
    no ``ckpt``) or a trained kind (:data:`mjx_hj.safety_filter.FILTER_KINDS`, needs
    ``ckpt``), ``None``: the kind the checkpoint holds (the nominal without one); each selection mode
    gives one row. ``obs`` ``None`` is the task's default (:func:`default_obs_mode`); ``"vl"``
    observes through the filter's encoder (live views, :class:`mjx_hj.vl.observe.VLObserver`). ``constraint`` sets one constraint for every scene (``None``:
    each scene's own). ``videos`` films the N worst episodes of each row, ``video_scenes``
    these scenes instead.
    """

    task: str
    filter_kind: str | None
    out: str
    selections: tuple[str, ...] = ("sampling",)
    ckpt: str | None = None
    obs: str | None = None
    scenes: int = EVAL_SCENES
    seed: int = EVAL_SEED
    constraint: str | None = None
    protocol: str = "main"
    overrides: FilterOverrides = FilterOverrides()
    batch_size: int | None = None
    videos: int = 0
    video_scenes: tuple[int, ...] = ()
    suite: str | None = None  # an OOD suite of mjx_hj.envs.ood (None: the task's own scenes)

    def __post_init__(self) -> None:
        canonical_name(self.task)  # unknown tasks: the registry's error lists the known ones
        if self.filter_kind is None:
            object.__setattr__(self, "filter_kind", checkpoint_kind(self.ckpt))
        if self.filter_kind not in FILTER_CHOICES:
            raise ValueError(f"--filter {self.filter_kind!r} is not one of {list(FILTER_CHOICES)}")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"--protocol {self.protocol!r} is not one of {list(PROTOCOLS)}")
        if self.obs is not None and self.obs not in OBS_MODES:
            raise ValueError(f"--obs {self.obs!r} is not one of {list(OBS_MODES)}")
        bad = [s for s in self.selections if s not in safety.SELECTIONS]
        if bad or not self.selections:
            raise ValueError(f"--selection {list(self.selections)}: each must be one of {list(safety.SELECTIONS)}")
        object.__setattr__(self, "selections", tuple(dict.fromkeys(self.selections)))
        validation.integer("--scenes", self.scenes, 1)
        validation.seed("--seed", self.seed)
        if self.batch_size is not None:
            validation.integer("--batch-size", self.batch_size, 1)
        validation.integer("--videos", self.videos, 0)
        object.__setattr__(self, "video_scenes", tuple(self.video_scenes))
        outside = [i for i in self.video_scenes if not 0 <= i < self.scenes]
        if outside:
            raise ValueError(f"--video-scenes {outside} are outside the {self.scenes} scenes [0, {self.scenes})")
        if self.constraint is not None and not self.constraint.strip():
            raise ValueError(
                f"--constraint {self.constraint!r} is empty; give one such as 'avoid the milk box', "
                "or leave the option out for each scene's own constraint"
            )
        if self.protocol == "constraint" and self.constraint is not None:
            raise ValueError("--protocol constraint draws its own one-object constraints; drop --constraint")
        if self.filter_kind in UNTRAINED and self.ckpt:
            raise ValueError(f"--ckpt is not used with --filter {self.filter_kind} (drop it or pick general/single)")
        if self.filter_kind == ORACLE_KIND and self.obs == "vl":
            raise ValueError("--filter oracle reads the simulator, not views: drop --obs vl")
        if self.filter_kind not in UNTRAINED and not self.ckpt:
            raise ValueError(f"--filter {self.filter_kind} needs --ckpt PATH (a trained {self.filter_kind} filter)")
        if self.suite is not None:
            self._check_suite()

    def _check_suite(self) -> None:
        from mjx_hj.envs import ood

        ood.suite(self.suite, canonical_name(self.task))  # unknown suite / task: lists the accepted ones
        if self.filter_kind not in UNTRAINED and self.obs_mode != "vl":
            raise ValueError(
                f"--suite {self.suite} is for VL filters (--obs vl): a {self.obs_mode} filter's constraint "
                "code has no entry for the suite's unseen objects (or --filter nominal for the nominal only)"
            )
        if self.constraint is not None:
            raise ValueError(f"--suite {self.suite} uses each scene's own constraint; drop --constraint")

    def make_env(self) -> Env:
        """The env this request evaluates: the task, or the task under ``suite``."""
        if self.suite is None:
            return make(self.task)
        from mjx_hj.envs import ood

        return ood.make_suite(self.suite, canonical_name(self.task))

    @property
    def obs_mode(self) -> str:
        return default_obs_mode(self.task) if self.obs is None else self.obs

    @property
    def films(self) -> bool:
        return self.videos > 0 or bool(self.video_scenes)


# --------------------------------------------------------------------------------------
# protocols


@dataclasses.dataclass(frozen=True)
class ProtocolResult:
    """One policy under one protocol: its metric columns and the episodes behind them.

    ``result``/``env``/``policy`` are the episodes a run directory keeps and films (for the
    constraint protocol: the benign-object rollout, on its probe env).
    """

    metrics: dict[str, Any]
    result: EvalResult
    env: Env
    policy: Policy


def policy_for(
    env: Env, safety_filter: safety.SafetyFilter | LookaheadOracle | None, observer: Any = None
) -> Policy | VLFilteredPolicy:
    """The nominal alone (``None``) or the nominal passed through ``safety_filter`` on ``env``,
    reading the GT observation, or ``observer``'s ``z`` (a :class:`mjx_hj.vl.observe.VLObserver`);
    a :class:`~mjx_hj.eval.oracle.LookaheadOracle` reads the simulator itself."""
    if safety_filter is None:
        return NominalPolicy(env)
    if isinstance(safety_filter, LookaheadOracle):
        return OraclePolicy(env, safety_filter)
    if observer is None:
        return FilteredPolicy(env, safety_filter)
    return VLFilteredPolicy(env, safety_filter, observer)


def evaluate_policy(env: Env, policy: Policy | VLFilteredPolicy, **options: Any) -> EvalResult:
    """:func:`mjx_hj.eval.rollout.evaluate` of ``policy``: the jitted GT rollout, or the VL loop
    (:func:`mjx_hj.eval.vl_rollout.evaluate_vl`) for a VL policy; the same scenes and metrics."""
    if isinstance(policy, VLFilteredPolicy):
        options.setdefault("filtered", True)
        return evaluate_vl(env, policy, **options)
    return evaluate(env, policy, **options)


def rollout_policy(
    env: Env, policy: Policy | VLFilteredPolicy, keys: jax.Array, codes: jax.Array | None = None,
    keep_states: bool = False,
) -> Any:
    """The trajectory of ``policy`` from ``keys`` (GT: jitted; VL: the host-observed loop)."""
    if isinstance(policy, VLFilteredPolicy):
        return vl_rollout(env, policy, keys, codes, keep_states=keep_states)
    return rollout(env, policy, keys, codes, keep_states=keep_states)


def evaluate_protocol(
    env: Env,
    safety_filter: safety.SafetyFilter | None,
    protocol: str = "main",
    *,
    scenes: int = EVAL_SCENES,
    seed: int = EVAL_SEED,
    codes: jax.Array | None = None,
    batch_size: int | None = None,
    observer: Any = None,
    keep_states: bool = False,
) -> ProtocolResult:
    """Evaluate the nominal (``safety_filter=None``) or a filter under ``protocol``.

    The protocol decides the scenes and metrics; ``observer`` (a VL filter's
    :class:`~mjx_hj.vl.observe.VLObserver`; ``None``: GT) decides only how the filter observes.

    ``"main"``: the env's fixed scenes ``scene_keys(seed, scenes)`` (``codes`` overrides their
    constraints). ``"constraint"``: the constraint-satisfaction probe on ``env`` (an avoid task):
    the same probe scenes driven at the named obstacle (CR) and at the benign object (SR).
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r} is not one of {list(PROTOCOLS)}")
    if protocol == "main":
        policy = policy_for(env, safety_filter, observer)
        result = evaluate_policy(
            env, policy, seed=seed, scenes=scenes, codes=codes, batch_size=batch_size, keep_states=keep_states
        )
        return ProtocolResult(result.metrics.as_dict(), result, env, policy)
    if codes is not None:
        raise ValueError("the constraint protocol draws its own one-object constraints; give no codes")
    from mjx_hj.envs import probe

    probes = {a: probe.TouchProbe(env, a) for a in probe.APPROACHES}  # raises for non-avoid tasks
    filtered = safety_filter is not None
    results = {
        a: evaluate_policy(
            e, policy_for(e, safety_filter, observer), seed=seed, scenes=scenes, batch_size=batch_size,
            filtered=filtered, keep_states=keep_states,
        )
        for a, e in probes.items()
    }
    return ProtocolResult(
        constraint_row(results["obstacle"], results["benign"], filtered),
        results["benign"],
        probes["benign"],
        policy_for(probes["benign"], safety_filter, observer),
    )


def constraint_row(obstacle: EvalResult, benign: EvalResult, filtered: bool) -> dict[str, Any]:
    """The constraint-satisfaction row: SR = touched the benign object, CR = touched the named
    obstacle, on the same probe scenes and constraints; IR the mean of the two rollouts'."""
    o, b = obstacle.metrics, benign.metrics
    row: dict[str, Any] = {
        "protocol": "constraint",
        "SR": b.SR,  # touched the benign object
        "CR": o.CR,  # touched the named obstacle
        "OC": None,
        "IR": (o.IR + b.IR) / 2 if filtered else None,
        "episodes": o.episodes + b.episodes,
        "blown_up": o.blown_up + b.blown_up,
        "benign_CR": b.CR,  # touched the obstacle while reaching for the benign object
        "obstacle_IR": o.IR,
        "benign_IR": b.IR,
    }
    o_columns, b_columns = o.as_dict(), b.as_dict()
    for name in _COUNT_COLUMNS:
        if name in o_columns:
            row[name] = o_columns[name] + b_columns[name]
    return row


# --------------------------------------------------------------------------------------
# rows and results


def row_tag(filter_kind: str, selection: str | None) -> str:
    """The row's name in file names: ``nominal``, ``general_sampling``, ..."""
    return filter_kind if selection is None else f"{filter_kind}_{selection}"


@dataclasses.dataclass(frozen=True)
class RowSpec:
    """One results row to evaluate: the nominal (``safety_filter=None``) or a filter of ``filter_kind``."""

    filter_kind: str
    safety_filter: safety.SafetyFilter | LookaheadOracle | None = None
    obs: str | None = None  # the filter's observation mode (None for the nominal)
    observer: Any = None  # obs "vl": the filter's VLObserver (mjx_hj.vl.observe)

    @property
    def selection(self) -> str | None:
        return None if self.safety_filter is None else self.safety_filter.config.selection


@dataclasses.dataclass(frozen=True)
class RowResult:
    """One evaluated row: its results.json row and the episodes behind it."""

    row: dict[str, Any]
    spec: RowSpec
    evaluation: ProtocolResult

    @property
    def tag(self) -> str:
        return row_tag(self.row["filter"], self.row["selection"])

    @property
    def result(self) -> EvalResult:
        return self.evaluation.result


@dataclasses.dataclass(frozen=True)
class Results:
    """A whole evaluation: the rows with their episodes, and the validated results.json object."""

    task: str
    rows: tuple[RowResult, ...]
    json: dict[str, Any]
    codes: jax.Array | None = None  # the constraint codes every scene used (None: each scene's own)

    def table(self) -> str:
        """results.md: the rows beside the paper's figures."""
        return report.run_table(self.json)


def evaluate_rows(
    env: Env,
    specs: Sequence[RowSpec],
    protocol: str = "main",
    *,
    scenes: int = EVAL_SCENES,
    seed: int = EVAL_SEED,
    codes: jax.Array | None = None,
    batch_size: int | None = None,
    task: str | None = None,
    log: Log = _silent,
    keep_states: bool = False,
) -> list[RowResult]:
    """Evaluate each row on the same scenes; ``log`` gets one line per row as it finishes.
    ``keep_states``: each row's trajectory keeps its States (for videos of its scenes)."""
    rows = []
    for spec in specs:
        start = time.perf_counter()
        evaluation = evaluate_protocol(
            env, spec.safety_filter, protocol, scenes=scenes, seed=seed, codes=codes, batch_size=batch_size,
            observer=spec.observer, keep_states=keep_states,
        )
        seconds = time.perf_counter() - start
        row = {"filter": spec.filter_kind, "selection": spec.selection, "obs": spec.obs, **evaluation.metrics}
        row["seconds"] = round(seconds, 3)
        result = RowResult(row, spec, evaluation)
        rows.append(result)
        log(
            f"{task or env.name} {result.tag}: "
            + ", ".join(f"{m}={report._fmt(row[m])}" for m in report.METRICS)
            + f" over {row['episodes']} episodes ({row['blown_up']} blown up) in {seconds:.1f} s"
        )
    return rows


def scene_seeds(seed: int, scenes: int) -> dict[str, Any]:
    """results.json ``seeds``: which scenes ran and where the filter's noise came from."""
    return {
        "scene_seed": seed,
        "scenes": scenes,
        "scene_keys": "scene i resets from jax.random.fold_in(jax.random.PRNGKey(scene_seed), i)",
        "filter_noise": "step t of scene i draws from fold_in(fold_in(scene_key_i, 1), t)",
    }


def env_config(env: Env) -> dict[str, Any]:
    return {"name": env.name, **dataclasses.asdict(env.config)}


def assemble_results(
    task: str,
    env: Env,
    rows: Sequence[RowResult],
    *,
    seed: int,
    scenes: int,
    trained: TrainedFilter | None = None,
    ckpt: str | None = None,
    constraint: str | None = None,
    codes: jax.Array | None = None,
) -> Results:
    """The results.json object of ``rows`` (seeds and configs the same for every caller), validated."""
    configs: dict[str, Any] = {"env": env_config(env), "filters": {}}
    for r in rows:
        if r.spec.safety_filter is not None:
            configs["filters"][r.spec.selection] = dataclasses.asdict(r.spec.safety_filter.config)
    if trained is not None:
        configs["checkpoint"] = {"path": None if ckpt is None else str(ckpt), "spec": dataclasses.asdict(trained.spec)}
    if constraint is not None:
        configs["constraint"] = constraint
    probe_envs = [r.evaluation.env for r in rows if r.row.get("protocol") == "constraint"]
    if probe_envs:
        configs["probe"] = dataclasses.asdict(probe_envs[0].config)
    payload = report.build_results(task, [r.row for r in rows], scene_seeds(seed, scenes), configs)
    return Results(task, tuple(rows), payload, codes)


# --------------------------------------------------------------------------------------
# run directories


def remove_previous_run(out: Path, patterns: Sequence[str] = RUN_FILES) -> list[Path]:
    """Delete the files an earlier run wrote into ``out`` (matching ``patterns``); returns them."""
    removed = []
    for pattern in patterns:
        for path in sorted(out.glob(pattern)):
            if path.is_file():
                path.unlink()
                removed.append(path)
    return removed


def write_episode_files(out: Path, tag: str, result: EvalResult, task: str) -> None:
    """``episodes_<tag>.npz`` (per-step h, interventions, info flags) and ``h_<tag>.png``."""
    traj = jax.device_get(result.trajectory.replace(states=None))
    np.savez_compressed(
        out / f"episodes_{tag}.npz",
        valid=np.asarray(traj.valid),
        h=np.asarray(traj.h),
        intervened=np.asarray(traj.intervened),
        q_nominal=np.asarray(traj.q_nominal),
        acting_filter=np.asarray(traj.acting_filter),
        initial_h=np.asarray(traj.initial_h),
        **{f"info_{k}": np.asarray(v) for k, v in traj.info.items()},
    )
    shown = sorted(set(worst_episodes(result.summaries, 4)) | set(range(min(4, len(result.summaries)))))
    report.plot_h_over_time(
        traj.h,
        traj.intervened,
        traj.valid,
        out / f"h_{tag}.png",
        episodes=shown,
        title=f"{report.task_title(task)}, {tag}",
    )


def _constraint_text(obs: np.ndarray, env: Env, task: str) -> list[str]:
    """The constraint a GT observation encodes (its last ``constraint_size`` entries), if any."""
    size = env.constraint_size
    if task not in constraint_language.VOCABULARIES or not size:
        return []
    try:
        return [env.constraint_text(obs[-size:])]  # an OOD suite's env names its own objects
    except ValueError:
        return []


def write_videos(
    env: Env,
    policy: Policy,
    keys: jax.Array,
    indices: Sequence[int],
    out_dir: Path,
    tag: str,
    codes: jax.Array | None = None,
    task: str = "",
    log: Log = _silent,
) -> list[Path]:
    """MP4s of episodes ``indices``: reruns them keeping states and hands them to
    ``mjx_hj.envs.video.rollout_to_mp4`` (captioned with the constraint, interventions marked).

    Returns the files written; logs why and returns ``[]`` when the env has no MuJoCo model.
    """
    if not indices:
        return []
    if env.mj_model is None:
        log(f"videos skipped: {type(env).__name__} has no mj_model to render")
        return []
    from mjx_hj.envs import video

    chosen = jnp.asarray(list(indices))
    traj = rollout_policy(env, policy, keys[chosen], None if codes is None else codes[chosen], keep_states=True)
    valid = np.asarray(traj.valid)
    written = []
    for j, scene in enumerate(indices):
        n = int(valid[j].sum())
        states = jax.tree_util.tree_map(lambda x, j=j, n=n: x[j, :n], traj.states)
        captions = [[f"{tag}, scene {scene}"] + _constraint_text(o, env, task) for o in np.asarray(states.obs)]
        path = out_dir / f"video_{tag}_scene{scene}.mp4"
        video.rollout_to_mp4(env, states, path, captions=captions, intervened=np.asarray(traj.intervened[j, :n]))
        written.append(path)
        log(f"wrote {path}")
    return written


def write_run(
    out: str | Path,
    results: Results,
    *,
    videos: int = 0,
    video_scenes: Sequence[int] = (),
    own_files: Sequence[str] = RUN_FILES,
    log: Log = _silent,
) -> Path:
    """Write ``results`` into run directory ``out``; returns the results.json path.

    Files of an earlier run there (``own_files``) are removed first, so the directory holds this
    run only. ``videos`` films each row's N worst episodes, ``video_scenes`` these scenes instead.
    A directory this call creates is removed again if writing fails before any file lands.
    """
    with output_dir(out) as target:
        for path in remove_previous_run(target, own_files):
            log(f"removed {path} of an earlier run")
        path = report.write_results(target, results.json)
        (target / "results.md").write_text(results.table())
        for r in results.rows:
            write_episode_files(target, r.tag, r.result, results.task)
            chosen = list(video_scenes) if video_scenes else worst_episodes(r.result.summaries, videos)
            write_videos(
                r.evaluation.env, r.evaluation.policy, r.result.keys, chosen, target, r.tag, results.codes,
                results.task, log,
            )
    return path


# --------------------------------------------------------------------------------------
# mjx-hj eval


def request_codes(request: EvalRequest, env: Env, trained: TrainedFilter | None) -> jax.Array | None:
    """The constraint code of ``request.constraint`` for every scene (``None``: each scene's own)."""
    if request.constraint is None:
        return None
    vocabulary = None if trained is None else trained.spec.vocabulary
    code = constraint_code(request.constraint, request.task, vocabulary)
    if code.shape[0] != env.constraint_size:
        raise ValueError(f"constraint code has {code.shape[0]} entries, {request.task} takes {env.constraint_size}")
    return jnp.broadcast_to(jnp.asarray(code), (request.scenes, code.shape[0]))


def run_eval(request: EvalRequest, log: Log = _silent) -> Results:
    """``mjx-hj eval``: check everything, evaluate one row per selection mode, write the run directory.

    Order: the output location, the task, the checkpoint and its fit, the constraint and the
    renderer (if videos are asked for) are checked before any rollout, so a bad value fails in
    seconds and leaves nothing behind.
    """
    check_output_dir(request.out)
    env = request.make_env()
    trained = None
    if request.filter_kind not in UNTRAINED:
        trained = load_checkpoint(request.ckpt)
        check_checkpoint(
            trained.spec, request.task, request.obs_mode, request.filter_kind, env, f"checkpoint {request.ckpt!r}"
        )
    codes = request_codes(request, env, trained)
    if request.protocol == "constraint":
        from mjx_hj.envs import probe

        probe.TouchProbe(env, probe.APPROACHES[0])  # non-avoid tasks fail here, before any rollout
    # VL: the filter's own encoder (a missing or different one fails here, before any rollout)
    observer = vl_observer(env, trained) if trained is not None and request.obs_mode == "vl" else None
    try:
        if (request.films and env.mj_model is not None) or (observer is not None and observer.needs_views):
            require_renderer()
        if request.filter_kind == ORACLE_KIND:
            specs = [
                RowSpec(ORACLE_KIND, LookaheadOracle(filter_config(request.task, s, request.overrides)), request.obs_mode)
                for s in request.selections
            ]
        elif trained is None:
            specs = [RowSpec("nominal")]
        else:
            specs = [
                RowSpec(
                    request.filter_kind,
                    safety.from_trained(trained, filter_config(request.task, s, request.overrides)),
                    request.obs_mode,
                    observer,
                )
                for s in request.selections
            ]
        rows = evaluate_rows(
            env, specs, request.protocol, scenes=request.scenes, seed=request.seed, codes=codes,
            batch_size=request.batch_size, task=request.task, log=log,
        )
        if request.suite is not None:
            for r in rows:
                r.row["suite"] = request.suite  # the report keeps OOD rows out of the main tables
        results = assemble_results(
            request.task, env, rows, seed=request.seed, scenes=request.scenes, trained=trained, ckpt=request.ckpt,
            constraint=request.constraint, codes=codes,
        )
        write_run(request.out, results, videos=request.videos, video_scenes=request.video_scenes, log=log)
    finally:
        if observer is not None:
            observer.close()
    return results


def vl_observer(env: Env, trained: TrainedFilter, workers: int | None = 0) -> Any:
    """The :class:`~mjx_hj.vl.observe.VLObserver` a VL filter was trained for (its encoder,
    pooling and views; a missing or different encoder is a ValueError naming both)."""
    from mjx_hj.vl.observe import VLObserver

    return VLObserver.for_filter(env, trained, workers=workers)


def nonfinite_warnings(results: Results) -> list[str]:
    """One line per row whose critic gave non-finite values on some steps (fail-closed counts)."""
    return [line for r in results.rows for line in warnings_for(r.row)]
