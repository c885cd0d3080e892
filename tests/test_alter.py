"""ALTER, stage by stage on small data: the template, signal-grounded annotation, duration-calibrated
progress, event pairs, the labelling rule and the label sidecar n0-check validates."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from training.advantage import (
    EpisodeScores,
    labels,
    local_change,
    median_filter,
    recovery_offset,
    score_episode,
    stages_from_progress,
    thresholds,
    write_advantage_labels,
)
from training.stages import (
    EpisodeSignals,
    StageInterval,
    TaskTemplate,
    annotate,
    event_pairs,
    progress,
    stage_of,
    stage_weights,
)

GRASP_TEMPLATE = "tasks/grasp/stages.json"


def test_the_grasp_template_loads_and_bad_templates_say_why():
    template = TaskTemplate.load(GRASP_TEMPLATE)
    assert template.names == ["baseline", "approach", "descend", "close", "squeeze", "lift", "hold"]
    assert template.stages[-1].ends_at is None and template.stages[-1].complete_after_s == 1.0
    for bad, says in [({"stages": []}, "at least one stage"),
                      ({"stages": [{"name": "a", "ends_at": "wave"}, {"name": "b"}]}, "ends_at 'wave'"),
                      ({"stages": [{"name": "a", "ends_at": "motion_onset"}, {"name": "a"}]}, "repeat"),
                      ({"stages": [{"name": "a", "ends_at": "motion_onset"}]}, "runs to the end"),
                      ({"stages": [{"name": "a", "ends_at": "motion_onset", "complete_after_s": 1},
                                   {"name": "b"}]}, "on the last stage only"),
                      ({"stages": [{"name": "a", "complete_after_s": -1}]}, "positive number")]:
        with pytest.raises(ValueError, match=says):
            TaskTemplate.from_dict(bad)


def test_progress_is_calibrated_by_mean_stage_durations():
    # Two demonstrations: stage durations (10, 30, 60) and (30, 30, 40): means 20, 30, 50.
    a = [StageInterval(0, 0, 10), StageInterval(1, 10, 40), StageInterval(2, 40, 100)]
    b = [StageInterval(0, 0, 30), StageInterval(1, 30, 60), StageInterval(2, 60, 100)]
    w = stage_weights([a, b], 3)
    np.testing.assert_allclose(w, [0.2, 0.3, 0.5])
    phi = progress(a, w, 100)
    assert phi[0] == 0.0 and phi[10] == pytest.approx(0.2) and phi[40] == pytest.approx(0.5)
    assert phi[5] == pytest.approx(0.1) and phi[25] == pytest.approx(0.2 + 0.3 * 15 / 30)
    assert phi[99] == pytest.approx(0.5 + 0.5 * 59 / 60) and np.all(np.diff(phi) > 0)
    np.testing.assert_array_equal(stage_of([0.0, 0.19, 0.2, 0.49, 0.5, 1.0], w), [0, 0, 1, 1, 2, 2])
    with pytest.raises(ValueError, match="in order"):
        stage_weights([[StageInterval(1, 0, 5), StageInterval(0, 5, 9), StageInterval(2, 9, 10)]], 3)


def _signals(length=120, fps=30.0) -> EpisodeSignals:
    """Still 0-19, move sideways 20-39, still 40-49, descend 50-69, close 70-79 (contact at 75),
    squeeze to 90, lift 90-110, hold still from 110."""
    pos = np.zeros((length, 3))
    pos[:, 2] = 0.2
    for t in range(length):
        if 20 <= t < 40:
            pos[t:, 0] = 0.002 * (t - 19)
        if 50 <= t < 70:
            pos[t:, 2] = 0.2 - 0.003 * (t - 49)
        if 90 <= t < 110:
            pos[t:, 2] = pos[89, 2] + 0.003 * (t - 89)
    gripper = np.zeros(length)
    gripper[70:80] = np.linspace(0.05, 0.5, 10)
    gripper[80:] = 0.5
    contact = np.zeros(length, bool)
    contact[75:] = True
    return EpisodeSignals(pos, gripper, contact, np.zeros(length, bool), fps)


def test_annotation_maps_signal_transitions_to_the_template_in_order():
    template = TaskTemplate.load(GRASP_TEMPLATE)
    intervals = annotate(_signals(), template)
    assert [iv.stage for iv in intervals] == list(range(7))
    bounds = [(iv.start, iv.end) for iv in intervals]
    assert bounds[0][0] == 0 and bounds[-1][1] == 120  # the hold would complete at ~140: past the end
    assert all(a[1] == b[0] for a, b in itertools.pairwise(bounds))  # contiguous
    starts = [iv.start for iv in intervals]
    # motion onset ~20, stop ~40, closing at 70, contact at 75, lift ~90, stop ~110 (smoothing: +-2)
    for got, want in zip(starts[1:], [20, 40, 70, 75, 90, 110], strict=True):
        assert abs(got - want) <= 2, (starts, want)


def test_progress_ends_at_the_tasks_completion():
    """The hold completes a second after it starts: the intervals end there and every later frame
    has φ = 1 (a still hold is not a clock)."""
    template = TaskTemplate.load(GRASP_TEMPLATE)
    intervals = annotate(_signals(length=200), template)
    hold = intervals[-1]
    assert hold.end - hold.start == 30 and hold.end < 200
    w = stage_weights([intervals], 7)
    phi = progress(intervals, w, 200)
    assert phi[hold.end - 1] < 1.0 and np.all(phi[hold.end:] == pytest.approx(1.0))
    assert np.all(np.diff(phi[:hold.end]) > 0)


def test_annotation_refuses_a_demonstration_without_the_transitions():
    signals = _signals()
    signals.contact[:] = False  # never touched: no contact onset, no lift onset
    with pytest.raises(ValueError, match=r"stage 3 \(close\): no contact_onset"):
        annotate(signals, TaskTemplate.load(GRASP_TEMPLATE))


def test_a_crush_ranks_the_frame_before_it_above_the_frames_after_it():
    signals = _signals()
    signals.crushes = (85,)
    crush = [p for p in event_pairs(signals) if p.kind == "crush"]
    assert [(p.a, p.b, p.y) for p in crush] == [(82, 88, 1), (82, 119, 1)]


def test_event_pairs_rank_before_a_drop_and_the_end_of_a_correction_higher():
    signals = _signals()
    signals.contact[100:] = False  # contact lost at 100 while the gripper is still closed: a drop
    signals.intervention[30:45] = True  # a correction
    pairs = event_pairs(signals)
    drop = [p for p in pairs if p.kind == "drop"]
    fix = [p for p in pairs if p.kind == "correction"]
    # Contact never comes back: the frame before the drop also ranks above the episode's end.
    assert [(p.a, p.b, p.y) for p in drop] == [(97, 103, 1), (97, 119, 1)]
    regrasped = _signals()
    regrasped.contact[100:110] = False  # lost at 100, back at 110
    assert [(p.a, p.b) for p in event_pairs(regrasped) if p.kind == "drop"] == [(97, 103)]
    assert len(fix) == 1 and 30 <= fix[0].b < fix[0].a < 45 and fix[0].y == 1
    # The same loss of contact with a planned release (gripper opening) is no drop.
    released = _signals()
    released.contact[100:] = False
    released.gripper[99:] = np.linspace(0.5, 0.0, 21)
    assert [p for p in event_pairs(released) if p.kind == "drop"] == []


def test_stages_from_predicted_progress_never_move_back():
    w = np.array([0.25, 0.25, 0.5])
    phi_hat = np.linspace(0, 1, 60)
    phi_hat[20] = 0.9  # a one-frame spike: the median filter removes it
    phi_hat[40:43] = 0.1  # a dip: the stage stays where it was
    stages = stages_from_progress(phi_hat, w)
    assert np.all(np.diff(stages) >= 0)
    assert stages[19] == stages[21] == 1 and stages[41] == stages[39]
    np.testing.assert_array_equal(median_filter([0, 0, 9, 0, 0]), [0, 0, 0, 0, 0])


def test_local_change_normalizes_short_horizons_and_is_zero_at_the_end():
    # A(x_a, x_b) = (a - b) / 100: progress linear in the frame index.
    r = local_change(lambda a, b: (np.asarray(a) - np.asarray(b)) / 100.0, length=80, horizon=50)
    np.testing.assert_allclose(r[:29], 0.5)  # a full horizon ahead
    np.testing.assert_allclose(r[30:79], 0.5)  # fewer frames left: scaled up to the full horizon
    assert r[79] == 0.0


def test_labels_keep_the_top_rho_within_each_stage():
    rng = np.random.default_rng(0)
    w = np.array([0.3, 0.3, 0.4])
    scores = []
    for e in range(20):
        phi = np.sort(rng.uniform(0, 1, 100))
        scores.append(EpisodeScores(e, phi, rng.standard_normal(100) + stage_of(phi, w), stage_of(phi, w)))
    q = thresholds(scores, 3, rho=0.3)
    stage = np.concatenate([s.stage for s in scores])
    positive = np.concatenate([labels(s, q) for s in scores])
    for k in range(3):
        assert positive[stage == k].mean() == pytest.approx(0.3, abs=0.01)
    with pytest.raises(ValueError, match="rho"):
        thresholds(scores, 3, rho=1.0)


def test_scoring_an_episode_uses_its_start_and_the_recovery_offset():
    w = np.array([0.5, 0.5])
    s = score_episode(3, 10, lambda a, b: (np.asarray(a) - np.asarray(b)) / 20.0, w, offset=0.4, horizon=4)
    np.testing.assert_allclose(s.progress, 0.4 + np.arange(10) / 20.0)
    np.testing.assert_array_equal(s.stage, [0] * 2 + [1] * 8)
    assert recovery_offset([0.3, 0.35, 0.4]) == pytest.approx(0.35)


def test_the_label_sidecar_is_written_read_and_checked(tmp_path):
    from episodes.labels import check_labels, read_labels

    (tmp_path / "meta").mkdir()
    w = np.array([0.5, 0.5])
    def linear(a, b):
        return (np.asarray(a) - np.asarray(b)) / 12.0

    scores = [score_episode(e, n, linear, w) for e, n in ((0, 12), (1, 8))]
    q = thresholds(scores, 2)
    write_advantage_labels(tmp_path, scores, q, {"rho": 0.3, "horizon": 50, "stages": ["a", "b"]})
    by_frame, meta = read_labels(tmp_path)
    assert len(by_frame) == 20 and meta["stages"] == ["a", "b"] and len(meta["thresholds"]) == 2
    assert check_labels(tmp_path, {0: 12, 1: 8}) == []
    problems = check_labels(tmp_path, {0: 12, 1: 9, 2: 5})
    assert any("episode 1 has labels for 8 frames" in p for p in problems)
    assert any("episode 2 has no labels" in p for p in problems)
    (tmp_path / "meta" / "n0_advantage.json").write_text(json.dumps({"stages": ["a"]}))
    assert any("stage indices outside 0..0" in p for p in check_labels(tmp_path, {0: 12, 1: 8}))


def test_auc_is_the_chance_a_success_scores_above_a_failure():
    from training.alter import auc

    assert auc([0.9, 0.8], [0.1, 0.2]) == 1.0 and auc([0.1], [0.9]) == 0.0
    assert auc([0.5, 0.9], [0.5, 0.1]) == pytest.approx((0.5 + 1 + 1 + 1) / 4)  # a tie counts half
    with pytest.raises(ValueError, match="both classes"):
        auc([], [0.1])


def test_the_auc_interval_holds_the_auc_and_narrows_with_more_episodes():
    from training.alter import auc, auc_interval

    rng = np.random.default_rng(3)
    few_won, few_lost = rng.normal(1.0, 1.0, 8), rng.normal(0.0, 1.0, 8)
    lo, hi = auc_interval(few_won, few_lost)
    assert lo <= auc(few_won, few_lost) <= hi and 0.0 <= lo < hi <= 1.0
    many_lo, many_hi = auc_interval(rng.normal(1.0, 1.0, 200), rng.normal(0.0, 1.0, 200))
    assert many_hi - many_lo < (hi - lo) / 2
    assert auc_interval([0.9, 0.8], [0.1, 0.2]) == (1.0, 1.0)  # separated in every resample


def test_the_label_check_refuses_labels_that_favour_failures_or_do_not_separate_outcomes():
    from training.alter import check_labels

    def row(category, success, positive, final, frames=100):
        return {"category": category, "success": success, "positive": positive, "frames": frames,
                "final_progress": final, "mean_local_change": final / 10}

    good = [row("demonstration", True, 40, 1.0), row("autonomous", True, 35, 0.95),
            row("hil", True, 30, 0.9), row("autonomous", False, 20, 0.5), row("hil", False, 25, 0.6)]
    result = check_labels(good, min_auc=0.7)
    assert result["passed"] and result["reasons"] == []
    assert result["auc_final_progress"] == 1.0 and result["positive_share"]["demonstration"] == 0.4
    assert result["auc_final_progress_95"] == (1.0, 1.0)
    assert result["positive_share"]["policy_failure"] == pytest.approx(0.225)
    # The shipped corpus's failure: demonstrations fewer positives than failing rollouts, and a final
    # progress that does not tell a crushed ball from a held one.
    bad = [row("demonstration", True, 23, 0.7), row("autonomous", True, 30, 0.6),
           row("autonomous", False, 31, 0.7), row("autonomous", False, 31, 0.6)]
    result = check_labels(bad, min_auc=0.7)
    assert not result["passed"] and len(result["reasons"]) == 2
    assert "fewer positives (0.23) than failing policy episodes (0.31)" in result["reasons"][1]
    assert "AUC 0.25 < 0.7" in result["reasons"][0]
    # With per-stage counts, each group's share per stage (None where a group has no frame there).
    staged = [{**r, "stage_frames": [60, 40, 0], "stage_positive": [r["positive"], 0, 0]} for r in good]
    by_stage = check_labels(staged, min_auc=0.7)["positive_share_by_stage"]
    assert by_stage["demonstration"] == [pytest.approx(40 / 60), 0.0, None]
    assert by_stage["policy_failure"] == [pytest.approx(45 / 120), 0.0, None]
    only_demos = check_labels([row("demonstration", True, 40, 1.0)], min_auc=0.7)
    assert not only_demos["passed"] and "both outcomes" in only_demos["reasons"][0]
