"""n0-replay against a real `n0-serve --preset tiny` on loopback, over real LeRobot files."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from episodes.dataset import open_dataset
from episodes.replay import chunk_noise, compare_chunk, replay
from kinematics.layout import pack
from kinematics.se3 import exp_so3, pose_matrix
from tests.conftest import REPO, start_server
from tests.rrd import read_rrd
from tests.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.slow  # real server processes or long episodes: not in the quick subset

H = 50  # the tiny preset's action horizon
LENGTH = 120  # -> chunks asked at frames 0, 50, 100


@pytest.fixture(scope="module")
def server():
    with start_server("--preset", "tiny") as proc:
        yield proc


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("replay") / "synthetic"
    return write_synthetic_dataset(root, episodes=2, length=LENGTH)


def test_compare_chunk_measures_position_rotation_and_gripper():
    base = pose_matrix(np.array([0.4, 0.0, 0.3]), np.eye(3))
    moved = pose_matrix(np.array([0.4, 0.003, 0.3]), exp_so3(np.array([0.0, 0.0, np.radians(2.0)])))
    logged = np.stack([pack([base], [0.2])] * 4)
    predicted = np.stack([pack([moved], [0.5])] * 4)
    errors = compare_chunk(predicted, logged[:3], num_arms=1, frame=0)
    assert errors.steps == 3
    np.testing.assert_allclose(errors.pos_err_mm, 3.0, atol=1e-9)
    np.testing.assert_allclose(errors.rot_err_deg, 2.0, atol=1e-9)
    np.testing.assert_allclose(errors.gripper_err, 0.3, atol=1e-9)


def test_replay_follows_the_full_chunk_contract(server, dataset):
    report = replay(dataset, server.address, progress=False)
    assert report["errors"] == []
    assert report["action_horizon"] == H
    assert [e["episode"] for e in report["episodes"]] == [0, 1]
    for episode in report["episodes"]:
        assert episode["frames"] == LENGTH
        assert episode["chunks"] == 3  # frames 0, 50, 100
        # 50 + 50 + 20 logged steps compared, one arm
        assert episode["pos_err_mm"]["count"] == LENGTH
        assert np.isfinite(episode["pos_err_mm"]["median"]) and episode["pos_err_mm"]["median"] > 0
        assert episode["latency_ms"]["roundtrip_ms"]["count"] == 3
    assert report["frames_per_s"] > 0


def test_seeded_replay_matches_an_independent_computation(server, dataset):
    """Episode 0's per-chunk errors, re-derived from raw predicts with the same noise."""
    from client.n0_client import N0Client
    from kinematics.relative import to_absolute

    report = replay(dataset, server.address, episodes=[0], seed=7, progress=False)
    per_chunk = report["episodes"][0]["per_chunk"]
    assert [c["frame"] for c in per_chunk] == [0, 50, 100]

    episode = open_dataset(dataset).episode(0)
    with N0Client(server.address, session="independent") as client:
        client.reset(prompt=episode.task)
        for chunk in per_chunk:
            frame = episode.frame(chunk["frame"])
            result = client.predict(frame["cameras"], frame["tactile"], frame["state"], prompt=episode.task,
                                    noise=chunk_noise(7, 0, chunk["frame"], H))
            predicted = to_absolute(result.actions, frame["state"].astype(np.float64), "world_delta")
            logged = episode.actions[chunk["frame"]:chunk["frame"] + H]
            err = np.linalg.norm(predicted[:len(logged), :3] - logged[:, :3], axis=1) * 1e3
            assert chunk["steps"] == len(logged)
            np.testing.assert_allclose(chunk["pos_err_mm"], err.mean(), rtol=1e-4)


def test_joint_space_replay_reports_joint_errors(dataset):
    """Against a joint-space checkpoint (6 joint deltas + a gripper, element-wise) the replay compares
    joint targets, not poses: joint errors in degrees over the mask's delta dims, gripper errors over
    its absolute dims, each chunk re-derived here from a raw predict with the same noise."""
    from client.n0_client import N0Client
    from kinematics.relative import to_absolute

    with start_server("--preset", "tiny", "--action-space", "joint",
                      "--action-convention", "elementwise:6,-1") as joint_server:
        report = replay(dataset, joint_server.address, episodes=[0], seed=3, progress=False)
        assert report["action_space"] == "joint" and report["errors"] == []
        episode_report = report["episodes"][0]
        assert episode_report["pos_err_mm"]["count"] == 0
        dims = open_dataset(dataset).episode(0).actions.shape[1]
        assert episode_report["joint_err_deg"]["count"] == LENGTH * (dims - 1)  # all but gripper dim 6
        assert episode_report["gripper_err"]["count"] == LENGTH
        episode = open_dataset(dataset).episode(0)
        with N0Client(joint_server.address, session="independent") as client:
            client.reset(prompt=episode.task)
            for chunk in episode_report["per_chunk"]:
                frame = episode.frame(chunk["frame"])
                result = client.predict(frame["cameras"], frame["tactile"], frame["state"],
                                        prompt=episode.task, noise=chunk_noise(3, 0, chunk["frame"], H))
                state = np.zeros(32)
                state[: frame["state"].shape[0]] = frame["state"]
                predicted = to_absolute(result.actions, state, "elementwise:6,-1")
                logged = episode.actions[chunk["frame"]:chunk["frame"] + H]
                err = np.abs(predicted[: len(logged), :dims] - logged)
                joints = [d for d in range(dims) if d != 6]
                expected = np.degrees(err[:, joints]).mean()
                np.testing.assert_allclose(chunk["joint_err_deg"], expected, rtol=1e-4)
                np.testing.assert_allclose(chunk["gripper_err"], err[:, 6].mean(), rtol=1e-4)


def test_cli_writes_report_and_fails_on_protocol_errors(server, dataset, tmp_path):
    out = tmp_path / "report.json"
    ok = subprocess.run([sys.executable, "-m", "episodes.replay", str(dataset), "--server", server.address,
                         "--episodes", "1", "--report", str(out), "--no-progress"],
                        cwd=REPO, capture_output=True, text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    report = json.loads(out.read_text())
    assert [e["episode"] for e in report["episodes"]] == [1]
    assert "frames/s" in ok.stdout

    bad = subprocess.run([sys.executable, "-m", "episodes.replay", str(dataset), "--server", server.address,
                          "--episodes", "0", "--robot", "no_such_robot", "--no-progress"],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert bad.returncode == 1
    assert "robot" in bad.stderr


def test_replay_logs_to_rerun_with_probe(server, dataset, tmp_path):
    report = replay(dataset, server.address, episodes=[0], probe=True, rerun=f"save:{tmp_path}",
                    progress=False)
    assert report["errors"] == []
    files = list(tmp_path.glob("*.rrd"))
    assert len(files) == 1
    entities = read_rrd(files[0])
    assert sorted(entities["/world/arm0/chunk"]) == [0, 1, 2]  # the server's step counter
    assert "/tactile/left_wrist_left" in entities
    assert "/probe/action_divergence" in entities


def test_replay_sends_only_the_streams_the_served_model_takes(dataset, tmp_path):
    """A dataset recorded with touch replays against a model without a tactile pathway."""
    import model as n0
    from model.checkpoint import build_model
    from model.config import preset

    cfg = preset("tiny")
    cfg.tactile.enabled = False
    n0.save(build_model(cfg, seed=0), tmp_path / "no-touch")
    with start_server("--checkpoint", str(tmp_path / "no-touch")) as server:
        report = replay(dataset, server.address, episodes=[0], seed=0, progress=False)
    assert report["errors"] == [] and report["overall"]["chunks"] == 3
    assert report["not_sent"] == sorted(open_dataset(dataset).feature_map.tactile)
