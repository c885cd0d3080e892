"""What a new user meets first: every command's expected failure is one line with exit status 2,
within seconds; help that shows every option's meaning and default without loading torch; a
robot-side install (no torch) told what to install; progress on long work; the README's example
control loop working on the served default model even when the server is slow."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zmq

from client.cli import add_options, option, options_from
from client.n0_client import N0Client, Timeout, Unreachable
from model.assets import GRASP_CHECKPOINT
from tests.conftest import REPO, start_server

pytestmark = pytest.mark.slow  # command lines run as subprocesses, servers: not in the quick subset

# A robot-side install: torch cannot be imported (the module is blocked before anything runs).
NO_TORCH = "import sys; sys.modules['torch'] = None; "


def free_address() -> str:
    """A loopback endpoint where nothing listens."""
    sock = zmq.Context.instance().socket(zmq.ROUTER)
    port = sock.bind_to_random_port("tcp://127.0.0.1")
    sock.close(linger=0)
    return f"tcp://127.0.0.1:{port}"


def run(code: str, *args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO)


def entry(module: str, func: str = "main", prelude: str = "") -> str:
    """Python code that runs a console script's entry point with sys.argv[1:]."""
    return f"{prelude}import sys; from {module} import {func}; sys.exit({func}(sys.argv[1:]))"


def assert_one_line_error(proc: subprocess.CompletedProcess, prog: str, *needles: str) -> str:
    lines = [line for line in proc.stderr.splitlines() if " INFO " not in line]
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error:"), proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------ n0-serve: checkpoints that do not load
def test_serve_wrong_checkpoint_path_is_one_line(tmp_path):
    proc = run(entry("server.cli"), "--checkpoint", str(tmp_path / "nowhere"))
    assert_one_line_error(proc, "n0-serve", "no such directory", "nowhere")


def test_fleet_wrong_checkpoint_path_is_one_line_before_any_cluster(tmp_path):
    proc = run(entry("server.fleet"), "--checkpoint", str(tmp_path / "nowhere"))
    assert_one_line_error(proc, "n0-fleet", "no such directory", "nowhere")


def test_fleet_doors_past_the_last_port_are_one_line_before_any_cluster():
    proc = run(entry("server.fleet"), "--bind", "tcp://127.0.0.1:65535", "--front-doors", "2")
    assert_one_line_error(proc, "n0-fleet", "past 65535", "--front-doors 2")


@pytest.mark.parametrize(("script", "says", "lines"), [
    ("import time; time.sleep(60)", "did not start in time", []),  # silent: the reader is not blocked
    ("print('starting', flush=True); raise SystemExit(3)", "exited with status 3", ["starting\n"]),
])
def test_a_child_that_never_says_it_is_ready_is_reported_by_its_deadline(tmp_path, script, says, lines):
    """The launcher's reader (client.local_server, also the fleet harness's) ends at the deadline or
    the child's exit, whatever the child prints or does not."""
    from client.local_server import ServerStartError, wait_for_line

    log = tmp_path / "child.log"
    log.write_text("the child's last line\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    seen: list[str] = []
    try:
        with pytest.raises(ServerStartError, match=f"n0-fleet {says}: the child's last line"):
            wait_for_line(proc, lambda line: line.startswith("ready"), time.monotonic() + 2.0, log,
                          "n0-fleet", seen.append)
    finally:
        proc.kill()
        proc.wait(10)
    assert seen == lines


def test_lines_written_together_are_each_seen_by_the_launcher(tmp_path):
    """Several lines in one write sit in the reader's buffer, not the pipe: each is still seen."""
    from client.local_server import wait_for_line

    script = ("import sys, time; sys.stdout.write('door 1\\ndoor 2\\nready\\n'); sys.stdout.flush(); "
              "time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    seen: list[str] = []
    try:
        line = wait_for_line(proc, lambda text: text.startswith("ready"), time.monotonic() + 60,
                             tmp_path / "log", "n0-fleet", seen.append)
    finally:
        proc.kill()
        proc.wait(10)
    assert line == "ready\n" and seen == ["door 1\n", "door 2\n", "ready\n"]


def test_serve_empty_checkpoint_directory_is_one_line(tmp_path):
    proc = run(entry("server.cli"), "--checkpoint", str(tmp_path))
    assert_one_line_error(proc, "n0-serve", "cannot load", "missing config.json")


def test_serve_checkpoint_not_matching_its_config_is_one_line(tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(GRASP_CHECKPOINT, bad)
    config = json.loads((bad / "config.json").read_text())
    config["model"]["llm"]["width"] *= 2
    (bad / "config.json").write_text(json.dumps(config))
    proc = run(entry("server.cli"), "--checkpoint", str(bad))
    assert_one_line_error(proc, "n0-serve", "does not match the model", "shape mismatch")


def test_serve_unknown_preset_is_one_line():
    proc = run(entry("server.cli"), "--preset", "no-such-preset")
    assert_one_line_error(proc, "n0-serve", "neither a preset", "tiny")


@pytest.mark.parametrize("module, func, prog, args", [
    ("server.cli", "main", "n0-serve", ["--preset", "tiny"]),
    ("training.cli", "main", "n0-train", ["--data", "d", "--out", "o"]),
    ("training.cli", "stats_main", "n0-stats", ["--data", "d", "--out", "o"]),
])
def test_server_side_commands_without_torch_say_what_to_install(module, func, prog, args):
    proc = run(entry(module, func, NO_TORCH), *args)
    line = assert_one_line_error(proc, prog, "torch", "pip install", "[server]")
    assert "download.pytorch.org/whl/cpu" in line  # the CPU-only wheel index


# ------------------------------------------------------------------ help
@pytest.mark.parametrize("module, func", [("training.cli", "main"), ("training.cli", "stats_main"),
                                          ("server.cli", "main"), ("episodes.check", "main")])
def test_help_answers_without_torch(module, func):
    proc = run(entry(module, func, NO_TORCH), "--help")
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout


def test_every_train_option_has_help_and_shows_its_default():
    from training.cli import stats_parser, train_parser

    for parser in (train_parser(), stats_parser()):
        for action in parser._actions:
            if action.dest == "help":
                continue
            assert action.help, f"{parser.prog} {action.option_strings}: no help text"
            text = parser.formatter_class(parser.prog)._get_help_string(action)
            if action.default is not None and action.nargs != 0 and not action.required:
                assert "(default: %(default)s)" in text, f"{parser.prog} {action.option_strings}"
    text = " ".join(train_parser().format_help().split())  # unwrapped
    for flag, default in (("--stage", "3"), ("--steps", "1000"), ("--lr", "2.5e-05"),
                          ("--temperature", "0.07"), ("--lambda-rec", "0.5"), ("--tactile", "on")):
        assert f"{flag} " in text and f"(default: {default})" in text, flag


def test_check_help_shows_defaults():
    from episodes.check import MAX_GOP

    proc = run(entry("episodes.check"), "--help")
    assert f"(default: {MAX_GOP})" in " ".join(proc.stdout.split())


def test_serve_help_does_not_deny_the_curve_option():
    proc = run(entry("server.cli"), "--help")
    assert "there is no authentication" not in proc.stdout
    assert "without CURVE" in proc.stdout


def test_config_options_are_derived_from_the_dataclass():
    """One edit adds a flag: the dataclass field is the option, its default and its help."""
    import argparse
    from dataclasses import dataclass

    @dataclass
    class Config:
        path: str = option(help="where")
        steps: int = option(5, "how many")
        rate: float = option(0.5, "how fast")
        loud: bool = option(False, "say more")
        mode: bool = option(True, "on or off", choices=("on", "off"), convert=lambda v: v == "on",
                            cli_default="on")
        name: str = option("x", "renamed flag", flag="--label")
        hidden: int = 3  # not an option

    parser = argparse.ArgumentParser()
    add_options(parser, Config)
    args = parser.parse_args(["--path", "p", "--steps", "7", "--loud", "--mode", "off", "--label", "y"])
    assert Config(**options_from(args, Config)) == Config("p", 7, 0.5, True, False, "y")
    assert Config(**options_from(parser.parse_args(["--path", "p"]), Config)) == Config("p")
    with pytest.raises(SystemExit):
        parser.parse_args(["--steps", "7"])  # --path is required: it has no default


# ------------------------------------------------------------------ dead addresses: reported within seconds
def test_client_reports_a_dead_address_within_seconds():
    address = free_address()
    started = time.monotonic()
    with N0Client(address, timeout_s=10.0, retries=3) as client, pytest.raises(Unreachable) as info:
        client.info()
    elapsed = time.monotonic() - started
    assert elapsed < 5.0, elapsed  # not (retries + 1) * timeout_s = 40 s
    assert isinstance(info.value, Timeout)  # code that catches Timeout still does
    assert "nothing answers at " + address in str(info.value) and "n0-serve running" in str(info.value)


def test_client_keeps_the_long_budget_for_a_server_that_answered_once():
    """A server that answered and then went silent gets every retry (Lazy Pirate), not the short
    first-contact wait."""
    ctx = zmq.Context.instance()
    router = ctx.socket(zmq.ROUTER)
    port = router.bind_to_random_port("tcp://127.0.0.1")
    from client.codec import packb, unpackb

    def answer_first_two() -> None:  # the first-contact ping and the info, then silence
        for _ in range(2):
            if not router.poll(5000):
                return
            frames = router.recv_multipart()
            request = unpackb(frames[-1])
            reply = {"status": "ok", "id": request.get("id"), "action_horizon": 50, "action_dim": 32}
            router.send_multipart([*frames[:-1], packb(reply)])

    thread = threading.Thread(target=answer_first_two, daemon=True)
    thread.start()
    try:
        with N0Client(f"tcp://127.0.0.1:{port}", timeout_s=0.4, retries=2, connect_timeout_s=3.0) as client:
            client.info()
            started = time.monotonic()
            with pytest.raises(Timeout) as info:
                client.ping()
            assert not isinstance(info.value, Unreachable) and info.value.attempts == 3
            assert time.monotonic() - started >= 3 * 0.4 - 0.05
    finally:
        thread.join(5)
        router.close(linger=0)


def test_replay_against_a_dead_address_fails_fast_with_one_line(tmp_path):
    from tests.synthetic import write_synthetic_dataset

    dataset = write_synthetic_dataset(tmp_path / "ds", episodes=1, length=20, baseline_s=0.2)
    address = free_address()
    started = time.monotonic()
    proc = run(entry("episodes.replay"), str(dataset), "--server", address)
    assert time.monotonic() - started < 20.0  # interpreter start-up included; the wait itself is 3 s
    assert_one_line_error(proc, "n0-replay", "nothing answers at " + address)


def test_control_loop_against_a_dead_address_fails_fast():
    address = free_address()
    started = time.monotonic()
    proc = subprocess.run([sys.executable, str(REPO / "examples" / "control_loop.py"), "--server", address],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert time.monotonic() - started < 20.0
    assert proc.returncode == 3 and "nothing answers at " + address in proc.stderr, proc.stderr


# ------------------------------------------------------------------ the example on a slowly served default
class DelayingProxy:
    """A loopback ROUTER in front of a real server that holds every predict reply back by `delay_s`
    (a CPU laptop, a loaded GPU), passing everything else through at once. Each client connection
    gets its own upstream DEALER, so the server sees ordinary one-hop envelopes."""

    def __init__(self, upstream: str, delay_s: float) -> None:
        self.upstream = upstream
        self.delay_s = delay_s
        self._ctx = zmq.Context()
        self.front = self._ctx.socket(zmq.ROUTER)
        self.address = f"tcp://127.0.0.1:{self.front.bind_to_random_port('tcp://127.0.0.1')}"
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from client.codec import unpack_body

        poller = zmq.Poller()
        poller.register(self.front, zmq.POLLIN)
        upstream: dict[bytes, zmq.Socket] = {}
        identity_of: dict[zmq.Socket, bytes] = {}
        held: list[tuple[float, list[bytes]]] = []
        while not self._stop.is_set():
            events = dict(poller.poll(5))
            if self.front in events:
                identity, *body = self.front.recv_multipart()
                if identity not in upstream:
                    sock = self._ctx.socket(zmq.DEALER)
                    sock.setsockopt(zmq.LINGER, 0)
                    sock.connect(self.upstream)
                    upstream[identity], identity_of[sock] = sock, identity
                    poller.register(sock, zmq.POLLIN)
                upstream[identity].send_multipart(body)
            for sock, identity in identity_of.items():
                if sock in events:
                    body = sock.recv_multipart()
                    reply = unpack_body(body[1:] if body and not body[0] else body)
                    delay = self.delay_s if isinstance(reply, dict) and "actions" in reply else 0.0
                    held.append((time.monotonic() + delay, [identity, *body]))
            now = time.monotonic()
            for item in [h for h in held if h[0] <= now]:
                held.remove(item)
                self.front.send_multipart(item[1])
        for sock in identity_of:
            sock.close(linger=0)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.front.close(linger=0)
        self._ctx.term()


@pytest.fixture(scope="module")
def default_server():
    with start_server() as server:  # no --checkpoint, no --preset: the bundled grasp-tiny
        yield server
        server.stop()


def test_example_control_loop_runs_on_the_default_model_when_predicts_are_slow(default_server):
    """The README's `examples/control_loop.py --platform ur5e`, with every predict taking 0.7 s more
    than the platform's 0.5 s observation-age limit allows: the loop fits the limit to the measured
    latency, says so, and executes every chunk."""
    proxy = DelayingProxy(default_server.address, delay_s=0.7)
    try:
        proc = subprocess.run([sys.executable, str(REPO / "examples" / "control_loop.py"), "--server",
                               proxy.address, "--platform", "ur5e", "--chunks", "2"],
                              capture_output=True, text=True, timeout=120, cwd=REPO)
    finally:
        proxy.close()
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "model 'grasp-tiny'" in proc.stdout
    assert "observation age limit" in proc.stdout and "measured latency" in proc.stdout
    assert "done: 100 ticks, 2 chunks, every step executed" in proc.stdout


def test_example_control_loop_still_explains_a_stale_observation(default_server):
    proxy = DelayingProxy(default_server.address, delay_s=0.7)
    try:
        proc = subprocess.run([sys.executable, str(REPO / "examples" / "control_loop.py"), "--server",
                               proxy.address, "--platform", "ur5e", "--chunks", "1",
                               "--max-observation-age", "0.5"],
                              capture_output=True, text=True, timeout=120, cwd=REPO)
    finally:
        proxy.close()
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "safety stop (stale_observation)" in proc.stderr and "--max-observation-age" in proc.stderr


# ------------------------------------------------------------------ logs and progress
def test_server_logs_the_device_and_dtype_it_chose(default_server):
    log = default_server.log()
    assert "serving grasp-tiny on cpu in float32" in log
    assert "(auto)" not in log


def test_idle_summary_says_no_predicts():
    from server.service import ServerStats

    stats = ServerStats()
    assert "no predicts" in stats.summary(sessions=0, queued=0) and "nan" not in stats.summary(0, 0)
    stats.record_reply("predict", 12.0, None)
    assert "p50 12.0 ms" in stats.summary(1, 0)


def test_evaluation_shows_progress_when_asked(default_server, capsys):
    from tasks.grasp import closed_loop_eval, evaluate_scripted

    evaluate_scripted(1, 5000, progress=True)
    closed_loop_eval(default_server.address, 1, 5000, progress=True)
    err = capsys.readouterr().err
    assert "scripted expert" in err and "closed loop (grasp-tiny)" in err and "1/1" in err
    evaluate_scripted(1, 5000)  # None: on a terminal only, and pytest's stderr is not one
    assert capsys.readouterr().err == ""


def test_make_task_data_shows_progress_when_asked(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tasks.make_dataset", str(tmp_path / "out"), "--episodes",
                           "1", "--episode-ticks", "30", "--progress"],
                          capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    assert "train: 100%" in proc.stderr and "1/1" in proc.stderr
    quiet = subprocess.run([sys.executable, "-m", "tasks.make_dataset", str(tmp_path / "quiet"), "--episodes",
                            "1", "--episode-ticks", "30"],
                           capture_output=True, text=True, timeout=300, cwd=REPO)
    assert quiet.returncode == 0 and "100%" not in quiet.stderr  # not a terminal: no bar


def test_evaluate_refuses_a_missing_checkpoint_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tasks.evaluate", "--checkpoint", str(tmp_path / "x"),
                           "--episodes", "1"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert_one_line_error(proc, "python -m tasks.evaluate", "no such directory")


def test_repository_license_is_an_spdx_string():
    import tomllib

    project = tomllib.loads(Path(REPO / "pyproject.toml").read_text())["project"]
    assert project["license"] == "Apache-2.0"


def test_evaluate_reports_a_checkpoint_that_does_not_load_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tasks.evaluate", "--checkpoint", str(tmp_path),
                           "--episodes", "1", "--no-progress"], capture_output=True, text=True, timeout=120,
                          cwd=REPO)
    assert_one_line_error(proc, "python -m tasks.evaluate", "n0-serve exited with status 2",
                          "missing config.json")


def test_make_task_data_reports_a_missing_policy_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tasks.make_dataset", str(tmp_path / "out"),
                           "--episodes", "1", "--policy", str(tmp_path / "nowhere")],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    assert_one_line_error(proc, "n0-make-task-data", "neither a server address nor a checkpoint directory")


def test_serve_reports_a_missing_curve_key_in_one_line(tmp_path):
    (tmp_path / "keys").mkdir()
    proc = run(entry("server.cli"), "--preset", "tiny", "--bind", "tcp://127.0.0.1:0",
               "--curve-secret-key", str(tmp_path / "none.key_secret"),
               "--authorized-keys", str(tmp_path / "keys"))
    assert_one_line_error(proc, "n0-serve", "none.key_secret")


def test_serve_options_are_the_server_config_fields():
    """ServerConfig is the one source of n0-serve's transport options, their defaults and help."""
    import dataclasses

    from server.cli import ServerConfig, build_parser

    parser = build_parser()
    by_dest = {a.dest: a for a in parser._actions}
    for f in dataclasses.fields(ServerConfig):
        action = by_dest[f.name]
        assert action.default == f.default and action.help == f.metadata["help"], f.name
    args = parser.parse_args(["--max-batch", "3", "--probe"])
    from client.cli import options_from

    config = ServerConfig(**options_from(args, ServerConfig))
    assert (config.max_batch, config.probe, config.bind) == (3, "zero_contact", "tcp://127.0.0.1:5556")
    with pytest.raises(SystemExit):
        parser.parse_args(["--max-batch", "0"])  # a positive integer is expected
