"""Rerun logging of what the policy saw and planned, off the inference path.

`Inspector.submit()` never blocks: records go through a bounded queue to one logging thread, and
when that thread falls behind, records are dropped and counted (`dropped`, reported by `info`).
One recording stream per session (recording id = session id); timelines `step` (the request index
in the episode) and `wall_time`.

Entity layout (documented in docs/inspection.md; used by the server and by n0-replay):

    cameras/<camera>                   Image     camera frame as received (RGB)
    tactile/<view>                     Image     contact difference, mid-grey = no change
    state                              BarChart  the 32-d state container
    world/arm<k>/state                 Points3D  end-effector position at the request (arm base frame)
    world/arm<k>/chunk                 LineStrips3D  predicted end-effector path, absolute (H points)
    chunk/arm<k>/gripper               BarChart  gripper channel over the chunk (H values)
    chunk/dims/<dd>                    BarChart  joint-space checkpoints instead of the two above: each
                                                 used container dim of the absolute chunk (H values)
    timing/<field>                     Scalars   decode_ms, queue_ms, preprocess_ms, infer_ms, total_ms
    probe/latent_divergence            Scalars   cosine distance of mean-pooled z, with vs touch removed
    probe/action_divergence            BarChart  per-step L2 distance of the two chunks (H values)
    prompt                             TextLog   the task prompt, when it changes
    warnings                           TextLog   e.g. a state whose rotation is not a pose
"""

from __future__ import annotations

import hashlib
import logging
import threading
from collections import OrderedDict, deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from kinematics.layout import GRIPPER, SLOT_DIM, infer_num_arms
from kinematics.relative import to_absolute

log = logging.getLogger(__name__)

MAX_REMEMBERED_NAMES = 4096  # spawn / connect: names whose recording count is kept

# Contact differences live in [-2, 2]; most contact signal is a small fraction of that range,
# so the picture is amplified before mapping to [0, 255] around mid-grey.
TACTILE_GAIN = 4.0


@dataclass
class _CloseMarker:
    session: str


@dataclass
class InspectionRecord:
    session: str
    step: int
    wall_time: float
    cameras: dict[str, np.ndarray]  # camera -> HxWx3 uint8
    tactile_diff: dict[str, np.ndarray]  # view -> (3, S, S) float32 in [-2, 2]
    state: np.ndarray  # (32,) float32, zero padded
    actions: np.ndarray  # (H, 32) chunk-relative, unnormalized
    action_convention: str
    timing: dict[str, float]
    prompt: str = ""
    probe: dict[str, object] | None = None
    action_space: str = "ee_pose"  # "joint": the absolute chunk is joint targets, drawn as such


def tactile_picture(diff: np.ndarray) -> np.ndarray:
    """(3, S, S) difference in [-2, 2] -> SxSx3 uint8, mid-grey where nothing changed."""
    img = 127.5 + np.transpose(diff, (1, 2, 0)) * (127.5 / 2.0) * TACTILE_GAIN
    return np.clip(img, 0, 255).astype(np.uint8)


RERUN_KINDS = ("spawn", "save", "connect")


def parse_rerun_spec(spec: str) -> tuple[str, str]:
    """`--rerun SPEC` -> (kind, argument): spawn, save:DIR or connect:URL. Raises `ValueError`
    naming the flag and what was expected; checked before anything slow starts (rerun itself is not
    imported here)."""
    kind, _, arg = spec.partition(":")
    if kind not in RERUN_KINDS or (kind == "save" and not arg):
        path_like = kind not in RERUN_KINDS and ("/" in spec or spec.startswith("."))
        hint = f"; to save recordings under {spec}: save:{spec}" if path_like else ""
        raise ValueError(f"--rerun: expected spawn, save:DIR or connect:URL, got {spec!r}{hint}")
    if kind == "save" and Path(arg).exists() and not Path(arg).is_dir():
        raise ValueError(f"--rerun {spec}: {arg} exists and is not a directory (expected a directory "
                         "for the .rrd files)")
    return kind, arg


class Inspector:
    """Rerun sink: `spawn`, `save:DIR` (one DIR/<session>.rrd per session) or `connect:URL`.

    A session name used again after its stream was closed (a new episode after `close`) gets a
    new recording, saved as DIR/<session>.1.rrd, .2.rrd, ..., never over the earlier one."""

    def __init__(self, spec: str, app_id: str = "n0-vtla", queue_size: int = 256) -> None:
        import rerun  # imported here: the server runs without it when inspection is off

        self._rr = rerun
        kind, arg = parse_rerun_spec(spec)
        self.kind, self.arg, self.app_id = kind, arg, app_id
        if kind == "save":
            Path(arg).mkdir(parents=True, exist_ok=True)
        if kind == "spawn":
            rerun.spawn(connect=False)  # one viewer for all sessions; streams connect to it below
        # One queue in order: records (at most `queue_size`; more are dropped and counted) and close
        # markers (never refused, so a close always lands after its session's last record).
        self.queue_size = queue_size
        self._items: deque[InspectionRecord | _CloseMarker | None] = deque()
        self._records_queued = 0
        self._cond = threading.Condition()
        self._submitted: set[str] = set()  # sessions with records since their last close marker
        self._streams: dict[str, object] = {}
        # Streams opened per name so far (spawn / connect: a reused name gets a new recording id);
        # bounded, as names are the peers' to choose. save:DIR numbers by the files already there.
        self._opened: OrderedDict[str, int] = OrderedDict()
        self._last_prompt: dict[str, str] = {}
        self.logged = 0
        self.dropped = 0
        self.failed = 0
        self.closed_streams = 0
        self._thread = threading.Thread(target=self._run, name="rerun-logger", daemon=True)
        self._thread.start()

    # -- called from the inference worker and the transport thread: never blocks -----------------
    def submit(self, record: InspectionRecord) -> None:
        with self._cond:
            if self._records_queued >= self.queue_size:
                self.dropped += 1
                dropped = self.dropped
            else:
                self._items.append(record)
                self._records_queued += 1
                self._submitted.add(record.session)
                self._cond.notify()
                return
        if dropped == 1 or dropped % 100 == 0:
            log.warning("rerun logging falls behind: %d records dropped so far", dropped)

    def close_session(self, session: str) -> None:
        """Flush and close the session's stream after its records queued so far (its .rrd file is
        complete afterwards). A session that logged nothing since its last close costs nothing."""
        with self._cond:
            if session not in self._submitted:
                return
            self._submitted.discard(session)
            self._items.append(_CloseMarker(session))
            self._cond.notify()

    def close(self, timeout_s: float = 10.0) -> None:
        with self._cond:
            self._items.append(None)
            self._cond.notify()
        self._thread.join(timeout_s)

    def stats(self) -> dict[str, int]:
        with self._cond:
            queued = self._records_queued
        return {"logged": self.logged, "dropped": self.dropped, "failed": self.failed, "queued": queued,
                "open_streams": len(self._streams)}

    # -- logging thread ------------------------------------------------------------------------
    def _next(self) -> InspectionRecord | _CloseMarker | None:
        with self._cond:
            while not self._items:
                self._cond.wait()
            item = self._items.popleft()
            if isinstance(item, InspectionRecord):
                self._records_queued -= 1
            return item

    def _run(self) -> None:
        while True:
            record = self._next()
            if record is None:
                break
            if isinstance(record, _CloseMarker):
                self._close_stream(record.session)
                continue
            try:
                self._log(record)
                self.logged += 1
            except Exception:  # a logging failure must never reach inference; it is counted and shown
                self.failed += 1
                log.exception("rerun logging failed for session %r step %d", record.session, record.step)
        for session in list(self._streams):
            self._close_stream(session)

    def _stream(self, session: str):
        rec = self._streams.get(session)
        if rec is None:
            rr = self._rr
            if self.kind == "save":
                # A name used before (in this process or by an earlier one writing here) gets the
                # next free ".N": an existing recording is never written over.
                stem, n = recording_file_stem(session), 0
                while (path := Path(self.arg) / f"{stem}{'' if n == 0 else f'.{n}'}.rrd").exists():
                    n += 1
            else:
                n = self._opened.pop(session, 0)
                self._opened[session] = n + 1
                while len(self._opened) > MAX_REMEMBERED_NAMES:
                    self._opened.popitem(last=False)
            rec = rr.RecordingStream(self.app_id, recording_id=session if n == 0 else f"{session}.{n}")
            if self.kind == "save":
                rec.save(str(path))
            elif self.kind == "connect":
                rec.connect_grpc(self.arg)
            else:
                rec.connect_grpc()
            self._streams[session] = rec
        return rec

    def _close_stream(self, session: str) -> None:
        rec = self._streams.pop(session, None)
        self._last_prompt.pop(session, None)
        if rec is None:
            return
        rec.flush()
        rec.disconnect()
        del rec
        # The SDK keeps a dropped Python recording alive (and its batcher threads running) until
        # orphaned recordings are swept; without this every closed session would cost two threads.
        from rerun_bindings import flush_and_cleanup_orphaned_recordings

        flush_and_cleanup_orphaned_recordings()
        self.closed_streams += 1

    def _log(self, r: InspectionRecord) -> None:
        rr = self._rr
        rec = self._stream(r.session)
        rec.set_time("step", sequence=r.step)
        rec.set_time("wall_time", timestamp=r.wall_time)
        if r.prompt != self._last_prompt.get(r.session):
            rec.log("prompt", rr.TextLog(r.prompt))
            self._last_prompt[r.session] = r.prompt
        for name, frame in r.cameras.items():
            rec.log(f"cameras/{name}", rr.Image(frame))
        for view, diff in r.tactile_diff.items():
            rec.log(f"tactile/{view}", rr.Image(tactile_picture(diff)))
        rec.log("state", rr.BarChart(r.state.astype(np.float64)))
        if r.action_space != "ee_pose":  # joint targets (or unknown): no end-effector path to draw
            targets = to_absolute(r.actions, r.state, r.action_convention)
            for dim in range(targets.shape[1]):
                if np.any(targets[:, dim]) or np.any(r.state[dim]):
                    rec.log(f"chunk/dims/{dim:02d}", rr.BarChart(targets[:, dim].astype(np.float64)))
            self._log_timing_and_probe(rec, r)
            return
        num_arms = infer_num_arms(r.state)
        try:
            path = to_absolute(r.actions, r.state, r.action_convention, num_arms=num_arms)  # (H, 32)
        except ValueError as exc:  # the state's rotation is not a valid rot6d: show the relative chunk
            rec.log("warnings", rr.TextLog(f"chunk shown relative to the state pose: {exc}", level="WARN"))
            path = r.actions
        for arm in range(num_arms):
            base = arm * SLOT_DIM
            rec.log(f"world/arm{arm}/state", rr.Points3D(r.state[None, base:base + 3]))
            rec.log(f"world/arm{arm}/chunk", rr.LineStrips3D([path[:, base:base + 3]]))
            rec.log(f"chunk/arm{arm}/gripper", rr.BarChart(path[:, base + GRIPPER].astype(np.float64)))
        self._log_timing_and_probe(rec, r)

    def _log_timing_and_probe(self, rec: Any, r: InspectionRecord) -> None:
        rr = self._rr
        for key, value in r.timing.items():
            rec.log(f"timing/{key}", rr.Scalars([float(value)]))
        if r.probe is not None:
            rec.log("probe/latent_divergence", rr.Scalars([float(r.probe["latent_divergence"])]))
            rec.log("probe/action_divergence",
                    rr.BarChart(np.asarray(r.probe["action_divergence"], dtype=np.float64)))


FILE_NAME_KEEP = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789-_")


def recording_file_stem(session: str) -> str:
    """An injective, file-system-safe stem for a session name: ASCII letters, digits, '-' and '_'
    stay, every other byte of its UTF-8 becomes %XX ('.' included, so the '.N' suffix of a reused
    name never collides with another session's name). A stem over 150 characters is cut and given
    '~' plus a SHA-256 prefix of the whole name ('~' appears nowhere else)."""
    stem = "".join(c if c in FILE_NAME_KEEP else "".join(f"%{b:02X}" for b in c.encode("utf-8"))
                   for c in session) or "%00"
    if len(stem) > 150:
        stem = stem[:150] + "~" + hashlib.sha256(session.encode("utf-8")).hexdigest()[:32]
    return stem

