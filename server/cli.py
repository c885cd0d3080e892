"""`n0-serve`: serve an N0-VTLA checkpoint (or a built-in preset) over ZeroMQ."""

from __future__ import annotations

import argparse
import gc
import logging
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from client.cli import (
    HelpFormatter,
    OneLineParser,
    add_options,
    fail,
    interrupted,
    options_from,
    require_server_extra,
)
from server.config import ADVANTAGE_TAGS, ServerConfig

log = logging.getLogger(__name__)

EPILOG = """\
protocol: docs/protocol.md (msgpack over ZeroMQ; DEALER or REQ clients).
Binding a non-loopback interface (e.g. --bind tcp://0.0.0.0:5556) exposes the server to the
network: without CURVE (--curve-secret-key with --authorized-keys, keys from n0-keys) any peer that
reaches the port is served, so do that only on a trusted network (docs/security.md).
SIGINT / SIGTERM: the running batch finishes, queued requests are answered not_ready, exit 0.
"""


class _Formatter(HelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Defaults shown, the epilog's lines kept."""


def build_parser() -> argparse.ArgumentParser:
    """`n0-serve`'s options: what to serve and how to load it, then every ServerConfig field."""
    p = OneLineParser(prog="n0-serve", description=__doc__, epilog=EPILOG, formatter_class=_Formatter)
    add_model_options(p)
    add_options(p, ServerConfig)
    p.add_argument("--rerun", metavar="SPEC",
                   help="log what the policy saw and planned to Rerun: spawn, save:DIR (one .rrd per "
                        "session) or connect:URL (default: off)")
    p.add_argument("--curve-secret-key", metavar="FILE",
                   help="turn on CURVE encryption with this server key pair (NAME.key_secret, made by "
                        "n0-keys); needs --authorized-keys")
    p.add_argument("--authorized-keys", metavar="DIR",
                   help="directory of client public keys (*.key) allowed to connect under CURVE")
    p.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"),
                   help="logging threshold")
    return p


def add_model_options(p: argparse.ArgumentParser) -> None:
    """What to serve and how to load it: n0-serve's options, and n0-fleet's."""
    source = p.add_mutually_exclusive_group()
    source.add_argument("--checkpoint", metavar="DIR",
                        help="checkpoint folder: this project's, an openpi conversion, a LeRobot pi05 or a "
                             "reference N0-VTLA directory (docs/model.md)")
    source.add_argument("--preset", metavar="NAME",
                        help="serve a built-in preset with seeded random weights (tiny, tiny-train, mid, "
                             "n0-vtla, pi05); without --checkpoint or --preset the bundled checkpoint "
                             "trained on the synthetic grasp task is served")
    p.add_argument("--tokenizer", metavar="FILE",
                   help="PaliGemma SentencePiece model (default: the checkpoint folder's, else the Hugging "
                        "Face cache of google/paligemma-3b-pt-224, else openpi's cache)")
    p.add_argument("--action-convention", metavar="SPEC",
                   help="the checkpoint's chunk convention where its files do not record it: world_delta, "
                        "body, absolute or elementwise:MASK (openpi's delta mask, e.g. "
                        "elementwise:6,-1,6,-1)")
    p.add_argument("--action-space", choices=("ee_pose", "joint"),
                   help="what the checkpoint's actions are where its files do not say: end-effector poses "
                        "(clients run IK) or joint targets")
    p.add_argument("--advantage-tag", default="checkpoint", choices=ADVANTAGE_TAGS,
                   help="the tag ending every prompt (ALTER, docs/training.md): checkpoint (the positive tag "
                        "where the checkpoint was trained advantage-conditioned, else none), positive, "
                        "negative (the behaviour ALTER ranked low: a diagnostic) or none (the plain prompt, "
                        "seen in the tag-dropout share of training)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--dtype", default="auto", choices=("auto", "float32", "bfloat16"),
                   help="backbone compute dtype; auto = bfloat16 on CUDA, float32 on CPU")


def load_options(args: argparse.Namespace) -> dict[str, Any]:
    """`Policy.load`'s keyword arguments from the options of `add_model_options` (and --seed)."""
    return {"device": args.device, "dtype": args.dtype, "seed": args.seed, "tokenizer": args.tokenizer,
            "action_convention": args.action_convention, "action_space": args.action_space,
            "advantage_tag": args.advantage_tag}


def default_source() -> str:
    """What `n0-serve` serves without --checkpoint or --preset: the bundled checkpoint trained on
    the synthetic grasp task (model/assets/grasp-tiny), or the tiny preset where it is missing."""
    from model.assets import GRASP_CHECKPOINT

    if (GRASP_CHECKPOINT / "model.safetensors").is_file():
        return str(GRASP_CHECKPOINT)
    log.warning("the bundled checkpoint %s is missing; serving the random-weight tiny preset",
                GRASP_CHECKPOINT)
    return "tiny"


def main(argv: Sequence[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # while loading: the server's own handler answers Ctrl-C once it serves
        interrupted("n0-serve", "stopped before serving")


def check_source(prog: str, args: argparse.Namespace) -> str:
    """What to serve, checked without torch: a checkpoint directory whose config this project reads
    (no weights are read), a preset, or the bundled default. Returns the source for `Policy.load`."""
    from model.config import PRESETS
    from model.formats import read_checkpoint

    if args.checkpoint is not None:
        if not Path(args.checkpoint).is_dir():
            fail(prog, f"--checkpoint {args.checkpoint}: no such directory (a checkpoint is a folder with "
                       f"config.json and model.safetensors; see docs/model.md)")
        try:
            read_checkpoint(args.checkpoint, action_convention=args.action_convention,
                            action_space=args.action_space)
        except (ValueError, OSError) as exc:  # CheckpointFormatError is a ValueError naming the file
            fail(prog, f"cannot load {args.checkpoint}: {exc}")
    elif args.preset is not None and args.preset not in PRESETS and not Path(args.preset).is_dir():
        fail(prog, f"--preset {args.preset!r}: neither a preset ({sorted(PRESETS)}) nor a directory")
    if args.tokenizer is not None and not Path(args.tokenizer).is_file():
        fail(prog, f"--tokenizer {args.tokenizer}: no such file (expected a SentencePiece .model file)")
    return args.checkpoint or args.preset or default_source()


def check_bind(prog: str, bind: str) -> None:
    """Bind `bind` once and let it go, so that a port in use is reported before the model loads
    (tens of seconds for a large checkpoint). A throwaway context: its term() returns only once
    the listener is really closed, so the server's own bind finds the port free."""
    if not bind.startswith("tcp://") or bind.rpartition(":")[2] in ("0", "*"):
        return  # a free port is picked: nothing to be in use
    with zmq.Context() as ctx:
        sock = ctx.socket(zmq.ROUTER)
        try:
            sock.bind(bind)
        except zmq.ZMQError as exc:
            fail(prog, f"--bind {bind}: cannot bind: {exc}")
        finally:
            sock.close(linger=0)


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if bool(args.curve_secret_key) != bool(args.authorized_keys):
        parser.error("--curve-secret-key and --authorized-keys go together")
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        stream=sys.stderr)
    # Everything a user can get wrong is checked before torch is imported and the model is loaded.
    if args.rerun:
        from client.inspection import parse_rerun_spec

        try:
            kind, where = parse_rerun_spec(args.rerun)
            if kind == "save":
                Path(where).mkdir(parents=True, exist_ok=True)
        except ValueError as exc:
            fail(parser.prog, str(exc))
        except OSError as exc:
            fail(parser.prog, f"--rerun {args.rerun}: cannot create {where}: {exc.strerror}")
    if args.curve_secret_key:
        from client.security import load_keys

        try:
            load_keys(args.curve_secret_key, need_secret=True)
        except (ValueError, OSError) as exc:
            fail(parser.prog, f"--curve-secret-key: {exc}")
        if not Path(args.authorized_keys).is_dir():
            fail(parser.prog, f"--authorized-keys {args.authorized_keys}: no such directory (expected a "
                              f"directory of client public keys, *.key, made by n0-keys)")
    source = check_source(parser.prog, args)
    require_server_extra(parser.prog)
    check_bind(parser.prog, args.bind)
    # Imported after the checks so that --help and every mistake above answer without loading torch.
    from server.policy import Policy
    from server.transport import Server

    log.info("loading %s (device %s, dtype %s)", source, args.device, args.dtype)
    try:
        policy = Policy.load(source, **load_options(args))
    except (ValueError, OSError) as exc:  # CheckpointError is a ValueError; both carry the reason
        fail(parser.prog, f"cannot load {source}: {exc}")
    if policy.module.checkpoint_info is not None:
        log.info("detected %s", policy.module.checkpoint_info.describe())
    log.info("serving %s on %s in %s", policy.name, policy.device, str(policy.dtype).removeprefix("torch."))
    config = ServerConfig(**options_from(args, ServerConfig))
    if config.compile != "off":  # every bucket compiled and warmed up before the socket is bound
        try:
            policy.compile(config.compile, config.max_batch)
        except Exception as exc:  # inductor/compiler errors are long; the log has the traceback
            log.exception("compiling failed")
            fail(parser.prog, f"--compile {config.compile}: compiling failed: {type(exc).__name__}: "
                              f"{str(exc).splitlines()[0] if str(exc) else ''}")
    inspector = None
    on_result = None
    if args.rerun:
        from client.inspection import Inspector

        inspector = Inspector(args.rerun)
        on_result = inspection_hook(inspector, policy.deploy.action_convention, policy.spec.state_dim,
                                    policy.deploy.action_space)
    ctx = zmq.Context()
    authenticator = None

    def before_bind(socket: zmq.Socket) -> None:
        nonlocal authenticator
        if args.curve_secret_key:
            from server.security import secure_server_socket

            authenticator, _ = secure_server_socket(ctx, socket, args.curve_secret_key, args.authorized_keys)

    try:
        server = Server(policy, config, ctx, on_result=on_result,
                        extra_info=(lambda: {"rerun": inspector.stats()}) if inspector is not None else None,
                        on_close=inspector.close_session if inspector is not None else None,
                        before_bind=before_bind, curve=bool(args.curve_secret_key))
    except zmq.ZMQError as exc:
        fail(parser.prog, f"cannot bind {args.bind}: {exc}")
    except (OSError, ValueError) as exc:  # e.g. a CURVE key file that is missing or malformed
        fail(parser.prog, str(exc))

    def on_signal(signum: int, _frame: object) -> None:
        log.info("received %s", signal.Signals(signum).name)
        server.stop()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # The bound address on one line, for scripts and tests that bind port 0.
    print(f"n0-serve listening on {server.address}", flush=True)
    # The socket thread must not wait on the readers: it gets the GIL back within 1 ms of asking,
    # and the collector neither walks the loaded model (frozen) nor runs every 700 allocations
    # while a reader builds a large message (a full collection then held every thread ~0.2 s).
    sys.setswitchinterval(0.001)
    gc.freeze()
    gc.set_threshold(100_000, 50, 100)
    server.serve()
    if inspector is not None:
        inspector.close()
    if authenticator is not None:
        authenticator.stop()
    ctx.term()
    return 0


def inspection_hook(inspector, action_convention: str, state_dim: int, action_space: str = "ee_pose"):
    """The worker's per-result callback that hands a record to the (non-blocking) Rerun logger."""
    from client.inspection import InspectionRecord

    def on_result(job, outcome, timing) -> None:
        request = job.request
        state = np.zeros(state_dim, np.float32)
        state[:request.state.shape[0]] = request.state
        tactile = job.observation.tactile
        inspector.submit(InspectionRecord(
            session=job.session, step=job.step, wall_time=time.time(), cameras=dict(request.images),
            tactile_diff=dict(tactile.diffs) if tactile is not None else {}, state=state,
            actions=outcome.actions, action_convention=action_convention, timing=dict(timing),
            prompt=job.observation.prompt, probe=outcome.probe, action_space=action_space))

    return on_result


if __name__ == "__main__":
    sys.exit(main())
