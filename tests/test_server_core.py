"""The server's parts on their own (no server process): the batcher and its watchdog, the readers'
fairness and control lane, the connection book, the service core's exception ladder."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from client.protocol import PredictRequest, ProtocolError
from server.batching import Batcher, Job
from server.readers import Message, RequestReaders
from server.service import guarded
from server.sessions import SessionStore
from server.wire import ConnectionBook


class _Obs:
    def __init__(self, rows=1, name=""):
        self.rows = rows
        self.name = name


class _Outcome:  # what the worker reads of server.policy.Outcome
    actions = np.zeros((1, 1), np.float32)
    probe = None


def _job(session: str, i: int, rows: int = 1) -> Job:
    return Job(envelope=[session.encode()], session=session, received=time.perf_counter(),
               request=PredictRequest(cmd="predict", id=i), observation=_Obs(rows, f"{session}{i}"))


def _wait(condition, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.01)


class _Replies:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.items: list[tuple[Job, dict]] = []

    def __call__(self, job: Job, reply: dict) -> None:
        with self.lock:
            self.items.append((job, reply))

    def ids(self) -> list:
        with self.lock:
            return [reply.get("id") for _, reply in self.items]


def _finish(job, outcome, timing, rows):
    return {"status": "ok", "id": job.request.id, "rows": rows}


def test_batcher_takes_each_sessions_oldest_job_only():
    batches: list[list[str]] = []
    gate = threading.Event()

    def infer(observations):
        gate.wait(10)
        batches.append([o.name for o in observations])
        return [_Outcome() for _ in observations]

    replies = _Replies()
    batcher = Batcher(infer, _finish, replies, max_batch=3, batch_wait_s=0.05)
    batcher.start()
    try:
        for i, session in enumerate(["a", "a", "b", "c", "d", "b"]):
            batcher.submit(_job(session, i))
        gate.set()
        _wait(lambda: len(replies.ids()) == 6)
        ids = replies.ids()
        assert batches[0] == ["a0", "b2", "c3"]
        assert all(len({name[0] for name in batch}) == len(batch) for batch in batches)
        assert ids.index(0) < ids.index(1) and ids.index(2) < ids.index(5)
    finally:
        batcher.stop()


def test_batches_keep_session_order_rows_and_one_job_per_session():
    """The queue taken apart batch by batch (no worker thread): every job once, each session's in
    order, at most max_batch rows (a probe's two included) and one job of a session per batch."""
    rng = np.random.default_rng(4)
    batcher = Batcher(lambda observations: [], _finish, _Replies(), max_batch=5, max_queue=10_000)
    sessions = [f"s{i}" for i in range(40)]
    for i in range(3000):
        batcher.submit(_job(sessions[int(rng.integers(0, len(sessions)))], i, rows=int(rng.integers(1, 3))))
    taken: list[Job] = []
    while batcher.queued():
        batch = batcher._take_batch()
        assert batch and sum(j.rows for j in batch) <= 5 and len({j.session for j in batch}) == len(batch)
        taken.extend(batch)
    assert sorted(j.request.id for j in taken) == list(range(3000))
    for session in sessions:
        ids = [j.request.id for j in taken if j.session == session]
        assert ids == sorted(ids)


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the injected death
def test_a_dead_worker_is_restarted_and_its_predicts_answered():
    """An exception past every handler ends the worker thread; the watchdog replaces it, answers
    the predicts it held `internal`, and the next predicts are served."""
    calls = {"n": 0}

    def infer(observations):
        calls["n"] += 1
        if calls["n"] == 1:
            raise SystemExit("injected: the worker thread ends here")  # not an Exception: no handler takes it
        return [_Outcome() for _ in observations]

    replies = _Replies()
    batcher = Batcher(infer, _finish, replies, max_batch=2, batch_wait_s=0.0)
    batcher.start()
    try:
        batcher.submit(_job("a", 0))
        _wait(lambda: not batcher.alive)
        assert batcher.watch() is True and batcher.restarts == 1
        assert replies.items[0][1]["code"] == "internal" and replies.items[0][1]["id"] == 0
        batcher.submit(_job("a", 1))
        _wait(lambda: len(replies.ids()) == 2)
        assert replies.items[1][1] == {"status": "ok", "id": 1, "rows": 1}
        assert batcher.watch() is False  # alive: nothing to do
    finally:
        batcher.stop()


def test_a_failing_reply_is_that_requests_reply():
    """`finish` raising for one job (a reply that cannot be built) answers that job through the
    ladder; its batch companions and the worker carry on."""
    from server.service import guarded as ladder

    def finish(job, outcome, timing, rows):
        def work():
            if job.request.id == 1:
                raise ValueError("cannot build this one")
            return {"status": "ok", "id": job.request.id}
        return ladder(work, job.request.id)

    replies = _Replies()
    batcher = Batcher(lambda obs: [_Outcome() for _ in obs], finish, replies, max_batch=4, batch_wait_s=0.05)
    batcher.start()
    try:
        for i, session in enumerate("abc"):
            batcher.submit(_job(session, i))
        _wait(lambda: len(replies.ids()) == 3)
        by_id = {reply["id"]: reply for _, reply in replies.items}
        assert by_id[1]["code"] == "internal" and "cannot build" in by_id[1]["message"]
        assert by_id[0]["status"] == by_id[2]["status"] == "ok"
        assert batcher.alive
    finally:
        batcher.stop()


def test_the_ladder_names_the_field_or_says_internal():
    from client.protocol import bad_request

    def refuse():
        raise bad_request("state: expected finite numbers", "state")

    assert guarded(refuse, 7) == {"status": "error", "code": "bad_request", "field": "state", "id": 7,
                                  "message": "state: expected finite numbers"}

    def bug():
        raise KeyError("x")

    reply = guarded(bug)
    assert reply["code"] == "internal" and "KeyError" in reply["message"]


def test_the_control_lane_takes_only_what_needs_no_decoding():
    from server.service import is_control

    assert is_control({"cmd": "ping"}) and is_control({"cmd": "reset", "session": "a"})
    assert is_control({"cmd": 7}) and is_control([1, 2]) and is_control({"cmd": np.zeros(3)})  # refused
    assert not is_control({"cmd": "predict"}) and not is_control({"state": [0.0]})  # reference: a predict
    assert not is_control({"cmd": "ping", "observation/image": b""})


# ---- readers ------------------------------------------------------------------------------------


def _message(peer: bytes, seq: int, body: bytes = b"x", nbytes: int = 10_000) -> Message:
    return Message([peer], [body], 0.0, nbytes, seq)


def test_readers_keep_each_connections_order_and_answer_a_failed_handler():
    seen, gate = [], threading.Event()
    failed = []

    def handle(message):
        gate.wait(10)
        seen.append((message.peer, message.seq))
        if message.body == [b"boom"]:
            raise RuntimeError("a bug")

    readers = RequestReaders(handle, lambda m: False, threads=1, on_failure=failed.append)
    readers.start()
    try:
        for seq, body in enumerate([b"x", b"boom", b"x"]):
            assert readers.submit(_message(b"A", seq, body))
        gate.set()
        _wait(lambda: len(seen) == 3)
        assert seen == [(b"A", 0), (b"A", 1), (b"A", 2)]
        assert [m.seq for m in failed] == [1]
    finally:
        readers.stop()


def test_readers_serve_a_cheap_connection_before_a_costly_ones_backlog():
    """Start-time fair queueing over reader CPU: a connection whose messages burn CPU falls behind,
    so a bystander's message is read next, not after the whole backlog."""
    seen = []
    first, hold, held, release = threading.Event(), threading.Event(), threading.Event(), threading.Event()

    def handle(message):
        seen.append(message.peer)
        if message.peer.startswith(b"hostile"):
            end = time.thread_time() + 0.02  # costly: 20 ms of CPU
            while time.thread_time() < end:
                pass
        if len(seen) == 1:
            first.wait(10)
        if hold.is_set() and not held.is_set():  # the reader stops inside one hostile message
            held.set()
            release.wait(30)

    readers = RequestReaders(handle, lambda m: False, threads=1)
    readers.start()
    try:
        for k in range(4):  # four hostile connections, eight costly messages each
            for seq in range(8):
                readers.submit(_message(b"hostile%d" % k, seq))
        first.set()
        _wait(lambda: len(seen) >= 8)  # every hostile connection has used CPU by now
        hold.set()
        assert held.wait(30)
        before = len(seen)
        readers.submit(_message(b"bystander", 0))
        release.set()
        _wait(lambda: b"bystander" in seen)
        # Read next, not after the four hostile connections' next messages as a round robin would.
        assert seen.index(b"bystander") == before, seen
    finally:
        release.set()
        readers.stop()


def test_small_messages_take_the_control_lane_and_predicts_go_back():
    """A small message is read by the control reader even while every general reader is busy;
    one the control lane hands back is read by a general reader, in its connection's order."""
    busy = threading.Event()
    release = threading.Event()
    order = []

    def handle(message):
        order.append(("general", message.peer, message.seq))
        if message.peer == b"heavy":
            busy.set()
            release.wait(10)

    def control(message):
        if message.body == [b"predict"]:
            return False
        order.append(("control", message.peer, message.seq))
        return True

    readers = RequestReaders(handle, control, threads=1)
    readers.start()
    try:
        readers.submit(_message(b"heavy", 0, nbytes=1 << 20))
        assert busy.wait(10)
        readers.submit(_message(b"pinger", 0, b"ping", nbytes=20))
        _wait(lambda: ("control", b"pinger", 0) in order)  # answered while the general reader is held
        readers.submit(_message(b"pinger", 1, b"predict", nbytes=20))
        readers.submit(_message(b"pinger", 2, b"ping", nbytes=20))
        time.sleep(0.2)
        assert ("control", b"pinger", 2) not in order  # waits behind its own predict
        release.set()
        _wait(lambda: ("control", b"pinger", 2) in order)
        assert order.index(("general", b"pinger", 1)) < order.index(("control", b"pinger", 2))
    finally:
        release.set()
        readers.stop()


# ---- the connection book ---------------------------------------------------------------------


def test_the_book_releases_in_arrival_order_and_bounds_each_connection():
    sent = []
    book = ConnectionBook(sent.append, max_outstanding=3, max_bytes=4000)
    assert [book.admit(b"A", 10) for _ in range(3)] == [0, 1, 2]
    assert "3 replies not yet sent" in book.admit(b"A", 10)
    assert book.admit(b"B", 900) == 0
    assert "a connection" in book.admit(b"B", 900)  # B's second request beyond its quarter
    book.deliver(b"A", 2, [b"A2"])
    book.deliver(b"A", 0, [b"A0"])
    assert sent == [[b"A0"]]
    book.deliver(b"A", 1, [b"A1"])
    assert sent == [[b"A0"], [b"A1"], [b"A2"]]
    book.deliver(b"A", 1, [b"again"])  # a second reply is dropped, never sent out of order
    assert sent[-1] == [b"A2"] and book.outstanding(b"A") == 0
    # Decoding grows what a request holds: charged, and refused past the bound.
    assert book.charge(b"B", 0, 50) is None
    assert book.admit(b"C", 10) == 0
    assert "requests in flight hold" in book.charge(b"C", 0, 10_000)
    book.deliver(b"B", 0, [b"B0"])
    book.deliver(b"C", 0, [b"C0"])
    assert book.nbytes == 0 and len(book) == 0


def test_session_quota_per_owner():
    store = SessionStore(max_sessions=10, ttl_s=60.0, max_per_owner=2)
    store.open("a", b"peer1")
    store.open("b", b"peer1")
    with pytest.raises(ProtocolError) as err:
        store.open("c", b"peer1")
    assert err.value.code == "overloaded" and err.value.field == "session"
    assert "limit 2 a connection" in err.value.message
    store.open("a", b"peer1")  # an existing session: no new share
    store.open("c", b"peer2")  # another owner has its own share
    store.close("a")
    store.open("d", b"peer1")  # closing frees a share
    assert len(store) == 3


def test_a_fleet_that_cannot_be_placed_is_refused_in_one_line():
    from server.config import FleetConfig
    from server.fleet import _missing_resources

    assert _missing_resources({"CPU": 2.0}, FleetConfig(replicas=2, cpus_per_replica=1.0), 0.0) is None
    says = _missing_resources({"CPU": 2.0}, FleetConfig(replicas=4, cpus_per_replica=1.0), 0.0)
    assert "needs 4 CPUs; the Ray cluster has 2" in says
    says = _missing_resources({"CPU": 64.0, "GPU": 1.0}, FleetConfig(replicas=2), 1.0)
    assert "needs 2 GPUs; the Ray cluster has 1" in says


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # the injected death
def test_n0_serve_replaces_a_worker_killed_by_an_injected_exception():
    """A real n0-serve (in this process, the tiny preset, real sockets): an exception no handler
    takes ends the inference worker mid-predict; that predict is answered `internal`, the watchdog
    starts a new worker, and the next predicts of every session are served."""
    import zmq

    from client.codec import packb, unpackb
    from server.config import ServerConfig
    from server.policy import Policy
    from server.transport import Server

    policy = Policy.load("tiny", device="cpu")
    real_infer, calls = policy.infer, {"n": 0}

    def infer(batch):
        calls["n"] += 1
        if calls["n"] == 1:
            raise SystemExit("injected inside the worker")
        return real_infer(batch)

    policy.infer = infer
    server = Server(policy, ServerConfig(bind="tcp://127.0.0.1:0", batch_wait_ms=0.0, log_interval_s=3600))
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(server.address)
    try:
        def ask(message):
            sock.send(packb(message))
            assert sock.poll(120_000), f"no reply to {message['cmd']}"
            return unpackb(sock.recv())

        image = np.zeros((32, 32, 3), np.uint8)
        predict = {"cmd": "predict", "session": "a", "images": {"base_0_rgb": image}, "state": [0.0] * 10}
        first = ask(predict)
        assert first["status"] == "error" and first["code"] == "internal", first
        assert "restarted" in first["message"]
        for session in ("a", "b"):
            reply = ask({**predict, "session": session})
            assert reply["status"] == "ok" and reply["actions"].shape == (50, 32), reply
        assert ask({"cmd": "info"})["worker_restarts"] == 1
    finally:
        sock.close()
        server.stop()
        thread.join(60)
