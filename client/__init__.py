"""Thin, torch-free client side of the N0-VTLA serving stack: wire protocol and safe codec."""

from client.codec import DecodeError, Limits, MessageTooLarge, decode_image, encode_image, packb, unpackb
from client.protocol import (
    ERROR_CODES,
    PROTOCOL_VERSION,
    ModelSpec,
    ProtocolError,
    ServerError,
    check_reply,
    close_request,
    info_request,
    ping_request,
    predict_request,
    reset_request,
)

__all__ = [
    "ERROR_CODES",
    "PROTOCOL_VERSION",
    "DecodeError",
    "Limits",
    "MessageTooLarge",
    "ModelSpec",
    "ProtocolError",
    "ServerError",
    "check_reply",
    "close_request",
    "decode_image",
    "encode_image",
    "info_request",
    "packb",
    "ping_request",
    "predict_request",
    "reset_request",
    "unpackb",
]
