"""Careless input and Ctrl-C, as a user meets them: every command run as a real process.

A mistake on the command line ends in one line on stderr (`PROG: error: ...`, exit status 2, no
traceback), naming the flag; n0-serve says so before it imports torch or loads the model. Ctrl-C
ends `n0-replay`, `n0-check` and the example control loop in one line with exit status 130; the
loop stops the arm first and closes its session."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zmq

from client import codec
from client.n0_client import N0Client
from tests.conftest import REPO, start_server
from tests.test_client import Router

EXAMPLE = str(REPO / "examples" / "control_loop.py")
# Records, as the process exits, whether torch was ever imported (the checks come before it).
TORCH_PROBE = ("import atexit, os, sys; atexit.register(lambda: open(os.environ['N0_TORCH_PROBE'], 'w')"
               ".write('torch' if 'torch' in sys.modules else 'no torch')); ")


def entry(module: str, func: str = "main", prelude: str = "") -> str:
    """Python code that runs a console script's entry point with sys.argv[1:]."""
    return f"{prelude}import sys; from {module} import {func}; sys.exit({func}(sys.argv[1:]))"


def default_sigint() -> None:
    """A child started from a non-interactive shell inherits SIGINT ignored; a terminal's does not."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def run(argv: list[str], timeout: float = 120.0, env: dict[str, str] | None = None
        ) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, timeout=timeout, cwd=REPO,
                          env={**os.environ, **(env or {})})


def one_line(returncode: int, stderr: str, status: int, prefix: str, *needles: str) -> str:
    """stderr is one line (besides the commands' INFO log lines) that starts with `prefix`, has every
    needle, and no traceback; the exit status is `status`."""
    lines = [line for line in stderr.splitlines() if " INFO " not in line]
    assert returncode == status, stderr
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    assert len(lines) == 1 and lines[0].startswith(prefix), stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def free_port() -> int:
    sock = zmq.Context.instance().socket(zmq.ROUTER)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    sock.close(linger=0)
    return port


def serve_without_loading(tmp_path: Path, *args: str) -> tuple[subprocess.CompletedProcess, str]:
    """Run n0-serve with `args`; returns the process and whether torch was imported."""
    probe = tmp_path / "torch-probe"
    proc = run([sys.executable, "-c", entry("server.cli", prelude=TORCH_PROBE), *args],
               env={"N0_TORCH_PROBE": str(probe)})
    assert "loading" not in proc.stderr, proc.stderr  # the model was never loaded
    return proc, probe.read_text()


# ------------------------------------------------------------------ --server: HOST:PORT, or one line
def test_host_port_without_tcp_is_taken_as_tcp():
    from client.cli import bind_address, server_address

    assert server_address("127.0.0.1:5556") == "tcp://127.0.0.1:5556"
    assert server_address("tcp://[::1]:5556") == "tcp://[::1]:5556"
    assert server_address("ipc:///tmp/n0.sock") == "ipc:///tmp/n0.sock"
    assert bind_address("tcp://127.0.0.1:0") == "tcp://127.0.0.1:0"
    assert bind_address("0.0.0.0:*") == "tcp://0.0.0.0:*"


@pytest.mark.slow
def test_replay_takes_host_port_and_says_nothing_answers_there(tmp_path):
    from tests.synthetic import write_synthetic_dataset

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=1, length=20, baseline_s=0.2)
    port = free_port()
    proc = run([sys.executable, "-c", entry("episodes.replay"), str(dataset), "--server",
                f"127.0.0.1:{port}"])
    one_line(proc.returncode, proc.stderr, 2, "n0-replay: error:", f"nothing answers at tcp://127.0.0.1:{port}")


@pytest.mark.slow
@pytest.mark.parametrize("command, prog", [
    ([sys.executable, "-c", entry("episodes.replay"), "DATASET"], "n0-replay"),
    ([sys.executable, EXAMPLE], "control_loop.py"),
])
@pytest.mark.parametrize("server, needles", [
    ("localhost", ("argument --server", "expected tcp://HOST:PORT or HOST:PORT", "'localhost'")),
    ("127.0.0.1:99999", ("argument --server", "port 99999", "1..65535")),
    ("http://127.0.0.1:5556", ("argument --server", "not a ZeroMQ transport")),
])
def test_a_server_address_that_is_no_endpoint_is_one_line(tmp_path, command, prog, server, needles):
    command = [str(tmp_path) if part == "DATASET" else part for part in command]
    proc = run([*command, "--server", server])
    one_line(proc.returncode, proc.stderr, 2, f"{prog}: error:", *needles)


@pytest.mark.slow
@pytest.mark.parametrize("args, needles", [
    (["--chunks", "0"], ("argument --chunks", "at least 1")),
    (["--timeout", "-1"], ("argument --timeout", "positive")),
    (["--platform", "ur6"], ("argument --platform", "invalid choice", "'ur6'")),
])
def test_example_refuses_unusable_numbers_in_one_line(args, needles):
    proc = run([sys.executable, EXAMPLE, *args])
    one_line(proc.returncode, proc.stderr, 2, "control_loop.py: error:", *needles)


@pytest.mark.slow
def test_replay_refuses_a_rerun_spec_that_is_a_path_in_one_line(tmp_path):
    proc = run([sys.executable, "-c", entry("episodes.replay"), str(tmp_path), "--rerun",
                str(tmp_path / "x")])
    one_line(proc.returncode, proc.stderr, 2, "n0-replay: error:", "--rerun", f"save:{tmp_path / 'x'}")


# ------------------------------------------------------------------ n0-serve: checked before torch
@pytest.mark.slow
def test_serve_refuses_a_rerun_spec_that_is_a_path_before_loading(tmp_path):
    proc, torch = serve_without_loading(tmp_path, "--rerun", str(tmp_path / "x"), "--bind", "tcp://127.0.0.1:0")
    one_line(proc.returncode, proc.stderr, 2, "n0-serve: error:", "--rerun", "spawn, save:DIR or connect:URL",
             f"save:{tmp_path / 'x'}")
    assert torch == "no torch"


@pytest.mark.slow
def test_serve_refuses_a_port_outside_the_tcp_range(tmp_path):
    proc, torch = serve_without_loading(tmp_path, "--bind", "tcp://127.0.0.1:99999")
    one_line(proc.returncode, proc.stderr, 2, "n0-serve: error:", "argument --bind", "99999", "1..65535")
    assert torch == "no torch"


@pytest.mark.slow
def test_serve_reports_a_port_in_use_before_loading(tmp_path):
    ctx = zmq.Context()
    taken = ctx.socket(zmq.ROUTER)
    port = taken.bind_to_random_port("tcp://127.0.0.1")
    try:
        proc, torch = serve_without_loading(tmp_path, "--bind", f"127.0.0.1:{port}")
    finally:
        taken.close(linger=0)
        ctx.term()
    one_line(proc.returncode, proc.stderr, 2, "n0-serve: error:", f"--bind tcp://127.0.0.1:{port}",
             "Address already in use")
    assert torch == "no torch"


@pytest.mark.slow
@pytest.mark.parametrize("make, needles", [
    (lambda root: root / "nowhere", ("--checkpoint", "no such directory")),
    (lambda root: root, ("cannot load", "missing config.json")),
])
def test_serve_reports_a_checkpoint_that_is_not_one_before_loading(tmp_path, make, needles):
    (tmp_path / "empty").mkdir()
    proc, torch = serve_without_loading(tmp_path, "--checkpoint", str(make(tmp_path / "empty")))
    one_line(proc.returncode, proc.stderr, 2, "n0-serve: error:", *needles)
    assert torch == "no torch"


@pytest.mark.slow
def test_serve_with_valid_input_still_loads(tmp_path):
    """The probe bind lets the port go: the same port is then bound by the server itself."""
    port = free_port()
    with start_server("--preset", "tiny", "--bind", f"127.0.0.1:{port}") as server:
        assert server.address == f"tcp://127.0.0.1:{port}"
        server.stop()


# ------------------------------------------------------------------ n0-keys
@pytest.mark.slow
def test_keys_refuses_a_file_as_its_directory(tmp_path):
    a_file = tmp_path / "a-file"
    a_file.write_text("not a directory")
    proc = run([sys.executable, "-c", entry("client.security"), "server", "--dir", str(a_file)])
    one_line(proc.returncode, proc.stderr, 2, "n0-keys: error:", f"--dir {a_file}", "not a directory")
    proc = run([sys.executable, "-c", entry("client.security"), "cell/2", "--dir", str(tmp_path)])
    one_line(proc.returncode, proc.stderr, 2, "n0-keys: error:", "'cell/2'", "--dir")


# ------------------------------------------------------------------ a front door started by hand
@pytest.mark.parametrize("args, env, needles", [
    (["--replicas", "1"], {"N0_FLEET_TOKEN": "t"}, ("give --redis", "--ray-address")),
    (["--replicas", "1", "--redis", "redis://127.0.0.1:1/0"], {"N0_FLEET_TOKEN": ""},
     ("$N0_FLEET_TOKEN is not set",)),
])
def test_a_front_door_missing_its_registry_or_token_is_one_line(args, env, needles):
    proc = run([sys.executable, "-m", "server.front_door", *args], env=env)
    one_line(proc.returncode, proc.stderr, 2, "python -m server.front_door: error:", *needles)


@pytest.mark.parametrize("args, env, needles", [
    (["--preset", "tiny"], {"N0_FLEET_TOKEN": "t"}, ("give --redis",)),
    (["--preset", "tiny", "--redis", "redis://127.0.0.1:1/0"], {"N0_FLEET_TOKEN": ""},
     ("$N0_FLEET_TOKEN is not set",)),
    (["--preset", "tiny", "--redis", "http://127.0.0.1:1/0"], {"N0_FLEET_TOKEN": "t"},
     ("--redis http://127.0.0.1:1/0",)),
    (["--preset", "nonesuch", "--redis", "redis://127.0.0.1:1/0"], {"N0_FLEET_TOKEN": "t"},
     ("--preset 'nonesuch'",)),
])
def test_a_replica_started_by_hand_refuses_careless_input_in_one_line(args, env, needles):
    proc = run([sys.executable, "-m", "server.replica", *args], env=env)
    one_line(proc.returncode, proc.stderr, 2, "python -m server.replica: error:", *needles)


# ------------------------------------------------------------------ the example against a real server
@pytest.fixture(scope="module")
def default_server():
    with start_server() as server:  # the bundled grasp-tiny: one arm
        yield server
        server.stop()


@pytest.mark.slow
def test_example_refuses_a_dual_arm_platform_for_a_single_arm_model_in_one_line(default_server):
    proc = run([sys.executable, EXAMPLE, "--server", default_server.address, "--platform", "dual_ur5e"])
    one_line(proc.returncode, proc.stderr, 2, "control_loop.py: error:", "--platform dual_ur5e", "2 arm(s)",
             "'grasp-tiny'", "single-arm model", "right_wrist_0_rgb")


@pytest.mark.slow
def test_example_takes_host_port_and_runs(default_server):
    proc = run([sys.executable, EXAMPLE, "--server", default_server.address.removeprefix("tcp://"),
                "--chunks", "1", "--max-observation-age", "60"])
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "done: 50 ticks, 1 chunks" in proc.stdout


@pytest.mark.slow
def test_ctrl_c_stops_the_example_arm_closes_its_session_and_ends_in_one_line(default_server):
    proc = subprocess.Popen([sys.executable, "-u", EXAMPLE, "--server", default_server.address, "--chunks",
                             "1000", "--max-observation-age", "60"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, preexec_fn=default_sigint)
    try:
        for line in proc.stdout:  # the episode is running: its second chunk is executing
            if line.startswith("chunk 1:"):
                break
        else:
            pytest.fail(f"the loop ended before its second chunk: {proc.wait()} {proc.stderr.read()}")
        proc.send_signal(signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    one_line(proc.returncode, stderr, 130, "control_loop.py: interrupted:", "arm stopped",
             "holding its last command", "steps of chunk", "session and connection closed")
    with N0Client(default_server.address) as client:
        assert client.info()["sessions"] == 0  # the loop's session (and the warm-up one) closed


# ------------------------------------------------------------------ Ctrl-C: n0-replay, n0-check
@pytest.mark.slow
def test_ctrl_c_ends_replay_in_one_line_and_closes_its_session(tmp_path):
    """A server that answers everything but predicts: n0-replay waits in its first predict."""
    from tests.synthetic import TACTILE_VIEW_ORDER, write_synthetic_dataset

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=1, length=20, baseline_s=0.2)

    def respond(request, _count):
        if request.get("cmd") == "info":
            return [codec.packb({"status": "ok", "id": request["id"], "protocol": 1, "model": "held",
                                 "action_horizon": 10, "action_dim": 32,
                                 "cameras": ["base_0_rgb", "left_wrist_0_rgb"],
                                 "tactile_views": list(TACTILE_VIEW_ORDER[:2]), "tactile": True})]
        if request.get("cmd") == "predict":
            return []  # held: the replay waits for it
        return [codec.packb({"status": "ok", "id": request.get("id"), "episode": "e1"})]

    router = Router(respond, lifetime_s=120.0)
    try:
        proc = subprocess.Popen([sys.executable, "-c", entry("episodes.replay"), str(dataset), "--server",
                                 router.address, "--no-progress"], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=REPO, preexec_fn=default_sigint)
        try:
            deadline = time.monotonic() + 90
            while not any(r.get("cmd") == "predict" for _, r in router.requests):
                assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
                time.sleep(0.05)
            proc.send_signal(signal.SIGINT)
            _, stderr = proc.communicate(timeout=60)
        finally:
            proc.kill()
            proc.wait()
        one_line(proc.returncode, stderr, 130, "n0-replay: interrupted:", "no report written")
        commands = [r.get("cmd") for _, r in router.requests]
        assert commands[-1] == "close", commands  # the session was dropped on the way out
    finally:
        router.close()


@pytest.mark.slow
def test_ctrl_c_ends_check_in_one_line(tmp_path):
    """n0-check in the middle of reading a dataset's (large) info.json: the file is open meanwhile."""
    root = tmp_path / "ds"
    (root / "meta").mkdir(parents=True)
    info = root / "meta" / "info.json"
    info.write_text('{"fps": 30, ' + '"padding": 0, ' * 3_000_000 + '"codebase_version": "v3.0"}')
    proc = subprocess.Popen([sys.executable, "-c", entry("episodes.check"), str(root)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            preexec_fn=default_sigint)
    try:
        fds = Path(f"/proc/{proc.pid}/fd")
        deadline = time.monotonic() + 90
        while True:  # wait until n0-check holds info.json open (it parses it inside `with open`)
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            try:
                if any(os.readlink(fd) == str(info) for fd in fds.iterdir()):
                    break
            except OSError:  # an fd closed while it was being read
                pass
            time.sleep(0.01)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
        proc.wait()
    one_line(proc.returncode, stderr, 130, "n0-check: interrupted:", "before the check finished")
    assert stdout == ""

