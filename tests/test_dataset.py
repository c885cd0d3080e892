"""Dataset reader and recorder: round trips, v2.1 reading, crash safety, feature maps."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from episodes.check import check_dataset
from episodes.dataset import DatasetError, FeatureMap, open_dataset, require_decoder
from episodes.recorder import EpisodeRecorder
from episodes.writing import RecorderError
from tests.synthetic import (
    SyntheticConfig,
    make_recorder,
    record_synthetic_episode,
    write_synthetic_dataset,
    write_v21_dataset,
)

REPO_ROOT = Path(__file__).resolve().parents[1]


def _assert_episode_matches(dataset, written, config):
    episode = dataset.episode(written["episode_index"])
    assert episode.length == config.length
    np.testing.assert_array_equal(episode.state, written["state"])
    np.testing.assert_array_equal(episode.actions, written["action"])
    np.testing.assert_array_equal(episode.column("intervention").reshape(-1), written["intervention"])
    chunks = episode.column("action.chunk")
    valid = episode.column("action.chunk_valid").reshape(-1)
    assert chunks.shape == (config.length, config.chunk_horizon, 32)
    assert sorted(np.flatnonzero(valid).tolist()) == sorted(written["chunks"])
    for i, chunk in written["chunks"].items():
        np.testing.assert_array_equal(chunks[i], chunk)
    np.testing.assert_allclose(episode.timestamps, np.arange(config.length) / config.fps, atol=1e-6)
    count = 0
    for i, frame in enumerate(episode.frames()):
        count += 1
        assert frame["index"] == i
        np.testing.assert_array_equal(frame["state"], written["state"][i])
        assert set(frame["tactile"]) == set(config.tactile)
        for view, image in frame["tactile"].items():
            assert image.shape == (*config.tactile[view], 3)
            np.testing.assert_array_equal(image, written["tactile"][i][view])  # lossless
        assert set(frame["cameras"]) == set(config.cameras)
        for name, image in frame["cameras"].items():
            error = np.abs(image.astype(np.int16) - written["cameras"][i][name]).astype(np.float64)
            assert error.mean() < 5.0, (i, name, error.mean())
    assert count == config.length
    return episode


def test_record_then_read_round_trip(tmp_path):
    config = SyntheticConfig(length=36, intervention_frames=(20, 26))
    with make_recorder(tmp_path / "ds", config) as recorder:
        first = record_synthetic_episode(
            recorder, config, seed=3, keep_frames=True, outcome="failure", notes="slipped at grasp"
        )
        second = record_synthetic_episode(recorder, config, seed=4, keep_frames=True, task="wipe the table")
    dataset = open_dataset(tmp_path / "ds")
    assert dataset.version == "v3.0" and dataset.fps == 30 and dataset.episodes == [0, 1]
    assert dataset.num_frames == 72
    episode = _assert_episode_matches(dataset, first, config)
    _assert_episode_matches(dataset, second, config)
    assert episode.task == "pick up the sponge"
    assert dataset.episode(1).task == "wipe the table"
    assert dataset.tasks == {0: "pick up the sponge", 1: "wipe the table"}
    meta = dataset.episode_meta(0)
    assert meta["outcome"] == "failure" and meta["notes"] == "slipped at grasp"
    assert meta["num_interventions"] == 6
    assert dataset.episode_meta(1)["outcome"] == "success"

    # Random access agrees with sequential decoding.
    frame = episode.frame(29)
    np.testing.assert_array_equal(
        frame["tactile"]["left_wrist_right"], first["tactile"][29]["left_wrist_right"]
    )
    window = list(episode.frames(start=10, stop=13))
    assert [f["index"] for f in window] == [10, 11, 12]
    # Decoding only some streams gives the same pixels for those and nothing for the rest.
    some = list(episode.frames(start=10, stop=13, streams=["left_wrist_right"]))
    assert all(f["cameras"] == {} and list(f["tactile"]) == ["left_wrist_right"] for f in some)
    for full, part in zip(window, some, strict=True):
        np.testing.assert_array_equal(part["tactile"]["left_wrist_right"],
                                      full["tactile"]["left_wrist_right"])
    with pytest.raises(KeyError, match="wrist_middle"):
        next(episode.frames(streams=["wrist_middle"]))
    assert check_dataset(tmp_path / "ds") == []


def test_dual_arm_four_tactile_views(tmp_path):
    config = SyntheticConfig(length=20, dual_arm=True, tactile_views=4, tactile_size=(24, 30))
    with make_recorder(tmp_path / "ds", config) as recorder:
        written = record_synthetic_episode(recorder, config, seed=1, keep_frames=True)
    dataset = open_dataset(tmp_path / "ds")
    assert set(dataset.feature_map.cameras) == {"base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"}
    assert set(dataset.feature_map.tactile) == set(config.tactile)
    episode = _assert_episode_matches(dataset, written, config)
    assert np.any(episode.actions[:, 10:20] != 0)


def test_lerobot_v30_metadata_layout(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=20)
    info = json.loads((root / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0"
    assert info["total_episodes"] == 2 and info["total_frames"] == 40 and info["total_tasks"] == 2
    assert info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    tactile = info["features"]["observation.tactile.left_wrist_left"]
    assert tactile["dtype"] == "video" and tactile["shape"] == [32, 40, 3]
    assert tactile["info"]["video.codec"] == "h264" and tactile["info"]["video.g"] <= 30
    # One file per episode: the second episode's row points at file-001 from timestamp 0.
    row = pq.read_table(root / "meta/episodes/chunk-000/file-001.parquet").to_pylist()[0]
    assert row["episode_index"] == 1 and row["data/file_index"] == 1
    assert row["dataset_from_index"] == 20 and row["dataset_to_index"] == 40
    assert row["videos/observation.images.base_0_rgb/from_timestamp"] == 0.0
    assert row["videos/observation.images.base_0_rgb/to_timestamp"] == pytest.approx(20 / 30)
    assert np.asarray(row["stats/observation.images.base_0_rgb/mean"]).shape == (3, 1, 1)
    tasks = pq.read_table(root / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((root / "meta/stats.json").read_text())
    for name in ("mean", "std", "min", "max", "q01", "q99", "count"):
        assert name in stats["action"]
    assert len(stats["action"]["q99"]) == 32
    assert np.asarray(stats["observation.tactile.left_wrist_left"]["mean"]).shape == (3, 1, 1)


def test_v21_dataset_reads(tmp_path):
    if "libsvtav1" not in __import__("av").codecs_available:
        pytest.skip("this PyAV build has no AV1 encoder to write the fixture")
    config = SyntheticConfig(length=24)
    root = write_v21_dataset(tmp_path / "v21", episodes=2, config=config)
    dataset = open_dataset(root)
    assert dataset.version == "v2.1" and dataset.episodes == [0, 1]
    assert dataset.feature_map.cameras == {
        "base_0_rgb": "observation.images.cam_high",
        "left_wrist_0_rgb": "observation.images.cam_left_wrist",
    }
    assert dataset.feature_map.tactile == {
        "left_wrist_left": "observation.images.tactile_left",
        "left_wrist_right": "observation.images.tactile_right",
    }
    episode = dataset.episode(1)
    assert episode.task == "stack the cups" and episode.state.shape == (24, 32)
    frames = list(episode.frames())
    assert len(frames) == 24
    assert frames[0]["cameras"]["base_0_rgb"].shape == (64, 64, 3)  # decoded from AV1
    assert frames[5]["tactile"]["left_wrist_left"].shape == (32, 40, 3)
    assert check_dataset(root) == []


def test_missing_decoder_is_reported_clearly():
    with pytest.raises(DatasetError, match=r"clip\.mp4: video codec 'nosuchcodec' cannot be decoded"):
        require_decoder("nosuchcodec", "clip.mp4")
    require_decoder("h264", "clip.mp4")


def test_bad_input_is_rejected_with_named_field(tmp_path):
    config = SyntheticConfig(length=5)
    with make_recorder(tmp_path / "ds", config) as recorder:
        recorder.start_episode("t")
        good = {
            "state": np.zeros(32),
            "action": np.zeros(32),
            "cameras": {n: np.zeros((*s, 3), np.uint8) for n, s in config.cameras.items()},
            "tactile": {v: np.zeros((*s, 3), np.uint8) for v, s in config.tactile.items()},
        }
        with pytest.raises(ValueError, match="tactile view 'left_wrist_left': expected 32x40x3 uint8"):
            recorder.add_frame(
                **{**good, "tactile": {**good["tactile"], "left_wrist_left": np.zeros((40, 40, 3), np.uint8)}}
            )
        with pytest.raises(ValueError, match="action: expected 32 floats"):
            recorder.add_frame(**{**good, "action": np.zeros(14)})
        with pytest.raises(ValueError, match="camera 'base_0_rgb' missing"):
            recorder.add_frame(
                **{**good, "cameras": {"left_wrist_0_rgb": good["cameras"]["left_wrist_0_rgb"]}}
            )
        with pytest.raises(ValueError, match="chunk: expected shape"):
            recorder.add_frame(**good, chunk=np.zeros((3, 32)))
        with pytest.raises(ValueError, match="outcome must be one of"):
            recorder.end_episode("great")
        recorder.discard_episode()
    # A dataset appears with its first episode: nothing was published, so nothing is there to resume.
    assert not (tmp_path / "ds" / "meta").exists()
    with pytest.raises(RecorderError, match="a new dataset needs fps and state_dim"):
        EpisodeRecorder(tmp_path / "ds")
    with make_recorder(tmp_path / "ds", config) as recorder:
        recorder.start_episode("t")
        recorder.add_frame(**good)
        recorder.end_episode("success")
    with pytest.raises(RecorderError, match="fps=15"):
        EpisodeRecorder(tmp_path / "ds", fps=15)


_KILLED_RECORDER = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {repo!r})
    from tests.synthetic import SyntheticConfig, SyntheticEpisode, make_recorder, record_synthetic_episode
    config = SyntheticConfig(length=30)
    recorder = make_recorder(sys.argv[1], config)
    for seed in (0, 1):
        record_synthetic_episode(recorder, config, seed)
    recorder.start_episode("doomed episode")
    episode = SyntheticEpisode(config, 2)
    for i in range(25):
        recorder.add_frame(**episode.frame(i))
    print("MID-EPISODE", flush=True)
    time.sleep(120)
    """
)


def test_sigkill_mid_episode_leaves_readable_dataset_and_resumes(tmp_path, caplog):
    root = tmp_path / "ds"
    script = tmp_path / "record.py"
    script.write_text(_KILLED_RECORDER.format(repo=str(REPO_ROOT)))
    process = subprocess.Popen([sys.executable, str(script), str(root)], stdout=subprocess.PIPE, text=True)
    try:
        line = process.stdout.readline()
        assert line.strip() == "MID-EPISODE", line
        os.kill(process.pid, signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == -signal.SIGKILL
    assert any((root / ".staging").iterdir()), "the unfinished episode should be left in staging"

    dataset = open_dataset(root)
    assert dataset.episodes == [0, 1]
    assert [len(list(dataset.episode(i).frames())) for i in (0, 1)] == [30, 30]
    assert check_dataset(root) == []

    config = SyntheticConfig(length=30)
    with caplog.at_level(logging.WARNING, logger="episodes.recorder"), \
            make_recorder(root, config) as recorder:
        assert recorder.num_episodes == 2
        written = record_synthetic_episode(recorder, config, seed=5, task="resumed episode")
    assert "discarding unfinished episode staging" in caplog.text
    assert written["episode_index"] == 2
    assert not (root / ".staging").exists()
    dataset = open_dataset(root)
    assert dataset.episodes == [0, 1, 2]
    assert dataset.episode(2).task == "resumed episode"
    np.testing.assert_array_equal(dataset.episode(2).state, written["state"])
    assert json.loads((root / "meta/info.json").read_text())["total_frames"] == 90
    assert check_dataset(root) == []


def test_crash_between_commit_and_info_update_is_repaired(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=2, length=20)
    info_path = root / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["total_episodes"], info["total_frames"] = 1, 20  # as if killed right after the episode-row commit
    info_path.write_text(json.dumps(info))
    # Files of an episode that never reached its commit point.
    orphan = root / "data/chunk-000/file-002.parquet"
    orphan.write_bytes(b"partial")
    assert {v.code for v in check_dataset(root)} == {"invalid_metadata"}
    with make_recorder(root, SyntheticConfig(length=20)) as recorder:
        assert recorder.num_episodes == 2
    assert not orphan.exists()
    assert json.loads(info_path.read_text())["total_episodes"] == 2
    assert check_dataset(root) == []


FEATURES_ALOHA = {
    "observation.state": {"dtype": "float32", "shape": [14]},
    "action": {"dtype": "float32", "shape": [14]},
    "observation.images.cam_high": {"dtype": "video", "shape": [480, 640, 3]},
    "observation.images.cam_low": {"dtype": "video", "shape": [480, 640, 3]},
    "observation.images.cam_left_wrist": {"dtype": "video", "shape": [480, 640, 3]},
    "observation.images.cam_right_wrist": {"dtype": "video", "shape": [480, 640, 3]},
    "observation.tactile.left_arm_left_finger": {"dtype": "video", "shape": [240, 320, 3]},
    "observation.tactile.left_arm_right_finger": {"dtype": "video", "shape": [240, 320, 3]},
    "observation.tactile.right_arm_left_finger": {"dtype": "video", "shape": [240, 320, 3]},
    "observation.tactile.right_arm_right_finger": {"dtype": "video", "shape": [240, 320, 3]},
}


def test_feature_map_defaults():
    fmap = FeatureMap.guess(FEATURES_ALOHA)
    assert fmap.cameras == {
        "base_0_rgb": "observation.images.cam_high",
        "left_wrist_0_rgb": "observation.images.cam_left_wrist",
        "right_wrist_0_rgb": "observation.images.cam_right_wrist",
    }
    assert fmap.tactile == {
        "left_wrist_left": "observation.tactile.left_arm_left_finger",
        "left_wrist_right": "observation.tactile.left_arm_right_finger",
        "right_wrist_left": "observation.tactile.right_arm_left_finger",
        "right_wrist_right": "observation.tactile.right_arm_right_finger",
    }
    assert fmap.unmapped == ["observation.images.cam_low"]
    assert fmap.state == "observation.state" and fmap.action == "action"

    single = FeatureMap.guess(
        {
            "observation.images.front": {
                "dtype": "image",
                "shape": [3, 96, 96],
                "names": ["channels", "height", "width"],
            },
            "observation.images.wrist": {"dtype": "video", "shape": [96, 96, 3]},
            "observation.images.left_tactile": {"dtype": "video", "shape": [32, 40, 3]},
            "observation.images.right_tactile": {"dtype": "video", "shape": [32, 40, 3]},
            "observation.state": {"dtype": "float32", "shape": [32]},
            "actions": {"dtype": "float32", "shape": [32]},
        }
    )
    assert single.cameras == {
        "base_0_rgb": "observation.images.front",
        "left_wrist_0_rgb": "observation.images.wrist",
    }
    assert single.tactile == {
        "left_wrist_left": "observation.images.left_tactile",
        "left_wrist_right": "observation.images.right_tactile",
    }
    assert single.action == "actions"


def test_feature_map_overrides():
    fmap = FeatureMap.guess(
        FEATURES_ALOHA,
        cameras={"base_0_rgb": "observation.images.cam_low", "right_wrist_0_rgb": None},
        tactile={"right_wrist_right": None},
    )
    assert fmap.cameras == {
        "base_0_rgb": "observation.images.cam_low",
        "left_wrist_0_rgb": "observation.images.cam_left_wrist",
    }
    assert "right_wrist_right" not in fmap.tactile and len(fmap.tactile) == 3
    # Moving a key to another slot removes it from the slot the guess gave it.
    moved = FeatureMap.guess(FEATURES_ALOHA, cameras={"base_0_rgb": "observation.images.cam_left_wrist"})
    assert moved.cameras["base_0_rgb"] == "observation.images.cam_left_wrist"
    assert "left_wrist_0_rgb" not in moved.cameras
    with pytest.raises(DatasetError, match=r"'observation\.images\.nope': not an image/video feature"):
        FeatureMap.guess(FEATURES_ALOHA, cameras={"base_0_rgb": "observation.images.nope"})
    with pytest.raises(DatasetError, match="unknown camera 'top'"):
        FeatureMap.guess(FEATURES_ALOHA, cameras={"top": "observation.images.cam_high"})


def test_feature_map_override_applies_to_reading(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, length=8)
    features = json.loads((root / "meta/info.json").read_text())["features"]
    fmap = FeatureMap.guess(features, cameras={"left_wrist_0_rgb": None}, tactile={"left_wrist_right": None})
    frame = open_dataset(root, feature_map=fmap).episode(0).frame(3)
    assert set(frame["cameras"]) == {"base_0_rgb"} and set(frame["tactile"]) == {"left_wrist_left"}


def test_nested_root_error_names_the_inner_dataset(tmp_path):
    write_synthetic_dataset(tmp_path / "outer" / "inner", episodes=1, length=8)
    with pytest.raises(DatasetError, match=r"nested below it.*inner"):
        open_dataset(tmp_path / "outer")
