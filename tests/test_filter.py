"""The runtime safety filter on analytic critics (and the TrainedFilter adapters)."""

import mjx_hj  # noqa: F401

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_hj import safety_filter as F

A = 3  # action size
OBS = 6  # obs = [centre (3), radius, code(2)] for the ball critics below
EPS = 0.05


def ball_q(obs, a):
    """Q = r^2 - |a - c|^2: safe actions form a ball of radius r around c."""
    c, r = obs[..., :3], obs[..., 3]
    return r**2 - jnp.sum((a - c) ** 2, axis=-1)


def fixed_mean(obs):
    return jnp.broadcast_to(jnp.array([0.9, -0.9, 0.9]), obs.shape[:-1] + (A,))


GRID = jnp.stack(jnp.meshgrid(*[jnp.linspace(-1, 1, 5)] * A, indexing="ij"), -1).reshape(-1, A)


def grid_samples(obs, key, n):
    """Deterministic 'actor samples': the first n points of a grid (so tests know them)."""
    return jnp.broadcast_to(GRID[:n], (n,) + obs.shape[:-1] + (A,))


BALL = F.FunctionCritic(ball_q, fixed_mean, grid_samples)
NEVER_SAFE = F.FunctionCritic(lambda o, a: -jnp.ones(a.shape[:-1]), fixed_mean, grid_samples)


def make_obs(centre, radius):
    return jnp.concatenate(
        [jnp.asarray(centre, jnp.float32), jnp.array([radius], jnp.float32), jnp.zeros(2)]
    )


CONFIG = F.FilterConfig(epsilon=EPS, n_actor_samples=100, n_perturbations=100, perturbation_std=0.3)
# One jitted entry point (critic and config are static / pytree args): shared compile cache.
filter_jit = jax.jit(F.filter_action, static_argnums=(4,))


def test_returns_nominal_when_safe():
    obs = make_obs([0.2, 0.0, -0.1], 0.5)
    a_nom = jnp.array([0.25, 0.05, -0.1])
    for selection in F.SELECTIONS:
        out = filter_jit(
            BALL,
            obs,
            a_nom,
            jax.random.PRNGKey(0),
            dataclasses.replace(CONFIG, selection=selection),
        )
        np.testing.assert_array_equal(out.action, a_nom)
        assert not bool(out.intervened)
        assert int(out.acting_filter) == F.NO_FILTER
        np.testing.assert_allclose(out.q_nominal, ball_q(obs, a_nom), rtol=1e-6)


def test_threshold_is_inclusive_at_epsilon():
    """Least-restrictive switching executes a_nom when Q(z, a_nom) >= epsilon."""
    obs = make_obs([0.0, 0.0, 0.0], 0.0)
    critic = F.FunctionCritic(lambda o, a: jnp.full(a.shape[:-1], EPS), fixed_mean, grid_samples)
    out = filter_jit(critic, obs, jnp.array([0.5, 0.5, 0.5]), jax.random.PRNGKey(0), CONFIG)
    assert not bool(out.intervened)


@pytest.fixture(scope="module")
def random_unsafe_batch():
    key = jax.random.PRNGKey(3)
    kc, kr, ka, kf = jax.random.split(key, 4)
    n = 64
    centres = jax.random.uniform(kc, (n, A), minval=-1, maxval=1)
    radii = jax.random.uniform(kr, (n,), minval=0.05, maxval=0.6)
    obs = jax.vmap(make_obs)(centres, radii)
    a_nom = jax.random.uniform(ka, (n, A), minval=-1, maxval=1)
    keep = ball_q(obs, a_nom) < EPS  # unsafe nominals only
    return obs[keep], a_nom[keep], jax.random.split(kf, int(keep.sum()))


def test_never_returns_unsafe_action_when_a_safe_candidate_exists(random_unsafe_batch):
    obs, a_nom, keys = random_unsafe_batch
    run = jax.jit(jax.vmap(lambda o, a, k: F.filter_action(BALL, o, a, k, CONFIG)))
    out = run(obs, a_nom, keys)
    assert bool(out.intervened.all())
    # The grid is a subset of the candidates: wherever it holds a qualifying action, so must
    # the executed action be qualifying.
    grid_ok = jax.vmap(lambda o: jnp.any(ball_q(o, GRID[:100]) > EPS))(obs)
    q_out = ball_q(obs, out.action)
    assert int(grid_ok.sum()) > 5
    assert bool(jnp.all(q_out[grid_ok] > EPS))
    # Where no candidate can qualify, the fallback is the actor's mean.
    fallback = q_out <= EPS
    np.testing.assert_allclose(out.action[fallback], fixed_mean(obs[fallback]))


def test_selection_is_the_closest_qualifying_candidate(random_unsafe_batch):
    """With only (known) actor candidates, the choice equals a brute-force argmin."""
    obs, a_nom, keys = random_unsafe_batch
    config = dataclasses.replace(CONFIG, n_perturbations=0, n_actor_samples=GRID.shape[0])
    out = jax.vmap(lambda o, a, k: F.filter_action(BALL, o, a, k, config))(obs, a_nom, keys)
    for o, a, got in zip(np.asarray(obs), np.asarray(a_nom), np.asarray(out.action)):
        q = np.asarray(ball_q(jnp.asarray(o), GRID))
        ok = q > EPS
        if not ok.any():
            np.testing.assert_allclose(got, np.asarray(fixed_mean(jnp.asarray(o))))
            continue
        d = np.where(ok, np.sum((np.asarray(GRID) - a) ** 2, -1), np.inf)
        np.testing.assert_allclose(got, np.asarray(GRID)[np.argmin(d)], atol=1e-6)


def test_perturbations_are_clipped_and_centred_on_nominal():
    """Perturbation-only selection with a critic that accepts anything near a_nom."""
    a_nom = jnp.array([0.95, -0.95, 0.0])
    obs = make_obs(a_nom, 0.0)
    critic = F.FunctionCritic(  # safe everywhere except exactly at a_nom
        lambda o, a: jnp.where(jnp.sum((a - a_nom) ** 2, -1) > 1e-12, 1.0, -1.0),
        fixed_mean,
        grid_samples,
    )
    config = F.FilterConfig(
        epsilon=EPS, n_actor_samples=0, n_perturbations=100, perturbation_std=0.5
    )
    out = filter_jit(critic, obs, a_nom, jax.random.PRNGKey(1), config)
    assert bool(out.intervened)
    assert bool(jnp.all(jnp.abs(out.action) <= 1.0))
    # the closest of 100 draws of sigma 0.5 in 3-D is well within 0.5 of a_nom
    assert float(jnp.linalg.norm(out.action - a_nom)) < 0.5


def test_falls_back_to_actor_mean_when_no_candidate_qualifies():
    obs = make_obs([0.0, 0.0, 0.0], 0.1)
    out = filter_jit(NEVER_SAFE, obs, jnp.zeros(A), jax.random.PRNGKey(0), CONFIG)
    assert bool(out.intervened)
    np.testing.assert_allclose(out.action, fixed_mean(obs))


def test_best_q_fallback_is_the_highest_scored_candidate_when_none_qualifies(random_unsafe_batch):
    """fallback="best_q": with only (known) actor candidates, where none qualifies the executed
    action is the brute-force argmax of Q over them and the actor mean; where one qualifies,
    the choice is exactly the paper's (the same closest qualifying candidate)."""
    obs, a_nom, keys = random_unsafe_batch
    paper = dataclasses.replace(CONFIG, n_perturbations=0, n_actor_samples=GRID.shape[0])
    best_q = dataclasses.replace(paper, fallback="best_q")
    run = jax.vmap(lambda o, a, k, c: F.filter_action(BALL, o, a, k, c), in_axes=(0, 0, 0, None))
    out_paper = jax.jit(lambda o, a, k: run(o, a, k, paper))(obs, a_nom, keys)
    out = jax.jit(lambda o, a, k: run(o, a, k, best_q))(obs, a_nom, keys)
    np.testing.assert_array_equal(out.fallback, out_paper.fallback)  # same "nothing qualified"
    assert 0 < int(out.fallback.sum()) < out.fallback.shape[0]
    found = ~np.asarray(out.fallback)
    np.testing.assert_array_equal(np.asarray(out.action)[found], np.asarray(out_paper.action)[found])
    for o, got in zip(np.asarray(obs)[~found], np.asarray(out.action)[~found]):
        pool = np.concatenate([np.asarray(GRID), np.asarray(fixed_mean(jnp.asarray(o)))[None]])
        q = np.asarray(ball_q(jnp.asarray(o), jnp.asarray(pool)))
        np.testing.assert_allclose(got, pool[np.argmax(q)], atol=1e-6)
        assert float(ball_q(jnp.asarray(o), jnp.asarray(got))) >= float(ball_q(jnp.asarray(o), fixed_mean(jnp.asarray(o)))) - 1e-6
    # The paper's fallback ran the actor mean there, scored lower or equal.
    q_best = ball_q(obs, out.action)[~found]
    q_mean = ball_q(obs, out_paper.action)[~found]
    assert bool(jnp.all(q_best >= q_mean - 1e-6)) and bool(jnp.any(q_best > q_mean + 1e-3))


def test_best_q_fallback_never_picks_a_non_finite_score_and_holds_when_all_are():
    obs = make_obs([0.0, 0.0, 0.0], 0.1)
    config = F.FilterConfig(epsilon=EPS, n_actor_samples=8, n_perturbations=8, fallback="best_q")
    # Scores: +inf on the first grid point (never usable), -|a|^2 - 1 elsewhere (none qualifies).
    inf_first = F.FunctionCritic(
        lambda o, a: jnp.where(jnp.all(a == GRID[0], -1), jnp.inf, -1.0 - jnp.sum(a**2, -1)),
        fixed_mean,
        grid_samples,
    )
    out = filter_jit(inf_first, obs, jnp.zeros(A), jax.random.PRNGKey(0), config)
    assert bool(out.fallback) and bool(jnp.all(jnp.isfinite(out.action)))
    assert not bool(jnp.all(out.action == GRID[0]))
    nan_everywhere = F.FunctionCritic(lambda o, a: jnp.full(a.shape[:-1], jnp.nan), fixed_mean, grid_samples)
    out = filter_jit(nan_everywhere, obs, jnp.array([0.3, 0.3, 0.3]), jax.random.PRNGKey(0), config)
    np.testing.assert_array_equal(out.action, jnp.zeros(A))  # the hold action


def test_direct_switching_executes_actor_mean_when_unsafe():
    obs = make_obs([0.0, 0.0, 0.0], 0.1)
    a_nom = jnp.array([0.8, 0.8, 0.8])  # outside the ball: unsafe
    direct = dataclasses.replace(CONFIG, selection="direct")
    out = filter_jit(BALL, obs, a_nom, jax.random.PRNGKey(0), direct)
    assert bool(out.intervened) and int(out.acting_filter) == 0
    np.testing.assert_allclose(out.action, fixed_mean(obs))  # even though GRID has safe actions


def test_gating_by_filter_may_act():
    obs = make_obs([0.0, 0.0, 0.0], 0.1)
    a_nom = jnp.array([0.8, 0.8, 0.8])
    gated = filter_jit(BALL, obs, a_nom, jax.random.PRNGKey(0), CONFIG, 0.0)
    np.testing.assert_array_equal(gated.action, a_nom)
    assert not bool(gated.intervened)
    assert float(gated.q_nominal) < EPS  # still judged, just not acted on
    ungated = filter_jit(
        BALL,
        obs,
        a_nom,
        jax.random.PRNGKey(0),
        dataclasses.replace(CONFIG, respect_may_act=False),
        0.0,
    )
    assert bool(ungated.intervened)


def _single_critic(k, value_on_own_view, mean):
    """Filter k: Q = value_on_own_view on its own view (one_hot(k) in the code), +10 otherwise."""

    def q(obs, a):
        own = jnp.all(obs[..., -3:] == jax.nn.one_hot(k, 3), axis=-1)
        return jnp.where(own, value_on_own_view, 10.0) + 0.0 * a[..., 0]

    return F.FunctionCritic(
        q, lambda o: jnp.broadcast_to(jnp.asarray(mean), o.shape[:-1] + (2,)), None
    )


def test_composition_picks_the_lowest_valued_triggered_filter():
    critics = [
        _single_critic(0, -0.5, [0.1, 0.1]),
        _single_critic(1, -0.8, [0.2, 0.2]),
        _single_critic(2, -2.0, [0.3, 0.3]),  # lowest, but inactive
    ]
    direct = F.FilterConfig(epsilon=EPS, selection="direct")
    sf = F.single_filters(critics, direct)
    a_nom = jnp.array([-1.0, 1.0])
    obs = jnp.array([0.5, 0.5, 1.0, 1.0, 0.0])  # code: filters 0 and 1 active
    out = jax.jit(lambda o: sf(o, a_nom, jax.random.PRNGKey(0)))(obs)
    assert bool(out.intervened) and int(out.acting_filter) == 1
    np.testing.assert_allclose(out.action, [0.2, 0.2])
    np.testing.assert_allclose(out.q_nominal, -0.8)
    # a safe filter never acts: only filter 0 triggers here
    critics[1] = _single_critic(1, 0.5, [0.2, 0.2])
    out = F.single_filters(critics, direct)(obs, a_nom, jax.random.PRNGKey(0))
    assert int(out.acting_filter) == 0
    np.testing.assert_allclose(out.action, [0.1, 0.1])
    # no active filter: a_nom passes
    out = F.single_filters(critics, direct)(
        jnp.array([0.5, 0.5, 0.0, 0.0, 0.0]), a_nom, jax.random.PRNGKey(0)
    )
    assert not bool(out.intervened) and int(out.acting_filter) == F.NO_FILTER
    np.testing.assert_array_equal(out.action, a_nom)
    # gating applies to the composition too
    out = F.single_filters(critics, direct)(obs, a_nom, jax.random.PRNGKey(0), 0.0)
    assert not bool(out.intervened)


def test_single_filter_observation_replaces_code():
    obs = jnp.array([[1.0, 2.0, 1.0, 1.0, 0.0]])
    np.testing.assert_array_equal(
        F.single_filter_observation(obs, 2, 3), [[1.0, 2.0, 0.0, 0.0, 1.0]]
    )


def test_batch_matches_per_state(random_unsafe_batch):
    obs, a_nom, keys = random_unsafe_batch
    sf = F.general_filter(BALL, CONFIG)
    batch = jax.jit(sf.batch)(obs[:6], a_nom[:6], keys[:6])
    for i in range(6):
        one = filter_jit(BALL, obs[i], a_nom[i], keys[i], CONFIG)
        np.testing.assert_allclose(batch.action[i], one.action, atol=1e-6)
        assert bool(batch.intervened[i]) == bool(one.intervened)


def test_config_and_preset_errors():
    with pytest.raises(ValueError, match="epsilon must be > 0"):
        F.FilterConfig(epsilon=0.0)
    with pytest.raises(ValueError, match="accepted: \\['sampling', 'direct'\\]"):
        F.FilterConfig(selection="greedy")
    with pytest.raises(ValueError, match="unknown fallback 'argmax'; accepted: \\['actor_mean', 'best_q'\\]"):
        F.FilterConfig(fallback="argmax")
    with pytest.raises(ValueError, match="tasks with presets"):
        F.preset("no_such_task")
    assert F.preset("safe_grab", selection="direct").selection == "direct"
    assert F.preset("stack_blocks_3").n_actor_samples == 100  # paper Appendix: N = M = 100
    assert F.preset("safe_grab").n_actor_samples == 0  # perturbations only on the avoid tasks


def random_trained(spec, seed=0):
    """A real TrainedFilter with random weights of the shapes ``spec`` implies."""
    from mjx_hj.safety_filter import TrainedFilter
    from mjx_hj.trained import abstract_params

    leaves, tree = jax.tree_util.tree_flatten(abstract_params(spec))
    rng = np.random.default_rng(seed)
    params = jax.tree_util.tree_unflatten(
        tree, [jnp.asarray(rng.normal(0.0, 0.3, s.shape), s.dtype) for s in leaves]
    )
    return TrainedFilter(params["actor"], params["critic"], spec)


def test_adapters_for_trained_filters(tmp_path):
    from mjx_hj.safety_filter import load
    from mjx_hj.trained import FilterSpec

    spec = FilterSpec(
        obs_size=5,
        action_size=2,
        hidden_size=16,
        depth=2,
        task="toy",
        obs_mode="toy",
        kind="single",
        n_filters=2,
        vocabulary=("rock 0", "rock 1"),
    )
    random_trained(spec).save(tmp_path / "single")
    loaded = load(tmp_path / "single")
    assert F.from_trained(loaded).config == F.preset("toy")
    small = F.preset("toy", n_actor_samples=4, n_perturbations=4)
    sf = F.from_trained(loaded, small)
    assert sf.composition == "single" and len(sf.critics) == 2
    obs = jnp.array([-1.0, 0.3, 0.0, 1.0, 1.0])
    out = jax.jit(lambda f, o: f(o, jnp.zeros(2), jax.random.PRNGKey(0)))(sf, obs)
    q = [
        float(c.q(F.single_filter_observation(obs, k, 2), jnp.zeros(2)))
        for k, c in enumerate(sf.critics)
    ]
    np.testing.assert_allclose(out.q_nominal, min(q), rtol=1e-5)
    assert out.action.shape == (2,)
    general = F.from_trained(
        loaded.single(0).replace(spec=dataclasses.replace(loaded.single(0).spec, kind="general")),
        F.preset("toy", selection="direct"),
    )
    out = jax.jit(lambda f, o: f(o, jnp.zeros(2), jax.random.PRNGKey(0)))(general, obs)
    expect = general.critics[0].mean_action(obs) if bool(out.intervened) else jnp.zeros(2)
    np.testing.assert_allclose(out.action, expect, rtol=1e-6)


@pytest.mark.parametrize("selection", F.SELECTIONS)
def test_passthrough_entries_always_come_from_the_nominal(selection):
    """The gripper of the pose tasks: the filter steers the motion, never the pass-through entry."""
    obs = make_obs([0.0, 0.0, 0.6], 0.45)  # safe ball around (0, 0, 0.6), radius 0.45
    a_nom = jnp.array([0.9, 0.9, -0.7])  # far outside: unsafe
    config = dataclasses.replace(CONFIG, selection=selection, passthrough=(2,))
    out = filter_jit(BALL, obs, a_nom, jax.random.PRNGKey(0), config)
    assert bool(out.intervened)
    assert float(out.action[2]) == pytest.approx(-0.7)  # taken from a_nom ...
    if selection == "sampling":
        # ... and the candidates were judged with it: with a_nom's -0.7 in the last entry no
        # candidate can reach the ball (|-0.7 - 0.6| > 0.45), so the (passed-through) mean runs.
        np.testing.assert_allclose(out.action, [0.9, -0.9, -0.7])
    free = filter_jit(BALL, obs, a_nom, jax.random.PRNGKey(0), dataclasses.replace(config, passthrough=()))
    assert float(free.action[2]) != pytest.approx(-0.7)
    with pytest.raises(TypeError):
        F.FilterConfig(passthrough=("grip",))


def test_detour_candidates_turn_the_motion_plane_and_keep_the_rest():
    a_nom = jnp.array([0.0, 0.8, 0.3])
    got = np.asarray(F.detour_candidates(a_nom, (90.0, -90.0, 30.0), (0, 1)))
    np.testing.assert_allclose(got[0], [-0.8, 0.0, 0.3], atol=1e-6)  # +90: +y turns to -x
    np.testing.assert_allclose(got[1], [0.8, 0.0, 0.3], atol=1e-6)
    np.testing.assert_allclose(got[2], [-0.8 * np.sin(np.pi / 6), 0.8 * np.cos(np.pi / 6), 0.3], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(got[:, :2], axis=-1), 0.8, atol=1e-6)  # same speed
    corner = np.asarray(F.detour_candidates(jnp.array([1.0, 1.0, 0.0]), (45.0,), (0, 1)))
    np.testing.assert_allclose(corner[0], [0.0, 1.0, 0.0], atol=1e-6)  # clipped to [-1, 1]


def wall_q(obs, a):
    """A wall ahead in +y: Q = 0.1 (1 - a_y) - 0.05, safe only while a_y < 0.5 (any a_x)."""
    del obs
    return 0.1 * (1.0 - a[..., 1]) - 0.05


def test_detours_slide_along_a_wall_the_nominal_pushes_straight_at():
    """Head-on push at a wall: no Gaussian perturbation within sigma of a_nom is safe, so the
    paper's rule falls back (the deadlock); with detour angles the filter turns the motion by
    the smallest listed angle that is safe, at the nominal's speed."""
    wall = F.FunctionCritic(wall_q, lambda o: jnp.zeros(o.shape[:-1] + (A,)), grid_samples)
    obs, a_nom = make_obs([0.0, 0.0, 0.0], 0.1), jnp.array([0.0, 1.0, 0.0])
    paper = F.FilterConfig(epsilon=1e-3, n_actor_samples=0, n_perturbations=100, perturbation_std=0.05)
    out = filter_jit(wall, obs, a_nom, jax.random.PRNGKey(0), paper)
    assert bool(out.intervened) and bool(out.fallback)
    np.testing.assert_allclose(out.action, jnp.zeros(A))  # the actor mean here: no motion
    detours = dataclasses.replace(paper, detour_angles=(30.0, -30.0, 60.0, -60.0, 90.0, -90.0))
    out = filter_jit(wall, obs, a_nom, jax.random.PRNGKey(0), detours)
    assert bool(out.intervened) and not bool(out.fallback)
    assert float(wall_q(obs, out.action)) > 1e-3
    # 30 degrees leaves a_y = 0.87 (unsafe); 60 degrees a_y = 0.5 (Q = 0, not > eps); 90 is the first.
    np.testing.assert_allclose(np.abs(np.asarray(out.action)), [1.0, 0.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="detour angle"):
        F.FilterConfig(detour_angles=(270.0,))
    with pytest.raises(ValueError, match="detour_dims must be two distinct"):
        F.FilterConfig(detour_dims=(1, 1))
