"""Shared test fixtures; the server launcher itself is `client.local_server`."""

from __future__ import annotations

from pathlib import Path

import pytest
import zmq

from client.local_server import LISTENING, ServerProcess, call, start_server

REPO = Path(__file__).resolve().parent.parent

__all__ = ["LISTENING", "REPO", "ServerProcess", "call", "start_server"]


@pytest.fixture
def dealer():
    """A DEALER socket factory; every socket made is closed at teardown."""
    made: list[zmq.Socket] = []

    def make(address: str, identity: bytes | None = None) -> zmq.Socket:
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        if identity is not None:
            sock.setsockopt(zmq.ROUTING_ID, identity)
        sock.connect(address)
        made.append(sock)
        return sock

    yield make
    for sock in made:
        sock.close()
