"""A trained nominal for the dataset: a pick-and-place policy behaviour-cloned from a built dataset, saved, loaded and run inside the MJX rollout.

The paper's dataset drives its scenes with a trained policy (pi0.5). Ours can be driven by any
policy of this module's form (``mjx-hj dataset build --policy DIR``): an MLP from the
observation :func:`features` to the 7-D action, with its input normalisation. ``mjx-hj dataset
policy --data DIR... --out POLICY`` trains one by behaviour cloning on built datasets (frame
``t``'s features, the action recorded in row ``t + 1``, which produced frame ``t + 1``); the
scripted nominal's per-trajectory perturbations that act on the action (noise, speed) still
apply to the policy's output, those inside the script (hover, transport height) do not.

What the policy sees is the privileged state the scripted nominal uses (TCP pose, fingers, the
grasp latch, the block's pose, the goal), not the cameras: it is a learned stand-in for the
nominal, not a vision policy.

On disk: ``policy.json`` (the spec: sizes, feature version, training summary and the params'
sha256) and ``params/`` (orbax). :func:`load` refuses a missing, incomplete, corrupt or altered
policy with a one-line error.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp

from mjx_hj import outputs, validation
from mjx_hj.envs.manipulation import ROBOT_FINGERS, ROBOT_TCP_POS, ROBOT_TCP_QUAT, quat_yaw
from mjx_hj.envs.objects import BLOCK_HALF
from mjx_hj.errors import drop_failed_reads, one_line, storage_error
from mjx_hj.networks import MLP
from mjx_hj.trained import nonfinite_leaves, params_sha256

# Bump when what ``features`` computes changes: a policy trained on other features is refused.
FEATURE_VERSION = 1
FEATURE_SIZE = 26
ACTION_SIZE = 7
SPEC_FILE = "policy.json"
KIND = "mjx-hj pick-and-place policy"
BLOCK_ROW, GOAL_ROW = 0, 1  # rows of the dataset scene's object poses (scene.DatasetScene.object_names)


def _rot6(quat_wxyz: jax.Array) -> jax.Array:
    """The first two columns of the rotation matrix of a unit quaternion (w, x, y, z): a
    continuous orientation code (q and -q give the same)."""
    w, x, y, z = (quat_wxyz[..., i] for i in range(4))
    c0 = jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], -1)
    c1 = jnp.stack([2 * (x * y - w * z), 1 - 2 * (x * x + z * z), 2 * (y * z + w * x)], -1)
    return jnp.concatenate([c0, c1], -1)


def features(robot: jax.Array, poses: jax.Array, held: jax.Array) -> jax.Array:
    """The policy's observation [..., FEATURE_SIZE] from a dataset record: ``robot`` [..., 23]
    (``env.robot_state``: 7 joint positions, 7 velocities, TCP position, TCP quaternion w-first,
    2 finger joints), ``poses`` [..., n_obj, 7] (``env.scene_poses``: position, quaternion
    w-first; row 0 the block, row 1 the goal) and ``held`` [...] (the grasp latch holds the block).

    TCP position (3), TCP orientation (6), fingers (2), held (1), block position (3), block
    minus TCP (3), block yaw as cos and sin (2), place point minus TCP (3), minus block (3)."""
    tcp, tcp_quat, fingers = robot[..., ROBOT_TCP_POS], robot[..., ROBOT_TCP_QUAT], robot[..., ROBOT_FINGERS]
    block = poses[..., BLOCK_ROW, :3]
    yaw = jnp.vectorize(quat_yaw, signature="(4)->()")(poses[..., BLOCK_ROW, 3:7])
    goal = poses[..., GOAL_ROW, :3]
    place = jnp.concatenate([goal[..., :2], jnp.full_like(goal[..., :1], BLOCK_HALF)], -1)
    held = jnp.asarray(held, jnp.float32)[..., None]
    return jnp.concatenate([tcp, _rot6(tcp_quat), fingers, held, block, block - tcp,
                            jnp.cos(yaw)[..., None], jnp.sin(yaw)[..., None], place - tcp, place - block], -1)


def records_from_columns(columns: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(robot, poses, held)`` of every frame of a trajectory CSV (``mjx_hj.dataset.open``),
    in the layout of the build's records (quaternions back to w-first): what ``features`` takes."""
    def cols(names: list[str]) -> np.ndarray:
        missing = [n for n in names if n not in columns]
        if missing:
            raise ValueError(f"trajectory CSV lacks columns {missing[:4]} (not a dataset built by mjx-hj?)")
        return np.stack([columns[n] for n in names], -1)

    robot = cols([f"q{i}" for i in range(7)] + [f"dq{i}" for i in range(7)]
                 + ["ee_x", "ee_y", "ee_z", "ee_qw", "ee_qx", "ee_qy", "ee_qz", "gripper_0", "gripper_1"])
    pose = lambda slug: cols([f"{slug}_{c}" for c in ("x", "y", "z", "qw", "qx", "qy", "qz")])
    poses = np.stack([pose("red_block"), pose("goal_region")], -2)
    held = cols(["task_object_grasped"])[..., 0] > 0.5
    return robot, poses, held


def behaviour_pairs(trajectories: list[dict[str, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """(features [N, F], actions [N, 7]): each frame t < T-1 of each trajectory's CSV columns,
    with the action of row t + 1 (the one applied in frame t's state)."""
    from mjx_hj.dataset.build import ACTION_NAMES

    xs, ys = [], []
    for columns in trajectories:
        robot, poses, held = records_from_columns(columns)
        if len(robot) < 2:
            continue
        xs.append(np.asarray(features(jnp.asarray(robot), jnp.asarray(poses), jnp.asarray(held)))[:-1])
        ys.append(np.stack([columns[f"action_{a}"] for a in ACTION_NAMES], -1)[1:])
    if not xs:
        raise ValueError("no trajectory has two frames: nothing to clone")
    return np.concatenate(xs).astype(np.float32), np.concatenate(ys).astype(np.float32)


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Behaviour cloning: an MLP of ``depth`` x ``hidden_size``, Adam on the mean squared action
    error, ``steps`` minibatches of ``batch_size``; ``validation_share`` of the trajectories held out."""

    hidden_size: int = 256
    depth: int = 3
    steps: int = 4000
    batch_size: int = 512
    learning_rate: float = 1e-3
    validation_share: float = 0.1
    seed: int = 0

    def __post_init__(self):
        validation.integer("hidden_size", self.hidden_size, 1)
        validation.integer("depth", self.depth, 1)
        validation.integer("steps", self.steps, 1)
        validation.integer("batch_size", self.batch_size, 1)
        validation.in_range("learning_rate", self.learning_rate, 0, low_open=True)
        validation.in_range("validation_share", self.validation_share, 0, 1, high_open=True)
        validation.seed("seed", self.seed)


@dataclasses.dataclass(frozen=True)
class Policy:
    """A loaded policy: its spec (``policy.json``) and float32 params (``{"net", "norm"}``)."""

    spec: dict[str, Any]
    params: dict[str, Any]

    @property
    def sha256(self) -> str:
        return self.spec["params_sha256"]

    def act(self, feats: jax.Array) -> jax.Array:
        """Actions in [-1, 1] [..., 7] for features [..., FEATURE_SIZE]."""
        return apply(self.spec, self.params, feats)


def _network(spec: dict[str, Any]) -> MLP:
    return MLP(hidden_size=int(spec["hidden_size"]), depth=int(spec["depth"]), out_size=ACTION_SIZE)


def apply(spec: dict[str, Any], params: dict[str, Any], feats: jax.Array) -> jax.Array:
    norm = params["norm"]
    return jnp.tanh(_network(spec).apply(params["net"], (feats - norm["mean"]) / norm["std"]))


def _split(n: int, share: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    order = np.random.default_rng(seed).permutation(n)
    held_out = int(round(share * n)) if n > 1 else 0
    return np.sort(order[held_out:]), np.sort(order[:held_out])


def train(dataset_dirs: list[str | os.PathLike], config: PolicyConfig = PolicyConfig()) -> tuple[Policy, dict[str, Any]]:
    """Behaviour-clone the actions of the datasets in ``dataset_dirs``; returns the policy and a
    report (pairs, trajectories, training and validation errors against always predicting the mean action)."""
    from mjx_hj import dataset as ds_lib

    trajectories, sources = [], []
    for d in dataset_dirs:
        ds = ds_lib.open(d)
        trajectories += [ds[i].columns for i in range(len(ds))]
        sources.append({"path": str(Path(d).resolve()), "trajectories": len(ds), "seed": ds.config.get("seed")})
    train_idx, val_idx = _split(len(trajectories), config.validation_share, config.seed)
    x, y = behaviour_pairs([trajectories[i] for i in train_idx])
    mean, std = x.mean(0), x.std(0) + 1e-3
    spec = {"kind": KIND, "feature_version": FEATURE_VERSION, "feature_size": FEATURE_SIZE, "action_size": ACTION_SIZE,
            "hidden_size": config.hidden_size, "depth": config.depth}
    net = _network(spec)
    key = jax.random.PRNGKey(config.seed)
    init_key, data_key = jax.random.split(key)
    params = {"net": net.init(init_key, jnp.zeros((1, FEATURE_SIZE))),
              "norm": {"mean": jnp.asarray(mean), "std": jnp.asarray(std)}}
    opt = optax.adam(config.learning_rate)
    xs, ys = jnp.asarray(x), jnp.asarray(y)

    def loss(net_params, xb, yb):
        """Behaviour cloning: mean over the batch and the 7 dims of (pi(x) - a)^2."""
        return jnp.mean((apply(spec, dict(params, net=net_params), xb) - yb) ** 2)

    @jax.jit
    def run(net_params, opt_state, keys):
        def step(carry, k):
            p, s = carry
            idx = jax.random.randint(k, (config.batch_size,), 0, xs.shape[0])
            value, grad = jax.value_and_grad(loss)(p, xs[idx], ys[idx])
            updates, s = opt.update(grad, s, p)
            return (optax.apply_updates(p, updates), s), value
        (net_params, opt_state), values = jax.lax.scan(step, (net_params, opt_state), keys)
        return net_params, opt_state, values

    net_params, opt_state = params["net"], opt.init(params["net"])
    net_params, _, losses = run(net_params, opt_state, jax.random.split(data_key, config.steps))
    params = dict(params, net=net_params)
    bad = nonfinite_leaves(params)
    if bad:
        raise ValueError(f"behaviour cloning diverged ({'; '.join(bad[:3])}); lower --learning-rate")

    def mse(xe, ye):
        return float(np.mean((np.asarray(apply(spec, params, jnp.asarray(xe))) - ye) ** 2))

    report: dict[str, Any] = {"pairs": int(len(x)), "train_trajectories": int(len(train_idx)),
                              "first_loss": float(losses[0]), "final_loss": float(losses[-50:].mean()),
                              "train_mse": mse(x, y), "train_mse_mean_action": float(np.mean((y - y.mean(0)) ** 2))}
    if len(val_idx):
        xv, yv = behaviour_pairs([trajectories[i] for i in val_idx])
        report.update(validation_trajectories=int(len(val_idx)), validation_pairs=int(len(xv)),
                      validation_mse=mse(xv, yv), validation_mse_mean_action=float(np.mean((yv - y.mean(0)) ** 2)))
    spec = dict(spec, config=dataclasses.asdict(config), datasets=sources, training=report,
                params_sha256=params_sha256(params))
    return Policy(spec, params), report


def save(policy: Policy, out: str | os.PathLike) -> Path:
    """Write ``policy`` to the new directory ``out`` (``policy.json`` last: it marks it complete)."""
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise ValueError(f"{out} is not empty; give a new --out for the policy")
    out.mkdir(parents=True, exist_ok=True)
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save((out / "params").resolve(), jax.device_get(policy.params))
    outputs.write_text_atomic(out / SPEC_FILE, json.dumps(policy.spec, indent=1))
    return out


def _abstract(spec: dict[str, Any]) -> dict[str, Any]:
    net = jax.eval_shape(lambda: _network(spec).init(jax.random.PRNGKey(0), jnp.zeros((1, FEATURE_SIZE))))
    vec = jax.ShapeDtypeStruct((FEATURE_SIZE,), jnp.float32)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    tree = {"net": net, "norm": {"mean": vec, "std": vec}}
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=device), tree)


def load(path: str | os.PathLike) -> Policy:
    """The policy saved in ``path`` (:func:`save`); one-line errors for a missing, incomplete,
    corrupt or altered one, or one of another feature version."""
    path = Path(path).resolve()
    if not path.is_dir():
        raise FileNotFoundError(f"no policy at {path} (directory missing); train one with `mjx-hj dataset policy`")
    missing = [n for n in (SPEC_FILE, "params") if not (path / n).exists()]
    if missing:
        raise ValueError(f"policy at {path} is incomplete: {missing} missing")
    try:
        spec = json.loads((path / SPEC_FILE).read_text())
        if spec.get("kind") != KIND:
            raise ValueError(f"kind {spec.get('kind')!r} is not {KIND!r}")
        for field in ("hidden_size", "depth", "feature_version", "params_sha256"):
            if field not in spec:
                raise ValueError(f"{field} missing")
    except (ValueError, UnicodeDecodeError) as err:
        raise ValueError(f"policy at {path}: {SPEC_FILE} is corrupt ({one_line(err)})") from None
    if spec["feature_version"] != FEATURE_VERSION:
        raise ValueError(f"policy at {path} was trained on features version {spec['feature_version']}; "
                         f"this mjx-hj computes version {FEATURE_VERSION}: retrain it")
    try:
        with ocp.StandardCheckpointer() as ckpt:
            params = ckpt.restore(path / "params", _abstract(spec))
    except Exception as err:  # orbax raises several types for damaged checkpoints
        message = storage_error(err)
        drop_failed_reads()
        raise ValueError(f"policy at {path}: params are corrupt ({message})") from None
    if params_sha256(params) != spec["params_sha256"]:
        raise ValueError(f"policy at {path}: params do not match their recorded hash: the file is damaged; "
                         "retrain or re-copy the policy")
    return Policy(spec, params)


@dataclasses.dataclass(frozen=True)
class PolicyRef:
    """A policy as a build's compiled rollout sees it: its directory and params hash (hashable,
    so the compiled program is cached per policy); ``policy()`` loads it once per process."""

    path: str
    sha256: str

    def policy(self) -> Policy:
        return load_once(self.path, self.sha256)


_CACHE: dict[tuple[str, str], Policy] = {}  # (directory, params sha256) -> the policy loaded from it


def load_once(path: str, sha256: str = "") -> Policy:
    """:func:`load` of ``path``, restored and verified once per process for each hash it had;
    with ``sha256`` (the hash a build recorded), a policy whose weights differ is refused."""
    if sha256 and (path, sha256) in _CACHE:
        return _CACHE[(path, sha256)]
    policy = load(path)
    if sha256 and policy.sha256 != sha256:
        raise ValueError(f"policy at {path} changed since the build recorded it (params sha256 "
                         f"{policy.sha256[:12]}, recorded {sha256[:12]}); use the same policy or another --out")
    _CACHE[(path, policy.sha256)] = policy
    return policy
