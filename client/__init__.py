"""Thin, torch-free client side of the N0-VTLA serving stack.

    from client import N0Client, ChunkExecutor, PlatformClient, get_platform

The wire protocol and safe codec (shared with the server), the policy client, the full-chunk
executor, platform configurations and safety checks. Dataset tools (dataset, recorder, check,
replay) and Rerun inspection are imported from their modules.
"""

from client.codec import DecodeError, Limits, MessageTooLarge, decode_image, encode_image, packb, unpackb
from client.executor import ChunkExecutor
from client.n0_client import N0Client, PredictResult, ServerError, Timeout, Unreachable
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
from client.safety import SafetyViolation

__all__ = [
    "ERROR_CODES",
    "PROTOCOL_VERSION",
    "ChunkExecutor",
    "DecodeError",
    "Limits",
    "MessageTooLarge",
    "ModelSpec",
    "N0Client",
    "PlatformClient",
    "PlatformConfig",
    "PredictResult",
    "ProtocolError",
    "SafetyViolation",
    "ServerError",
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
