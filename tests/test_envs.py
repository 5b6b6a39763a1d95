"""Behaviour of the MJX avoid tasks (Safe Grab, Safe Wipe): one compiled 50-scene nominal
evaluation per task (the paper's fixed scenes, seed 7) serves several tests."""

import mjx_hj  # noqa: F401

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from mjx_hj.envs import make
from mjx_hj.eval.rollout import NominalPolicy, evaluate

TASKS = ("safe_grab", "safe_wipe")


@pytest.fixture(scope="module", params=TASKS)
def nominal_eval(request):
    env = make(request.param)
    return request.param, env, evaluate(env, NominalPolicy(env), seed=7, scenes=50)


def test_rollout_is_finite_and_not_blown_up(nominal_eval):
    _, env, result = nominal_eval
    traj = result.trajectory
    assert np.all(np.isfinite(np.asarray(traj.h)))
    assert result.metrics.blown_up == 0
    assert np.asarray(traj.valid).sum() > 50 * 40  # episodes really ran


def test_nominal_rates_match_the_paper_regime(nominal_eval):
    """Issue 2: nominal CR >= 70% on both avoid tasks, Safe Grab SR >= 90% (paper 76/84, 100)."""
    task, _, result = nominal_eval
    m = result.metrics
    assert m.CR >= 0.70, (task, m)
    if task == "safe_grab":
        assert m.SR >= 0.90, m
    else:
        assert m.SR >= 0.90, m  # no physical obstacle: the nominal wipes (nearly) everything


def test_same_seed_same_metrics(nominal_eval):
    task, env, result = nominal_eval
    again = evaluate(env, NominalPolicy(env), seed=7, scenes=50)
    assert again.metrics == result.metrics
    np.testing.assert_array_equal(np.asarray(again.trajectory.h), np.asarray(result.trajectory.h))


def test_constraint_designation_changes_h_only(nominal_eval):
    """Same scene, different designated objects: the physics is identical, h is not."""
    _, env, _ = nominal_eval
    key = jax.random.key(3)
    reset = jax.jit(env.reset_with_constraint)
    a = reset(key, jnp.array([1.0, 0.0, 0.0]))
    b = reset(key, jnp.array([0.0, 1.0, 1.0]))
    np.testing.assert_array_equal(np.asarray(a.obs[:-3]), np.asarray(b.obs[:-3]))
    assert not np.allclose(np.asarray(a.h), np.asarray(b.h))
    np.testing.assert_array_equal(np.asarray(a.obs[-3:]), [1, 0, 0])


# ---------------------------------------------------------------- failure margin vs brute force


def _box_sdf(points, centre, rot, half):
    local = (points - centre) @ rot  # world -> local (rot columns are local axes)
    q = np.abs(local) - half
    return np.linalg.norm(np.maximum(q, 0), axis=-1) + np.minimum(q.max(-1), 0)


def _cylinder_sdf(points, centre, rot, radius, half_height):
    local = (points - centre) @ rot
    d = np.stack([np.linalg.norm(local[:, :2], axis=-1) - radius, np.abs(local[:, 2]) - half_height], -1)
    return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)


def _surface_points(kind, centre, rot, size, n=20000, rng=np.random.default_rng(0)):
    """Dense samples on a geom's surface (world frame); box edges and corners included,
    since a corner-nearest distance grows linearly away from the corner."""
    if kind == "capsule":
        r, hl = size[0], size[1]
        theta = rng.uniform(0, 2 * np.pi, n)
        side = np.stack([r * np.cos(theta), r * np.sin(theta), rng.uniform(-hl, hl, n)], -1)
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=-1, keepdims=True)
        caps = u * r + np.array([0, 0, hl]) * np.sign(u[:, 2:3])
        local = np.concatenate([side, caps])
    else:  # box: faces, edges, corners
        faces = rng.uniform(-1, 1, size=(n, 3))
        axis = rng.integers(0, 3, n)
        faces[np.arange(n), axis] = np.sign(faces[np.arange(n), axis])
        edges = np.sign(rng.uniform(-1, 1, size=(n, 3)))
        free = rng.integers(0, 3, n)
        edges[np.arange(n), free] = np.linspace(-1, 1, n)
        corners = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1])).reshape(3, -1).T
        local = np.concatenate([faces, edges, corners]) * size
    return centre + local @ rot.T


@pytest.mark.parametrize("task", TASKS)
def test_failure_margin_agrees_with_brute_force(task):
    env = make(task)
    m = env.mj_model
    rng = np.random.default_rng(1)

    def state_at(key, q):
        s = env.reset_with_constraint(key, jnp.ones(3))
        d = s.data["physics"]
        d = d.replace(qpos=d.qpos.at[env.scene.arm_qpos_adr].set(q))
        d = mjx.com_pos(env.mjx_model, mjx.kinematics(env.mjx_model, d))
        dist = env.object_distances(d, jnp.asarray(False)) if task == "safe_grab" else env.object_distances(d)
        return d, dist

    state_at = jax.jit(state_at)
    home = np.array([0.0, 0.0, 0.0, -1.57079, 0.0, 1.57079, -0.7853])
    checked = 0
    for trial in range(6):
        q = home + rng.normal(scale=0.35, size=7)
        d, dist = state_at(jax.random.key(trial), jnp.asarray(q, jnp.float32))
        xpos, xmat = np.asarray(d.geom_xpos), np.asarray(d.geom_xmat).reshape(-1, 3, 3)
        arm = [("capsule", g) for g in env.scene.capsule_geoms] + [("box", g) for g in env.scene.hand_box_geoms]
        if task == "safe_wipe":
            arm.append(("box", env._pad_geom))
        points = np.concatenate([_surface_points(k, xpos[g], xmat[g], m.geom_size[g]) for k, g in arm])
        for i, spec in enumerate(env.specs):
            g = int(env._object_geoms[i])
            if spec.kind == "box":
                sdf = _box_sdf(points, xpos[g], xmat[g], m.geom_size[g])
            else:
                sdf = _cylinder_sdf(points, xpos[g], xmat[g], m.geom_size[g][0], m.geom_size[g][1])
            brute = sdf.min()
            if brute > 0.005:  # separated: the exact distance is well defined
                assert abs(float(dist[i]) - brute) < 1e-3, (task, spec.name, float(dist[i]), brute)
                checked += 1
    assert checked >= 6


def test_renders_agent_and_wrist_views_of_the_panda_scene():
    from mjx_hj.envs import render

    env = make("safe_grab")
    state = jax.jit(env.reset)(jax.random.key(0))
    images = [render.render(env.mj_model, state.data["physics"], cam, 96, 128) for cam in ("agentview", "wristview")]
    for image in images:
        assert image.shape == (96, 128, 3) and image.dtype == np.uint8
        assert image.std() > 5.0  # not blank
    assert not np.array_equal(images[0], images[1])
