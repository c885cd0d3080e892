"""ALTER's pairwise progress model: its inputs and range, the loss, pair sampling, training on
real frames, and saving it; then the n0-alter commands end to end on a small grasp corpus."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from episodes.dataset import open_dataset
from model.checkpoint import build_model
from model.config import preset
from model.preprocess import Preprocessor, PromptTokenizer
from tests.synthetic import write_synthetic_dataset
from training import alter
from training.progress import (
    ANCHOR_FRACTION,
    EVENT_FRACTION,
    EVENT_WEIGHT,
    MARGIN,
    Observations,
    PairwiseProgress,
    load_progress_model,
    progress_loss,
    sample_pairs,
    save_progress_model,
    score_pairs,
    train_progress_model,
)


def small_policy():
    cfg = preset("tiny")
    cfg.vision.image_size = 56
    cfg.tactile.encoder.image_size = 56
    cfg.action_horizon = 8
    return build_model(cfg, seed=0)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    root = write_synthetic_dataset(tmp_path_factory.mktemp("progress") / "ds", episodes=2, length=24,
                                   baseline_s=0.2)
    ds = open_dataset(root)
    policy = small_policy()
    pre = Preprocessor(policy.config, policy.deploy, PromptTokenizer.bundled_tiny(), {})
    return ds, policy, pre


def test_the_score_is_in_range_and_depends_on_both_observations(corpus):
    ds, policy, pre = corpus
    model = PairwiseProgress.from_policy(policy)
    assert policy.expert is not None and model.backbone.expert is None  # the policy is untouched
    obs = Observations([ds], pre, policy.config.cameras)
    a = score_pairs(model, obs, 0, 0, np.array([0, 5, 23]), np.array([23, 5, 0]))
    assert a.shape == (3,) and np.all(np.abs(a) <= 1.0)
    # Scored a frame at a time (nothing reused) the pairs score the same as an episode at a time.
    one = [score_pairs(model, obs, 0, 0, np.array([x]), np.array([y]))[0]
           for x, y in ((0, 23), (5, 5), (23, 0))]
    np.testing.assert_allclose(a, one, atol=1e-6)
    with torch.no_grad():  # swapping the two observations changes the score (the slots differ)
        model.slot.normal_()
    b = score_pairs(model, obs, 0, 0, np.array([0, 23]), np.array([23, 0]))
    assert b[0] != pytest.approx(b[1])


def test_the_loss_is_squared_error_on_demonstrations_and_a_weighted_squared_hinge_on_events():
    a = torch.tensor([0.5, 0.1, -0.3, 0.01])
    target = torch.tensor([0.2, 0.0, 0.0, 0.0])
    is_event = torch.tensor([False, True, True, True])
    y = torch.tensor([0.0, 1.0, 1.0, 1.0])
    loss, terms = progress_loss(a, target, is_event, y)
    hinge = [max(0.0, MARGIN - 0.1) ** 2, max(0.0, MARGIN + 0.3) ** 2, max(0.0, MARGIN - 0.01) ** 2]
    expected = ((0.5 - 0.2) ** 2 + 0.1 * sum(hinge)) / 4
    assert float(loss) == pytest.approx(expected)
    assert terms["dense"] == pytest.approx(0.09) and terms["event"] == pytest.approx(np.mean(hinge))


def test_pairs_mix_events_at_their_rate_and_reverse_them_at_random():
    rng = np.random.default_rng(0)
    demos = [(0, 0, np.linspace(0, 1, 50))]
    events = [(0, 1, 10, 20, 1)]
    pairs = sample_pairs(rng, demos, events, 20_000)
    events_drawn = [p for p in pairs if p.is_event]
    assert len(events_drawn) / len(pairs) == pytest.approx(EVENT_FRACTION, abs=0.005)
    reversed_ = [p for p in events_drawn if (p.a, p.b, p.y) == (20, 10, -1)]
    assert len(reversed_) / len(events_drawn) == pytest.approx(0.5, abs=0.05)
    assert all((p.a, p.b, p.y) in ((10, 20, 1), (20, 10, -1)) for p in events_drawn)
    demo = [p for p in pairs if not p.is_event][:100]
    assert all(p.target == pytest.approx((p.a - p.b) / 49) for p in demo)


def test_anchored_pairs_put_the_episode_start_in_either_slot_at_their_rate():
    rng = np.random.default_rng(1)
    phi = np.linspace(0, 1, 300)
    pairs = sample_pairs(rng, [(0, 0, phi)], [], 20_000, event_fraction=0.0, anchor_fraction=0.4)
    at_start = [p for p in pairs if 0 in (p.a, p.b)]
    # Uniform frames meet the start in 2/300 of the pairs; anchoring adds the share asked for.
    assert len(at_start) / len(pairs) == pytest.approx(0.4 + 0.6 * 2 / 300, abs=0.015)
    assert sum(p.b == 0 for p in at_start) / len(at_start) == pytest.approx(0.5, abs=0.03)
    assert all(p.target == pytest.approx(phi[p.a] - phi[p.b]) for p in pairs)
    with pytest.raises(ValueError, match="anchor_fraction"):
        train_progress_model(None, None, [(0, 0, phi)], [], steps=1, anchor_fraction=1.5)


def test_the_command_line_defaults_are_the_models():
    assert (alter.EVENT_FRACTION, alter.MARGIN, alter.EVENT_WEIGHT, alter.ANCHOR_FRACTION) == (
        EVENT_FRACTION, MARGIN, EVENT_WEIGHT, ANCHOR_FRACTION)


def test_training_fits_progress_and_the_saved_model_scores_the_same(corpus, tmp_path):
    ds, policy, pre = corpus
    torch.manual_seed(0)
    model = PairwiseProgress.from_policy(policy)
    obs = Observations([ds], pre, policy.config.cameras)
    phi = np.linspace(0, 1, ds.episode(0).length)
    fixed = obs.batch(sample_pairs(np.random.default_rng(5), [(0, 0, phi)], [], 32))

    def error() -> float:
        with torch.no_grad():
            a = model(fixed["images_a"], fixed["masks_a"], fixed["images_b"], fixed["masks_b"],
                      fixed["tokens"], fixed["token_mask"])
        return float(((a - fixed["target"]) ** 2).mean())

    before = error()
    log = train_progress_model(model, obs, [(0, 0, phi)], [(0, 1, 3, 12, 1)], steps=80, batch_size=8,
                               lr=1e-3, progress=False)
    assert len(log) == 80 and all(np.isfinite(r["loss"]) for r in log)
    assert error() < 0.4 * before, (before, error())  # φ_a - φ_b is learned from the frames alone
    save_progress_model(model, tmp_path / "pm", {"steps": 80})
    loaded = load_progress_model(tmp_path / "pm")
    frames = np.arange(ds.episode(0).length)
    np.testing.assert_allclose(score_pairs(loaded, obs, 0, 0, frames, frames[::-1]),
                               score_pairs(model, obs, 0, 0, frames, frames[::-1]), atol=1e-6)
    assert json.loads((tmp_path / "pm" / "progress.json").read_text()) == {"steps": 80}
    with pytest.raises(FileNotFoundError, match=r"no progress\.safetensors"):
        load_progress_model(tmp_path)


@pytest.mark.slow
def test_the_alter_commands_run_end_to_end_on_grasp_demonstrations(tmp_path):
    from episodes.check import check_dataset
    from episodes.labels import read_labels
    from tasks.grasp import GraspConfig
    from tasks.make_dataset import write_dataset
    from training.alter import main

    demos = tmp_path / "demos"
    write_dataset(demos, seeds=[0, 1], config=GraspConfig(episode_ticks=170), progress=False)
    ann, pm = tmp_path / "ann.json", tmp_path / "pm"
    assert main(["annotate", str(demos), "--template", "tasks/grasp/stages.json", "--out", str(ann),
                 "--no-progress"]) == 0
    annotations = json.loads(ann.read_text())
    assert annotations["template"][0] == "baseline" and sum(annotations["weights"]) == pytest.approx(1.0)
    assert len(next(iter(annotations["datasets"].values()))) == 2 and annotations["failed"] == {}
    assert main(["train-progress", "--annotations", str(ann), "--events", str(demos), "--init",
                 "model/assets/grasp-tiny", "--out", str(pm), "--steps", "3", "--batch-size", "4",
                 "--no-progress"]) == 0
    assert main(["label", str(demos), "--progress-model", str(pm), "--annotations", str(ann),
                 "--no-progress"]) == 0
    labels, meta = read_labels(demos)
    assert len(labels) == 2 * 170 and meta["rho"] == 0.3 and meta["stages"] == annotations["template"]
    assert not [v for v in check_dataset(demos) if v.code == "labels_invalid"]
    # The chi0-style baseline: equal stage shares, no event pairs, and its labels' stages alike.
    chi0 = tmp_path / "chi0"
    assert main(["train-progress", "--annotations", str(ann), "--events", str(demos), "--init",
                 "model/assets/grasp-tiny", "--out", str(chi0), "--steps", "2", "--batch-size", "4",
                 "--targets", "chi0", "--no-progress"]) == 0
    info = json.loads((chi0 / "progress.json").read_text())
    assert info["targets"] == "chi0" and info["event_pairs"] == 0
    assert main(["label", str(demos), "--progress-model", str(chi0), "--annotations", str(ann),
                 "--no-progress"]) == 0
    assert read_labels(demos)[1]["weights"] == pytest.approx([1 / 7] * 7)
    png = tmp_path / "progress.png"
    assert main(["plot", str(demos), "--episodes", "0,1", "--progress-model", str(pm), "--annotations",
                 str(ann), "--out", str(png), "--rerun", f"save:{tmp_path / 'rrd'}", "--no-progress"]) == 0
    assert png.stat().st_size > 1000 and list((tmp_path / "rrd").glob("*.rrd"))


def test_the_chi0_baseline_gives_every_stage_an_equal_share():
    from training.alter import stage_weights_for

    annotations = {"weights": [0.1, 0.2, 0.7]}
    assert stage_weights_for(annotations, "alter").tolist() == [0.1, 0.2, 0.7]
    assert stage_weights_for(annotations, "chi0") == pytest.approx([1 / 3] * 3)
