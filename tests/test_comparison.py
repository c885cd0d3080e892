"""The fair comparison's statistics and driver (benchmarks/alter_comparison.py): Wilson intervals,
the one-sided Fisher exact test, the commands every variant runs and the table read back from
real `tasks.evaluate` reports."""

from __future__ import annotations

import argparse
import importlib.util
import json
import sys
from fractions import Fraction
from math import comb
from pathlib import Path

import pytest

from tasks.evaluate import evaluate
from tasks.grasp import GraspConfig
from tasks.grasp.evaluation import fisher_greater, wilson_interval

ROOT = Path(__file__).resolve().parent.parent


def load_driver():
    if "alter_comparison" not in sys.modules:  # registered first: its dataclasses look themselves up
        path = ROOT / "benchmarks" / "alter_comparison.py"
        spec = importlib.util.spec_from_file_location("alter_comparison", path)
        sys.modules["alter_comparison"] = module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    return sys.modules["alter_comparison"]


def test_wilson_interval_matches_the_closed_form_and_stays_in_bounds():
    lo, hi = wilson_interval(14, 50)
    assert lo == pytest.approx(0.17474, abs=1e-4) and hi == pytest.approx(0.41665, abs=1e-4)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == pytest.approx(1.0)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for k in range(0, 101, 7):  # the observed rate always lies inside
        lo, hi = wilson_interval(k, 100)
        assert lo <= k / 100 <= hi
    with pytest.raises(ValueError, match=r"successes: expected 0\.\.10, got 11"):
        wilson_interval(11, 10)


def test_fisher_greater_is_the_hypergeometric_tail():
    # Fisher's tea tasting: 3 of 4 cups right against 1 of 4: P = (16 + 1) / 70
    assert fisher_greater(3, 4, 1, 4) == pytest.approx(17 / 70)
    # by the definition, term by term, for a table with unequal arms
    a, n, b, m = 9, 30, 4, 25
    k = a + b
    tail = sum(Fraction(comb(n, x) * comb(m, k - x), comb(n + m, k)) for x in range(a, min(k, n) + 1))
    assert fisher_greater(a, n, b, m) == pytest.approx(float(tail))
    assert fisher_greater(0, 10, 0, 10) == 1.0  # no evidence either way
    assert fisher_greater(5, 10, 5, 10) > 0.5
    assert fisher_greater(14, 50, 4, 50) == pytest.approx(0.0087, abs=2e-4)
    assert fisher_greater(4, 50, 14, 50) > 0.99
    with pytest.raises(ValueError, match="b_successes"):
        fisher_greater(1, 2, 3, 2)


def test_every_variant_trains_from_its_starting_point_with_the_shared_budget(tmp_path):
    driver = load_driver()
    args = argparse.Namespace(
        corpus=tmp_path / "corpus", chi0_corpus=tmp_path / "corpus-chi0", foundation=tmp_path / "fair",
        steps=1234, cache_dir=tmp_path / "cache", out=tmp_path / "out")
    commands = {name: driver.train_command(name, variant, 7, args, tmp_path / name)
                for name, variant in driver.VARIANTS.items()}

    def value(cmd, flag):
        return cmd[cmd.index(flag) + 1]

    for name, cmd in commands.items():
        variant = driver.VARIANTS[name]
        assert value(cmd, "--steps") == "1234" and value(cmd, "--norm-stats") == "init"
        assert value(cmd, "--stage") == "3" and value(cmd, "--seed") == "7"
        assert value(cmd, "--init") == str(tmp_path / "fair" / ("s2" if name.startswith("n0") else "base"))
        assert ("--tactile" in cmd) == name.startswith("pi05")
        assert ("--advantage" in cmd) == (variant.labels is not None)
        data = [cmd[i + 1] for i, c in enumerate(cmd) if c == "--data"]
        corpus = tmp_path / ("corpus-chi0" if name == "n0-chi0" else "corpus")
        assert data[:2] == [str(corpus / "demos" / "train"), str(corpus / "demos-b" / "train")]
        targets, frames = value(cmd, "--target").split(","), value(cmd, "--frames").split(",")
        assert len(targets) == len(frames) == len(data)
        for d, t, f in zip(data, targets, frames, strict=True):
            policy_run = Path(d).parent.name in ("rollouts", "hil")
            assert (t, f) == (("executed", "chunk-starts") if policy_run else ("recorded", "all"))
    assert len([c for c in commands["n0-sft"] if c == "--data"]) == 2
    assert len([c for c in commands["n0-alter"] if c == "--data"]) == 5


def test_trained_reads_the_last_logged_step(tmp_path):
    driver = load_driver()
    assert not driver.trained(tmp_path, 10)
    (tmp_path / "model.safetensors").write_bytes(b"x")
    (tmp_path / "train_log.jsonl").write_text(json.dumps({"step": 5}) + "\n")
    assert not driver.trained(tmp_path, 10)
    (tmp_path / "train_log.jsonl").write_text("".join(json.dumps({"step": s}) + "\n" for s in (5, 10)))
    assert driver.trained(tmp_path, 10)


def test_the_table_pools_seeds_and_tests_each_ordering_on_real_reports(tmp_path, capsys):
    driver = load_driver()
    config = GraspConfig(end_at_completion=True)
    report = evaluate([], 4, 1000, progress=False, config=config)
    expert, vision = report["policies"]["scripted expert"], report["policies"]["vision-only baseline"]
    # stand-ins for two trained variants: the expert's and the vision-only baseline's scenes, as a
    # checkpoint's result sits in a tasks.evaluate report
    for name, result in (("n0-alter", expert), ("n0-sft", vision)):
        for seed in (0, 1):
            run = tmp_path / f"{name}-s{seed}"
            run.mkdir()
            (run / "eval.json").write_text(json.dumps(
                {**report, "policies": {**report["policies"], str(run): result}}, default=str))
    # the tag-trained variant's weights served with the negative tag: the vision-only scenes
    for seed in (0, 1):
        run = tmp_path / f"n0-alter-s{seed}"
        (run / "eval-negative.json").write_text(json.dumps(
            {**report, "advantage_tag": "negative", "policies": {**report["policies"], str(run): vision}},
            default=str))
    args = argparse.Namespace(
        out=tmp_path, variants=["n0-alter", "n0-sft"], seeds=[0, 1], reference=[], steps=10,
        episodes=4, eval_seed=1000, served_tags=["negative"])
    negative = tmp_path / "n0-alter-s0" / "eval-negative.json"
    assert driver.served_report(tmp_path / "n0-alter-s0", "negative") == negative
    assert driver.evaluated(negative, args, "negative")
    assert not driver.evaluated(negative, args)  # not the checkpoint's own tag
    assert not driver.evaluated(tmp_path / "n0-alter-s0" / "eval.json", args, "negative")
    cmd = driver.eval_command(tmp_path / "n0-alter-s0", tmp_path / "r.json", args, "negative")
    assert cmd[cmd.index("--advantage-tag") + 1] == "negative"
    report_path = tmp_path / "n0-sft-s0" / "eval.json"
    assert driver.evaluated(report_path, args)  # these scenes: not evaluated again
    assert not driver.evaluated(report_path, argparse.Namespace(eval_seed=1000, episodes=5))
    assert not driver.evaluated(report_path, argparse.Namespace(eval_seed=2000, episodes=4))
    assert not driver.evaluated(tmp_path / "missing.json", args)
    cut = tmp_path / "interrupted.json"
    cut.write_text(json.dumps({**report, "interrupted": True}, default=str))
    assert not driver.evaluated(cut, args)
    table = driver.table(args)
    rows = table["rows"]
    assert rows["n0-alter"]["successes"] == 2 * expert["successes"] and rows["n0-alter"]["episodes"] == 8
    assert rows["n0-sft"]["successes"] == 2 * vision["successes"]
    assert rows["vision-only baseline"]["episodes"] == 4
    lost = sum(not o["success"] for o in vision["episodes"])
    assert sum(rows["n0-sft"]["seeds"][0]["failures"].values()) == lost
    (test,) = [t for t in table["tests"] if (t["better"], t["worse"]) == ("n0-alter", "n0-sft")]
    assert test["p_one_sided"] == pytest.approx(fisher_greater(
        rows["n0-alter"]["successes"], 8, rows["n0-sft"]["successes"], 8))
    assert test["p_reverse"] == pytest.approx(fisher_greater(
        rows["n0-sft"]["successes"], 8, rows["n0-alter"]["successes"], 8))
    assert table["best"] == max(("n0-alter", "n0-sft"), key=lambda n: rows[n]["rate"])
    assert rows["n0-alter, served negative"]["successes"] == 2 * vision["successes"]
    assert "n0-sft, served negative" not in rows  # a variant trained without tags is served as it is
    (tags,) = [t for t in table["tests"] if t["worse"] == "n0-alter, served negative"]
    assert tags["better"] == "n0-alter" and tags["p_one_sided"] == test["p_one_sided"]
    driver.print_table(table)
    out = capsys.readouterr().out
    assert f"| n0-alter | {expert['successes']}/4, {expert['successes']}/4 |" in out
    assert "| n0-alter > n0-sft |" in out


def load_confound():
    path = ROOT / "benchmarks" / "alter_label_confound.py"
    spec = importlib.util.spec_from_file_location("alter_label_confound", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_the_label_confound_check_reads_real_episodes_notes_and_actions(tmp_path, capsys):
    """Three real grasp-task demonstrations, labelled so that the hold frames of wider balls are
    positive: the check finds the share following width_m, by tercile too."""
    import numpy as np

    from episodes.dataset import open_dataset
    from episodes.labels import write_labels
    from tasks.make_dataset import write_dataset

    root = tmp_path / "demos"
    write_dataset(root, seeds=[0, 1, 2], config=GraspConfig(end_at_completion=True), progress=False)
    ds = open_dataset(root)
    widths = {e: json.loads(ds.episode_meta(e)["notes"])["width_m"] for e in ds.episodes}
    rank = {e: r for r, e in enumerate(sorted(widths, key=widths.get))}
    rows = {k: [] for k in ("episode_index", "frame_index", "advantage", "progress", "local_change", "stage")}
    for e in ds.episodes:
        n = ds.episode(e).length
        stage = np.where(np.arange(n) < n // 2, 0, 1).astype(np.int16)  # "reach", then "hold"
        # hold: the widest ball's frames all positive, the middle one's every other, the narrowest none
        positive = (stage == 1) & (np.arange(n) % 2 < rank[e])
        rows["episode_index"].append(np.full(n, e))
        rows["frame_index"].append(np.arange(n))
        rows["advantage"].append(positive)
        rows["progress"].append(np.linspace(0, 1, n, dtype=np.float32))
        rows["local_change"].append(np.zeros(n, np.float32))
        rows["stage"].append(stage)
    write_labels(root, {k: np.concatenate(v) for k, v in rows.items()},
                 {"stages": ["reach", "hold"], "rho": 0.3})
    confound = load_confound()
    shares = confound.episode_shares(root, "width_m", ["hold"])
    assert np.allclose(sorted(shares["in_stages"]), [0.0, 0.5, 1.0], atol=0.01)
    s = confound.summary(shares)
    assert s["episodes"] == 3 and s["r_in_stages"] > 0.95
    assert [t["in_stages"] for t in s["terciles"]] == sorted(t["in_stages"] for t in s["terciles"])
    gripper = confound.episode_shares(root, "action[9].max", ["hold"])["value"]
    assert np.allclose(gripper, [np.asarray(ds.episode(e).actions)[:, 9].max() for e in ds.episodes])
    with pytest.raises(ValueError, match="notes hold no number 'colour'"):
        confound.episode_shares(root, "colour", ["hold"])
    with pytest.raises(ValueError, match=r"--stages: \['lift'\] are not stages"):
        confound.episode_shares(root, "width_m", ["lift"])
    assert confound.main([str(root), "--stages", "hold"]) == 0
    assert "3 episodes; r(width_m, positive share)" in capsys.readouterr().out
