"""CURVE key pairs for the transport, and the `n0-keys` command that makes them.

Keys are stored in ZeroMQ's certificate format (`zmq.auth`): `NAME.key` holds the public key
only and may be copied anywhere (the server's allow-list is a directory of such files);
`NAME.key_secret` holds both halves and stays on the machine that owns it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth

from client.cli import OneLineParser, fail


@dataclass(frozen=True)
class CurveKeys:
    """A CURVE identity (secret may be None for a peer's public key only), z85-encoded bytes."""

    public: bytes
    secret: bytes | None = None


def generate_keypair(directory: str | Path, name: str) -> tuple[Path, Path]:
    """Write NAME.key and NAME.key_secret into `directory`; return (public_file, secret_file)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    public, secret = (Path(p) for p in zmq.auth.create_certificates(directory, name))
    os.chmod(secret, 0o600)
    return public, secret


def load_keys(path: str | Path, need_secret: bool = False) -> CurveKeys:
    """Read a certificate file; with need_secret, a public-only file is an error that says so."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"CURVE key file {str(path)!r} does not exist")
    try:
        public, secret = zmq.auth.load_certificate(path)
    except ValueError as exc:
        raise ValueError(f"CURVE key file {str(path)!r} is not a ZeroMQ certificate: {exc}") from exc
    if need_secret and not secret:
        raise ValueError(f"CURVE key file {str(path)!r} holds no secret key (expected NAME.key_secret)")
    return CurveKeys(public=public, secret=secret or None)


def apply_client_keys(socket: zmq.Socket, client: CurveKeys, server_public: bytes) -> None:
    """Make `socket` a CURVE client of the server whose public key is `server_public`."""
    if client.secret is None:
        raise ValueError("client CURVE keys: a secret key is required")
    socket.curve_secretkey = client.secret
    socket.curve_publickey = client.public
    socket.curve_serverkey = server_public


def main(argv: list[str] | None = None) -> int:
    parser = OneLineParser(
        prog="n0-keys",
        description="Generate a CURVE key pair for n0-serve (server) or a robot client. Copy NAME.key "
        "(public) to the other side: client public keys go into the server's --authorized-keys "
        "directory; the server's public key is given to clients with --server-key.",
    )
    parser.add_argument("name", help="key pair name, e.g. 'server' or 'ur5e-cell-2'")
    parser.add_argument("--dir", default=".", help="directory to write NAME.key and NAME.key_secret into")
    parser.add_argument("--force", action="store_true", help="overwrite an existing key pair")
    args = parser.parse_args(argv)
    if not args.name or args.name in (".", "..") or "/" in args.name or os.sep in args.name:
        parser.error(f"name: expected a file name without a directory, e.g. 'server', got {args.name!r} "
                     "(the directory is --dir)")
    directory = Path(args.dir)
    if directory.exists() and not directory.is_dir():
        parser.error(f"--dir {args.dir}: exists and is not a directory (expected the directory to write "
                     f"{args.name}.key and {args.name}.key_secret into)")
    target = directory / f"{args.name}.key_secret"
    if target.exists() and not args.force:
        parser.error(f"{target} exists; pass --force to overwrite it")
    try:
        public, secret = generate_keypair(args.dir, args.name)
    except OSError as exc:  # e.g. a directory that cannot be created or written
        fail(parser.prog, f"--dir {args.dir}: cannot write the key pair: {exc.strerror or exc}")
    print(f"public key (share): {public}")
    print(f"secret key (keep):  {secret}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
