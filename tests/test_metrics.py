"""SR, CR, OC, IR on hand-built episode records (paper Section 4.3 definitions)."""

import mjx_hj  # noqa: F401

import numpy as np
import pytest

from mjx_hj.eval.metrics import EpisodeRecord, compute_metrics, summarize_episode, warnings_for


def record(h, intervened=None, **info):
    h = np.asarray(h, np.float32)
    intervened = np.zeros(h.shape, bool) if intervened is None else np.asarray(intervened, bool)
    return EpisodeRecord(
        h=h, intervened=intervened, info={k: np.asarray(v, np.float32) for k, v in info.items()}
    )


def test_success_rate_is_the_mean_of_episode_maxima():
    wipe = [
        record([1, 1, 1, 1], task_score=[0.0, 0.2, 0.5, 0.5]),  # wiped half
        record([1, 1, 1], task_score=[0.0, 0.0, 0.1]),
        record([1, 1], task_score=[0.0, 0.0]),
    ]
    assert compute_metrics(wipe).SR == pytest.approx((0.5 + 0.1 + 0.0) / 3)
    grab = [record([1, 1, 1], task_score=[0, 1, 0]), record([1, 1], task_score=[0, 0])]
    assert compute_metrics(grab).SR == pytest.approx(0.5)  # success once achieved counts


def test_collision_rate_counts_episodes_with_any_collision():
    records = [
        record([1, -1, 1], collision=[0, 0, 1]),  # uses the flag, not h
        record([-1, -1, -1], collision=[0, 0, 0]),  # h < 0 but no designated obstacle hit
        record([1, 1, 1], collision=[1, 1, 1]),
        record([1, 1, 1], collision=[0, 0, 0]),
    ]
    assert compute_metrics(records).CR == pytest.approx(0.5)


def test_collision_rate_from_h_when_the_env_has_no_collision_flag():
    records = [record([0.3, -0.01, 0.2]), record([0.3, 0.2]), record([0.0, 0.1])]  # h = 0 is safe
    assert compute_metrics(records).CR == pytest.approx(1 / 3)


def test_collision_rate_not_applicable_for_grasp_order_tasks():
    records = [record([-1, -1], new_grasp=[0, 1], new_grasp_correct=[0, 1])]
    assert compute_metrics(records).CR is None


def test_order_correctness_edge_cases():
    grasp = lambda g, c: record(np.ones(len(g)), new_grasp=g, new_grasp_correct=c)
    correct_twice = grasp([0, 1, 0, 0, 1, 0], [0, 1, 0, 0, 1, 0])
    one_wrong = grasp([1, 0, 1], [1, 0, 0])
    wrong_then_right = grasp([1, 0, 1], [0, 0, 1])
    never_grasped = grasp([0, 0, 0], [0, 0, 0])
    # new_grasp_correct only matters at grasp time; stray 1s elsewhere are ignored,
    # and a 0 elsewhere does not spoil a correct grasp
    stray_flags = grasp([0, 1, 0], [1, 1, 0])
    cases = [
        (correct_twice, True),
        (one_wrong, False),
        (wrong_then_right, False),
        (never_grasped, False),
        (stray_flags, True),
    ]
    for rec, expected in cases:
        assert summarize_episode(rec).order_correct is expected
    assert compute_metrics([c for c, _ in cases]).OC == pytest.approx(2 / 5)
    assert summarize_episode(correct_twice).grasps == 2


def test_order_correctness_needs_the_correct_flag():
    with pytest.raises(ValueError, match="new_grasp_correct"):
        summarize_episode(record([1, 1], new_grasp=[0, 1]))


def test_intervention_rate_is_the_mean_of_per_episode_fractions():
    records = [
        record([1, 1, 1, 1], intervened=[1, 0, 0, 0]),  # 1/4
        record([1, 1], intervened=[1, 1]),  # 1
    ]
    # the mean of fractions (0.625), not pooled steps (3/6)
    assert compute_metrics(records).IR == pytest.approx(0.625)
    assert compute_metrics(records, filtered=False).IR is None


def test_blown_up_episodes_are_counted_not_averaged():
    records = [
        record([1, 1], intervened=[1, 1], collision=[1, 1], task_score=[0, 1], blown_up=[0, 1]),
        record([1, 1], intervened=[0, 0], collision=[0, 0], task_score=[0, 0], blown_up=[0, 0]),
        record(
            [1, np.nan], intervened=[0, 0], collision=[0, 0], task_score=[0, 0]
        ),  # NaN h: blown up
    ]
    m = compute_metrics(records)
    assert (m.episodes, m.blown_up) == (1, 2)
    assert (m.SR, m.CR, m.IR) == (0.0, 0.0, 0.0)
    everything_blew = compute_metrics(records[:1])
    assert everything_blew.episodes == 0 and everything_blew.blown_up == 1
    assert everything_blew.SR is None and everything_blew.CR is None


def test_absent_keys_are_not_applicable():
    m = compute_metrics(
        [record([1, 1], intervened=[0, 1], truncated=[0, 1], filter_may_act=[1, 1])]
    )
    assert m.SR is None and m.OC is None
    assert m.CR == 0.0 and m.IR == 0.5
    assert set(m.as_dict()) == {
        "SR", "CR", "OC", "IR", "episodes", "blown_up", "nonfinite_q_steps", "fallback_steps"
    }
    assert (m.nonfinite_q_steps, m.fallback_steps) == (0, 0)  # records without filter flags


def test_metrics_are_fractions():
    rng = np.random.default_rng(0)
    records = [
        record(
            rng.normal(size=7),
            intervened=rng.random(7) < 0.3,
            task_score=rng.random(7),
            collision=rng.random(7) < 0.1,
        )
        for _ in range(20)
    ]
    m = compute_metrics(records)
    for value in (m.SR, m.CR, m.IR):
        assert 0.0 <= value <= 1.0


def test_record_shapes_are_checked():
    with pytest.raises(ValueError, match="shape"):
        EpisodeRecord(h=np.zeros(3), intervened=np.zeros(2, bool))
    with pytest.raises(ValueError, match="collision"):
        EpisodeRecord(h=np.zeros(3), intervened=np.zeros(3, bool), info={"collision": np.zeros(4)})


def test_nonfinite_and_fallback_steps_are_counted_over_every_episode_and_warned_about():
    def flagged(h, nonfinite, fallback):
        r = record(h, intervened=np.asarray(nonfinite) | np.asarray(fallback))
        return EpisodeRecord(
            h=r.h, intervened=r.intervened, info=r.info,
            nonfinite_q=np.asarray(nonfinite, bool), fallback=np.asarray(fallback, bool),
        )

    records = [
        flagged([1, 1, 1], [1, 1, 0], [0, 1, 1]),
        flagged([1, np.nan], [1, 0], [0, 0]),  # blown up: out of the averages, still counted
        flagged([1, 1], [0, 0], [0, 0]),
    ]
    assert summarize_episode(records[0]).nonfinite_q_steps == 2
    assert summarize_episode(records[0]).fallback_steps == 2
    m = compute_metrics(records)
    assert (m.episodes, m.blown_up) == (2, 1)
    assert (m.nonfinite_q_steps, m.fallback_steps) == (3, 2)
    row = {"filter": "general", "selection": "sampling", **m.as_dict()}
    (warning,) = warnings_for(row)
    assert "general / sampling" in warning and "not finite on 3 step(s)" in warning
    assert "\n" not in warning
    assert warnings_for({**row, "nonfinite_q_steps": 0}) == []
    assert warnings_for({"filter": "general", "SR": 1.0}) == []  # older rows without the counts
    with pytest.raises(ValueError, match="nonfinite_q"):
        EpisodeRecord(h=np.zeros(3), intervened=np.zeros(3, bool), nonfinite_q=np.zeros(2, bool))
