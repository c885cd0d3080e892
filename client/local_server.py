"""Start `n0-serve` as a subprocess on a free loopback port, and make one-off calls to it.

    server = start_server("--preset", "tiny", "--max-batch", "4")
    reply = call(server.address, {"cmd": "ping"})
    server.stop()

For tests, benchmarks, evaluation scripts and examples: `start_server` binds a free 127.0.0.1
port (`--bind tcp://127.0.0.1:0`, unless the args name a `--bind`), waits until the server
answers `ping`, and kills it if it does not come up in time. The server runs in its own process,
so this module needs no torch.
"""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zmq

from client.codec import packb, unpackb

LISTENING = "n0-serve listening on "


class ServerProcess:
    """A running `n0-serve`; `.address` is its tcp://127.0.0.1:PORT endpoint."""

    def __init__(self, proc: subprocess.Popen, address: str, log_path: Path) -> None:
        self.proc = proc
        self.address = address
        self.log_path = log_path

    def log(self) -> str:
        """What the server has written to stderr so far."""
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 30.0) -> int:
        """SIGTERM, wait for a graceful exit; returns the exit code (kills on timeout)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def __enter__(self) -> ServerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.kill()


class ServerStartError(RuntimeError):
    """`n0-serve` exited or did not come up; the message ends with the last line it logged (for a
    checkpoint that does not load, its one-line reason), `log` holds all of it."""

    def __init__(self, what: str, log_path: Path, program: str = "n0-serve") -> None:
        self.log = log_path.read_text(errors="replace")
        lines = [line for line in self.log.splitlines() if line.strip()]
        last = lines[-1] if lines else "(nothing logged)"
        super().__init__(f"{program} {what}: {last} (full log: {log_path})")


def start_server(*args: str, timeout_s: float = 180.0, ping: bool = True) -> ServerProcess:
    """Start `n0-serve *args` on a free loopback port and wait for it to answer `ping`.

    ping=False returns once the address is known (for servers a plain socket cannot reach, e.g. CURVE)."""
    argv = [*_n0_serve(), *args]
    if "--bind" not in args:
        argv += ["--bind", "tcp://127.0.0.1:0"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with tempfile.NamedTemporaryFile(prefix="n0-serve-", suffix=".log", delete=False) as log_file:
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=log_file, env=env, text=True)
    log_path = Path(log_file.name)
    deadline = time.monotonic() + timeout_s
    try:
        address = _read_address(proc, deadline, log_path)
        server = ServerProcess(proc, address, log_path)
        while ping:
            try:
                if call(address, {"cmd": "ping"}, timeout_s=2.0).get("status") == "ok":
                    return server
            except TimeoutError:
                pass
            if time.monotonic() > deadline or proc.poll() is not None:
                raise ServerStartError("did not answer ping", log_path)
        return server
    except BaseException:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        raise


def _n0_serve() -> list[str]:
    """The installed console script (what users run); the module when it is not installed."""
    script = Path(sys.executable).parent / "n0-serve"
    if script.exists():
        return [str(script)]
    found = shutil.which("n0-serve")
    return [found] if found else [sys.executable, "-m", "server.cli"]


def _read_address(proc: subprocess.Popen, deadline: float, log_path: Path) -> str:
    line = wait_for_line(proc, lambda text: text.startswith(LISTENING), deadline, log_path)
    return line[len(LISTENING):].strip()


def wait_for_line(proc: subprocess.Popen, done: Callable[[str], bool], deadline: float, log_path: Path,
                  program: str = "n0-serve", on_line: Callable[[str], None] | None = None) -> str:
    """Read a text-mode child's stdout until `done` holds for a line, which is returned. Every line,
    then and later, goes to `on_line` (the child's output is drained until it ends, so a chatty child
    never blocks on a full pipe). ServerStartError (naming `program`) when the child's output ends
    first or `deadline` (time.monotonic) passes.

    The lines are read on a thread of their own: a blocking read cannot hold up the caller past its
    deadline, and lines that arrive together (held in the reader's buffer, where polling the pipe
    cannot see them) are all seen."""
    assert proc.stdout is not None
    lines: queue.Queue[str | None] = queue.Queue()
    waiting = threading.Event()
    waiting.set()

    def read() -> None:
        for line in proc.stdout:
            if on_line is not None:
                on_line(line)
            if waiting.is_set():
                lines.put(line)
        lines.put(None)  # the end of its output

    threading.Thread(target=read, name=f"{program}-stdout", daemon=True).start()
    try:
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = lines.get(timeout=min(left, 0.5))
            except queue.Empty:
                continue
            if line is None:
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    raise ServerStartError("closed its output", log_path, program) from None
                raise ServerStartError(f"exited with status {proc.returncode}", log_path, program)
            if done(line):
                return line
        raise ServerStartError("did not start in time", log_path, program)
    finally:
        waiting.clear()


def call(address_or_socket: str | zmq.Socket, msg: Any, timeout_s: float = 30.0, raw: bool = False) -> Any:
    """Send one request (a message to encode, or raw bytes with raw=True) and return the decoded reply.

    With an address, a fresh DEALER on a context of its own is used and closed (a one-shot request
    does not depend on the state of the process's shared context); raises TimeoutError when no reply
    comes."""
    own = isinstance(address_or_socket, str)
    ctx = zmq.Context() if own else None
    sock = ctx.socket(zmq.DEALER) if ctx is not None else address_or_socket
    try:
        if own:
            sock.setsockopt(zmq.LINGER, 0)
            sock.setsockopt(zmq.SNDTIMEO, int(timeout_s * 1000))
            sock.connect(address_or_socket)
        try:
            sock.send(msg if raw else packb(msg))
        except zmq.Again:
            raise TimeoutError(f"could not send within {timeout_s} s") from None
        if not sock.poll(int(timeout_s * 1000)):
            raise TimeoutError(f"no reply within {timeout_s} s")
        return unpackb(sock.recv())
    finally:
        if ctx is not None:
            sock.close(linger=0)
            ctx.term()
