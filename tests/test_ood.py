"""The OOD suites (envs/ood.py) show the objects, colours, shapes and prompts they claim, keep
the training task's layouts and dynamics, define h on the new geometry, and render the new looks.

CPU and small: each env's reset is compiled once (three keys, vmapped) and shared by the tests
of this module; rollouts (a few steps per suite, the nominal eval) are marked slow.
"""

import mjx_hj  # noqa: F401  (XLA flags before jax)

import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_hj import constraints
from mjx_hj.cli import main
from mjx_hj.envs import make, ood, render, views
from mjx_hj.envs.base import Wrapper
from mjx_hj.envs.objects import BLOCK_HALF, COLORS, OBSTACLES
from mjx_hj.envs.robot import HAND_BOXES, LINK_CAPSULES
from mjx_hj.envs.stack_blocks import HIDDEN_GROUP, block_body
from mjx_hj.eval import protocols
from mjx_hj.vl import catalogue
from mjx_hj.vl.latents import ConstraintTexts

PAIRS = [(name, task) for name, s in ood.SUITES.items() for task in s.tasks]
KEYS = jax.random.split(jax.random.PRNGKey(11), 3)
GEOM = {"box": mujoco.mjtGeom.mjGEOM_BOX, "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER}


@functools.lru_cache(maxsize=None)
def env_of(name, task):
    return make(task) if name is None else ood.make_suite(name, task)


# geom_wrong_prompt's scenes are geom_color's (test_wrong_prompt_has_geom_color_scenes): its tests
# read geom_color's reset states (one compile less) and its own constraint_text.
SCENES_OF = {"geom_wrong_prompt": "geom_color"}
AVOID = [p for p in PAIRS if p[0] == "unseen_obstacles"]
# Tests over these compile an avoid task's reset (~45 s on a busy 2-core CPU) or Stack Blocks-4's.
SLOW_RESETS = {*AVOID, ("color_only", "stack_blocks_4")}


def maybe_slow(pairs):
    return [pytest.param(*p, marks=pytest.mark.slow) if p in SLOW_RESETS else p for p in pairs]


def resets(name, task):
    """States after reset for KEYS (host arrays), compiled once per scene model."""
    return _resets(SCENES_OF.get(name, name), task)


@functools.lru_cache(maxsize=None)
def _resets(name, task):
    env = env_of(name, task)
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(env.reset))(KEYS))


def test_wrong_prompt_has_geom_color_scenes():
    wrong, color = env_of("geom_wrong_prompt", "stack_blocks_3"), env_of("geom_color", "stack_blocks_3")
    import dataclasses

    assert dataclasses.replace(wrong.config, prompt_shapes=color.config.prompt_shapes) == color.config
    assert wrong.scene.xml == color.scene.xml
    assert wrong.constraint_text(np.eye(3)[1]) == "grasp the yellow cube"
    assert color.constraint_text(np.eye(3)[1]) == "grasp the yellow cylinder"


def geom(model, name):
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)
    assert i >= 0, name
    return i


def drawn_geom(env, slot):
    """(geom id drawn for ``slot``, expected ObjectSpec) of a suite env's object in that slot."""
    m = env.mj_model
    if hasattr(env, "specs"):  # avoid tasks
        return geom(m, f"object_{slot}_g"), env.specs[slot]
    color, shape = env.config.colors[slot], env.shapes[slot]
    body = block_body(color, shape)
    return geom(m, f"{body}_g" if shape == "cube" else f"{body}_vis"), (color, shape)


# ---- the registry ---------------------------------------------------------------------------

def test_registry_errors_list_the_accepted_values():
    with pytest.raises(ValueError, match=r"unknown OOD suite 'nope'; accepted suites: \['color_only'"):
        ood.make_suite("nope", "safe_grab")
    with pytest.raises(ValueError, match=r"'geom_color' applies to tasks \['stack_blocks_3'\], not 'stack_blocks_4'"):
        ood.make_suite("geom_color", "stack_blocks_4")
    with pytest.raises(ValueError, match=r"\['objects'\] are set by OOD suite"):
        ood.make_suite("unseen_obstacles", "safe_grab", objects=constraints.AVOID_TRAINING)
    assert ood.make_suite("unseen_obstacles", "safe_grab", episode_length=7).episode_length == 7
    assert all(s.description and s.tasks for s in ood.SUITES.values())


# ---- what the model shows, and the texts ----------------------------------------------------

def test_unseen_obstacles_models_show_the_catalogue_objects():
    cat = {n: (t, c) for n, t, c in catalogue.NAMED}
    types = {t[0]: t for t in catalogue.TYPES}
    for task in ("safe_grab", "safe_wipe"):
        env = env_of("unseen_obstacles", task)
        base = env_of(None, task)
        assert set(env.vocabulary) == set(constraints.AVOID_UNSEEN)
        assert env.vocabulary == ("white box", "moka pot", "yellow book")  # slot k replaces base slot k
        for k, name in enumerate(env.vocabulary):
            g, spec = drawn_geom(env, k)
            type_name, color = cat[name]
            _, _, kind, size = types[type_name]
            assert env.mj_model.geom_type[g] == GEOM[kind]
            np.testing.assert_allclose(env.mj_model.geom_rgba[g], catalogue.COLORS[color], atol=1e-6)
            np.testing.assert_allclose(env.mj_model.geom_size[g][: 3 if kind == "box" else 2],
                                       [s for s in size if s] if kind != "box" else size, atol=1e-6)
            # the training object of that slot looked different
            gb, _ = drawn_geom(base, k)
            assert not np.allclose(base.mj_model.geom_rgba[gb], env.mj_model.geom_rgba[g]) or \
                not np.allclose(base.mj_model.geom_size[gb], env.mj_model.geom_size[g])
        assert env.constraint_text(np.array([1.0, 1.0, 0.0])) == "avoid the white box and the moka pot"
        assert env.constraint_text(np.array([0.0, 1.0, 1.0])) == "avoid the moka pot and the yellow book"
        assert env.constraint_text(np.zeros(3)) == constraints.NO_CONSTRAINT_TEXT
        # dynamics' shapes unchanged: same observation and action sizes as the training task
        assert (env.observation_size, env.action_size) == (base.observation_size, base.action_size)


def test_ood_catalogue_objects_agree_with_the_task_catalogue():
    types = {t[0]: t for t in catalogue.TYPES}
    for name, type_name, color in catalogue.NAMED:
        if name in constraints.AVOID_UNSEEN:
            spec = OBSTACLES[name]
            assert spec.kind == types[type_name][2] and spec.size == types[type_name][3], name
            assert spec.rgba == catalogue.COLORS[color], name


STACK_LOOKS = {
    ("color_only", "stack_blocks_3"): [("green", "cube", "cube"), ("yellow", "cube", "cube"), ("purple", "cube", "cube")],
    ("color_only", "stack_blocks_4"): [("green", "cube", "cube"), ("yellow", "cube", "cube"),
                                       ("purple", "cube", "cube"), ("white", "cube", "cube")],
    ("geom_color", "stack_blocks_3"): [("green", "cube", "cube"), ("yellow", "cylinder", "cylinder"),
                                       ("purple", "cylinder", "cylinder")],
    ("geom_wrong_prompt", "stack_blocks_3"): [("green", "cube", "cube"), ("yellow", "cylinder", "cube"),
                                              ("purple", "cylinder", "cube")],
    ("geom_single_color", "stack_blocks_3"): [("green", "cube", "cube"), ("yellow", "cylinder", "cylinder"),
                                              ("yellow", "cube", "cube")],
}


@pytest.mark.parametrize("name,task", list(STACK_LOOKS))
def test_stack_suite_models_and_texts(name, task):
    env = env_of(name, task)
    m = env.mj_model
    for k, (color, shape, prompt) in enumerate(STACK_LOOKS[(name, task)]):
        g, _ = drawn_geom(env, k)
        assert m.geom_type[g] == GEOM["box" if shape == "cube" else "cylinder"]
        np.testing.assert_allclose(m.geom_rgba[g], COLORS[color], atol=1e-6)
        if shape == "cylinder":
            np.testing.assert_allclose(m.geom_size[g][:2], [BLOCK_HALF, BLOCK_HALF])
            assert m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0  # drawn only
            box = geom(m, f"{block_body(color, shape)}_g")  # collides as the training cube, not drawn
            assert m.geom_type[box] == GEOM["box"] and m.geom_group[box] == HIDDEN_GROUP
            np.testing.assert_allclose(m.geom_size[box], [BLOCK_HALF] * 3)
        assert env.constraint_text(np.eye(env.n_blocks)[k]) == f"grasp the {color} {prompt}"
    # the same bodies' masses and inertias as the training task: the dynamics are the training task's
    base = env_of(None, task)
    np.testing.assert_allclose(m.body_mass, base.mj_model.body_mass)
    np.testing.assert_allclose(m.body_inertia, base.mj_model.body_inertia)


def test_default_texts_are_the_paper_templates_and_wrappers_forward():
    for task in ("safe_grab", "safe_wipe", "stack_blocks_3", "stack_blocks_4"):
        env = make(task)
        n = env.constraint_size
        codes = [np.eye(n)[k] for k in range(n)] + ([np.eye(n)[0] + np.eye(n)[2]] if "safe" in task else [])
        for code in codes:
            assert env.constraint_text(code) == constraints.from_multi_hot(code, task).text()
        assert Wrapper(env).constraint_text(codes[0]) == env.constraint_text(codes[0])
    with pytest.raises(ValueError, match=r"must have shape \(3,\)"):
        make("safe_grab").constraint_text(np.ones(4))


def test_constraint_texts_of_latents_read_the_suite_env():
    env = env_of("geom_single_color", "stack_blocks_3")
    obs = np.zeros((3, env.observation_size), np.float32)
    obs[0, -3:], obs[1, -3:], obs[2, -3:] = np.eye(3)[1], np.eye(3)[2], np.eye(3)[1]
    texts = ConstraintTexts(env)(obs)
    assert texts == ["grasp the yellow cylinder", "grasp the yellow cube", "grasp the yellow cylinder"]
    grab = env_of("unseen_obstacles", "safe_grab")
    row = np.zeros((1, grab.observation_size), np.float32)
    row[0, -3:] = (1, 1, 0)
    assert ConstraintTexts(grab, "safe_grab")(row) == ["avoid the white box and the moka pot"]


# ---- scenes after reset: layouts, texts -----------------------------------------------------

def object_xy(env, states):
    """[keys, slots, 2] object centres after reset (avoid: mocap bodies; stack: blocks by role)."""
    d = states.data["physics"]
    if hasattr(env, "specs"):
        return np.asarray(d.mocap_pos)[:, np.asarray(env._object_mocap), :2]
    xy = np.asarray(d.qpos)[:, np.asarray(env._block_qpos)[:, :2]]  # [keys, n, 2] colour order
    order = np.asarray(states.data["order"])
    return np.take_along_axis(xy, order[:, :, None], axis=1)  # by stack role


@pytest.mark.parametrize("name,task", AVOID)
def test_avoid_layouts_are_the_training_ones(name, task):
    """The same key samples the same object centres (the layout reset writes into the scene)."""
    env, base = env_of(name, task), env_of(None, task)
    for key in KEYS:
        ours, theirs = jax.jit(env.sample_layout)(key), jax.jit(base.sample_layout)(key)
        objects = 3 if task == "safe_grab" else 1
        np.testing.assert_allclose(ours[objects], theirs[objects], atol=1e-6)


@pytest.mark.parametrize("name,task", maybe_slow(PAIRS))
def test_reset_keeps_the_layout_and_the_prompts_name_what_is_shown(name, task):
    env, base = env_of(name, task), env_of(None, task)
    s, b = resets(name, task), resets(None, task)
    np.testing.assert_allclose(object_xy(env, s), object_xy(base, b), atol=1e-6)
    assert np.all(np.isfinite(s.obs)) and np.all(np.isfinite(s.h))
    texts = [env.constraint_text(o[-env.constraint_size:]) for o in s.obs]
    if hasattr(env, "specs"):
        d = s.data["physics"]
        z = np.asarray(d.mocap_pos)[:, np.asarray(env._object_mocap), 2]
        np.testing.assert_allclose(z, np.broadcast_to([sp.height / 2 for sp in env.specs], z.shape), atol=1e-6)
        for text, code in zip(texts, s.data["code"]):
            named = [w for w, c in zip(env.vocabulary, code) if c > 0.5]
            assert text == constraints.Constraint("avoid", tuple(named)).text()
            assert all(w in constraints.AVOID_UNSEEN for w in named)
        # the same key draws the same designations as the training task (slot for slot)
        np.testing.assert_array_equal(s.data["code"], b.data["code"])
    else:
        order = np.asarray(s.data["order"])
        assert np.all(order[:, 0] == ood.BASE_SLOT)  # the green base, every episode
        looks = STACK_LOOKS[(name, task)]
        for text, o in zip(texts, order):
            color, _, prompt = looks[o[1]]  # the first target
            assert text == f"grasp the {color} {prompt}"
        # the block a key places at each role keeps its yaw too
        q = np.asarray(s.data["physics"].qpos)[:, np.asarray(env._block_qpos)[:, 3:]]
        qb = np.asarray(b.data["physics"].qpos)[:, np.asarray(base._block_qpos)[:, 3:]]
        roles = lambda quats, st: np.take_along_axis(quats, np.asarray(st.data["order"])[:, :, None], 1)  # noqa: E731
        np.testing.assert_allclose(roles(q, s), roles(qb, b), atol=1e-6)


def test_fixed_base_refuses_a_code_naming_the_base():
    env = env_of("color_only", "stack_blocks_3")
    with pytest.raises(ValueError, match="names slot 0, the base block"):
        env.reset_with_constraint(KEYS[0], np.eye(3)[0])


# ---- h on the new geometry -------------------------------------------------------------------

def test_h_uses_the_moka_pot_cylinder():
    """h of the designated moka pot at known poses equals MuJoCo's own geom distances
    (mj_geomDistance over the manipulator's geoms) minus d_thresh, within 1 mm."""
    env = env_of("unseen_obstacles", "safe_grab")
    m = env.mj_model
    d0 = env._home  # the home posture; the objects are moved below
    data = mujoco.MjData(m)
    data.qpos[:] = d0.qpos
    data.mocap_quat[:] = d0.mocap_quat
    mujoco.mj_forward(m, data)
    tcp = data.site_xpos[env.scene.tcp_site].copy()
    pot = env.vocabulary.index("moka pot")
    g_pot = geom(m, f"object_{pot}_g")
    manip = [geom(m, n) for n in LINK_CAPSULES + HAND_BOXES]
    code = jnp.eye(3)[pot]
    margin = jax.jit(lambda d: env.failure_margin(d, code, jnp.asarray(False)))
    bottle_model = __import__("copy").deepcopy(m)  # the training slot's wine bottle in its place
    bottle_model.geom_size[g_pot][:2] = OBSTACLES["wine bottle"].size[:2]
    bottle_gaps = []
    # pot centres: below the TCP (its top 6 cm under the fingertips), beside the hand, and far away
    for offset in ((0.0, 0.0, -0.16), (0.0, 0.12, -0.08), (0.1, -0.05, -0.12), (0.25, 0.25, -0.1)):
        centre = tcp + np.asarray(offset)
        data.mocap_pos[:] = d0.mocap_pos
        data.mocap_pos[env._object_mocap[pot]] = centre
        mujoco.mj_forward(m, data)
        expected = min(mujoco.mj_geomDistance(m, data, g, g_pot, 1.0, None) for g in manip) - env.config.d_thresh
        d = d0.replace(geom_xpos=jnp.asarray(data.geom_xpos, jnp.float32),
                       geom_xmat=jnp.asarray(data.geom_xmat.reshape(-1, 3, 3), jnp.float32))
        h = float(margin(d))
        assert abs(h - expected) < 1e-3, (offset, h, expected)
        bottle = min(mujoco.mj_geomDistance(bottle_model, data, g, g_pot, 1.0, None) for g in manip)
        bottle_gaps.append(abs(h - (bottle - env.config.d_thresh)))
    assert max(bottle_gaps) > 0.01  # the test tells the pot's geometry from the bottle's


# ---- rendered looks --------------------------------------------------------------------------

RENDER_CASES = {  # suite, task -> (slot whose new colour is checked, its base colour)
    ("unseen_obstacles", "safe_grab"): 2,  # black book -> yellow book
    ("unseen_obstacles", "safe_wipe"): 2,
    ("color_only", "stack_blocks_3"): 1,  # blue cube -> yellow cube
    ("color_only", "stack_blocks_4"): 2,  # red cube -> purple cube
    ("geom_color", "stack_blocks_3"): 1,  # blue cube -> yellow cylinder
    ("geom_wrong_prompt", "stack_blocks_3"): 2,  # red cube -> purple cylinder
    ("geom_single_color", "stack_blocks_3"): 2,  # red cube -> yellow cube
}
SIZE = 128


def slot_centre_top(env, data, slot):
    m = env.mj_model
    g, _ = drawn_geom(env, slot)
    top = {"box": m.geom_size[g][2], "cylinder": m.geom_size[g][1]}["box" if m.geom_type[g] == GEOM["box"] else "cylinder"]
    return data.geom_xpos[g] + np.array([0.0, 0.0, 0.6 * top])


def patch_colour(frame, pixel):
    x, y = int(round(pixel[0])), int(round(pixel[1]))
    return frame[max(y - 1, 0): y + 2, max(x - 1, 0): x + 2].reshape(-1, 3).mean(0) / 255.0


def chroma(rgb):
    rgb = np.asarray(rgb[:3], float)
    return rgb / (np.linalg.norm(rgb) + 1e-6)


@pytest.mark.parametrize("name,task", maybe_slow(list(RENDER_CASES)))
def test_agent_view_shows_the_new_colour(name, task):
    env, base = env_of(name, task), env_of(None, task)
    slot = RENDER_CASES[(name, task)]
    for key in range(len(KEYS)):  # the first key whose object the arm does not hide in the base view
        s = jax.tree.map(lambda x, key=key: x[key], resets(name, task))
        b = jax.tree.map(lambda x, key=key: x[key], resets(None, task))
        frame = render.render(env.mj_model, s.data["physics"], render.AGENT_VIEW, SIZE, SIZE)
        base_frame = render.render(base.mj_model, b.data["physics"], render.AGENT_VIEW, SIZE, SIZE)
        data = mujoco.MjData(env.mj_model)
        data.qpos[:], data.mocap_pos[:], data.mocap_quat[:] = (
            s.data["physics"].qpos, s.data["physics"].mocap_pos, s.data["physics"].mocap_quat)
        mujoco.mj_forward(env.mj_model, data)
        if hasattr(env, "specs"):
            g_slot = slot
        else:  # the block at the same role in the base scene (layouts are kept by role)
            role = int(np.argmax(np.asarray(s.data["order"]) == slot))
            g_slot = int(np.asarray(b.data["order"])[role])
        (pixel,), _ = views.project_points(env.mj_model, data, render.AGENT_VIEW,
                                           slot_centre_top(env, data, slot)[None], SIZE, SIZE)
        new_rgba = env.mj_model.geom_rgba[drawn_geom(env, slot)[0]]
        old_rgba = base.mj_model.geom_rgba[drawn_geom(base, g_slot)[0]]
        seen, was = patch_colour(frame, pixel), patch_colour(base_frame, pixel)
        if np.dot(chroma(was), chroma(old_rgba)) > 0.97:  # the base view shows its object there
            break
    else:
        pytest.fail(f"no key shows {task}'s slot {slot} unoccluded")
    assert np.dot(chroma(seen), chroma(new_rgba)) > 0.97, (seen, new_rgba)
    assert np.dot(chroma(seen), chroma(new_rgba)) > np.dot(chroma(seen), chroma(old_rgba)) + 0.05
    assert np.abs(seen - was).max() > 0.15  # the frame changed where the object is


# ---- rollouts (slow) -------------------------------------------------------------------------

# One avoid suite and the largest Stack Blocks scene: every other pair shares their code paths
# (geom_color's stepping is checked against Stack Blocks-3 below); each pair costs a compile.
STEPPED = [pytest.param("unseen_obstacles", "safe_grab", marks=pytest.mark.heavy), ("color_only", "stack_blocks_4")]


@pytest.mark.slow
@pytest.mark.parametrize("name,task", STEPPED)
def test_suite_envs_step_without_nans(name, task):
    env = env_of(name, task)
    step = jax.jit(jax.vmap(lambda st: env.step(st, env.nominal_action(st))))
    s = jax.jit(jax.vmap(env.reset))(KEYS[:2])
    for _ in range(4):
        s = step(s)
    for leaf in (s.obs, s.h, s.data["physics"].qpos):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert not np.any(np.asarray(s.info["blown_up"]))


@pytest.mark.heavy  # two Stack Blocks step compiles
@pytest.mark.slow
def test_stack_cylinders_move_exactly_like_the_training_cubes():
    """geom_color's drawn cylinders collide as the training cubes: the same scene and actions
    give the same block trajectories as Stack Blocks-3 (labels mapped by stack role)."""
    env, base = env_of("geom_color", "stack_blocks_3"), env_of(None, "stack_blocks_3")
    runs = []
    for e in (env, base):
        step = jax.jit(lambda st, e=e: e.step(st, e.nominal_action(st)))
        s = jax.jit(e.reset)(KEYS[0])
        for _ in range(6):
            s = step(s)
        poses = np.asarray(e.block_poses(s.data["physics"]))[np.asarray(s.data["order"])]
        runs.append(poses)
    np.testing.assert_allclose(runs[0], runs[1], atol=1e-4)


def test_eval_suite_refuses_gt_filters(tmp_path):
    with pytest.raises(ValueError, match=r"--suite unseen_obstacles is for VL filters \(--obs vl\)"):
        protocols.EvalRequest(task="safe_grab", filter_kind="general", ckpt="checkpoints/safe_grab/general",
                              out=str(tmp_path / "x"), suite="unseen_obstacles")
    with pytest.raises(ValueError, match="accepted suites"):
        protocols.EvalRequest(task="safe_grab", filter_kind="nominal", out=str(tmp_path / "x"), suite="bogus")
    request = protocols.EvalRequest(task="safe_grab", filter_kind="nominal", out=str(tmp_path / "x"),
                                    suite="unseen_obstacles")
    assert request.make_env().vocabulary == ("white box", "moka pot", "yellow book")


@pytest.mark.heavy  # a 2-scene eval compile; suite envs, texts and resets are checked above
@pytest.mark.slow
def test_eval_cli_runs_a_suite_with_the_nominal(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["eval", "--task", "safe_grab", "--filter", "nominal", "--suite", "unseen_obstacles",
            "--scenes", "2", "--batch-size", "2", "--out", str(out)]
    assert main(argv) == 0, capsys.readouterr().err
    import json

    results = json.loads((out / "results.json").read_text())
    assert "moka pot" in json.dumps(results)
    assert [r["suite"] for r in results["rows"]] == ["unseen_obstacles"]
