"""The long-running commands under Ctrl-C: one line and exit 130, what they finished kept, a rerun that
goes on (n0-make-task-data, n0-train, tasks.evaluate, n0-alter label), and the ALTER commands' other
one-line answers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
GRASP_TINY = REPO / "model" / "assets" / "grasp-tiny"


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class Running:
    """A command run in the background with its output collected line by line as it comes."""

    def __init__(self, cmd: list[str]) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        # Ctrl-C as a terminal would deliver it, even where this test runs as a background job (whose
        # children inherit an ignored SIGINT, and would then never be interrupted).
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                     env=env, preexec_fn=_default_sigint)
        self.out: list[str] = []
        self.err: list[str] = []
        self._readers = [threading.Thread(target=self._read, args=(stream, lines), daemon=True)
                         for stream, lines in ((self.proc.stdout, self.out), (self.proc.stderr, self.err))]
        for reader in self._readers:
            reader.start()

    @staticmethod
    def _read(stream, lines: list[str]) -> None:
        for line in stream:
            lines.append(line)

    def wait_for(self, condition: Callable[[], bool], limit_s: float = 600.0) -> None:
        deadline = time.monotonic() + limit_s
        while not condition():
            if self.proc.poll() is not None:
                self.finish()
                pytest.fail(f"exited ({self.proc.returncode}) before the condition held:\n{self.text()}")
            if time.monotonic() > deadline:
                self.proc.kill()
                pytest.fail(f"the condition did not hold within {limit_s} s:\n{self.text()}")
            time.sleep(0.05)

    def interrupt(self) -> int:
        self.proc.send_signal(signal.SIGINT)
        return self.finish()

    def finish(self, limit_s: float = 300.0) -> int:
        rc = self.proc.wait(timeout=limit_s)
        for reader in self._readers:
            reader.join(timeout=30)
        return rc

    def text(self) -> str:
        return "".join(self.out) + "".join(self.err)


def assert_interrupted(run: Running, rc: int, prog: str, *words: str) -> str:
    """Exit 130 and exactly one stderr line, `PROG: interrupted: ...`, no traceback."""
    err = "".join(run.err)
    assert rc == 130, run.text()
    assert "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: interrupted: "), err
    for word in words:
        assert word in lines[0], lines[0]
    return lines[0]


def run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)


# ------------------------------------------------------------------------------ n0-make-task-data
@pytest.mark.slow
def test_an_interrupted_recording_keeps_its_complete_episodes_and_resumes(tmp_path):
    from episodes.check import check_dataset
    from episodes.dataset import open_dataset

    out = tmp_path / "data"
    cmd = [str(BIN / "n0-make-task-data"), str(out), "--episodes", "6", "--holdout", "1", "--seed", "20",
           "--episode-ticks", "40", "--no-progress"]
    job = Running(cmd)
    job.wait_for(lambda: (out / "train" / "meta" / "info.json").is_file())  # the first episode committed
    line = assert_interrupted(job, job.interrupt(), "n0-make-task-data", "--resume", str(out / "train"))
    assert "of 6 episodes" in line
    violations = check_dataset(out / "train")
    assert violations == [], [str(v) for v in violations]
    kept = open_dataset(out / "train").episodes
    assert 1 <= len(kept) < 6 and not (out / "task.json").exists()

    again = run(cmd)  # without --resume: refused, and the refusal says how to go on
    assert again.returncode == 2 and "--resume" in again.stderr and "Traceback" not in again.stderr
    other = run([*cmd[:7], "99", *cmd[8:], "--resume"])  # other seeds: not the same recording
    assert other.returncode == 2, other.stderr
    assert "not the dataset this command was recording" in other.stderr

    resumed = run([*cmd, "--resume"])
    assert resumed.returncode == 0, resumed.stderr
    assert f"({len(kept)} already there)" in resumed.stdout
    for split, seeds in (("train", list(range(20, 26))), ("holdout", [26])):
        ds = open_dataset(out / split)
        assert [json.loads(ds.episode_meta(i)["notes"])["seed"] for i in ds.episodes] == seeds
        assert check_dataset(out / split) == []
    task = json.loads((out / "task.json").read_text())
    assert task["splits"]["train"]["episodes"] == 6 and task["splits"]["train"]["resumed_from"] == len(kept)


# ------------------------------------------------------------------------------ n0-train
@pytest.fixture(scope="module")
def train_env(tmp_path_factory):
    import model as n0
    from model.checkpoint import build_model
    from tests.synthetic import write_synthetic_dataset
    from tests.test_train import small_config

    tmp = tmp_path_factory.mktemp("train_cli")
    root = write_synthetic_dataset(tmp / "ds", episodes=2, length=32, baseline_s=0.2)
    n0.save(build_model(small_config(), seed=4), tmp / "init")
    return root, tmp / "init"


def train_cmd(root: Path, init: Path, out: Path, steps: int) -> list[str]:
    return [str(BIN / "n0-train"), "--data", str(root), "--out", str(out), "--stage", "free",
            "--init", str(init), "--batch-size", "4", "--warmup", "1", "--lr", "1e-3", "--log-every", "1",
            "--steps", str(steps)]


@pytest.mark.slow
def test_an_interrupted_training_saves_a_checkpoint_that_loads_and_resumes(train_env, tmp_path):
    import model as n0

    root, init = train_env
    out = tmp_path / "run"
    log = out / "train_log.jsonl"
    job = Running(train_cmd(root, init, out, 100_000))
    job.wait_for(lambda: log.is_file() and log.read_text().count("\n") >= 2)  # two steps done
    line = assert_interrupted(job, job.interrupt(), "n0-train", "--resume", "checkpoints/step_")
    checkpoints = sorted((out / "checkpoints").iterdir())
    assert len(checkpoints) == 1 and (checkpoints[0] / "train_state.pt").is_file()
    step = int(checkpoints[0].name.removeprefix("step_"))
    assert str(checkpoints[0]) in line and f"after {step} steps" in line and step >= 2
    n0.load(checkpoints[0])  # a serving checkpoint
    assert not (out / "config.json").exists()  # the finished run's checkpoint is not faked

    resumed = run([*train_cmd(root, init, out, step + 2), "--resume"])
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming {checkpoints[0]} at step {step}" in resumed.stdout
    assert f"saved checkpoint {out} (step {step + 2} of {step + 2}" in resumed.stdout
    steps = [json.loads(r)["step"] for r in log.read_text().splitlines()]
    assert steps == list(range(1, step + 3))  # the log goes on where it stopped
    n0.load(out)
    finished = run([*train_cmd(root, init, out, step + 4), "--resume"])
    assert finished.returncode == 2 and "finished run" in finished.stderr


@pytest.mark.slow
def test_a_failed_training_leaves_no_out_and_resume_needs_a_checkpoint(train_env, tmp_path):
    root, init = train_env
    out = tmp_path / "never"
    too_big = run([*train_cmd(root, init, out, 2), "--batch-size", "1000"])
    assert too_big.returncode == 2 and "fewer than one global batch" in too_big.stderr
    assert not out.exists()
    nothing = run([*train_cmd(root, init, out, 2), "--resume"])
    assert nothing.returncode == 2 and "no checkpoint to continue from" in nothing.stderr
    assert "Traceback" not in nothing.stderr and len(nothing.stderr.strip().splitlines()) == 1


# ------------------------------------------------------------------------------ tasks.evaluate
@pytest.mark.slow
def test_an_interrupted_evaluation_keeps_the_policies_it_finished(tmp_path):
    report = tmp_path / "report.json"
    job = Running([sys.executable, "-m", "tasks.evaluate", "--checkpoint", str(GRASP_TINY), "--episodes", "3",
                   "--seed", "1000", "--report", str(report), "--no-progress"])
    job.wait_for(lambda: any(line.startswith("vision-only baseline: success") for line in job.out))
    assert_interrupted(job, job.interrupt(), "python -m tasks.evaluate", str(report))
    kept = json.loads(report.read_text())
    assert kept["interrupted"] and list(kept["policies"]) == ["scripted expert", "vision-only baseline"]


# ------------------------------------------------------------------------------ n0-alter
@pytest.fixture(scope="module")
def alter_env(tmp_path_factory):
    from tasks.grasp import GraspConfig
    from tasks.make_dataset import write_dataset
    from training.alter import main

    tmp = tmp_path_factory.mktemp("alter_cli")
    demos = tmp / "demos"
    write_dataset(demos, seeds=[0, 1], config=GraspConfig(episode_ticks=170), progress=False)
    one = tmp / "one"
    write_dataset(one, seeds=[2], config=GraspConfig(episode_ticks=170), progress=False)
    ann, pm = tmp / "ann.json", tmp / "pm"
    assert main(["annotate", str(demos), "--template", "tasks/grasp/stages.json", "--out", str(ann),
                 "--no-progress"]) == 0
    assert main(["train-progress", "--annotations", str(ann), "--init", str(GRASP_TINY), "--out", str(pm),
                 "--steps", "2", "--batch-size", "4", "--no-progress"]) == 0
    return demos, one, ann, pm


@pytest.mark.slow
def test_an_interrupted_labelling_writes_nothing(alter_env):
    demos, one, ann, pm = alter_env
    job = Running([str(BIN / "n0-alter"), "label", str(demos), str(one), "--progress-model", str(pm),
                   "--annotations", str(ann), "--no-progress"])
    job.wait_for(lambda: any(line.startswith("scoring 3 episodes") for line in job.out))
    assert_interrupted(job, job.interrupt(), "n0-alter label", "no labels written")
    assert not list(demos.glob("meta/n0_advantage*")) and not list(one.glob("meta/n0_advantage*"))


@pytest.mark.slow
def test_plot_names_the_episodes_a_dataset_holds(alter_env, tmp_path):
    _, one, ann, pm = alter_env
    proc = run([str(BIN / "n0-alter"), "plot", str(one), "--episodes", "0,1,2", "--progress-model", str(pm),
                "--annotations", str(ann), "--out", str(tmp_path / "p.png"), "--no-progress"])
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == (f"n0-alter plot: error: --episodes: {one} has no episode 1, 2; it holds "
                                   "episode 0")
    assert not (tmp_path / "p.png").exists()


@pytest.mark.slow
def test_check_refuses_labels_it_cannot_vouch_for(alter_env, tmp_path):
    demos, one, ann, pm = alter_env
    report = tmp_path / "check.json"
    proc = run([str(BIN / "n0-alter"), "check", str(demos), str(one), "--progress-model", str(pm),
                "--annotations", str(ann), "--out", str(report), "--no-progress"])
    assert proc.returncode == 1, proc.stderr  # demonstrations only: no policy episode to tell apart
    assert proc.stderr.strip().splitlines() == [
        "n0-alter check: failed: needs policy episodes of both outcomes (0 successes, 0 failures); needs "
        "demonstrations and failing policy episodes to compare positive shares; do not train a policy on "
        "these labels"]
    result = json.loads(report.read_text())
    assert not result["passed"] and result["episodes"]["demonstration"] == 3 and len(result["rows"]) == 3
    assert all(0 <= r["positive"] <= r["frames"] == 170 for r in result["rows"])
    assert all(sum(r["stage_frames"]) == r["frames"] and sum(r["stage_positive"]) == r["positive"]
               for r in result["rows"])


def test_a_stage_no_frame_reached_says_no_samples():
    from training.alter import stage_summary

    lines = stage_summary(["close", "lift"], np.array([0, 0, 0]), np.array([True, False, False]),
                          np.array([0.25, np.nan]))
    assert "positive 0.33" in lines[0] and "threshold 0.2500" in lines[0]
    assert "no samples" in lines[1] and "nan" not in lines[1]


# ------------------------------------------------------------------------------ a fair fine-tuning protocol
@pytest.mark.slow
def test_norm_stats_init_keeps_the_base_checkpoints_statistics(train_env, tmp_path):
    from model.preprocess import load_norm_stats
    from tests.synthetic import write_synthetic_dataset
    from training.cli import main

    root, init = train_env
    common = ["--batch-size", "4", "--warmup", "1", "--lr", "1e-3", "--stage", "free", "--steps", "1"]
    base = tmp_path / "base"
    main(["--data", str(root), "--out", str(base), "--init", str(init), *common])
    other = write_synthetic_dataset(tmp_path / "other", episodes=3, length=40, baseline_s=0.2)
    kept, fresh = tmp_path / "kept", tmp_path / "fresh"
    main(["--data", str(other), "--out", str(kept), "--init", str(base), "--norm-stats", "init", *common])
    main(["--data", str(other), "--out", str(fresh), "--init", str(base), *common])
    (robot, want), = load_norm_stats(base).items()
    got, recomputed = load_norm_stats(kept)[robot], load_norm_stats(fresh)[robot]
    np.testing.assert_array_equal(got["actions"].q99, want["actions"].q99)
    assert not np.array_equal(recomputed["actions"].q99, want["actions"].q99)  # the new data's scale differs
    with pytest.raises(SystemExit):  # a preset has no statistics to keep
        main(["--data", str(other), "--out", str(tmp_path / "x"), "--init", "tiny", "--norm-stats", "init",
              *common])


def test_chunk_start_frames_are_recorded_and_are_the_only_samples_asked_for(tmp_path):
    from episodes.dataset import DatasetError, open_dataset
    from model.config import DeployConfig
    from model.preprocess import Preprocessor, PromptTokenizer
    from tasks.grasp import ROBOT_NAME, GraspConfig
    from tasks.make_dataset import write_dataset
    from tests.test_train import small_config
    from training.data import TrainingData, compute_norm_stats

    root = tmp_path / "demo"
    write_dataset(root, [3], GraspConfig(episode_ticks=120), progress=False)
    ds = open_dataset(root)
    assert json.loads(ds.episode_meta(0)["notes"])["chunk_starts"] == [0, 50, 100]
    cfg = small_config()
    pre = Preprocessor(cfg, DeployConfig(), PromptTokenizer.bundled_tiny(),
                       {ROBOT_NAME: compute_norm_stats(ds, cfg.action_horizon)})
    every = TrainingData(ds, pre, ROBOT_NAME, tactile=False, decode=False)
    starts = TrainingData(ds, pre, ROBOT_NAME, tactile=False, decode=False, frames="chunk-starts")
    assert len(every) == 120 and starts.index == [(0, 0), (0, 50), (0, 100)]
    from tests.synthetic import write_synthetic_dataset

    bare = open_dataset(write_synthetic_dataset(tmp_path / "bare", episodes=1, length=16, baseline_s=0.2))
    stats = compute_norm_stats(bare, cfg.action_horizon)
    with pytest.raises(DatasetError, match="no chunk_starts"):
        TrainingData(bare, Preprocessor(cfg, DeployConfig(), PromptTokenizer.bundled_tiny(),
                                        {"synthetic_arm": stats}), "synthetic_arm", decode=False,
                     frames="chunk-starts")
