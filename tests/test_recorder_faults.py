"""The recorder under faults: SIGKILL at every publishing step with a reader checking between, a full
disk (a real small tmpfs where one can be mounted, file-size limits and injected errors everywhere),
and the deployment subscriber keeping the control loop going when recording fails.

The steps are the recorder's own (``episodes.recorder.step_hook`` is called after each), so the kill
points are deterministic: a child process records an episode and waits at every step for the parent,
which checks the dataset (``episodes.check``, never reopening it with a recorder) and then lets the
child go on or SIGKILLs it there.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import selectors
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import episodes.recorder as recorder_module
from episodes.check import check_dataset
from episodes.dataset import open_dataset
from episodes.layout import DATA_PATH, VIDEO_PATH, camera_key, tactile_key
from episodes.recorder import EpisodeKeptWarning, EpisodeLostError, EpisodeRecorder, RecorderError
from episodes.writing import ExchangeUnsupported, VideoWriter
from tests.synthetic import SyntheticConfig, SyntheticEpisode, make_recorder, record_synthetic_episode

REPO_ROOT = Path(__file__).resolve().parents[1]
CONFIG = SyntheticConfig(length=30)
WAIT_S = 600  # generous: the machine may be loaded; nothing here asserts on time

# --------------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------------


def _files(root: Path) -> dict[str, tuple[int, int, int]]:
    """Every file under ``root`` but the lock: (inode, size, mtime) by relative path."""
    out = {}
    for path in sorted(root.rglob("*")):
        if path.is_file() and path.name != ".recorder.lock":
            st = path.stat()
            out[path.relative_to(root).as_posix()] = (st.st_ino, st.st_size, st.st_mtime_ns)
    return out


def _settled_open_files_under(root: Path, limit_s: float = 30.0) -> list[str]:
    """`_open_files_under`, once files that background threads (pyarrow's, the encoders') are still
    closing have closed: what is still open after `limit_s` is held for good."""
    deadline = time.monotonic() + limit_s
    while (held := _open_files_under(root)) and time.monotonic() < deadline:
        time.sleep(0.05)
    return held


def _open_files_under(root: Path) -> list[str]:
    """Files under ``root`` this process holds open (deleted ones too: their space is not free)."""
    fd_dir = Path("/proc/self/fd")
    if not fd_dir.is_dir():
        pytest.skip("needs /proc/self/fd")
    held = []
    for fd in os.listdir(fd_dir):
        with contextlib.suppress(OSError):
            target = os.readlink(fd_dir / fd)
            if target.startswith(str(root.resolve())) and not target.endswith(".recorder.lock"):
                held.append(target)
    return held


def _media(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for tree in ("data", "videos")
                  for p in (root / tree).rglob("*") if p.is_file())


def _expected_media(episodes: int) -> list[str]:
    keys = [camera_key(c) for c in CONFIG.cameras] + [tactile_key(v) for v in CONFIG.tactile]
    return sorted([DATA_PATH.format(chunk_index=0, file_index=e) for e in range(episodes)]
                  + [VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=e)
                     for k in keys for e in range(episodes)])


def _publish_steps(index: int) -> list[str]:
    """The steps of publishing episode ``index`` of a CONFIG dataset, in order."""
    keys = [camera_key(c) for c in CONFIG.cameras] + [tactile_key(v) for v in CONFIG.tactile]
    placed = [DATA_PATH.format(chunk_index=0, file_index=index)]
    placed += [VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=index) for k in keys]
    return ["staged", *(f"placed {p}" for p in placed), "committed", "cleaned"]


def _assert_reader_sees(root: Path, episodes: int) -> None:
    """What a reader sees now: a dataset passing n0-check with ``episodes`` episodes (none: no dataset)."""
    violations = check_dataset(root)
    if episodes == 0:
        assert [v.code for v in violations] == ["not_a_dataset"], [str(v) for v in violations]
        return
    assert violations == [], [str(v) for v in violations]
    assert open_dataset(root).episodes == list(range(episodes))


def _record(recorder: EpisodeRecorder, seed: int, task: str = "pick up the sponge") -> int:
    return record_synthetic_episode(recorder, CONFIG, seed, task=task)["episode_index"]


def _raise_at(step_name: str, error: OSError):
    def hook(step: str) -> None:
        if step == step_name:
            raise error
    return hook


@pytest.fixture(scope="module")
def one_episode(tmp_path_factory) -> Path:
    """A dataset of one CONFIG episode, recorded once per module; copy it before writing."""
    root = tmp_path_factory.mktemp("base") / "ds"
    with make_recorder(root, CONFIG) as recorder:
        _record(recorder, seed=0)
    return root


@pytest.fixture
def dataset(one_episode, tmp_path) -> Path:
    root = tmp_path / "ds"
    shutil.copytree(one_episode, root)
    return root


@pytest.fixture
def hook(monkeypatch):
    """Set ``episodes.recorder.step_hook`` for one test."""
    def set_hook(function):
        monkeypatch.setattr(recorder_module, "step_hook", function)
    return set_hook


# --------------------------------------------------------------------------------------------------
# SIGKILL at every publishing step, a reader checking between
# --------------------------------------------------------------------------------------------------

_CHILD = textwrap.dedent(
    """
    import sys
    sys.path.insert(0, {repo!r})
    import episodes.recorder as recorder_module
    from tests.synthetic import SyntheticConfig, make_recorder, record_synthetic_episode

    def pause(step):  # the parent checks the dataset now, then lets us go on or kills us
        print("STEP " + step, flush=True)
        if sys.stdin.readline().strip() != "go":
            raise SystemExit(3)

    recorder_module.step_hook = pause
    config = SyntheticConfig(length={length})
    with make_recorder(sys.argv[1], config) as recorder:
        record_synthetic_episode(recorder, config, seed=7, task="a task new to the dataset")
    print("DONE", flush=True)
    """
)


def _drive_child(script: Path, root: Path, kill_at: str | None, check_each: int | None) -> list[str]:
    """Run the child on ``root``; at each step check the dataset when ``check_each`` (the episodes
    committed before this one) is given, and SIGKILL the child at ``kill_at``. Returns the steps seen."""
    process = subprocess.Popen([sys.executable, str(script), str(root)], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)
    steps: list[str] = []
    selector = selectors.DefaultSelector()
    selector.register(process.stdout, selectors.EVENT_READ)
    try:
        while True:
            assert selector.select(timeout=WAIT_S), f"child silent for {WAIT_S} s after {steps}"
            line = process.stdout.readline().strip()
            if line in ("DONE", ""):
                break
            step = line.removeprefix("STEP ")
            steps.append(step)
            if check_each is not None:  # the child is stopped right after this step
                committed = "committed" in steps
                _assert_reader_sees(root, check_each + committed)
            if step == kill_at:
                os.kill(process.pid, signal.SIGKILL)
                assert process.wait(timeout=WAIT_S) == -signal.SIGKILL
                return steps
            process.stdin.write("go\n")
            process.stdin.flush()
        assert process.wait(timeout=WAIT_S) == 0
        return steps
    finally:
        selector.close()
        if process.poll() is None:
            process.kill()
            process.wait()


@pytest.fixture(scope="module")
def child_script(tmp_path_factory) -> Path:
    script = tmp_path_factory.mktemp("child") / "record.py"
    script.write_text(_CHILD.format(repo=str(REPO_ROOT), length=CONFIG.length))
    return script


def test_a_reader_between_any_two_publishing_steps_sees_a_valid_dataset(dataset, child_script):
    steps = _drive_child(child_script, dataset, kill_at=None, check_each=1)
    assert steps == _publish_steps(1)
    _assert_reader_sees(dataset, 2)
    assert _media(dataset) == _expected_media(2)
    assert not (dataset / ".staging").exists()


def test_a_reader_whose_read_straddles_a_commit_sees_one_state(dataset, monkeypatch):
    """A commit lands between the reader's info.json and its episode rows (and stats.json): what the
    reader returns is one published state, as n0-check and a loader need."""
    import episodes.dataset as dataset_module

    read_rows = dataset_module.LeRobotDataset._load_episode_meta
    commits: list[int] = []

    def rows_after_a_commit(self):
        if not commits:  # the first read of the rows: a whole episode is published first
            with make_recorder(dataset, CONFIG) as recorder:
                commits.append(_record(recorder, seed=1))
        return read_rows(self)

    monkeypatch.setattr(dataset_module.LeRobotDataset, "_load_episode_meta", rows_after_a_commit)
    seen = open_dataset(dataset)
    assert commits == [1]
    assert seen.episodes == [0, 1] and seen.info["total_episodes"] == 2
    assert seen.info["total_frames"] == seen.num_frames == 2 * CONFIG.length
    stats = seen.load_stats()
    assert stats is not None and int(stats["action"]["count"][0]) == 2 * CONFIG.length
    monkeypatch.undo()
    _assert_reader_sees(dataset, 2)


def _quick(steps: list[str], keep: set[str]) -> list:
    """``steps`` as parameters, all but ``keep`` marked slow (the reader test checks every step)."""
    return [pytest.param(s, marks=() if s in keep else pytest.mark.slow) for s in steps]


@pytest.mark.parametrize("step", _quick(_publish_steps(1), {_publish_steps(1)[-3], "committed"}))
def test_sigkill_at_each_publishing_step(dataset, child_script, step, caplog):
    _drive_child(child_script, dataset, kill_at=step, check_each=None)
    committed = _publish_steps(1).index(step) >= _publish_steps(1).index("committed")
    # The directory as the killed recorder left it, not reopened: a reader sees a valid dataset.
    _assert_reader_sees(dataset, 1 + committed)
    # Reopening cleans up what the kill left (unreferenced media, staging) and appends.
    with caplog.at_level(logging.WARNING, logger="episodes.recorder"), \
            make_recorder(dataset, CONFIG) as recorder:
        assert recorder.num_episodes == 1 + committed
        assert _media(dataset) == _expected_media(1 + committed)
        assert _record(recorder, seed=9) == 1 + committed
    assert "rewriting them" not in caplog.text  # the metadata never needed a repair
    _assert_reader_sees(dataset, 2 + committed)
    assert _media(dataset) == _expected_media(2 + committed)
    assert not (dataset / ".staging").exists()


@pytest.mark.parametrize("step", _quick([None, _publish_steps(0)[-3], "committed"],
                                        {None, _publish_steps(0)[-3]}))
def test_sigkill_while_publishing_the_first_episode(tmp_path, child_script, step):
    """Before its first commit there is no dataset (nothing half-made); after it, a valid one."""
    root = tmp_path / "new"
    if step is None:
        assert _drive_child(child_script, root, kill_at=None, check_each=0) == _publish_steps(0)
        _assert_reader_sees(root, 1)
        return
    _drive_child(child_script, root, kill_at=step, check_each=None)
    committed = step == "committed"
    _assert_reader_sees(root, int(committed))
    with make_recorder(root, CONFIG) as recorder:  # leftovers of an uncommitted first episode go
        assert recorder.num_episodes == int(committed)
        _record(recorder, seed=9)
    _assert_reader_sees(root, 1 + committed)
    assert _media(root) == _expected_media(1 + committed)


# --------------------------------------------------------------------------------------------------
# Failures at chosen points (portable: injected errors)
# --------------------------------------------------------------------------------------------------


def test_opening_writes_nothing_and_removes_stale_temporaries(dataset):
    for name in (".stats.json.tmp", ".info.json.tmp"):  # an older recorder's interrupted writes
        (dataset / "meta" / name).write_text("{")
    before = {k: v for k, v in _files(dataset).items() if not k.endswith(".tmp")}
    with make_recorder(dataset, CONFIG) as recorder:
        assert recorder.num_episodes == 1
    assert _files(dataset) == before  # same inodes, sizes, times: nothing rewritten
    _assert_reader_sees(dataset, 1)


@pytest.mark.parametrize("step", ["staged", _publish_steps(1)[3]])
def test_a_failure_before_the_commit_loses_only_that_episode(dataset, hook, step):
    before = _files(dataset)
    with make_recorder(dataset, CONFIG) as recorder:
        hook(_raise_at(step, OSError(errno.ENOSPC, "No space left on device")))
        with pytest.raises(OSError, match="No space left"):
            _record(recorder, seed=3)
        assert not recorder.recording and recorder.num_episodes == 1
        assert _files(dataset) == before  # nothing of it visible, nothing of it left
        assert _settled_open_files_under(dataset) == []
        _assert_reader_sees(dataset, 1)
        hook(None)
        assert _record(recorder, seed=4) == 1  # the recorder goes on
    _assert_reader_sees(dataset, 2)
    assert not (dataset / ".staging").exists()


def test_a_failure_after_the_commit_reports_the_episode_kept(dataset, hook):
    with make_recorder(dataset, CONFIG) as recorder:
        hook(_raise_at("committed", OSError(errno.EIO, "Input/output error")))
        with pytest.warns(EpisodeKeptWarning, match="episode 1 is in the dataset"):
            assert _record(recorder, seed=3) == 1
        assert recorder.num_episodes == 1 + 1 and 1 in recorder.kept_with_problems
        assert _settled_open_files_under(dataset) == []
        hook(None)
        assert _record(recorder, seed=4) == 2
    _assert_reader_sees(dataset, 3)
    assert not (dataset / ".staging").exists()


def _fail_encoder_after(monkeypatch, frames: int) -> None:
    """Every video writer fails with ENOSPC once it has ``frames`` frames (on the encoder thread)."""
    add = VideoWriter.add

    def failing_add(self, image):
        if self.frames >= frames:
            raise OSError(errno.ENOSPC, "No space left on device", str(self.path))
        add(self, image)

    monkeypatch.setattr(VideoWriter, "add", failing_add)


def _record_until_lost(recorder: EpisodeRecorder, config: SyntheticConfig = CONFIG, noise: bool = False,
                       limit: int = 3000) -> int:
    """Add frames until the recorder says the episode is lost; returns how many it took."""
    episode, rng = SyntheticEpisode(config, 5), np.random.default_rng(0)
    recorder.start_episode("doomed")
    for i in range(limit):
        frame = episode.frame(i % config.length)
        if noise:  # incompressible frames: the files grow fast
            frame["cameras"] = {k: rng.integers(0, 256, v.shape, np.uint8)
                                for k, v in frame["cameras"].items()}
        try:
            recorder.add_frame(**frame)
        except EpisodeLostError:
            return i
    raise AssertionError(f"the episode was not lost within {limit} frames")


def test_an_encoder_failure_mid_episode_drops_the_episode_and_frees_its_files(dataset, monkeypatch):
    before = _files(dataset)
    with make_recorder(dataset, CONFIG) as recorder:
        _fail_encoder_after(monkeypatch, 10)
        assert _record_until_lost(recorder) >= 10
        assert not recorder.recording
        with pytest.raises(RecorderError, match="no episode is being recorded"):
            recorder.add_frame(**SyntheticEpisode(CONFIG).frame(0))
        assert _settled_open_files_under(dataset) == []
        assert _files(dataset) == before
        monkeypatch.undo()
        assert _record(recorder, seed=4) == 1
    _assert_reader_sees(dataset, 2)


def test_without_directory_swaps_metadata_is_replaced_file_by_file(dataset, monkeypatch, caplog):
    def unsupported(a, b):
        raise ExchangeUnsupported(errno.EINVAL, "Invalid argument")

    monkeypatch.setattr(recorder_module, "exchange_paths", unsupported)
    with caplog.at_level(logging.WARNING, logger="episodes.recorder"), \
            make_recorder(dataset, CONFIG) as recorder:
        _record(recorder, seed=1, task="another task")
        _record(recorder, seed=2)
    assert caplog.text.count("cannot swap directories atomically") == 1
    _assert_reader_sees(dataset, 3)
    assert not (dataset / ".staging").exists()


# --------------------------------------------------------------------------------------------------
# A full disk for real: a small tmpfs (root on Linux), else a file-size limit in a child process
# --------------------------------------------------------------------------------------------------


@pytest.fixture
def small_disk(tmp_path):
    disk = tmp_path / "disk"
    disk.mkdir()
    if not sys.platform.startswith("linux") or os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root on Linux (the RLIMIT_FSIZE test covers the rest)")
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=16m", "tmpfs", str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.strip()}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def _fill(disk: Path, leave: int = 0) -> Path:
    """Fill ``disk`` with one file, then free ``leave`` bytes of it."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        for block in (1 << 20, 1 << 12, 1):
            with contextlib.suppress(OSError):  # ENOSPC: full at this block size, try a smaller one
                while True:
                    os.write(fd, b"\0" * block)
    finally:
        os.close(fd)
    if leave:
        os.truncate(filler, max(0, filler.stat().st_size - leave))
    return filler


def _no_temporaries(root: Path) -> None:
    leftovers = [p for p in root.rglob("*")
                 if p.is_file() and (p.name.endswith(".tmp") or ".staging" in p.parts)]
    assert leftovers == []


def test_full_disk_open_and_mid_episode(small_disk):
    root = small_disk / "ds"
    with make_recorder(root, CONFIG) as recorder:
        _record(recorder, seed=0)
    filler = _fill(small_disk)
    before = _files(root)
    with make_recorder(root, CONFIG) as recorder:  # opening needs no free space
        assert recorder.num_episodes == 1
        assert _files(root) == before
        filler.unlink()
        _fill(small_disk, leave=128 * 1024)  # room for some frames, not for the episode
        assert _record_until_lost(recorder, noise=True) > 0
        assert not recorder.recording
        assert _settled_open_files_under(root) == []  # the deleted videos' space is free again
        _no_temporaries(root)
        assert _files(root) == before
        _assert_reader_sees(root, 1)
        (small_disk / "filler").unlink()
        assert _record(recorder, seed=1) == 1
    _assert_reader_sees(root, 2)
    _no_temporaries(root)


def test_full_disk_at_end_episode(small_disk):
    root = small_disk / "ds"
    with make_recorder(root, CONFIG) as recorder:
        _record(recorder, seed=0)
        before = _files(root)
        episode = SyntheticEpisode(CONFIG, 1)
        recorder.start_episode("filled up at the end")
        for i in range(CONFIG.length):
            recorder.add_frame(**episode.frame(i))
        filler = _fill(small_disk)
        with pytest.raises((RecorderError, OSError)):  # not committed: said so
            recorder.end_episode("success")
        assert not recorder.recording and recorder.num_episodes == 1
        assert _settled_open_files_under(root) == []
        _no_temporaries(root)
        assert _files(root) == before
        _assert_reader_sees(root, 1)
        filler.unlink()
        assert _record(recorder, seed=2) == 1
    _assert_reader_sees(root, 2)


_LIMITED_CHILD = textwrap.dedent(
    """
    import os, resource, signal, sys
    sys.path.insert(0, {repo!r})
    from episodes.recorder import EpisodeLostError
    from tests.synthetic import SyntheticConfig, SyntheticEpisode, make_recorder

    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG instead
    resource.setrlimit(resource.RLIMIT_FSIZE, (0, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    config = SyntheticConfig(length={length})
    with make_recorder(sys.argv[1], config) as recorder:  # opening writes no byte
        print("OPENED", recorder.num_episodes, flush=True)
        recorder.start_episode("doomed")
        episode = SyntheticEpisode(config, 1)
        try:
            for i in range(3000):
                recorder.add_frame(**episode.frame(i % config.length))
        except EpisodeLostError as exc:
            print("LOST", recorder.recording, flush=True)
        held = []
        for fd in os.listdir("/proc/self/fd"):
            try:
                held.append(os.readlink(f"/proc/self/fd/{{fd}}"))
            except OSError:  # the listing's own descriptor, closed by now
                pass
        print("HELD", [h for h in held if h.startswith(sys.argv[1]) and not h.endswith(".lock")])
    """
)


def test_no_bytes_writable_in_a_child_process(dataset, tmp_path):
    """Without tmpfs: a process that may not write a single byte still opens the dataset, and loses
    only the episode it records."""
    if not Path("/proc/self/fd").is_dir():
        pytest.skip("needs /proc/self/fd")
    script = tmp_path / "limited.py"
    script.write_text(_LIMITED_CHILD.format(repo=str(REPO_ROOT), length=CONFIG.length))
    before = _files(dataset)
    done = subprocess.run([sys.executable, str(script), str(dataset.resolve())], capture_output=True,
                          text=True, timeout=WAIT_S)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split("\n")[:3] == ["OPENED 1", "LOST False", "HELD []"], done.stdout + done.stderr
    assert _files(dataset) == before
    _no_temporaries(dataset)
    _assert_reader_sees(dataset, 1)


# --------------------------------------------------------------------------------------------------
# The deployment subscriber: recording fails, the control loop goes on
# --------------------------------------------------------------------------------------------------


class _Robot:
    """An environment replaying a synthetic episode's observations."""

    def __init__(self) -> None:
        self.episode, self.t, self.applied = SyntheticEpisode(CONFIG, 2), 0, []

    def _observation(self):
        frame = self.episode.frame(self.t % CONFIG.length)
        return SimpleNamespace(images=frame["cameras"], tactile=frame["tactile"], state=frame["state"])

    def reset(self):
        self.t = 0
        return self._observation()

    def step(self, action):
        self.applied.append(action)
        self.t += 1
        return self._observation()

    @property
    def done(self) -> bool:
        return False


class _Planner:
    """A chunk policy commanding the synthetic episode's absolute actions."""

    def __init__(self, robot: _Robot) -> None:
        self.robot = robot

    def reset(self) -> None:
        pass

    def plan(self, observation):
        from client.runtime import Chunk

        e, t = self.robot.episode, self.robot.t
        steps = [SimpleNamespace(container=e.action((t + k) % CONFIG.length))
                 for k in range(CONFIG.chunk_horizon)]
        return Chunk(steps, result=SimpleNamespace(actions=e.chunk(0)))


def _platform_client():
    platform = SimpleNamespace(control_hz=CONFIG.fps, cameras=list(CONFIG.cameras),
                               tactile_views=list(CONFIG.tactile), robot_schema="synthetic_arm",
                               name="synthetic")
    return SimpleNamespace(prompt="stack the cups", platform=platform,
                           spec=SimpleNamespace(action_horizon=CONFIG.chunk_horizon),
                           action_convention="world_delta", measured_state=lambda obs: obs.state)


def test_a_failing_recording_never_stops_the_control_loop(tmp_path, monkeypatch, caplog):
    from client.runtime import ChunkAgent, Runtime
    from episodes.deployment import DeploymentRecording

    robot = _Robot()
    recording = DeploymentRecording(tmp_path / "corpus", _platform_client())
    runtime = Runtime(robot, ChunkAgent(_Planner(robot), CONFIG.chunk_horizon), [recording])

    def cannot_open(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    with caplog.at_level(logging.ERROR, logger="episodes.deployment"):
        monkeypatch.setattr(recorder_module, "EpisodeRecorder", cannot_open)
        assert runtime.run_episode(max_ticks=CONFIG.length).ticks == CONFIG.length  # cannot open
        monkeypatch.undo()
        _fail_encoder_after(monkeypatch, 5)
        assert runtime.run_episode(max_ticks=CONFIG.length).ticks == CONFIG.length  # fails mid-episode
        monkeypatch.undo()
        assert runtime.run_episode(max_ticks=CONFIG.length).ticks == CONFIG.length  # recorded
    recording.close()
    assert len(robot.applied) == 3 * CONFIG.length  # every tick of every episode was played
    assert recording.episodes == [0]
    reasons = [r.split(":")[0] for r in recording.not_recorded]
    # The encoder runs on its own thread: its failure surfaces at a later tick, or, on a slow machine,
    # only when the episode is saved. Either way that episode is not recorded and the loop goes on.
    assert reasons[0] == "starting the recording", reasons
    assert reasons[1].startswith("recording tick ") or reasons[1] == "saving the episode", reasons
    assert len(reasons) == 2
    assert caplog.text.count("episode not recorded") == 2
    assert _settled_open_files_under(tmp_path / "corpus") == []
    _assert_reader_sees(tmp_path / "corpus", 1)
