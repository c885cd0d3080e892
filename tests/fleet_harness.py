"""Local fleet processes for the tests and benchmarks: a throwaway redis-server and `n0-fleet`."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

START_TIMEOUT_S = 300.0


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RedisProcess:
    """A throwaway `redis-server` on a free loopback port, no persistence."""

    def __init__(self, binary: str = "redis-server", timeout_s: float = 20.0) -> None:
        import redis

        self.port = _free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc = subprocess.Popen([binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no"], stdout=subprocess.DEVNULL)
        client = redis.Redis(port=self.port)
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                client.ping()
                return
            except redis.ConnectionError:
                if time.monotonic() > deadline or self.proc.poll() is not None:
                    self.stop()
                    raise RuntimeError(f"redis-server did not start on port {self.port}") from None
                time.sleep(0.1)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


class FleetProcess:
    """`n0-fleet ARGS` as a child process: its front doors' (pid, address), stdout lines, stderr log."""

    def __init__(self, *args: str, log_path: str | None = None) -> None:
        from client.local_server import wait_for_line

        self.log_path = log_path or tempfile.mkstemp(prefix="n0-fleet-", suffix=".log")[1]
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen([sys.executable, "-m", "server.fleet", *args], stdout=subprocess.PIPE,
                                     stderr=self._log, text=True, start_new_session=True,
                                     env={**os.environ, "RAY_DEDUP_LOGS": "0"})
        self.doors: list[tuple[int, str]] = []
        self.lines: list[str] = []

        def seen(line: str) -> None:
            self.lines.append(line)
            if line.startswith("n0-fleet front door pid"):
                words = line.split()
                self.doors.append((int(words[4]), words[-1]))

        try:  # the reader goes on collecting the lines that follow
            wait_for_line(self.proc, lambda line: line.startswith("n0-fleet ready"),
                          time.monotonic() + START_TIMEOUT_S, Path(self.log_path), "n0-fleet", seen)
        except BaseException:
            self.stop()
            raise

    @property
    def addresses(self) -> list[str]:
        return [address for _, address in self.doors]

    def log(self) -> str:
        with open(self.log_path) as f:
            return f.read()

    def stop(self, timeout_s: float = 90.0) -> None:
        """SIGTERM (doors, then replicas and the local Ray cluster stop), SIGKILL to the group if stuck."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
        self._log.close()


