"""`n0-fleet`: one model on several Ray Serve replicas behind ZeroMQ front doors (docs/scaling.md).

    n0-fleet --checkpoint DIR --replicas 2 --front-doors 2 --bind tcp://0.0.0.0:5556 \\
             --redis redis://127.0.0.1:6379/0 [--ray-address HOST:PORT]

Ray Serve places the replicas (`server.replica.PolicyReplica`: n0-serve itself, on a data
endpoint of its own), checks their health and restarts them; requests do not travel through Ray.
Each front door (`server.front_door`) forwards a request's frames over ZeroMQ to the replica that
owns its session: placed on first sight by a consistent-hash ring over the replicas the door can
reach, and moved only when that replica is gone. A session's state (robot, prompt, views, tactile
baselines, step) is also written to Redis, fenced by version, whenever it changes, so the replica
a session moves to reads it back and the episode goes on; without Redis, or with Redis down, that
session starts again with `implicit_reset`, and the reply says why. With Redis the replicas also
publish their endpoints there (the replica registry), and the doors need no Ray at all. With
`--direct` each replica also serves robots on an endpoint of its own, which the doors name in their
replies, and `N0Client` sends its session's requests there (back to a door when it fails).

Ray and Redis are the `fleet` extra (`pip install -e '.[fleet]'`), imported only once a fleet starts.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict
from typing import Any

from client.cli import HelpFormatter, add_options, fail, options_from, require_server_extra
from server.cli import default_source, load_options
from server.config import WIRE_FIELDS, FleetConfig, ServerConfig
from server.front_door import APP_NAME, DEPLOYMENT, TOKEN_ENV

log = logging.getLogger(__name__)



# ---------------------------------------------------------------------------------------------
# The application and the launcher


def build_app(source: str, load: dict[str, Any], server: ServerConfig, fleet: FleetConfig,
              gpus: float, token: str) -> Any:
    """The Ray Serve application: `fleet.replicas` replicas of `source`, each serving its own data
    endpoint (the doors find them in the registry or through Ray; requests never cross Ray)."""
    from ray import serve

    from server.replica import PolicyReplica

    deployment = serve.deployment(
        PolicyReplica, name=DEPLOYMENT, num_replicas=fleet.replicas,
        ray_actor_options={"num_cpus": fleet.cpus_per_replica, "num_gpus": gpus},
        max_ongoing_requests=16,  # Ray calls are `info` and health checks only
        health_check_period_s=10.0, health_check_timeout_s=30.0, graceful_shutdown_timeout_s=5.0,
        logging_config={"enable_access_log": False, "log_level": "INFO"},
    )
    return deployment.bind(source, load, asdict(server), fleet.redis, token, fleet.replica_host, fleet.direct)


def build_parser() -> argparse.ArgumentParser:
    """`n0-fleet`'s options: n0-serve's model options and ServerConfig fields, then FleetConfig's."""
    from server.cli import add_model_options

    p = argparse.ArgumentParser(prog="n0-fleet", description=__doc__.split("\n\n")[0],
                                formatter_class=HelpFormatter,
                                epilog="docs/scaling.md: topology, failure handling, KubeRay.")
    add_model_options(p)
    add_options(p, ServerConfig)
    add_options(p, FleetConfig)
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="logging threshold")
    return p


def door_address(bind: str, index: int) -> str:
    """Door `index`'s endpoint: `bind` with its port moved up by `index` (port 0 stays 0)."""
    head, _, port = bind.rpartition(":")
    if not port.isdigit() or int(port) == 0:
        return bind
    return f"{head}:{int(port) + index}"


class _Door:
    """A front-door process, restarted when it dies."""

    def __init__(self, argv: list[str], bind: str) -> None:
        self.argv, self.bind = argv, bind
        self.proc: subprocess.Popen | None = None
        self.address: str | None = None

    def start(self, timeout_s: float = 120.0) -> str:
        self.proc = subprocess.Popen([*self.argv, "--bind", self.address or self.bind],
                                     stdout=subprocess.PIPE, text=True)
        deadline = time.monotonic() + timeout_s
        assert self.proc.stdout is not None
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError(f"front door exited with status {self.proc.wait()} before listening")
            if line.startswith("n0-fleet front door listening on "):
                self.address = line.split(" on ", 1)[1].split()[0]
                threading.Thread(target=self._drain, daemon=True).start()
                return self.address
        raise RuntimeError("front door did not start within its timeout")

    def _drain(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for _ in self.proc.stdout:
            pass


def _plan(args: argparse.Namespace) -> tuple[str, dict[str, Any], ServerConfig, FleetConfig, float]:
    """What to deploy, from parsed options, on the Ray cluster this process is connected to."""
    import ray

    server = ServerConfig(**options_from(args, ServerConfig))
    fleet = FleetConfig(**options_from(args, FleetConfig))
    source = args.checkpoint or args.preset or default_source()
    load = load_options(args)
    gpus = fleet.gpus_per_replica
    if gpus is None:
        gpus = 1.0 if ray.cluster_resources().get("GPU", 0) >= 1 else 0.0
    if gpus == 0 and args.device == "auto":
        load["device"] = "cpu"
    return source, load, server, fleet, gpus


def app_builder(args: dict[str, Any]) -> Any:
    """The replicas alone, as a Ray Serve application builder: n0-fleet's options as `args` (names
    with underscores), for `serve run` and KubeRay's `serveConfigV2` (docs/scaling.md); the front
    doors then run on their own (`python -m server.front_door`)."""
    argv: list[str] = []
    for key, value in args.items():
        flag = f"--{key.replace('_', '-')}"
        if isinstance(value, bool):  # a switch (`direct: true` in YAML)
            argv += [flag] if value else []
        else:
            argv += [flag, str(value)]
    token = os.environ.get(TOKEN_ENV, "")
    if not token:
        raise RuntimeError(f"${TOKEN_ENV} must be set, the same for the replicas and the front doors "
                           "(docs/scaling.md, KubeRay)")
    source, load, server, fleet, gpus = _plan(build_parser().parse_args(argv))
    return build_app(source, load, server, fleet, gpus, token)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    require_server_extra(parser.prog)
    try:
        import ray
        from ray import serve
    except ImportError:
        fail(parser.prog, "Ray Serve is not installed: pip install -e '.[fleet]'")
    if args.checkpoint is not None and not os.path.isdir(args.checkpoint):
        fail(parser.prog, f"--checkpoint {args.checkpoint}: no such directory (a checkpoint is a folder "
                          "with config.json and model.safetensors; see docs/model.md)")
    last_port = door_address(args.bind, args.front_doors - 1).rpartition(":")[2]
    if last_port.isdigit() and int(last_port) > 65535:
        fail(parser.prog, f"--bind {args.bind} with --front-doors {args.front_doors}: the last door would "
                          f"listen on port {last_port}, past 65535 (lower the port)")
    if args.redis:
        check_redis(parser.prog, args.redis)
    for name, value in RAY_ENVIRONMENT.items():  # a cluster started here; KubeRay's manifests set them too
        os.environ.setdefault(name, value)
    # Ray's own servers listen on every interface whatever is asked (it replaces a loopback node
    # address by the host's): docs/security.md. What is ours stays on loopback for a loopback --bind.
    ray.init(address=args.ray_address, include_dashboard=False, log_to_driver=True,
             logging_level=logging.WARNING)
    source, load, server, fleet, gpus = _plan(args)
    if fleet.replica_host is None and args.ray_address is None and _is_loopback(args.bind):
        fleet = dataclasses.replace(fleet, replica_host="127.0.0.1")
    token = os.environ.get(TOKEN_ENV) or secrets.token_hex(16)
    gcs = ray.get_runtime_context().gcs_address
    log.info("Ray cluster at %s: %s", gcs, ray.cluster_resources())
    missing = _missing_resources(ray.cluster_resources(), fleet, gpus)
    if missing:
        ray.shutdown()
        fail(parser.prog, missing)
    serve.start(http_options={"location": "NoServer"})
    started = time.monotonic()
    serve.run(build_app(source, load, server, fleet, gpus, token), name=APP_NAME, route_prefix=None)
    log.info("%d replica(s) of %s ready in %.1f s", fleet.replicas, source, time.monotonic() - started)
    # Doors find the replicas in the registry where there is Redis (then they need no Ray), else
    # through Ray; the token travels in their environment, never on a command line.
    where = ["--ray-address", gcs, *(["--redis", fleet.redis] if fleet.redis else [])]
    os.environ[TOKEN_ENV] = token
    door_argv = [sys.executable, "-m", "server.front_door", *where,
                 "--replicas", str(fleet.replicas), "--log-level", args.log_level,
                 *[f"--{f.replace('_', '-')}={v}" for f, v in asdict(server).items()
                   if f in WIRE_FIELDS and f != "bind"]]
    doors = [_Door(door_argv, door_address(server.bind, i)) for i in range(fleet.front_doors)]
    for door in doors:
        address = door.start()
        print(f"n0-fleet front door pid {door.proc.pid} listening on {address}", flush=True)
    print(f"n0-fleet ready: {fleet.replicas} replica(s), ray {gcs}", flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    while not stop.wait(0.5):
        for door in doors:
            if door.proc is not None and door.proc.poll() is not None:
                log.warning("front door %s exited with status %s; restarting it", door.address,
                            door.proc.returncode)
                try:
                    door.start()
                    print(f"n0-fleet front door pid {door.proc.pid} restarted on {door.address}", flush=True)
                except RuntimeError as exc:
                    log.error("front door %s could not be restarted: %s", door.address, exc)
    log.info("stopping: front doors, then the replicas")
    for door in doors:
        if door.proc is not None and door.proc.poll() is None:
            door.proc.terminate()
    for door in doors:
        if door.proc is not None:
            try:
                door.proc.wait(10)
            except subprocess.TimeoutExpired:
                door.proc.kill()
    serve.shutdown()
    ray.shutdown()
    return 0


# Ray for a fleet whose requests never cross it: replicas at the priority of the rest (Ray starts
# workers at nice 15; inference is the work here), and Ray's own polling slowed down, since it only
# places, checks and restarts replicas (an idle fleet's CPU: docs/benchmarks.md). Serve's controller
# loop from 0.1 s to 1 s, its metrics exported every 5 s, no core metrics collection.
RAY_ENVIRONMENT = {"RAY_worker_niceness": "0", "RAY_DEDUP_LOGS": "0",
                   "RAY_SERVE_CONTROL_LOOP_INTERVAL_S": "1.0", "RAY_SERVE_METRICS_EXPORT_INTERVAL_MS": "5000",
                   "RAY_enable_metrics_collection": "0"}


def _is_loopback(bind: str) -> bool:
    host = bind.split("://", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")


def _missing_resources(resources: dict[str, float], fleet: FleetConfig, gpus: float) -> str | None:
    """What the cluster lacks for the replicas asked for, in one line (None when they fit): Ray
    would otherwise wait for resources that never come."""
    need_cpu = fleet.replicas * fleet.cpus_per_replica
    need_gpu = fleet.replicas * gpus
    have_cpu, have_gpu = resources.get("CPU", 0.0), resources.get("GPU", 0.0)
    if need_cpu > have_cpu:
        return (f"--replicas {fleet.replicas} x --cpus-per-replica {fleet.cpus_per_replica:g} needs "
                f"{need_cpu:g} CPUs; the Ray cluster has {have_cpu:g} (lower either, or add nodes)")
    if need_gpu > have_gpu:
        return (f"--replicas {fleet.replicas} x {gpus:g} GPU needs {need_gpu:g} GPUs; the Ray cluster has "
                f"{have_gpu:g} (lower --replicas or --gpus-per-replica)")
    return None


def check_redis(prog: str, url: str) -> None:
    """Refuse a malformed URL at start; an unreachable Redis is only a warning (the fleet serves on)."""
    import redis

    try:
        client = redis.Redis.from_url(url, socket_timeout=1.0, socket_connect_timeout=1.0)
    except ValueError as exc:
        fail(prog, f"--redis {url}: {exc}")
    try:
        client.ping()
    except (redis.RedisError, OSError) as exc:
        log.warning("Redis at %s does not answer (%s); serving on, with implicit resets on re-homing",
                    url, exc)



if __name__ == "__main__":
    # Run from the importable module (not __main__), so that Ray's workers import what it names.
    from server.fleet import main as fleet_main

    sys.exit(fleet_main())
