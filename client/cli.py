"""What every command-line tool of the project shares: expected failures end in one line.

An expected failure (a wrong path, a checkpoint that does not load, a server that does not answer,
a missing extra) prints `PROG: error: WHAT` to stderr and exits with status 2, like argparse's own
usage errors; tracebacks are for bugs.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import importlib.util
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any, NoReturn

USAGE_ERROR = 2  # exit status of an expected failure (argparse uses the same)
INTERRUPTED = 130  # 128 + SIGINT: what a shell reports for a command ended by Ctrl-C

CPU_TORCH = "pip install torch --index-url https://download.pytorch.org/whl/cpu"


def fail(prog: str, message: str) -> NoReturn:
    """Print `prog: error: message` on one line to stderr and exit with status 2."""
    text = " ".join(str(message).split())  # one line, whatever the message held
    print(f"{prog}: error: {text}", file=sys.stderr, flush=True)
    raise SystemExit(USAGE_ERROR)


def interrupted(prog: str, message: str) -> NoReturn:
    """Ctrl-C: print `prog: interrupted: message` on one line to stderr and exit with status 130."""
    text = " ".join(str(message).split())
    print(f"{prog}: interrupted: {text}", file=sys.stderr, flush=True)
    raise SystemExit(INTERRUPTED)


@contextlib.contextmanager
def interrupts_deferred() -> Iterator[None]:
    """Hold Ctrl-C back until the block is done (a write that must land whole: an episode's
    publishing, a checkpoint), then raise it. Off the main thread, where Python handles no signal,
    a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[int] = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def require_server_extra(prog: str) -> None:
    """Exit with a one-line hint when the server-side packages (torch, ...) are not installed."""
    missing = [name for name in ("torch", "safetensors", "sentencepiece")
               if importlib.util.find_spec(name) is None]
    if missing:
        fail(prog, f"{', '.join(missing)} not installed: {prog} runs the model and needs the server extra: "
                   f"pip install -e '.[server]' (on a machine without a GPU, first: {CPU_TORCH})")


# ------------------------------------------------------------------ config dataclass -> argparse
class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default, except where there is none (None, or a required option)."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=32)

    def _get_help_string(self, action: argparse.Action) -> str:
        switch = action.nargs == 0  # store_true and the like: the flag's presence is the value
        if action.default is None or action.required or action.default is argparse.SUPPRESS or switch:
            return action.help or ""
        return super()._get_help_string(action)


def option(default: Any = dataclasses.MISSING, help: str = "", *, flag: str | None = None,
           convert: Callable[[Any], Any] | None = None, cli_default: Any = None,
           **argparse_kwargs: Any) -> Any:
    """A config dataclass field that is also a command-line option.

    The dataclass is the one place its default and help live; `add_options` derives the argparse
    option (`--field-name`, or `flag`) from it. `convert` maps the parsed value to the field's value
    (e.g. "on"/"off" -> bool), with `cli_default` the default as typed on the command line; other
    keywords go to `add_argument` (choices, type, action, ...).
    """
    if not help:
        raise ValueError("option: help text is required")
    metadata = {"help": help, "flag": flag, "convert": convert, "cli_default": cli_default,
                "argparse": argparse_kwargs}
    return dataclasses.field(default=default, metadata=metadata)


def _cli_fields(cls: type, only: Iterable[str] | None) -> list[dataclasses.Field]:
    fields = [f for f in dataclasses.fields(cls) if "help" in f.metadata]
    if only is not None:
        names = list(only)
        by_name = {f.name: f for f in fields}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise ValueError(f"{cls.__name__} has no command-line option(s) {unknown}")
        fields = [by_name[n] for n in names]
    return fields


def add_options(parser: argparse.ArgumentParser, cls: type, only: Iterable[str] | None = None) -> None:
    """Add one option per `option(...)` field of the dataclass `cls` (or the fields named in `only`).

    The default is the field's (shown by the parser's ArgumentDefaultsHelpFormatter); a field
    without a default is a required option. The option's type is the default's type unless the
    field says otherwise; a bool default of False becomes a plain switch.
    """
    for f in _cli_fields(cls, only):
        meta = f.metadata
        kwargs = dict(meta["argparse"])
        if f.default is dataclasses.MISSING:
            kwargs["required"] = True
        else:
            kwargs["default"] = f.default if meta["cli_default"] is None else meta["cli_default"]
            if "type" not in kwargs and "action" not in kwargs and "choices" not in kwargs:
                if isinstance(f.default, bool):
                    if f.default:
                        raise TypeError(f"{cls.__name__}.{f.name}: a True switch needs choices and convert")
                    kwargs["action"] = "store_true"
                elif isinstance(f.default, (int, float, str)):
                    kwargs["type"] = type(f.default)
        parser.add_argument(meta["flag"] or "--" + f.name.replace("_", "-"), dest=f.name,
                            help=meta["help"], **kwargs)


def options_from(args: argparse.Namespace, cls: type, only: Iterable[str] | None = None) -> dict[str, Any]:
    """The parsed values of `cls`'s options, converted to field values (for `cls(**...)`)."""
    values = {}
    for f in _cli_fields(cls, only):
        value = getattr(args, f.name)
        convert = f.metadata["convert"]
        values[f.name] = convert(value) if convert is not None and value is not None else value
    return values


# ------------------------------------------------------------------ progress
def progress(iterable: Iterable[Any], desc: str, show: bool | None = None,
             **tqdm_kwargs: Any) -> Iterable[Any]:
    """A tqdm progress bar over `iterable` on stderr: shown when `show` is True, hidden when False,
    and with None (the commands' default) shown only when stderr is a terminal."""
    from tqdm import tqdm

    return tqdm(iterable, desc=desc, disable=None if show is None else not show, **tqdm_kwargs)


# ------------------------------------------------------------------ careless input: one line, the flag named
class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line (`PROG: error: WHAT (see PROG --help)`,
    exit status 2), like every other expected failure: a screen of usage above the one line that
    matters hides it."""

    def error(self, message: str) -> NoReturn:
        fail(self.prog, f"{message} (see {self.prog} --help)")


# Transports libzmq knows; an endpoint is TRANSPORT://ADDRESS.
ZMQ_TRANSPORTS = ("tcp", "ipc", "inproc", "ws", "wss", "udp", "pgm", "epgm", "norm", "tipc", "vmci")


def endpoint(text: str, *, bind: bool = False) -> str:
    """A ZeroMQ endpoint from the command line: `tcp://HOST:PORT` (or another transport's
    endpoint) as it is, `HOST:PORT` with the `tcp://` it lacks. A TCP port must be 1..65535; a
    bound one may also be 0 or `*` (a free one). Raises `argparse.ArgumentTypeError` saying what
    was expected (argparse prefixes the flag); libzmq itself would take port 99999 modulo 65536."""
    text = text.strip()
    scheme, sep, rest = text.partition("://")
    if not sep:
        scheme, rest = "tcp", text  # HOST:PORT, as one writes it everywhere else
    elif scheme not in ZMQ_TRANSPORTS:
        raise argparse.ArgumentTypeError(f"expected tcp://HOST:PORT (or HOST:PORT), got {text!r}: "
                                         f"{scheme!r} is not a ZeroMQ transport")
    if scheme != "tcp":
        if not rest:
            raise argparse.ArgumentTypeError(f"expected {scheme}://ADDRESS, got {text!r}")
        return text
    host, colon, port = rest.rpartition(":")
    free = " (0 or * picks a free one)" if bind else ""
    bracketed = host.startswith("[") and host.endswith("]")  # an IPv6 address: [::1]
    if not colon or not host or not port or (("[" in host or "]" in host) and not bracketed):
        raise argparse.ArgumentTypeError(f"expected tcp://HOST:PORT or HOST:PORT, got {text!r}")
    if bind and port == "*":
        return f"tcp://{host}:*"
    if not port.isdigit():
        raise argparse.ArgumentTypeError(f"port {port!r} of {text!r} is not a number: "
                                         f"expected 1..65535{free}")
    number = int(port)
    if not (1 <= number <= 65535 or (bind and number == 0)):
        raise argparse.ArgumentTypeError(f"port {number} of {text!r} is outside 1..65535{free}")
    return f"tcp://{host}:{number}"


def server_address(text: str) -> str:
    """`--server`: the endpoint a client connects to (`endpoint`; HOST:PORT gets tcp://)."""
    return endpoint(text)


def bind_address(text: str) -> str:
    """`--bind`: the endpoint a server binds (`endpoint`; port 0 or * picks a free one)."""
    return endpoint(text, bind=True)
