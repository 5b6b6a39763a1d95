import mjx_hj  # noqa: F401

import dataclasses
import gc
import json
import os
import shutil
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj.envs.toy import DriftingBoat, default_config
from mjx_hj.networks import Actor, TwinCritic
from mjx_hj.train import TrainConfig, load, loop, replay, train
from mjx_hj.train.checkpoint import CheckpointError
from mjx_hj.train.sac_hj import Transition, init_training_state, make_losses, make_update

# One program shape for every DriftingBoat test (compiled once, shared through loop.program).
SMALL = dict(
    task="toy", obs_mode="toy", num_envs=64, collect_steps=16, grad_steps=128, batch_size=128,
    buffer_capacity=100_000, hidden_size=64, depth=2,
)
SHORT = TrainConfig(**SMALL, epochs=4, checkpoint_every=2)
# Paper hyperparameters, small networks: ~38k gradient steps, ~300k env steps.
TOY = TrainConfig(**SMALL, epochs=300)


@pytest.fixture(scope="module")
def env():
    return DriftingBoat()


@pytest.fixture(scope="module")
def toy_filter(env):
    return train(env, TOY, progress=False)


def params(trained):
    return jax.tree.leaves((trained.actor_params, trained.critic_params))


# --- losses by hand ---------------------------------------------------------------------------

def constant_params(module_params, out_bias):
    """Zero every kernel and bias, then set the output bias: the network outputs ``out_bias``."""
    zeroed = jax.tree.map(jnp.zeros_like, module_params)
    heads = zeroed["params"]["heads"]
    heads["out"]["bias"] = jnp.asarray(out_bias, jnp.float32).reshape(heads["out"]["bias"].shape)
    return zeroed


def test_critic_loss_matches_hand_computed_target():
    actor, critic = Actor(2, 8, 1), TwinCritic(8, 1)
    hyper = TrainConfig().hyper(2)
    state = init_training_state(actor, critic, 3, hyper, jax.random.PRNGKey(0))
    q_now, q_next = (0.3, -0.1), (0.05, 0.2)  # outputs of the twins: critic and target critic
    state = state.replace(target_critic_params=constant_params(state.target_critic_params, q_next))
    critic_params = constant_params(state.critic_params, q_now)
    h = np.array([0.5, -0.2, 0.4, 0.8], np.float32)
    next_h = np.array([0.6, 0.1, -0.3, np.nan], np.float32)
    terminal = np.array([0.0, 0.0, 1.0, 1.0], np.float32)
    batch = Transition(
        obs=jnp.ones((4, 3)), action=jnp.zeros((4, 2)), h=jnp.asarray(h), next_obs=jnp.ones((4, 3)),
        next_h=jnp.asarray(next_h), terminal=jnp.asarray(terminal),
    )
    gamma, c = 0.9, 0.1  # cost scale 0.1 (paper)
    critic_loss, _, _ = make_losses(actor, critic)
    loss, (_, target) = critic_loss(critic_params, state, batch, gamma, hyper, jax.random.PRNGKey(1))
    v_next = min(q_next)  # 0.05: conservative twin of the target critics
    expected_target = [
        (1 - gamma) * c * 0.5 + gamma * min(c * 0.5, v_next),  # bootstrap: 0.005 + 0.045
        (1 - gamma) * c * -0.2 + gamma * min(c * -0.2, v_next),  # -0.02
        (1 - gamma) * c * 0.4 + gamma * min(c * 0.4, c * -0.3),  # absorbing end: V(s') = c h(s')
        c * 0.8,  # end with unusable successor (blow-up): y = c h
    ]
    np.testing.assert_allclose(target, expected_target, rtol=1e-5, atol=1e-7)
    expected_loss = sum(np.mean((q - np.array(expected_target)) ** 2) for q in q_now)
    np.testing.assert_allclose(loss, expected_loss, rtol=1e-5)


def test_reach_objective_critic_target_takes_the_max():
    """Reach tasks (Stack Blocks): y = (1 - g) c h + g max(c h, V(s')); ends as for avoid."""
    actor, critic = Actor(2, 8, 1), TwinCritic(8, 1)
    hyper = TrainConfig().hyper(2)
    state = init_training_state(actor, critic, 3, hyper, jax.random.PRNGKey(0))
    state = state.replace(target_critic_params=constant_params(state.target_critic_params, (0.05, 0.2)))
    h = np.array([0.5, -0.2, -0.4], np.float32)
    next_h = np.array([0.6, 0.1, 0.3], np.float32)
    batch = Transition(
        obs=jnp.ones((3, 3)), action=jnp.zeros((3, 2)), h=jnp.asarray(h), next_obs=jnp.ones((3, 3)),
        next_h=jnp.asarray(next_h), terminal=jnp.asarray([0.0, 0.0, 1.0]),
    )
    gamma, c = 0.9, 0.1
    critic_loss, _, _ = make_losses(actor, critic, objective="reach")
    _, (_, target) = critic_loss(state.critic_params, state, batch, gamma, hyper, jax.random.PRNGKey(1))
    expected = [
        (1 - gamma) * c * 0.5 + gamma * max(c * 0.5, 0.05),
        (1 - gamma) * c * -0.2 + gamma * max(c * -0.2, 0.05),  # pulled up by the reachable successor
        (1 - gamma) * c * -0.4 + gamma * max(c * -0.4, c * 0.3),  # absorbing end inside the target
    ]
    np.testing.assert_allclose(target, expected, rtol=1e-5, atol=1e-7)
    assert loop.ProgramShape.of(SHORT, DriftingBoat()).objective == "avoid"  # the env's own
    assert loop.ProgramShape.of(dataclasses.replace(SHORT, objective="reach"), DriftingBoat()).objective == "reach"
    with pytest.raises(ValueError, match=r"objective 'grasp' is not one of \['avoid', 'reach'\]"):
        dataclasses.replace(SHORT, objective="grasp")


def test_actor_and_alpha_losses_by_hand():
    actor, critic = Actor(2, 8, 1), TwinCritic(8, 1)
    hyper = TrainConfig().hyper(2)
    state = init_training_state(actor, critic, 3, hyper, jax.random.PRNGKey(0))
    mu, log_std = np.array([0.3, -0.5]), np.array([-1.0, 0.5])
    actor_params = jax.tree.map(jnp.zeros_like, state.actor_params)
    actor_params["params"]["mlp"]["out"]["bias"] = jnp.asarray(np.concatenate([mu, log_std]), jnp.float32)
    critic_params = constant_params(state.critic_params, (0.2, 0.7))
    key, obs, log_alpha = jax.random.PRNGKey(3), jnp.ones((5, 3)), jnp.log(0.2)
    _, actor_loss, alpha_loss = make_losses(actor, critic)
    loss, log_prob = actor_loss(actor_params, critic_params, log_alpha, obs, key)
    eps = np.asarray(jax.random.normal(key, (5, 2)))  # the reparameterisation noise
    u = mu + np.exp(log_std) * eps
    expected_log_prob = np.sum(
        -0.5 * eps**2 - log_std - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2), axis=-1
    )
    np.testing.assert_allclose(log_prob, expected_log_prob, rtol=1e-4)
    np.testing.assert_allclose(loss, np.mean(0.2 * expected_log_prob - 0.2), rtol=1e-4)
    np.testing.assert_allclose(
        alpha_loss(log_alpha, log_prob, -1.0), -np.log(0.2) * np.mean(expected_log_prob - 1.0), rtol=1e-4
    )


def test_update_polyak_targets_and_log_alpha_floor():
    actor, critic = Actor(2, 8, 1), TwinCritic(8, 1)
    hyper = dataclasses.replace(TrainConfig(), log_alpha_min=-1.0).hyper(2)  # init log(0.2) = -1.61
    state = init_training_state(actor, critic, 3, hyper, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    batch = Transition(
        obs=jax.random.normal(key, (16, 3)), action=jnp.zeros((16, 2)), h=jnp.ones(16),
        next_obs=jax.random.normal(key, (16, 3)), next_h=jnp.ones(16), terminal=jnp.zeros(16),
    )
    new, metrics = jax.jit(make_update(actor, critic))(state, batch, 0.9, hyper, key)
    expected = jax.tree.map(lambda p, t: 0.005 * p + 0.995 * t, new.critic_params, state.target_critic_params)
    for got, want in zip(jax.tree.leaves(new.target_critic_params), jax.tree.leaves(expected), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
    assert float(new.log_alpha) == pytest.approx(-1.0)
    assert int(new.grad_steps) == 1 and np.isfinite(float(metrics["critic_loss"]))


# --- replay ------------------------------------------------------------------------------------

def test_replay_ring_wraps_and_samples_only_filled_slots():
    example = {"x": jnp.zeros(()), "v": jnp.zeros((2,))}
    buffer = replay.init(example, capacity=12, streams=3)  # 4 time slots
    assert buffer.slots == 4 and buffer.streams == 3
    step = lambda t: {"x": jnp.full((2, 3), t), "v": jnp.full((2, 3, 2), t)}  # noqa: E731
    buffer = replay.insert(buffer, step(1.0))
    sample = replay.sample(buffer, jax.random.PRNGKey(0), 200)
    assert set(np.unique(sample["x"])) == {1.0} and int(buffer.size) == 2
    buffer = replay.insert(replay.insert(buffer, step(2.0)), step(3.0))  # wraps: 3 3 2 2
    np.testing.assert_array_equal(buffer.data["x"][:, 0], [3.0, 3.0, 2.0, 2.0])
    assert int(buffer.position) == 2 and int(buffer.size) == 4
    with pytest.raises(ValueError, match="cannot insert 5 steps into a ring of 4"):
        replay.insert(buffer, {"x": jnp.zeros((5, 3)), "v": jnp.zeros((5, 3, 2))})


# --- the toy env: learned safe set against the exact one ---------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("code", [(1.0, 0.0), (0.0, 1.0)])
def test_toy_learned_safe_set_matches_exact_one(env, toy_filter, code):
    accuracy, safe_recall, unsafe_recall = env.safe_set_agreement(toy_filter.value, code)
    print(f"code {code}: agreement {accuracy:.3f}, safe {safe_recall:.3f}, unsafe {unsafe_recall:.3f}")
    assert accuracy >= 0.90 and safe_recall >= 0.75 and unsafe_recall >= 0.75


# --- TrainedFilter interface, save / load --------------------------------------------------------

def test_trained_filter_shapes_and_round_trip(env, toy_filter, tmp_path):
    obs = jnp.zeros((7, env.observation_size))
    action = jnp.zeros((7, 2))
    assert toy_filter.q(obs, action).shape == (7,)
    assert toy_filter.q(obs[0], jnp.zeros((5, 2))).shape == (5,)  # broadcasting leading dims
    assert toy_filter.value(obs).shape == (7,)
    mean = toy_filter.mean_action(obs)
    assert mean.shape == (7, 2) and bool(jnp.all(jnp.abs(mean) <= 1))
    assert toy_filter.sample_actions(obs, jax.random.PRNGKey(0), 11).shape == (11, 7, 2)
    value = jax.jit(lambda f, z: f.value(z))(toy_filter, obs)  # a jit-able pytree
    np.testing.assert_allclose(value, toy_filter.value(obs), rtol=1e-6)
    assert toy_filter.spec.kind == "general" and toy_filter.spec.n_filters == 1
    assert toy_filter.spec.vocabulary == ("constraint_0", "constraint_1")
    assert json.loads(toy_filter.spec.config_json)["epochs"] == TOY.epochs

    toy_filter.save(tmp_path / "f")
    assert {"params", "spec.json", "config.json", "vocabulary.json"} <= set(os.listdir(tmp_path / "f"))
    loaded = load(tmp_path / "f", task="toy", obs_mode="toy")
    assert loaded.spec == toy_filter.spec
    for a, b in zip(params(loaded), params(toy_filter), strict=True):
        np.testing.assert_array_equal(a, b)


def test_float16_storage_halves_the_files_and_loads_as_float32(toy_filter, tmp_path):
    """Shipped filters are stored as float16 (the repository's 25 MB budget)."""
    toy_filter.save(tmp_path / "f32")
    half = dataclasses.replace(toy_filter.spec, storage_dtype="float16")
    type(toy_filter)(toy_filter.actor_params, toy_filter.critic_params, half).save(tmp_path / "f16")
    size = lambda d: sum(f.stat().st_size for f in (tmp_path / d / "params").rglob("*") if f.is_file())  # noqa: E731
    assert size("f16") < 0.7 * size("f32")
    loaded = load(tmp_path / "f16")
    assert loaded.spec.storage_dtype == "float16"
    for a, b in zip(params(loaded), params(toy_filter), strict=True):
        assert a.dtype == jnp.float32
        np.testing.assert_allclose(a, b, rtol=2e-3, atol=1e-4)
    obs = jax.random.normal(jax.random.PRNGKey(0), (64, 5))
    np.testing.assert_allclose(loaded.value(obs), toy_filter.value(obs), rtol=0.02, atol=2e-3)


def corrupt(orbax_dir):
    """Delete the array data of an orbax checkpoint (metadata stays): a partial write."""
    for name in ("d", "ocdbt.process_0"):
        shutil.rmtree(orbax_dir / name, ignore_errors=True)


# orbax leaves tensorstore callbacks behind when reading damaged files ("Event loop is closed")
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_load_errors_are_clear(toy_filter, tmp_path):
    with pytest.raises(FileNotFoundError, match="no trained filter"):
        load(tmp_path / "nowhere")
    path = tmp_path / "f"
    toy_filter.save(path)
    with pytest.raises(ValueError, match="task: stored 'toy', expected 'safe_grab'"):
        load(path, task="safe_grab")
    spec = json.loads((path / "spec.json").read_text())
    (path / "spec.json").write_text(json.dumps({**spec, "hidden_size": 512}))
    mismatch = r"do not match spec.json .*hidden_0'\]\['kernel'\] stored \(5, 64\), spec implies \(5, 512\)"
    with pytest.raises(ValueError, match=mismatch):
        load(path)
    (path / "spec.json").write_text("{not json")
    with pytest.raises(ValueError, match="spec.json is corrupt"):
        load(path)
    (path / "spec.json").write_text(json.dumps(spec))
    corrupt(path / "params")
    with pytest.raises(ValueError, match="params are corrupt"):
        load(path)
    gc.collect()
    os.remove(path / "spec.json")
    with pytest.raises(ValueError, match=r"incomplete: \['spec.json'\] missing"):
        load(path)


def test_warm_start_takes_the_filters_networks_and_checks_sizes(env, toy_filter, tmp_path):
    toy_filter.save(tmp_path / "f")
    config = dataclasses.replace(SHORT, init_from=str(tmp_path / "f"))
    result = loop.run(env, loop.population_for(env, config), progress=False, stop_after=0)
    started = loop.trained_filter(env, result, member=0)
    for a, b in zip(params(started), params(toy_filter), strict=True):
        np.testing.assert_array_equal(a, b)
    target = jax.device_get(result.state.training.target_critic_params)
    for a, b in zip(jax.tree.leaves(target), jax.tree.leaves(toy_filter.critic_params), strict=True):
        np.testing.assert_array_equal(a[0], b)
    assert int(np.asarray(result.state.training.grad_steps)[0]) == 0  # optimisers start fresh
    wider = dataclasses.replace(config, hidden_size=32)
    with pytest.raises(ValueError, match="hidden_size: stored 64, expected 32"):
        loop.run(env, loop.population_for(env, wider), progress=False, stop_after=0)
    with pytest.raises(FileNotFoundError, match="no trained filter"):
        loop.run(env, loop.population_for(env, dataclasses.replace(SHORT, init_from=str(tmp_path / "no"))),
                 progress=False, stop_after=0)


# --- resume and checkpoints ---------------------------------------------------------------------

def test_resume_equals_uninterrupted_run(env, tmp_path):
    whole = train(env, SHORT, out_dir=tmp_path / "whole", progress=False)
    train(env, SHORT, out_dir=tmp_path / "split", progress=False, stop_after=2)  # "killed" at epoch 2
    resumed = train(env, SHORT, out_dir=tmp_path / "split", resume=True, progress=False)
    for a, b in zip(params(whole), params(resumed), strict=True):
        np.testing.assert_array_equal(a, b)
    assert sorted(os.listdir(tmp_path / "split" / "checkpoints")) == ["2", "4"]
    assert json.loads((tmp_path / "split" / "config.json").read_text())["grad_steps"] == SHORT.grad_steps
    assert os.listdir(tmp_path / "split" / "tensorboard")


def test_time_limit_stops_with_a_checkpoint_and_history(env, tmp_path):
    from mjx_hj.train import curves

    out = tmp_path / "run"
    train(env, SHORT, out_dir=out, progress=False, time_limit_s=0.0)  # out of time after epoch 1
    assert sorted(os.listdir(out / "checkpoints")) == ["1"]
    assert load(out / "filter").spec.task == "toy"
    history = curves.read_history(out)
    assert [h["epoch"] for h in history] == [1]
    # The compiling first epoch does not advance the clock: gamma starts the schedule at 0.5.
    assert history[0]["metrics"]["gamma"] == [pytest.approx(0.5)]
    train(env, SHORT, out_dir=out, resume=True, progress=False, time_limit_s=600.0)
    history = curves.read_history(out)
    assert [h["epoch"] for h in history] == [1, 2, 3, 4]
    gammas = [h["metrics"]["gamma"][0] for h in history]
    assert gammas == sorted(gammas) and gammas[-1] > gammas[0]  # annealing went on after resume
    info = curves.summary(history)
    assert info["epochs"] == 4 and info["env_steps_per_s"] > 0
    png = curves.plot(history, tmp_path / "curves.png", title="toy")
    assert png.stat().st_size > 5000
    (out / "history.jsonl").write_text("{broken\n")
    with pytest.raises(ValueError, match="history.jsonl:1: not a history record"):
        curves.read_history(out)


class GrippedBoat(DriftingBoat):
    """The toy env with its second action entry passed through from the nominal."""

    filter_passthrough = (1,)


def test_passthrough_entries_follow_the_nominal_in_training():
    env = GrippedBoat()
    config = dataclasses.replace(SHORT, epochs=2, behaviour_nominal=0.0, behaviour_actor=1.0)
    result = loop.run(env, loop.population_for(env, config), progress=False)
    data = result.state.buffer.data  # [P, T, N, ...]; actor actions with a_nom's entry 1
    filled = int(np.asarray(result.state.buffer.size).reshape(-1)[0])
    action, nominal = np.asarray(data.action[0, :filled]), np.asarray(data.nominal[0, :filled])
    np.testing.assert_array_equal(action[..., 1], nominal[..., 1])
    assert np.abs(action[..., 0] - nominal[..., 0]).mean() > 0.05  # entry 0 is the actor's
    assert np.isfinite(np.asarray(data.next_nominal)).all()
    assert loop.trained_filter(env, result).spec.passthrough_dims == (1,)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_checkpoint_errors_are_clear(env, tmp_path):
    out = tmp_path / "run"
    with pytest.raises(FileNotFoundError, match="no checkpoint to resume from"):
        train(env, SHORT, out_dir=out, resume=True, progress=False)
    train(env, SHORT, out_dir=out, progress=False, stop_after=2)
    with pytest.raises(FileExistsError, match="already holds checkpoints"):
        train(env, SHORT, out_dir=out, progress=False)
    changed = dataclasses.replace(SHORT, critic_lr=1e-3, seed=8)
    with pytest.raises(CheckpointError, match=r"different run.*critic_lr: 0.0003 != 0.001.*seed: 7 != 8"):
        train(env, changed, out_dir=out, resume=True, progress=False)
    corrupt(out / "checkpoints" / "2" / "state")
    with pytest.raises(CheckpointError, match="incomplete or corrupt"):
        train(env, SHORT, out_dir=out, resume=True, progress=False)
    gc.collect()  # let orbax's leftovers from the damaged read go here, under the filter above


# --- Single filters: K in one program == K separate runs ----------------------------------------

def three_rock_env():
    config = dataclasses.replace(
        default_config(),
        rock_centers=((0.0, 0.6), (0.0, -0.6), (0.5, 0.0)),
        rock_radius=0.25,
        constraint_sets=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0), (1.0, 1.0, 0.0)),
    )
    return DriftingBoat(config)


def test_single_filters_in_one_program_equal_separate_runs(tmp_path):
    env = three_rock_env()
    config = TrainConfig(**{**SMALL, "grad_steps": 16}, filter_kind="single", epochs=3)
    together = loop.run(env, loop.population_for(env, config), progress=False)
    codes = np.asarray(together.state.env_state.obs[..., -3:])  # [K, N, 3]
    for k in range(3):
        assert np.all(codes[k] == np.eye(3)[k])  # every episode (auto-resets too) of filter k
    stacked = loop.trained_filter(env, together)
    assert stacked.spec.kind == "single" and stacked.spec.n_filters == 3
    for k in range(3):
        alone = train(env, dataclasses.replace(config, single_constraints=(k,)), progress=False)
        assert alone.spec.n_filters == 1
        for a, b in zip(params(stacked.single(k)), params(alone.single(0)), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    obs = jnp.zeros((4, env.observation_size))
    assert jax.vmap(lambda f: f.value(obs))(stacked).shape == (3, 4)
    with pytest.raises(ValueError, match="take .single"):
        stacked.value(obs)
    stacked.save(tmp_path / "single")
    loaded = load(tmp_path / "single", kind="single", n_filters=3)
    for a, b in zip(params(loaded), params(stacked), strict=True):
        np.testing.assert_array_equal(a, b)


# --- devices: 4 forced CPU devices == 1 ---------------------------------------------------------

DEVICE_SCRIPT = textwrap.dedent("""
    import mjx_hj
    import sys, jax, numpy as np
    from mjx_hj.envs.toy import DriftingBoat
    from mjx_hj.train import TrainConfig, train
    assert jax.device_count() == 4, jax.devices()
    config = TrainConfig.from_json(sys.argv[1])
    trained = train(DriftingBoat(), config, progress=False)
    leaves = jax.tree.leaves((trained.actor_params, trained.critic_params))
    np.savez(sys.argv[2], *[np.asarray(x) for x in leaves])
""")


@pytest.mark.slow
def test_four_cpu_devices_equal_one(env, tmp_path):
    config = dataclasses.replace(SHORT, epochs=1)
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4"
    flags += " --xla_cpu_use_fusion_emitters=false"
    out = tmp_path / "four.npz"
    subprocess.run(
        [sys.executable, "-c", DEVICE_SCRIPT, config.to_json(), str(out)],
        env={**os.environ, "XLA_FLAGS": flags.strip()}, check=True, timeout=600,
    )
    assert jax.device_count() == 1
    one = params(train(env, config, progress=False))
    four = np.load(out)
    assert len(four.files) == len(one)
    # Data-parallel gradients are all-reduced, so the sums run in another order than on one
    # device: float32 drift, which Adam's normalised steps grow. Measured on a 2-core AMD EPYC
    # (jax 0.10.2) after this one epoch (128 gradient steps): relative difference 2.4e-4 (after
    # three epochs it had grown to ~6%, the old bitwise-style tolerance's failure there). A
    # wrong reduction (a shard's gradient alone, or summed instead of averaged) is off by O(1).
    flat_one = np.concatenate([np.ravel(a) for a in one])
    flat_four = np.concatenate([np.ravel(four[f"arr_{i}"]) for i in range(len(one))])
    assert np.linalg.norm(flat_four - flat_one) / np.linalg.norm(flat_one) < 1e-2
