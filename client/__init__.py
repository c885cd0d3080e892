"""Thin, torch-free client side of the N0-VTLA serving stack.

    from client import N0Client, ChunkExecutor, PlatformClient, get_platform

The wire (`codec`, `protocol`: numpy, msgpack and zmq only, shared with the server), the policy
client (`n0_client`), the full-chunk executor, platform configurations, safety checks, the
simulated arm and the Rerun logger (`inspection`, shared by the server and n0-replay). LeRobot
datasets, recording, checking and replay live in the `episodes` package.

Names are imported on first use, so `import client.codec` (what the server needs) does not load
the robot-side runtime, and nothing here loads torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from client.codec import DecodeError, Limits, MessageTooLarge, decode_image, encode_image, packb, unpackb
    from client.executor import ChunkExecutor
    from client.n0_client import N0Client, PredictResult, ServerError, SessionLost, Timeout, Unreachable
    from client.platforms import PlatformConfig, get_platform
    from client.protocol import (
        ERROR_CODES,
        PROTOCOL_VERSION,
        ModelSpec,
        ProtocolError,
        check_reply,
        close_request,
        info_request,
        ping_request,
        predict_request,
        reset_request,
    )
    from client.robot_client import PlatformClient
    from client.runtime import Chunk, ChunkAgent, ChunkLog, Runtime, Subscriber
    from client.safety import SafetyViolation

_MODULES = {
    "client.codec": ("DecodeError", "Limits", "MessageTooLarge", "decode_image", "encode_image", "packb",
                     "unpackb"),
    "client.executor": ("ChunkExecutor",),
    "client.n0_client": ("N0Client", "PredictResult", "ServerError", "SessionLost", "Timeout", "Unreachable"),
    "client.platforms": ("PlatformConfig", "get_platform"),
    "client.protocol": ("ERROR_CODES", "PROTOCOL_VERSION", "ModelSpec", "ProtocolError", "check_reply",
                        "close_request", "info_request", "ping_request", "predict_request", "reset_request"),
    "client.robot_client": ("PlatformClient",),
    "client.runtime": ("Chunk", "ChunkAgent", "ChunkLog", "Runtime", "Subscriber"),
    "client.safety": ("SafetyViolation",),
}
_HOME = {name: module for module, names in _MODULES.items() for name in names}

__all__ = [
    "ERROR_CODES",
    "PROTOCOL_VERSION",
    "Chunk",
    "ChunkAgent",
    "ChunkExecutor",
    "ChunkLog",
    "DecodeError",
    "Limits",
    "MessageTooLarge",
    "ModelSpec",
    "N0Client",
    "PlatformClient",
    "PlatformConfig",
    "PredictResult",
    "ProtocolError",
    "Runtime",
    "SafetyViolation",
    "ServerError",
    "SessionLost",
    "Subscriber",
    "Timeout",
    "Unreachable",
    "check_reply",
    "close_request",
    "decode_image",
    "encode_image",
    "get_platform",
    "info_request",
    "packb",
    "ping_request",
    "predict_request",
    "reset_request",
    "unpackb",
]


def __getattr__(name: str) -> Any:
    if name in _HOME:
        return getattr(importlib.import_module(_HOME[name]), name)
    raise AttributeError(f"module 'client' has no attribute {name!r}")
