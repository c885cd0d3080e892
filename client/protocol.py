"""Wire protocol v1: request builders, request validation, replies, error codes.

Torch-free and shared by both ends: a client builds requests with `*_request()` and checks
replies with `check_reply()`; the server turns a received body into a typed request with
`decode_message()` and `parse_request()`, which raise `ProtocolError` carrying the error code,
a message saying what was expected, and the offending field, and answers with `ok_reply()` /
`error_reply()`.

The reference N0-VTLA ZeroMQ format (no `cmd` means predict, `observation/...` keys, nested
lists, `infer_time_ms`) is translated here, at the boundary, by `from_reference()`, and its
replies by `to_reference_reply()`; nothing past this module sees that format. The full
reference is docs/protocol.md.

One module on purpose (about 640 lines): the wire's whole contract — names, the served model's
description, request builders, validation, replies and the reference adapter — reads in one
place, and both ends import exactly this.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from client.codec import (
    DEFAULT_LIMITS,
    DecodeError,
    Limits,
    MessageTooLarge,
    decode_image,
    image_header_size,
    is_compressed_image,
    pack_frames,
    packb,
    unpack_message,
)
from kinematics.relative import DEFAULT_CONVENTION, check_convention

PROTOCOL_VERSION = 1
# Body encodings a server may accept (`info` lists them under `wire_modes`): one msgpack frame, or
# a msgpack header plus one frame per array (client.codec.pack_frames).
WIRE_MODES = ("msgpack", "frames")
COMMANDS = ("info", "ping", "reset", "predict", "close")

BAD_REQUEST = "bad_request"
UNKNOWN_CMD = "unknown_cmd"
TOO_LARGE = "too_large"
OVERLOADED = "overloaded"
NOT_READY = "not_ready"
INTERNAL = "internal"
ERROR_CODES = (BAD_REQUEST, UNKNOWN_CMD, TOO_LARGE, OVERLOADED, NOT_READY, INTERNAL)

# The probe's touch-removed counterfactual: every session view at zero difference (its baseline),
# or no tactile at all (the learned null token). `probe: true` means the first.
PROBE_MODES = ("zero_contact", "null")

MAX_SESSION_LEN = 256
MAX_ID_LEN = 256
MAX_PROMPT_LEN = 2000  # characters: far past any task prompt, and cheap to tokenize
MAX_ROBOT_LEN = 128
_STRING_BOUNDS = {"prompt": MAX_PROMPT_LEN, "robot": MAX_ROBOT_LEN}

_COMMON_FIELDS = ("cmd", "id", "session")
IMPLICIT_SESSION_PREFIX = "zmq:"  # sessions named after a connection's routing identity
_FIELDS = {
    "info": (),
    "ping": (),
    "reset": ("robot", "prompt", "tactile_views"),
    "predict": ("images", "tactile", "state", "prompt", "robot", "noise", "probe"),
    "close": (),
}


class ProtocolError(Exception):
    """A request the server refuses; becomes an error reply."""

    def __init__(self, code: str, message: str, field: str = "") -> None:
        if code not in ERROR_CODES:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(f"{code}: {message}" + (f" (field {field!r})" if field else ""))
        self.code = code
        self.message = message
        self.field = field

    def reply(self, request_id: Any = None) -> dict[str, Any]:
        return error_reply(self.code, self.message, self.field, request_id)


class ClientError(Exception):
    """Base of every error a client of this protocol raises (N0Client's are all of this kind)."""


class ServerError(ClientError, RuntimeError):
    """An error reply received by a client: its `code`, `message`, `field` and the `cmd` it answered."""

    def __init__(self, code: str, message: str, field: str = "", cmd: str | None = None) -> None:
        where = f" (field {field!r})" if field else ""
        text = f"{cmd}: server error {code}{where}: {message}" if cmd else f"{code}: {message}{where}"
        super().__init__(text)
        self.code = code
        self.message = message
        self.field = field
        self.cmd = cmd


def bad_request(message: str, field: str = "") -> ProtocolError:
    return ProtocolError(BAD_REQUEST, message, field)


# ---------------------------------------------------------------------------------------------
# What the served model accepts

# The names on the wire (openpi's cameras; two tactile sensors per gripper, left arm first), shared
# by the server's model, the platforms, the dataset reader and the tasks. model.config states the
# same names for the network (it imports nothing of ours; a test holds them equal).
CAMERAS: tuple[str, ...] = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
TACTILE_VIEWS: tuple[str, ...] = ("left_wrist_left", "left_wrist_right", "right_wrist_left",
                                  "right_wrist_right")


@dataclass(frozen=True)
class ModelSpec:
    """What the served model is and accepts: the model half of the server's `info` reply, typed.

    The server builds one from its checkpoint, validates every request against it and sends it
    as `info` (`to_info`); a client parses that reply once (`from_info`, which names any field
    that is missing or malformed) and every consumer reads the fields from here."""

    cameras: tuple[str, ...]
    tactile_views: tuple[str, ...]  # empty: no tactile pathway
    state_dim: int = 32
    action_horizon: int = 50
    action_dim: int = 32
    robots: tuple[str, ...] = ()  # empty: the model has no per-robot statistics to choose from
    default_robot: str | None = None
    model: str = ""
    checkpoint_format: str = "preset"  # the directory family it was read from (model.formats)
    action_convention: str = DEFAULT_CONVENTION  # kinematics.relative's names
    action_space: str = "ee_pose"  # ee_pose | joint | unspecified
    advantage_tag: str | None = None  # the ALTER tag ending every served prompt: positive, negative
    num_steps: int = 10  # flow-matching integration steps per chunk
    device: str = "cpu"
    dtype: str = "float32"

    @property
    def tactile(self) -> bool:
        """Whether the model has a tactile pathway (and takes tactile views)."""
        return bool(self.tactile_views)

    def to_info(self) -> dict[str, Any]:
        """The fields as the `info` reply carries them."""
        return {"model": self.model, "checkpoint_format": self.checkpoint_format,
                "action_horizon": self.action_horizon, "action_dim": self.action_dim,
                "cameras": list(self.cameras), "tactile_views": list(self.tactile_views),
                "state_dim": self.state_dim, "robots": list(self.robots), "default_robot": self.default_robot,
                "action_convention": self.action_convention, "action_space": self.action_space,
                "advantage_tag": self.advantage_tag, "num_steps": self.num_steps, "device": self.device,
                "dtype": self.dtype, "tactile": self.tactile}

    @classmethod
    def from_info(cls, info: Mapping[str, Any]) -> ModelSpec:
        """Parse an `info` reply. Raises `ValueError` naming the field (`info.FIELD: expected ...`).

        `action_horizon` and `action_dim` are required; a field an older or smaller server does not
        send takes its default (no cameras, no tactile views, the default convention). A server
        without a tactile pathway (`tactile: false`) takes no views."""
        if not isinstance(info, Mapping):
            raise ValueError(f"info: expected a map, got {type(info).__name__}")
        defaults = cls(cameras=(), tactile_views=())

        def get(key: str, kind: type | tuple[type, ...], required: bool = False) -> Any:
            if key not in info or info[key] is None:
                if required:
                    raise ValueError(f"info.{key}: missing")
                return getattr(defaults, key)
            value = info[key]
            if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
                names = "/".join(k.__name__ for k in (kind if isinstance(kind, tuple) else (kind,)))
                raise ValueError(f"info.{key}: expected {names}, got {value!r}")
            return value

        def names(key: str, required: bool = False) -> tuple[str, ...]:
            value = get(key, (list, tuple), required)
            if not all(isinstance(v, str) for v in value):
                raise ValueError(f"info.{key}: expected a list of names, got {value!r}")
            return tuple(value)

        horizon, dim = get("action_horizon", int, True), get("action_dim", int, True)
        for key, value in (("action_horizon", horizon), ("action_dim", dim)):
            if value < 1:
                raise ValueError(f"info.{key}: expected a positive int, got {value}")
        views = names("tactile_views") if info.get("tactile", True) else ()
        convention = get("action_convention", str)
        try:
            convention = check_convention(convention)
        except ValueError as exc:
            raise ValueError(f"info.action_convention: {exc}") from None
        tag = get("advantage_tag", str)
        if tag not in (None, "positive", "negative"):
            raise ValueError(f"info.advantage_tag: expected 'positive', 'negative' or null, got {tag!r}")
        return cls(cameras=names("cameras"), tactile_views=views, state_dim=get("state_dim", int),
                   action_horizon=horizon, action_dim=dim, robots=names("robots"),
                   default_robot=get("default_robot", str), model=get("model", str),
                   checkpoint_format=get("checkpoint_format", str), action_convention=convention,
                   action_space=get("action_space", str), advantage_tag=tag,
                   num_steps=get("num_steps", int),
                   device=get("device", str), dtype=get("dtype", str))


# ---------------------------------------------------------------------------------------------
# Typed requests (server side)


@dataclass
class Request:
    cmd: str
    id: Any = None
    session: str | None = None  # None: the ZeroMQ routing identity names the session
    reference: bool = False  # arrived in the reference N0-VTLA format


@dataclass
class ResetRequest(Request):
    robot: str | None = None
    prompt: str | None = None
    tactile_views: tuple[str, ...] | None = None


@dataclass
class PredictRequest(Request):
    images: dict[str, np.ndarray] = field(default_factory=dict)  # camera -> HxWx3 uint8 RGB
    tactile: dict[str, np.ndarray] = field(default_factory=dict)  # view -> HxWx3 uint8 RGB
    state: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # (n <= state_dim,)
    prompt: str | None = None
    robot: str | None = None
    noise: np.ndarray | None = None  # (H, action_dim) float32
    probe: str | None = None  # None, or the touch-removed counterfactual: one of PROBE_MODES


def check_request_field(key: str) -> None:
    """Refuse (`DecodeError`) a top-level field no request (v1 or reference format) has; called
    while a message is decoded, before the field's value is read."""
    if key not in _REQUEST_FIELDS and not key.startswith("observation/"):
        raise DecodeError(f"unexpected field {key[:64]!r}, expected only {sorted(_REQUEST_FIELDS)} "
                          "or observation/... keys", key[:64])


def decode_message(body: Any, limits: Limits = DEFAULT_LIMITS) -> Any:
    """The body frames received -> decoded request message; codec errors become `ProtocolError`.

    `body`: one msgpack frame (bytes or a buffer), or the list of body frames: a single frame is
    plain msgpack, several are the multipart wire mode (header + array frames). A top-level field
    no request has is refused before its value is decoded (`check_request_field`)."""
    try:
        return unpack_message(body if isinstance(body, list) else [body], limits, check_request_field)
    except MessageTooLarge as exc:
        raise ProtocolError(TOO_LARGE, exc.message, exc.field) from None
    except DecodeError as exc:
        message = f"{exc.field}: {exc.message}" if exc.field else exc.message
        raise bad_request(message, exc.field) from None


def encode_body(message: Any, wire: str = "msgpack") -> list[Any]:
    """A message as the body frames of `wire` mode (`WIRE_MODES`), ready for send_multipart."""
    if wire == "msgpack":
        return [packb(message)]
    if wire == "frames":
        return pack_frames(message)
    raise ValueError(f"wire: expected one of {WIRE_MODES}, got {wire!r}")


def wire_of(body: list[Any]) -> str:
    """The wire mode a list of body frames was sent in (several frames: the multipart mode)."""
    return "frames" if len(body) > 1 else "msgpack"


def request_id_of(msg: Any) -> Any:
    """The `id` to echo in a reply, when the message has a usable one."""
    if isinstance(msg, dict):
        value = msg.get("id")
        if _valid_id(value):
            return value
    return None


def parse_request(msg: Any, spec: ModelSpec, limits: Limits = DEFAULT_LIMITS) -> Request:
    """Decoded message -> typed, validated request; raises `ProtocolError`."""
    if not isinstance(msg, dict):
        raise bad_request(f"expected a msgpack map, got {_kind(msg)}")
    reference = is_reference(msg)
    if reference:
        msg = from_reference(msg, spec)
    cmd = msg.get("cmd")
    if not isinstance(cmd, str):
        raise bad_request(f"cmd: expected a string, one of {list(COMMANDS)}, got {_kind(cmd)}", "cmd")
    if cmd not in COMMANDS:
        raise ProtocolError(UNKNOWN_CMD, f"unknown cmd {cmd[:64]!r}, expected one of {list(COMMANDS)}",
                            "cmd")
    allowed = _COMMON_FIELDS + _FIELDS[cmd]
    for key in msg:
        if key not in allowed:
            raise bad_request(f"unexpected field {key[:64]!r} in {cmd}, expected only {list(allowed)}",
                              key[:64])
    request_id = msg.get("id")
    if not _valid_id(request_id):
        raise bad_request(f"id: expected a string (at most {MAX_ID_LEN} characters) or an integer, "
                          f"got {_kind(request_id)}", "id")
    session = msg.get("session")
    if session is not None and not (isinstance(session, str) and 0 < len(session) <= MAX_SESSION_LEN):
        raise bad_request(f"session: expected a non-empty string of at most {MAX_SESSION_LEN} "
                          f"characters, got {_kind(session)}", "session")
    if session is not None and session.startswith(IMPLICIT_SESSION_PREFIX):
        # Implicit sessions are named by the server from a connection's routing identity; a peer that
        # could name one could reset another connection's session and capture its baselines.
        raise bad_request(f"session: names starting with {IMPLICIT_SESSION_PREFIX!r} are the server's own "
                          f"(a connection's implicit session); choose another name", "session")
    common = {"cmd": cmd, "id": request_id, "session": session, "reference": reference}
    if cmd == "reset":
        return ResetRequest(**common, robot=_robot(msg, spec), prompt=_optional_str(msg, "prompt"),
                            tactile_views=_views(msg, spec))
    if cmd == "predict":
        return _predict(msg, spec, limits, common)
    return Request(**common)


def _predict(msg: dict, spec: ModelSpec, limits: Limits, common: dict) -> PredictRequest:
    _check_decoding_budget(msg, limits)
    images = _frames(msg.get("images", {}), "images", spec.cameras, "camera", limits)
    tactile = _frames(msg.get("tactile", {}), "tactile", spec.tactile_views, "tactile view", limits)
    if "state" not in msg:
        raise bad_request(f"state: required, expected up to {spec.state_dim} finite numbers", "state")
    noise = msg.get("noise")
    if noise is not None:
        want = (spec.action_horizon, spec.action_dim)
        if not (isinstance(noise, np.ndarray) and noise.dtype == np.float32 and noise.shape == want):
            raise bad_request(f"noise: expected a {want[0]}x{want[1]} float32 array, got {_describe(noise)}",
                              "noise")
        if not np.all(np.isfinite(noise)):
            raise bad_request("noise: expected finite numbers", "noise")
        noise = np.array(noise)  # own writable copy
    probe = msg.get("probe", False)
    if probe is True:
        probe = PROBE_MODES[0]
    elif probe is False or probe is None:
        probe = None
    elif not isinstance(probe, str) or probe not in PROBE_MODES:  # (an array has no plain `in`)
        raise bad_request(f"probe: expected a bool or one of {list(PROBE_MODES)}, got {_describe(probe)}",
                          "probe")
    state = _state(msg["state"], spec)
    if common["reference"]:
        _check_reference_state(state, spec)
    return PredictRequest(**common, images=images, tactile=tactile, state=state,
                          prompt=_optional_str(msg, "prompt"), robot=_robot(msg, spec), noise=noise,
                          probe=probe)


def _check_reference_state(state: np.ndarray, spec: ModelSpec) -> None:
    """A reference-format reply is made absolute from the request's state (`to_reference_reply`):
    refuse a state that convention cannot compose with (a degenerate rotation), before any work."""
    from kinematics.relative import to_absolute

    padded = np.zeros(spec.action_dim, np.float64)
    padded[: len(state)] = state
    identity = np.zeros((1, spec.action_dim), np.float64)
    identity[0, 3:9] = identity[0, 13:19] = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)  # identity rot6d, both slots
    try:
        to_absolute(identity, padded, spec.action_convention)
    except ValueError as exc:
        raise bad_request(f"state: {exc} (a reference-format reply is absolute: the checkpoint's "
                          f"convention {spec.action_convention} composes the chunk with this state)",
                          "state") from None


def _check_decoding_budget(msg: dict, limits: Limits) -> None:
    """Refuse a request whose compressed images would decode to more pixels than one request may
    hold, from their headers alone, before any is decoded."""
    total = 0
    for name in ("images", "tactile"):
        value = msg.get(name)
        if not isinstance(value, dict):
            continue
        for frame in value.values():
            if isinstance(frame, bytes) and is_compressed_image(frame):
                try:
                    width, height = image_header_size(frame)
                except ValueError:
                    continue  # refused with its field when it is decoded
                total += width * height
    if total > limits.max_decoded_pixels:
        raise bad_request(f"images and tactile: the PNG/JPEG frames decode to {total} pixels, at most "
                          f"{limits.max_decoded_pixels} in one request", "images")


def _frames(value: Any, name: str, expected: Sequence[str], what: str, limits: Limits) -> dict:
    if not isinstance(value, dict):
        raise bad_request(f"{name}: expected a map {{{what}: HxWx3 uint8}}, got {_kind(value)}", name)
    frames = {}
    for key, frame in value.items():
        path = f"{name}.{key[:64]}"  # a field names the key, shortened: a reply never echoes 1 MiB
        if key not in expected:
            raise bad_request(f"unknown {what} {key[:64]!r}, expected one of {list(expected)}", path)
        frames[key] = _frame(frame, path, f"{what} {key!r}", limits)
    return frames


def _frame(value: Any, path: str, what: str, limits: Limits) -> np.ndarray:
    if isinstance(value, bytes):
        try:
            return decode_image(value, path, limits)
        except DecodeError as exc:
            raise bad_request(f"{what}: {exc.message}", path) from None
    if not (isinstance(value, np.ndarray) and value.dtype == np.uint8 and value.ndim == 3
            and value.shape[2] == 3 and value.shape[0] > 0 and value.shape[1] > 0):
        raise bad_request(f"{what}: expected HxWx3 uint8 (or PNG/JPEG bytes), got {_describe(value)}", path)
    if value.shape[0] * value.shape[1] > limits.max_image_pixels:
        raise bad_request(f"{what}: {value.shape[1]}x{value.shape[0]} pixels, at most "
                          f"{limits.max_image_pixels} accepted", path)
    return value


def _state(value: Any, spec: ModelSpec) -> np.ndarray:
    expected = f"expected a 1-D list or array of at most {spec.state_dim} finite numbers"
    if isinstance(value, np.ndarray):
        if value.ndim != 1 or value.dtype.kind not in "iuf":
            raise bad_request(f"state: {expected}, got {_describe(value)}", "state")
        wide = value.astype(np.float64)
    elif isinstance(value, list):
        bad = next((i for i, v in enumerate(value)
                    if isinstance(v, bool) or not isinstance(v, (int, float))), None)
        if bad is not None:
            raise bad_request(f"state: {expected}, got {_kind(value[bad])} at index {bad}", "state")
        try:
            wide = np.asarray(value, dtype=np.float64).reshape(-1)
        except OverflowError:
            raise bad_request(f"state: {expected}, got an integer out of range", "state") from None
    else:
        raise bad_request(f"state: {expected}, got {_kind(value)}", "state")
    if wide.shape[0] > spec.state_dim:
        raise bad_request(f"state: got {wide.shape[0]} values, at most {spec.state_dim} accepted "
                          "(never truncated)", "state")
    # Finite in float32 too: a value beyond its range would become inf on the way in.
    ok = np.isfinite(wide) & (np.abs(wide) <= np.finfo(np.float32).max)
    if not ok.all():
        i = int(np.argmin(ok))
        raise bad_request(f"state: {expected}, got {wide[i]} at index {i}", "state")
    return wide.astype(np.float32)


def _optional_str(msg: dict, key: str) -> str | None:
    value = msg.get(key)
    if value is None:
        return None
    if not isinstance(value, str):
        raise bad_request(f"{key}: expected a string, got {_kind(value)}", key)
    bound = _STRING_BOUNDS[key]
    if len(value) > bound:
        raise bad_request(f"{key}: {len(value)} characters, at most {bound} accepted", key)
    return value


def _robot(msg: dict, spec: ModelSpec) -> str | None:
    robot = _optional_str(msg, "robot")
    if robot is not None and spec.robots and robot not in spec.robots:
        raise bad_request(f"robot: unknown {robot[:64]!r}, expected one of {list(spec.robots)}", "robot")
    return robot


def _views(msg: dict, spec: ModelSpec) -> tuple[str, ...] | None:
    value = msg.get("tactile_views")
    if value is None:
        return None
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise bad_request(f"tactile_views: expected a list of view names from {list(spec.tactile_views)}, "
                          f"got {_kind(value)}", "tactile_views")
    for v in value:
        if v not in spec.tactile_views:
            raise bad_request(f"unknown tactile view {v[:64]!r}, expected one of {list(spec.tactile_views)}",
                              "tactile_views")
    if len(set(value)) != len(value):
        raise bad_request("tactile_views: a view is named twice", "tactile_views")
    return tuple(value)


def _valid_id(value: Any) -> bool:
    if value is None or (isinstance(value, int) and not isinstance(value, bool)):
        return True
    return isinstance(value, str) and len(value) <= MAX_ID_LEN


def _kind(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return _describe(value)
    if isinstance(value, str):
        return f"str {value[:32]!r}"
    return type(value).__name__ if value is not None else "nothing"


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"{tuple(value.shape)} {value.dtype}"
    if isinstance(value, bytes):
        return f"{len(value)} bytes"
    return _kind(value)


# ---------------------------------------------------------------------------------------------
# Reference N0-VTLA format adapter

REFERENCE_CAMERA_KEYS = ("observation/image", "observation/wrist_image", "observation/secondary_image")
# The reference server's tactile wire names in its matching order; it feeds the i-th present
# name (in this order) to model view i. Canonical model views also travel by their own name.
REFERENCE_TACTILE_NAMES = ("left", "right", "left_wrist_left", "left_wrist_right", "right_wrist_left",
                           "right_wrist_right")
# `noise` is this server's addition (reproducible chunks); the reference's own clients never send it.
_REFERENCE_FIELDS = ("cmd", "id", "session", "state", "prompt", "noise")
_REQUEST_FIELDS = frozenset((*_COMMON_FIELDS, *(f for fields in _FIELDS.values() for f in fields),
                             *_REFERENCE_FIELDS))


def is_reference(msg: Mapping[str, Any]) -> bool:
    """A message in the reference format: no `cmd` (= predict), or `observation/...` keys."""
    return "cmd" not in msg or any(isinstance(k, str) and k.startswith("observation/") for k in msg)


def reference_camera_map(spec: ModelSpec) -> dict[str, str]:
    """Reference camera key -> model camera (base, left wrist, right wrist, in the model's order)."""
    return dict(zip(REFERENCE_CAMERA_KEYS, spec.cameras, strict=False))


def reference_tactile_map(spec: ModelSpec) -> dict[str, str]:
    """`observation/<name>_tactile` key -> model tactile view.

    `left`/`right` (a single gripper's two sensors) are the model's first two views;
    `left_wrist_left` ... `right_wrist_right` are views 0..3, which for the canonical view names
    are the views of the same name. A model view's own name is always accepted."""
    views = spec.tactile_views
    table = {f"observation/{v}_tactile": v for v in views}
    positions = {"left": 0, "right": 1, "left_wrist_left": 0, "left_wrist_right": 1, "right_wrist_left": 2,
                 "right_wrist_right": 3}
    for name in REFERENCE_TACTILE_NAMES:
        key = f"observation/{name}_tactile"
        if key not in table and positions[name] < len(views):
            table[key] = views[positions[name]]
    return table


def from_reference(msg: Mapping[str, Any], spec: ModelSpec) -> dict[str, Any]:
    """A reference-format message -> the same request in the v1 form."""
    cameras = reference_camera_map(spec)
    tactile_keys = reference_tactile_map(spec)
    out: dict[str, Any] = {"cmd": msg.get("cmd", "predict")}
    images: dict[str, Any] = {}
    tactile: dict[str, Any] = {}
    sources: dict[str, str] = {}
    for key, value in msg.items():
        if key in _REFERENCE_FIELDS:
            if key == "prompt" and isinstance(value, bytes):
                try:
                    value = value.decode("utf-8")
                except UnicodeDecodeError:
                    raise bad_request("prompt: expected UTF-8 text", "prompt") from None
            if key == "cmd":
                continue
            out[key] = value
        elif key in cameras:
            images[cameras[key]] = _reference_frame(value, key)
        elif key in tactile_keys:
            view = tactile_keys[key]
            if view in sources:
                raise bad_request(f"{key} and {sources[view]} both name tactile view {view!r}", key)
            sources[view] = key
            tactile[view] = _reference_frame(value, key)
        elif isinstance(key, str) and key.startswith("observation/"):
            expected = [*cameras, *tactile_keys]
            raise bad_request(f"unknown observation key {key[:64]!r}, expected one of {expected}", key[:64])
        else:
            raise bad_request(f"unexpected field {str(key)[:64]!r} in a reference-format request, "
                              f"expected only {[*_REFERENCE_FIELDS, 'observation/...']}", str(key)[:64])
    if images or tactile or out["cmd"] == "predict":
        out["images"] = images
        out["tactile"] = tactile
    return out


def _reference_frame(value: Any, key: str) -> Any:
    """Reference images: PNG/JPEG bytes, HWC/CHW uint8 arrays or nested lists of 0..255."""
    if isinstance(value, list):
        try:
            arr = np.array(value)
        except ValueError:
            raise bad_request("image as nested lists: rows of unequal length", key) from None
        if arr.dtype.kind not in "iu" or arr.size == 0 or arr.min() < 0 or arr.max() > 255:
            raise bad_request(f"image as nested lists: expected integers 0..255, got {arr.dtype}", key)
        value = arr.astype(np.uint8)
    if isinstance(value, np.ndarray) and value.ndim == 3 and value.shape[0] == 3 and value.shape[2] != 3:
        value = np.ascontiguousarray(value.transpose(1, 2, 0))  # CHW -> HWC
    return value


def to_reference_reply(reply: dict[str, Any], state: np.ndarray | None = None,
                       convention: str | None = None) -> dict[str, Any]:
    """A v1 reply -> what reference clients read: `infer_time_ms` and the actions as nested lists,
    **absolute** (the reference server runs its output transforms before replying): the
    checkpoint's `convention` applied to the request's `state` (zero-padded to the container)."""
    from kinematics.relative import to_absolute

    out = dict(reply)
    actions = out.get("actions")
    if isinstance(actions, np.ndarray):
        if convention is not None and state is not None:
            padded = np.zeros(actions.shape[-1], np.float64)
            padded[: len(state)] = state
            actions = to_absolute(actions, padded, convention).astype(np.float32)
        out["actions"] = actions.tolist()
    if "timing" in out:
        out["infer_time_ms"] = out["timing"]["total_ms"]
    return out


# ---------------------------------------------------------------------------------------------
# Replies


def ok_reply(request_id: Any = None, **fields: Any) -> dict[str, Any]:
    reply: dict[str, Any] = {"status": "ok", **fields}
    if request_id is not None:
        reply["id"] = request_id
    return reply


def error_reply(code: str, message: str, field: str = "", request_id: Any = None) -> dict[str, Any]:
    reply: dict[str, Any] = {"status": "error", "code": code, "message": message, "field": field}
    if request_id is not None:
        reply["id"] = request_id
    return reply


def check_reply(reply: Any) -> dict[str, Any]:
    """Return an ok reply; raise `ServerError` for an error reply, ValueError for anything else."""
    if not isinstance(reply, dict) or reply.get("status") not in ("ok", "error"):
        raise ValueError(f"not a protocol reply: {reply!r:.200}")
    if reply["status"] == "error":
        raise ServerError(str(reply.get("code", INTERNAL)), str(reply.get("message", "")),
                          str(reply.get("field", "") or ""))
    return reply


# ---------------------------------------------------------------------------------------------
# Request builders (client side)


def _with_common(cmd: str, session: str | None, request_id: Any) -> dict[str, Any]:
    msg: dict[str, Any] = {"cmd": cmd}
    if session is not None:
        msg["session"] = session
    if request_id is not None:
        msg["id"] = request_id
    return msg


def info_request(request_id: Any = None) -> dict[str, Any]:
    return _with_common("info", None, request_id)


def ping_request(request_id: Any = None) -> dict[str, Any]:
    return _with_common("ping", None, request_id)


def reset_request(session: str | None = None, *, robot: str | None = None, prompt: str | None = None,
                  tactile_views: Sequence[str] | None = None, request_id: Any = None) -> dict[str, Any]:
    msg = _with_common("reset", session, request_id)
    if robot is not None:
        msg["robot"] = robot
    if prompt is not None:
        msg["prompt"] = prompt
    if tactile_views is not None:
        msg["tactile_views"] = list(tactile_views)
    return msg


def predict_request(session: str | None, *, images: Mapping[str, np.ndarray | bytes],
                    state: Sequence[float] | np.ndarray,
                    tactile: Mapping[str, np.ndarray | bytes] | None = None, prompt: str | None = None,
                    robot: str | None = None, noise: np.ndarray | None = None, probe: bool | str = False,
                    request_id: Any = None) -> dict[str, Any]:
    msg = _with_common("predict", session, request_id)
    msg["images"] = {k: _contiguous(v) for k, v in images.items()}
    msg["tactile"] = {k: _contiguous(v) for k, v in (tactile or {}).items()}
    msg["state"] = np.asarray(state, dtype=np.float32).reshape(-1)
    if prompt is not None:
        msg["prompt"] = prompt
    if robot is not None:
        msg["robot"] = robot
    if noise is not None:
        msg["noise"] = np.ascontiguousarray(noise, dtype=np.float32)
    if probe:
        msg["probe"] = probe
    return msg


def close_request(session: str | None = None, request_id: Any = None) -> dict[str, Any]:
    return _with_common("close", session, request_id)


def _contiguous(value: Any) -> Any:
    return np.ascontiguousarray(value) if isinstance(value, np.ndarray) else value
