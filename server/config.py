"""The servers' settings, written once: `n0-serve`, `n0-fleet` and a fleet's front doors derive
their command-line options from these fields (`client.cli.add_options`).

`ServerConfig` holds every field; the groups below say which part of a server reads each one, so
a shell offers exactly the options it reads: n0-serve all of them, a front door `WIRE_FIELDS`,
a fleet replica `SERVICE_FIELDS` and `BATCH_FIELDS`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

from client.cli import bind_address, option
from client.protocol import PROBE_MODES

# The compiled path's modes (`model.config.COMPILE_MODES`, which tests/test_import_light.py holds this
# to): stated here too, so a fleet's front door, which reads this config, imports nothing of the model.
COMPILE_MODES = ("off", "default", "max-autotune")

# What ends every served prompt (`n0-serve --advantage-tag`; model.preprocess writes the tags):
# "checkpoint" is what the checkpoint says (DeployConfig.advantage_tag: the positive tag or none).
ADVANTAGE_TAGS = ("checkpoint", "positive", "negative", "none")

MIB = 1 << 20


def positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def positive_float(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


def non_negative_float(text: str) -> float:
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {text}")
    return value


@dataclass
class ServerConfig:
    """Every server setting (the groups below say who reads which)."""

    # ---- the wire (server.wire, server.readers): what a peer may make the server hold
    bind: str = option("tcp://127.0.0.1:5556",
                       "ZeroMQ endpoint of the ROUTER socket (HOST:PORT means tcp://HOST:PORT); port 0 "
                       "picks a free one", type=bind_address)
    max_message_mb: float = option(64.0, "largest request accepted, in MiB; larger ones get 'too_large' "
                                   "(up to twice this; beyond that ZeroMQ drops them and disconnects the "
                                   "peer)", type=positive_float)
    max_pending_per_connection: int = option(
        16, "most requests one connection may have waiting for their replies (being read, queued or "
        "running); beyond it that connection's requests are refused 'overloaded', nobody else's",
        type=positive_int)
    max_queue_mb: float = option(1024.0, "memory that requests waiting to be read and predicts queued for "
                                 "inference may hold, in MiB (one connection: a quarter of it); beyond "
                                 "it 'overloaded'", type=positive_float)
    readers: int = option(2, "threads that decode and preprocess requests, off the thread that owns the "
                          "socket (so no request can hold up ping, info or other connections)",
                          type=positive_int)
    max_connections: int = option(512, "most TCP connections held at once; one beyond it is closed as it "
                                  "is accepted (kept below the process's file-descriptor limit, which "
                                  "is raised to its hard limit at start)", type=positive_int)
    idle_timeout_s: float = option(300.0, "close a connection that has sent no complete message for this "
                                   "long (a robot's client reconnects by itself)", type=positive_float)
    heartbeat_s: float = option(10.0, "ZMTP heartbeat period: a peer that answers none within three "
                                "periods is disconnected (dead networks, half-open connections)",
                                type=positive_float)
    # ---- the service core (server.service): sessions and what a predict is run with
    session_ttl_s: float = option(600.0, "forget a session idle for this long", type=positive_float)
    max_sessions: int = option(64, "most sessions held; a new one beyond it is refused 'overloaded'",
                               type=positive_int)
    max_sessions_per_connection: int = option(
        16, "most sessions one connection (one CURVE key, where CURVE is on) may create and hold; "
        "beyond it its new sessions are refused 'overloaded', so no peer can fill the table",
        type=positive_int)
    seed: int = option(0, "seed of preset weights and of the server's noise stream")
    probe: str | None = option(None, "run the touch-removed counterfactual beside every predict (same "
                               "noise, same batch): zero_contact (every view at its baseline; the default "
                               "when the flag has no value) or null (no tactile: the learned null token). "
                               "Requests may also ask with their own `probe` field (default: off)",
                               nargs="?", const="zero_contact", choices=PROBE_MODES)
    log_interval_s: float = option(60.0, "period of the summary log line (requests/s, latency, "
                                   "sessions, batch sizes)", type=positive_float)
    compile: str = option("off", "run predicts through torch.compile'd graphs with static shapes: each "
                          "batch is padded up to a bucket (1, 2, 4, ... up to --max-batch rows), every "
                          "bucket compiled and warmed up at start (minutes). default: inductor kernels, "
                          "replayed as CUDA graphs on a GPU; max-autotune: also autotunes the matrix "
                          "products (a longer start). off: eager PyTorch (docs/model.md says when "
                          "compiling pays)", choices=COMPILE_MODES)
    # ---- batching (server.batching)
    max_batch: int = option(8, "most rows in one forward pass (predicts of different sessions; a "
                            "probe takes two)", type=positive_int)
    batch_wait_ms: float = option(2.0, "how long the oldest queued predict waits for others to join "
                                  "its batch", type=non_negative_float)
    max_queue: int = option(256, "most predicts queued for inference; beyond it 'overloaded'",
                            type=positive_int)

    def __post_init__(self) -> None:
        # argparse checks the flag; this checks a config built in code (a fleet replica's)
        if self.compile not in COMPILE_MODES:
            raise ValueError(f"compile: expected one of {list(COMPILE_MODES)}, got {self.compile!r}")

    @property
    def max_message_bytes(self) -> int:
        return int(self.max_message_mb * MIB)

    @property
    def max_queue_bytes(self) -> int:
        return int(self.max_queue_mb * MIB)


WIRE_FIELDS = ("bind", "max_message_mb", "max_pending_per_connection", "max_queue_mb", "readers",
               "max_connections", "idle_timeout_s", "heartbeat_s")
SERVICE_FIELDS = ("session_ttl_s", "max_sessions", "max_sessions_per_connection", "seed", "probe",
                  "log_interval_s", "compile")
BATCH_FIELDS = ("max_batch", "batch_wait_ms", "max_queue")


@dataclass
class FleetConfig:
    """The fleet's own settings; `n0-fleet` derives its options from these and `ServerConfig`'s (all of
    them: the doors read the wire's, the replicas the service's and the batching's)."""

    replicas: int = option(2, "Ray Serve replicas of the model (one GPU each where the cluster has GPUs)",
                           type=positive_int)
    front_doors: int = option(1, "ZeroMQ front doors; door i binds --bind's port + i (port 0: a free one "
                              "each). Each is its own process; clients take the list of addresses",
                              type=positive_int)
    ray_address: str | None = option(None, "an existing Ray cluster (HOST:PORT or 'auto'); default: start "
                                     "a local one")
    redis: str | None = option(None, "Redis URL where sessions' baselines outlive their replica, e.g. "
                               "redis://127.0.0.1:6379/0 (default: none; a re-homed session then starts "
                               "again with implicit_reset)")
    gpus_per_replica: float | None = option(None, "GPUs each replica takes (default: 1 when the cluster "
                                            "has GPUs, else 0 and the replica runs on CPU)",
                                            type=float)
    cpus_per_replica: float = option(1.0, "CPUs Ray reserves for each replica", type=positive_float)
    direct: bool = option(False, "robots send their sessions' requests straight to the replica that holds "
                          "them: each replica also listens for robots (on --replica-host, a free port), a "
                          "door names the session's replica in its reset and predict replies, and N0Client "
                          "goes there, back to the doors when it fails. Robots must reach the replicas' "
                          "hosts")
    replica_host: str | None = option(None, "the address each replica's data endpoint binds and the doors "
                                      "connect to (default: the Ray node's address; 127.0.0.1 for a "
                                      "cluster started here with a loopback --bind)")
