"""The session mirror against a real redis-server: fenced writes, one round trip per predict,
validated reads (what Redis returns is never trusted)."""

from __future__ import annotations

import shutil
import time

import numpy as np
import pytest

from server.sessions import Session

pytest.importorskip("redis", reason="the mirror needs the fleet extra: pip install -e '.[fleet]'")

VIEWS = ("left_wrist_left", "left_wrist_right")
SHAPE = (3, 8, 8)


@pytest.fixture(scope="module")
def redis_url():
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not installed (Debian: apt-get install redis-server; .ci/run does)")
    from tests.fleet_harness import RedisProcess

    server = RedisProcess()
    yield server.url
    server.stop()


def _session(name: str, version: int, fill: float = 0.5) -> Session:
    session = Session(name)
    session.reset("ur5e", "pick", None)
    session.views = VIEWS[:1]
    session.baselines = {VIEWS[0]: np.full(SHAPE, fill, np.float32)}
    session.frame_shapes = {VIEWS[0]: (64, 64, 3)}
    session.version, session.step = version, 3
    return session


def test_a_stale_write_never_wins(redis_url):
    from server.mirror import SessionMirror

    mirror = SessionMirror(redis_url, 60.0, views=VIEWS, baseline_shape=SHAPE)
    newer, older = _session("fence", 5, fill=0.9), _session("fence", 4, fill=0.1)
    assert mirror.save(newer)
    assert not mirror.save(older)  # a late write of an older version: refused
    assert not mirror.save(_session("fence", 5, fill=0.2))  # the same version: refused too
    state = mirror.load("fence")
    assert state["version"] == 5 and state["baselines"][VIEWS[0]][0, 0, 0] == pytest.approx(0.9)
    assert mirror.stale_writes == 2
    # touch: the replica's copy at the stored version -> agreed (the step written); an older copy
    # -> the stored state comes back; a newer copy -> agreed, nothing read.
    newer.step = 7
    assert mirror.touch(newer) is True
    assert mirror.load("fence")["step"] == 8  # the step this predict leaves
    behind = _session("fence", 3)
    back = mirror.touch(behind)
    assert isinstance(back, dict) and back["version"] == 5
    assert mirror.touch(_session("fence", 6)) is True
    assert mirror.touch(_session("absent", 1)) is None
    mirror.client.close()


@pytest.mark.parametrize(("field", "value", "why"), [
    ("version", b"garbage", "not a number"),
    ("state", b"\xc1not msgpack", "does not decode"),
    ("baseline", np.zeros((3, 4, 4), np.float32), "not a finite float32 array"),
    ("baseline", np.full(SHAPE, np.nan, np.float32), "not a finite float32 array"),
    ("view", "elbow", "not views of this model"),
])
def test_what_redis_returns_is_validated_and_a_bad_session_is_lost(redis_url, field, value, why, caplog):
    import redis

    from client.codec import packb
    from server.mirror import SessionMirror

    name = f"bad-{field}-{why[:8]}"
    good = {"robot": None, "prompt": "pick", "declared_views": None, "views": [VIEWS[0]],
            "baselines": {VIEWS[0]: np.zeros(SHAPE, np.float32)}, "frame_shapes": {VIEWS[0]: [64, 64, 3]},
            "was_reset": True, "episode": "e1"}
    version, state = b"3", good
    if field == "version":
        version = value
    elif field == "baseline":
        state = {**good, "baselines": {VIEWS[0]: value}}
    elif field == "view":
        state = {**good, "views": [value]}
    blob = value if field == "state" else packb(state)
    client = redis.Redis.from_url(redis_url)
    client.hset(f"n0:session:{name}", mapping={"version": version, "state": blob, "step": 2})

    mirror = SessionMirror(redis_url, 60.0, views=VIEWS, baseline_shape=SHAPE)
    loaded = mirror.load(name) if field != "version" else mirror.touch(_session(name, 1))
    mirror.client.close()
    invalid = mirror.invalid
    assert loaded is None and invalid == 1
    assert not client.exists(f"n0:session:{name}")  # deleted: never used, never refreshed
    assert why in caplog.text


def test_steps_of_owned_sessions_are_written_in_the_background_and_a_newer_copy_is_noticed(redis_url):
    import threading

    from server.mirror import SessionMirror, StepWriter

    mirror = SessionMirror(redis_url, 60.0, views=VIEWS, baseline_shape=SHAPE)
    owned, changed = _session("owned", 2), _session("changed", 2)
    for session in (owned, changed):
        assert mirror.save(session)
    newer = _session("changed", 9)
    assert mirror.save(newer)  # another replica changed it meanwhile
    stale: list[tuple[str, int]] = []
    seen = threading.Event()
    writer = StepWriter(mirror, lambda name, version: (stale.append((name, version)), seen.set()))
    try:
        owned.step = changed.step = 11
        writer.mark(owned)
        writer.mark(changed)
        assert seen.wait(30), "the newer stored version was not noticed"
        assert stale == [("changed", 9)]
        assert mirror.load("owned")["step"] == 11  # the owned session's step, fenced by its version
        assert mirror.load("changed")["step"] == 3  # the newer copy is left as it is
        mirror.client.delete(mirror.key("owned"))  # Redis lost it: the next write stores it whole
        owned.step = 12
        writer.mark(owned)
        deadline = time.monotonic() + 30
        while mirror.load("owned") is None:
            assert time.monotonic() < deadline, "a session Redis lost was not written again"
            time.sleep(0.05)
        assert mirror.load("owned")["step"] == 12
    finally:
        writer.stop()
        mirror.client.close()
