"""n0-check: a clean recording passes; each data-engineering pitfall is caught with its own code."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from episodes.check import SYMPTOMS, check_dataset, main
from tests.synthetic import reencode_video, write_synthetic_dataset

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    return write_synthetic_dataset(tmp_path_factory.mktemp("clean") / "ds", episodes=2)


@pytest.fixture
def copy_of_clean(clean, tmp_path) -> Path:
    target = tmp_path / "ds"
    shutil.copytree(clean, target)
    return target


def codes(root: Path) -> set[str]:
    return {v.code for v in check_dataset(root)}


def test_clean_dataset_passes_cli_subprocess(clean):
    result = subprocess.run(
        [sys.executable, "-m", "episodes.check", str(clean), "--json"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout)
    assert report["ok"] is True and report["violations"] == []


def test_truncated_video_is_caught_by_cli(copy_of_clean):
    video = copy_of_clean / "videos/observation.images.base_0_rgb/chunk-000/file-001.mp4"
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 2])
    result = subprocess.run(
        [sys.executable, "-m", "episodes.check", str(copy_of_clean), "--json"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 1
    violations = json.loads(result.stdout)["violations"]
    corrupt = [v for v in violations if v["code"] == "corrupt_video"]
    assert corrupt, violations
    assert corrupt[0]["episode"] == 1
    assert corrupt[0]["file"] == "videos/observation.images.base_0_rgb/chunk-000/file-001.mp4"
    assert "data-loading worker" in corrupt[0]["symptom"]


def test_padded_tactile_is_caught(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, pad_tactile=4)
    violations = [v for v in check_dataset(root) if v.code == "tactile_padded"]
    assert violations, check_dataset(root)
    assert "black borders" in violations[0].message
    assert "native resolution" in violations[0].message
    assert {v.file.split("/")[1] for v in violations} == {
        "observation.tactile.left_wrist_left",
        "observation.tactile.left_wrist_right",
    }


def test_large_gop_is_caught(copy_of_clean):
    video = copy_of_clean / "videos/observation.tactile.left_wrist_left/chunk-000/file-000.mp4"
    reencode_video(video, gop=120)
    violations = check_dataset(copy_of_clean)
    assert [v.code for v in violations] == ["gop_too_large"], violations
    assert violations[0].episode == 0
    assert "40 frames apart" in violations[0].message
    assert "keyframe" in violations[0].symptom


def test_missing_baseline_is_caught(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, baseline_s=0.0)
    violations = [v for v in check_dataset(root) if v.code == "missing_baseline"]
    assert violations
    assert "zero-contact reference" in violations[0].symptom


def test_short_baseline_is_caught(tmp_path):
    # Contact starts after 0.2 s: static, but not for the required 0.5 s.
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, baseline_s=0.2)
    assert "missing_baseline" in codes(root)


def test_millimetre_units_are_caught(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, units="mm")
    violations = check_dataset(root)
    mm = [v for v in violations if v.code == "mm_units"]
    assert mm and "millimetres" in mm[0].message
    assert "mean position channel" in mm[0].symptom


def test_delta_actions_are_caught(tmp_path):
    root = write_synthetic_dataset(tmp_path / "ds", episodes=1, actions="delta")
    violations = [v for v in check_dataset(root) if v.code == "delta_actions"]
    assert violations
    assert "unusable on hardware" in violations[0].symptom


def test_nested_root_is_caught(clean, tmp_path):
    outer = tmp_path / "datasets"
    shutil.copytree(clean, outer / "neo" / "pick_sponge")
    violations = check_dataset(outer)
    assert [v.code for v in violations] == ["nested_root"]
    assert "neo/pick_sponge" in violations[0].message
    assert main([str(outer)]) == 1


def test_dataset_inside_dataset_is_caught(copy_of_clean, clean):
    shutil.copytree(clean, copy_of_clean / "extra")
    assert codes(copy_of_clean) == {"nested_root"}


def test_stale_stats_are_caught(copy_of_clean):
    stats_path = copy_of_clean / "meta/stats.json"
    stats = json.loads(stats_path.read_text())
    stats["action"]["mean"][0] += 0.05
    stats_path.write_text(json.dumps(stats))
    violations = check_dataset(copy_of_clean)
    assert [v.code for v in violations] == ["stats_inconsistent"]
    assert "mean[0]" in violations[0].message


def test_absolute_stats_under_declared_relative_transform_are_caught(copy_of_clean):
    info_path = copy_of_clean / "meta/info.json"
    info = json.loads(info_path.read_text())
    info["n0"]["action_stats"] = "chunk_relative"
    info_path.write_text(json.dumps(info))
    violations = check_dataset(copy_of_clean)
    assert [v.code for v in violations] == ["stats_not_relative"]
    assert "match the absolute actions" in violations[0].message
    assert "wrong action scale" in violations[0].symptom


def test_missing_video_frames_are_caught(copy_of_clean):
    # A video shorter than its episode (dropped frames at the end) decodes fine but misses frames.
    from tests.synthetic import decode_video, encode_video

    video = copy_of_clean / "videos/observation.images.left_wrist_0_rgb/chunk-000/file-000.mp4"
    frames = decode_video(video)
    encode_video(video, frames[:-5], 30, options={"g": "30"})
    violations = check_dataset(copy_of_clean)
    assert [v.code for v in violations] == ["corrupt_video"]
    assert "35 frames" in violations[0].message


def test_not_a_dataset(tmp_path):
    assert codes(tmp_path) == {"not_a_dataset"}


def test_every_code_has_a_symptom():
    assert all(isinstance(text, str) and text for text in SYMPTOMS.values())


@pytest.fixture(scope="module")
def grasp_episode(tmp_path_factory) -> Path:
    """One real grasp-task demonstration: the gel renderer's fine texture, touched from frame ~90."""
    from tasks.grasp import GraspConfig
    from tasks.make_dataset import write_dataset

    root = tmp_path_factory.mktemp("grasp") / "ds"
    write_dataset(root, seeds=[0], config=GraspConfig(end_at_completion=True), progress=False)
    return root


def _as_lerobot_h264_writes_it(root: Path, baseline_from: int | None = None) -> None:
    """Re-encode every tactile stream as LeRobot's own encoder does with vcodec h264 (crf 30,
    keyframes every 2 frames, yuv420p); `baseline_from`: a frame copied over frames 5-14 first."""
    from tests.synthetic import decode_video, encode_video

    for video in sorted(root.glob("videos/observation.tactile.*/chunk-*/file-*.mp4")):
        frames = decode_video(video)
        if baseline_from is not None:
            frames[5:15] = [frames[baseline_from]] * 10
        encode_video(video, frames, 30, "libx264", "yuv420p", {"g": "2", "crf": "30"})
        assert len(decode_video(video)) == len(frames)


def test_a_still_gel_through_lossy_h264_keeps_its_baseline_and_a_touch_does_not(grasp_episode, tmp_path):
    """The lossy encoding leaves ~0.6 % of a still gel's pixels off by more than 25 (n0-check's
    old per-pixel test called that a missing baseline); the 5x5-mean test passes it, and still
    catches a touch in the first 0.5 s through the same encoding. ALTER's contact signal is the
    same test: contact starts where the gel is touched, not at frame 1."""
    from episodes.dataset import open_dataset
    from training.stages import EpisodeSignals

    lossy = tmp_path / "lossy"
    shutil.copytree(grasp_episode, lossy)
    _as_lerobot_h264_writes_it(lossy)
    assert "missing_baseline" not in codes(lossy)
    contact = EpisodeSignals.from_episode(open_dataset(lossy).episode(0)).contact
    exact = EpisodeSignals.from_episode(open_dataset(grasp_episode).episode(0)).contact
    assert not contact[:60].any() and contact[-1]
    assert abs(int(contact.argmax()) - int(exact.argmax())) <= 2
    touched = tmp_path / "touched"
    shutil.copytree(grasp_episode, touched)
    _as_lerobot_h264_writes_it(touched, baseline_from=int(exact.argmax()) + 10)
    violations = [v for v in check_dataset(touched) if v.code == "missing_baseline"]
    assert violations and "frame 5 (0.17s) differs from frame 0" in violations[0].message
