"""CURVE encryption and client allow-listing for the server socket (ZAP)."""

from __future__ import annotations

import logging
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from client.security import load_keys

log = logging.getLogger(__name__)


class AllowList:
    """ZAP credentials provider: the public keys in a directory of `*.key` files.

    The directory is read at start; a refused key is logged with its z85 text so an operator
    can add it deliberately (or see who is knocking).
    """

    def __init__(self, directory: str | Path) -> None:
        directory = Path(directory)
        if not directory.is_dir():
            raise FileNotFoundError(f"--authorized-keys: {str(directory)!r} is not a directory")
        self.keys: dict[bytes, str] = {}
        for path in sorted(directory.glob("*.key")):
            self.keys[load_keys(path).public] = path.stem
        if not self.keys:
            raise ValueError(f"--authorized-keys: no *.key files in {str(directory)!r}")
        self.refused = 0

    def callback(self, domain: str, key: bytes) -> bool:
        name = self.keys.get(key)
        if name is None:
            self.refused += 1
            log.warning("refused a client with an unknown CURVE key %s", key.decode("ascii", "replace"))
            return False
        log.debug("allowed CURVE client %r", name)
        return True


def secure_server_socket(context: zmq.Context, socket: zmq.Socket, secret_key_file: str | Path,
                         authorized_keys_dir: str | Path) -> tuple[ThreadAuthenticator, AllowList]:
    """Turn on CURVE on `socket` (before bind) with ZAP checking clients against the allow-list."""
    server = load_keys(secret_key_file, need_secret=True)
    allow = AllowList(authorized_keys_dir)
    auth = ThreadAuthenticator(context, log=logging.getLogger(__name__ + ".zap"))
    auth.start()
    auth.configure_curve_callback(domain="*", credentials_provider=allow)
    socket.curve_secretkey = server.secret
    socket.curve_publickey = server.public
    socket.curve_server = True
    log.info("CURVE on: %d authorized client keys from %s", len(allow.keys), authorized_keys_dir)
    return auth, allow
