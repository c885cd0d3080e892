"""The bundled trained checkpoint: `n0-serve` with no arguments serves it, and it replays an episode
it never saw (a held-out seed of the synthetic grasp task) far better than the same untrained model."""

from __future__ import annotations

import pytest

from episodes.replay import replay
from model.assets import GRASP_CHECKPOINT
from tasks.make_dataset import write_dataset
from tests.conftest import call, start_server

pytestmark = pytest.mark.slow  # real server processes or long episodes: not in the quick subset

HELD_OUT_SEED = 5000  # the checkpoint was trained on seeds 0..239 (docs/training.md)
# Median position error of the replayed chunks: 3.3 mm when the checkpoint was made (seed 0
# noise; docs/training.md), 2206 mm for the untrained preset.
BOUND_MM = 15.0


@pytest.fixture(scope="module")
def episode(tmp_path_factory):
    root = tmp_path_factory.mktemp("grasp") / "held_out"
    summary = write_dataset(root, seeds=[HELD_OUT_SEED])
    assert summary["successes"] == 1  # the scripted expert's demonstration is a successful one
    return root


def median_position_error_mm(episode, *server_args: str) -> float:
    with start_server(*server_args) as server:
        report = replay(episode, server.address, seed=0, progress=False)
    assert report["errors"] == [] and report["overall"]["chunks"] == 6  # 300 frames, chunks of 50
    return report["overall"]["pos_err_mm"]["median"]


def test_n0_serve_without_arguments_serves_the_trained_checkpoint():
    assert (GRASP_CHECKPOINT / "model.safetensors").is_file()
    with start_server() as server:
        info = call(server.address, {"cmd": "info"})
    assert info["model"] == GRASP_CHECKPOINT.name and info["tactile"] is True
    assert info["default_robot"] == "grasp_sim_arm" and info["robots"] == ["grasp_sim_arm"]
    assert info["cameras"] == ["base_0_rgb", "left_wrist_0_rgb"]
    assert info["tactile_views"] == ["left_wrist_left", "left_wrist_right"]


def test_held_out_episode_replays_within_the_learned_bound(episode):
    trained = median_position_error_mm(episode)
    untrained = median_position_error_mm(episode, "--preset", "tiny-train")
    assert trained < BOUND_MM, f"trained checkpoint: median position error {trained:.1f} mm"
    assert trained < 0.05 * untrained, (trained, untrained)
