"""CURVE: key generation, an allow-listed robot is served, an unknown key gets nothing and is logged."""

from __future__ import annotations

import stat
import subprocess
import sys
import time

import numpy as np
import pytest

from client.n0_client import N0Client, Timeout
from client.security import generate_keypair, load_keys
from tests.conftest import REPO, start_server
from tests.synthetic import write_synthetic_dataset

pytestmark = pytest.mark.slow  # real server processes or long episodes: not in the quick subset


def test_n0_keys_writes_a_pair_and_refuses_to_overwrite(tmp_path):
    run = [sys.executable, "-m", "client.security", "robot-1", "--dir", str(tmp_path)]
    first = subprocess.run(run, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert first.returncode == 0, first.stderr
    public, secret = tmp_path / "robot-1.key", tmp_path / "robot-1.key_secret"
    keys = load_keys(secret, need_secret=True)
    assert load_keys(public).public == keys.public and load_keys(public).secret is None
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600
    again = subprocess.run(run, capture_output=True, text=True, timeout=60, cwd=REPO)
    assert again.returncode != 0 and "--force" in again.stderr
    with pytest.raises(ValueError, match="no secret key"):
        load_keys(public, need_secret=True)


def test_only_allow_listed_clients_are_served(tmp_path):
    server_pub, server_secret = generate_keypair(tmp_path / "server", "server")
    robot_pub, robot_secret = generate_keypair(tmp_path / "robot", "robot")
    _, stranger_secret = generate_keypair(tmp_path / "stranger", "stranger")
    allowed = tmp_path / "authorized"
    allowed.mkdir()
    (allowed / "robot.key").write_bytes(robot_pub.read_bytes())
    server_key = load_keys(server_pub).public

    with start_server("--preset", "tiny", "--curve-secret-key", str(server_secret),
                      "--authorized-keys", str(allowed), ping=False) as server:
        with N0Client(server.address, session="robot", timeout_s=30, retries=0,
                      curve=(load_keys(robot_secret, need_secret=True), server_key)) as robot:
            assert robot.info()["action_horizon"] == 50
            robot.reset(prompt="stack the blocks")
            frame = np.zeros((32, 32, 3), np.uint8)
            result = robot.predict({"base_0_rgb": frame}, {"left_wrist_left": frame},
                                   np.zeros(10, np.float32))
            assert result.actions.shape == (50, 32)

        # the replay tool takes the same keys from the command line
        dataset = write_synthetic_dataset(tmp_path / "data", episodes=1, length=60)
        argv = [sys.executable, "-m", "episodes.replay", str(dataset), "--server", server.address,
                "--curve-secret-key", str(robot_secret), "--server-key", str(server_pub), "--no-progress"]
        replay = subprocess.run(argv, capture_output=True, text=True, timeout=300, cwd=REPO)
        assert replay.returncode == 0, replay.stderr
        assert "1 episodes, 2 chunks" in replay.stdout

        stranger_keys = load_keys(stranger_secret, need_secret=True)
        with N0Client(server.address, session="stranger", timeout_s=1.0, retries=0,
                      curve=(stranger_keys, server_key)) as stranger, pytest.raises(Timeout):
            stranger.ping()
        deadline = time.monotonic() + 10
        while "refused a client with an unknown CURVE key" not in server.log():
            assert time.monotonic() < deadline, server.log()
            time.sleep(0.1)
        assert stranger_keys.public.decode() in server.log()


def test_empty_allow_list_is_refused_at_start(tmp_path):
    _, server_secret = generate_keypair(tmp_path, "server")
    (tmp_path / "empty").mkdir()
    argv = [sys.executable, "-m", "server.cli", "--preset", "tiny", "--bind", "tcp://127.0.0.1:0",
            "--curve-secret-key", str(server_secret), "--authorized-keys", str(tmp_path / "empty")]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode != 0
    assert "no *.key files" in proc.stderr


def test_under_curve_a_client_keys_session_quota_spans_its_connections(tmp_path):
    """With CURVE on, sessions are owned by the client's key: a robot cannot dodge the
    per-connection session quota by opening more connections."""
    from client.protocol import ServerError

    server_pub, server_secret = generate_keypair(tmp_path / "server", "server")
    robot_pub, robot_secret = generate_keypair(tmp_path / "robot", "robot")
    allowed = tmp_path / "authorized"
    allowed.mkdir()
    (allowed / "robot.key").write_bytes(robot_pub.read_bytes())
    keys, server_key = load_keys(robot_secret, need_secret=True), load_keys(server_pub).public
    with start_server("--preset", "tiny", "--curve-secret-key", str(server_secret), "--authorized-keys",
                      str(allowed), "--max-sessions-per-connection", "2", ping=False) as server:
        clients = [N0Client(server.address, session=f"s{i}", timeout_s=30, retries=0,
                            curve=(keys, server_key)) for i in range(3)]
        try:
            clients[0].reset()
            clients[1].reset()  # another connection, the same key: its second session
            with pytest.raises(ServerError) as refused:
                clients[2].reset()
            assert refused.value.code == "overloaded" and refused.value.field == "session"
        finally:
            for client in clients:
                client.close()
