"""The Rerun inspector writes the documented entities, per session, with the right steps."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from client.inspection import InspectionRecord, Inspector, tactile_picture
from kinematics.layout import pack
from kinematics.se3 import exp_so3, pose_matrix
from tests.conftest import call, start_server
from tests.rrd import read_rrd, recording_ids

pytestmark = pytest.mark.slow  # real server processes or long episodes: not in the quick subset

H = 50


def _state(num_arms: int) -> np.ndarray:
    poses = [pose_matrix(np.array([0.4, 0.1 * k, 0.3]), exp_so3(np.array([0.1, 0.2, 0.3 * k])))
             for k in range(num_arms)]
    return pack(poses, [0.5] * num_arms).astype(np.float32)


def _record(session: str, step: int, num_arms: int, probe: bool) -> InspectionRecord:
    rng = np.random.default_rng(step)
    actions = np.zeros((H, 32), np.float32)
    identity6 = np.array([1, 0, 0, 0, 1, 0], np.float32)
    for arm in range(num_arms):
        base = 10 * arm
        actions[:, base:base + 3] = np.linspace(0, 0.05, H)[:, None] * np.array([1, 0, 0])
        actions[:, base + 3:base + 9] = identity6
        actions[:, base + 9] = np.linspace(0.0, 1.0, H)
    diff = np.zeros((3, 16, 16), np.float32)
    diff[:, 4:8, 4:8] = 0.3
    return InspectionRecord(
        session=session, step=step, wall_time=1.7e9 + step,
        cameras={"base_0_rgb": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)},
        tactile_diff={"left_wrist_left": diff},
        state=_state(num_arms), actions=actions, action_convention="world_delta",
        timing={"infer_ms": 10.0 + step, "total_ms": 12.0 + step}, prompt="pick up the cup",
        probe={"latent_divergence": 0.25, "action_divergence": np.linspace(0, 1, H)} if probe else None,
    )


def test_saved_recording_has_documented_entities(tmp_path):
    inspector = Inspector(f"save:{tmp_path}")
    for step in range(3):
        inspector.submit(_record("robot-a", step, num_arms=1, probe=True))
        inspector.submit(_record("dual-b", step, num_arms=2, probe=False))
    inspector.close()
    assert inspector.stats()["logged"] == 6 and inspector.stats()["dropped"] == 0

    assert recording_ids(tmp_path / "robot-a.rrd") == ["robot-a"]
    single = read_rrd(tmp_path / "robot-a.rrd")
    for entity in ("/cameras/base_0_rgb", "/tactile/left_wrist_left", "/state", "/world/arm0/state",
                   "/world/arm0/chunk", "/chunk/arm0/gripper", "/timing/infer_ms", "/timing/total_ms",
                   "/probe/latent_divergence", "/probe/action_divergence"):
        assert sorted(single[entity]) == [0, 1, 2], entity
    assert "/world/arm1/chunk" not in single
    strip = single["/world/arm0/chunk"][2]["LineStrips3D:strips"][0]
    assert len(strip) == H
    # world_delta: the path starts at the state position and moves +5 cm in x
    np.testing.assert_allclose(strip[0], [0.4, 0.0, 0.3], atol=1e-6)
    np.testing.assert_allclose(strip[-1], [0.45, 0.0, 0.3], atol=1e-6)
    assert single["/timing/infer_ms"][1]["Scalars:scalars"] == [11.0]
    assert single["/probe/latent_divergence"][0]["Scalars:scalars"] == [0.25]
    image = single["/cameras/base_0_rgb"][0]["Image:format"][0]
    assert (image["width"], image["height"]) == (32, 24)

    dual = read_rrd(tmp_path / "dual-b.rrd")
    assert sorted(dual["/world/arm1/chunk"]) == [0, 1, 2]
    arm1 = dual["/world/arm1/chunk"][0]["LineStrips3D:strips"][0]
    np.testing.assert_allclose(arm1[0], [0.4, 0.1, 0.3], atol=1e-6)
    assert "/probe/action_divergence" not in dual


def test_joint_space_chunk_is_drawn_as_joint_targets(tmp_path):
    """A joint-space checkpoint's chunk is joints, not poses: each used dim of the absolute chunk
    (the element-wise deltas added to the joint state) is logged; no end-effector path is drawn."""
    import dataclasses

    state = np.zeros(32, np.float32)
    state[:7] = [0.1, -0.5, 0.4, 0.0, 0.2, 0.3, 0.8]  # six joints + a gripper
    actions = np.zeros((H, 32), np.float32)
    actions[:, 0] = np.linspace(0.0, 0.2, H)  # joint 0 moves by up to 0.2 rad
    actions[:, 6] = 0.25  # the gripper, absolute
    record = dataclasses.replace(_record("joint-c", 0, 1, False), state=state, actions=actions,
                                 action_convention="elementwise:6,-1", action_space="joint")
    inspector = Inspector(f"save:{tmp_path}")
    inspector.submit(record)
    inspector.close()
    entities = read_rrd(tmp_path / "joint-c.rrd")
    assert "/world/arm0/chunk" not in entities and "/timing/infer_ms" in entities

    def bars(entity: str) -> list[float]:
        value = next(v for k, v in entities[entity][0].items() if k.startswith("BarChart:values"))
        return value[0]["buffer"]

    np.testing.assert_allclose(bars("/chunk/dims/00"), 0.1 + np.linspace(0.0, 0.2, H), atol=1e-6)
    np.testing.assert_allclose(bars("/chunk/dims/06"), 0.25, atol=1e-7)
    assert "/chunk/dims/07" not in entities  # unused dims are not logged


def test_tactile_picture_is_mid_grey_without_contact():
    diff = np.zeros((3, 8, 8), np.float32)
    diff[0, 0, 0] = 2.0
    picture = tactile_picture(diff)
    assert picture.shape == (8, 8, 3) and picture.dtype == np.uint8
    assert picture[4, 4].tolist() == [127, 127, 127]
    assert picture[0, 0, 0] == 255


def test_full_queue_drops_and_counts(tmp_path):
    inspector = Inspector(f"save:{tmp_path}", queue_size=1)
    # The logging thread is slower than a tight loop of submits: some records must be dropped,
    # none may block, and every record is either logged or counted as dropped.
    for step in range(200):
        inspector.submit(_record("s", step, num_arms=1, probe=False))
    inspector.close()
    stats = inspector.stats()
    assert stats["dropped"] > 0
    assert stats["logged"] + stats["dropped"] == 200


def test_bad_spec_is_rejected():
    with pytest.raises(ValueError, match="--rerun"):
        Inspector("file:/tmp/x")


def test_server_logs_documented_entities_per_session(tmp_path):
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (40, 48, 3), dtype=np.uint8)
    touched = base.copy()
    touched[10:30, 10:30] = 255
    state = _state(1)
    with start_server("--preset", "tiny", "--rerun", f"save:{tmp_path}") as server:
        call(server.address, {"cmd": "reset", "session": "arm-a", "prompt": "pick up the cup"})
        for tactile, probe in ((base, True), (touched, True), (touched, False)):
            reply = call(server.address, {
                "cmd": "predict", "session": "arm-a", "state": state, "probe": probe,
                "images": {"base_0_rgb": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)},
                "tactile": {"left_wrist_left": tactile}})
            assert reply["status"] == "ok", reply
        assert call(server.address, {"cmd": "close", "session": "arm-a"})["closed"] is True
        deadline = time.monotonic() + 10  # the logging thread runs behind the replies
        while call(server.address, {"cmd": "info"})["rerun"]["logged"] < 3 and time.monotonic() < deadline:
            time.sleep(0.1)
        info = call(server.address, {"cmd": "info"})
        assert info["rerun"]["logged"] == 3 and info["rerun"]["dropped"] == 0
        assert server.stop() == 0
    entities = read_rrd(tmp_path / "arm-a.rrd")
    assert sorted(entities["/world/arm0/chunk"]) == [0, 1, 2]
    assert len(entities["/world/arm0/chunk"][0]["LineStrips3D:strips"][0]) == H
    assert sorted(entities["/probe/latent_divergence"]) == [0, 1]  # only the probed requests
    assert entities["/probe/latent_divergence"][0]["Scalars:scalars"][0] == pytest.approx(0.0, abs=1e-6)
    assert entities["/probe/latent_divergence"][1]["Scalars:scalars"][0] > 0
    image = entities["/tactile/left_wrist_left"]
    fmt = image[0]["Image:format"][0]
    assert (fmt["width"], fmt["height"]) == (16 * 14, 16 * 14)  # the model's tactile input size
    assert sorted(entities["/timing/infer_ms"]) == [0, 1, 2]
    assert "/prompt" in entities


def test_reused_session_name_gets_a_new_file(tmp_path):
    inspector = Inspector(f"save:{tmp_path}")
    inspector.submit(_record("robot", 0, num_arms=1, probe=False))
    inspector.close_session("robot")
    inspector.submit(_record("robot", 0, num_arms=1, probe=False))
    inspector.submit(_record("robot", 1, num_arms=1, probe=False))
    inspector.close()
    assert sorted(read_rrd(tmp_path / "robot.rrd")["/state"]) == [0]
    assert sorted(read_rrd(tmp_path / "robot.1.rrd")["/state"]) == [0, 1]
    assert recording_ids(tmp_path / "robot.1.rrd") == ["robot.1"]


def test_recording_files_are_an_injective_function_of_session_names(tmp_path):
    """No two sessions ever share a file: separators, dots, a reused name and names equal in their
    first 150 characters all get files of their own, and an existing file is never written over."""
    from client.inspection import recording_file_stem

    long_a, long_b = "x" * 200 + "a", "x" * 200 + "b"
    names = ["cell/1", "cell_1", "arm.1", "arm", "über", "%C3%BCber", long_a, long_b]
    stems = [recording_file_stem(n) for n in names]
    assert len(set(stems)) == len(names) and all("/" not in s and len(s) < 200 for s in stems)
    (tmp_path / f"{recording_file_stem('old')}.rrd").write_bytes(b"an earlier recording")
    inspector = Inspector(f"save:{tmp_path}")
    for step, name in enumerate([*names, "old"]):
        inspector.submit(_record(name, step, num_arms=1, probe=False))
    inspector.close_session("arm")
    inspector.submit(_record("arm", 50, num_arms=1, probe=False))  # the name reused: a new file
    inspector.close()
    assert (tmp_path / "old.rrd").read_bytes() == b"an earlier recording"
    files = sorted(p.name for p in tmp_path.glob("*.rrd"))
    assert len(files) == len(names) + 3  # + the old file, the new "old" and the reused "arm"
    for name in names:
        entities = read_rrd(tmp_path / f"{recording_file_stem(name)}.rrd")  # each readable, its own
        assert "/state" in entities
    assert recording_ids(tmp_path / "old.1.rrd") == ["old.1"]  # not merged with the earlier "old"
    assert sorted(read_rrd(tmp_path / "arm.1.rrd")["/state"]) == [50]


def _os_threads() -> int:
    return len(os.listdir("/proc/self/task"))


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads through /proc")
def test_closed_streams_release_their_threads(tmp_path):
    inspector = Inspector(f"save:{tmp_path}")
    inspector.submit(_record("warm-up", 0, num_arms=1, probe=False))
    inspector.close_session("warm-up")
    inspector.close_session("never-logged")  # nothing queued for it: costs nothing
    before = None
    for i in range(40):
        inspector.submit(_record(f"episode-{i}", 0, num_arms=1, probe=False))
        inspector.close_session(f"episode-{i}")
        if i == 4:
            _wait_idle(inspector)
            before = _os_threads()
    _wait_idle(inspector)
    after = _os_threads()
    stats = inspector.stats()
    inspector.close()
    assert stats["open_streams"] == 0 and stats["logged"] == 41
    assert after <= before + 1, f"{after - before} threads more after 35 more sessions were closed"
    assert len(list(tmp_path.glob("episode-*.rrd"))) == 40


def test_a_full_queue_never_blocks_a_close_and_the_close_follows_its_records(tmp_path):
    inspector = Inspector(f"save:{tmp_path}", queue_size=2)
    started = time.perf_counter()
    for step in range(50):
        inspector.submit(_record("ep", step, num_arms=1, probe=False))
        inspector.close_session("ep")
        inspector.submit(_record("ep", step, num_arms=1, probe=False))
    elapsed = time.perf_counter() - started
    inspector.close()
    assert elapsed < 1.0  # nothing waited for the logging thread
    stats = inspector.stats()
    assert stats["logged"] + stats["dropped"] == 100
    # Every file is complete (readable to its end): no record landed after its stream's close.
    files = sorted(tmp_path.glob("ep*.rrd"))
    assert files and all(read_rrd(path).get("/state") for path in files)


def _wait_idle(inspector: Inspector, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while inspector.stats()["queued"] or inspector.stats()["open_streams"]:
        assert time.monotonic() < deadline, inspector.stats()
        time.sleep(0.02)
    time.sleep(0.1)  # the last close finishing after its marker left the queue


def test_a_close_pipelined_behind_a_predict_ends_the_recording_after_its_last_step(tmp_path):
    """A DEALER sends predict, close, predict, close without waiting: each episode's steps land in
    its own complete file, none in an orphan."""
    import zmq

    from client.codec import packb, unpackb

    rng = np.random.default_rng(1)
    with start_server("--preset", "tiny", "--rerun", f"save:{tmp_path}", "--batch-wait-ms", "50") as server:
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(server.address)
        try:
            sent = []
            for _episode in range(2):
                for _step in range(2):
                    sent.append({"cmd": "predict", "session": "ep", "id": len(sent), "state": _state(1),
                                 "images": {"base_0_rgb": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)}})
                sent.append({"cmd": "close", "session": "ep", "id": len(sent)})
            for message in sent:
                sock.send(packb(message))
            replies = []
            while len(replies) < len(sent):
                assert sock.poll(30_000), f"only {len(replies)} replies"
                replies.append(unpackb(sock.recv()))
        finally:
            sock.close()
        assert [r["id"] for r in replies] == list(range(len(sent)))  # in the order sent
        assert all(r["status"] == "ok" for r in replies), replies
        assert server.stop() == 0
    assert sorted(p.name for p in tmp_path.glob("*.rrd")) == ["ep.1.rrd", "ep.rrd"]
    for name in ("ep.rrd", "ep.1.rrd"):
        assert sorted(read_rrd(tmp_path / name)["/state"]) == [0, 1]
