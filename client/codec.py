"""Safe msgpack codec for the wire protocol (torch-free; shared by client and server).

Encoding writes numpy arrays in msgpack-numpy's wire form
``{b"nd": True, b"type": dtype.str, b"kind": b"", b"shape": [...], b"data": <bin>}`` so any
msgpack-numpy peer can read them. Decoding is our own: it never unpickles (msgpack-numpy's own
hook calls ``pickle.loads`` for object arrays), accepts only plain numeric dtypes, checks that
the byte length matches the shape, and bounds message size, nesting depth, string, bin, array
and map lengths, ndim and element counts. openpi's array form
``{b"__ndarray__": True, b"data", b"dtype", b"shape"}`` is accepted too.

Every decoding error is a `DecodeError` whose `field` is the dotted path of the offending value
(e.g. ``tactile.left_wrist_left``), so a reply can say exactly what was wrong.

The multipart ("frames") wire mode (`pack_frames` / `unpack_frames`) sends the same message as a
msgpack header followed by one ZeroMQ frame per array: each array map in the header carries
``frame: k`` (index into the frames after the header) instead of ``data``, so megabyte-sized images
go from the caller's buffer to the socket and from the socket into a numpy array without being
copied into or out of a msgpack body.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import msgpack
import numpy as np

# Plain numeric dtypes only: no objects, no structured/void, no big-endian, no datetimes.
ALLOWED_DTYPES: dict[str, np.dtype] = {
    np.dtype(name).str: np.dtype(name)
    for name in ("bool", "uint8", "int8", "int16", "uint16", "int32", "int64", "float16", "float32",
                 "float64")
}


@dataclass(frozen=True)
class Limits:
    """Bounds applied while decoding one message."""

    max_message_bytes: int = 64 << 20
    max_depth: int = 32  # containers inside containers
    max_str_len: int = 1 << 20
    max_array_len: int = 1 << 22  # items in one msgpack array
    max_map_len: int = 4096
    max_ndim: int = 8
    max_elements: int = 1 << 28  # elements in one numpy array
    max_image_pixels: int = 4096 * 4096  # decoded PNG/JPEG width * height
    max_decoded_pixels: int = 2 * 4096 * 4096  # all the PNG/JPEG images of one message together
    max_frames: int = 256  # array frames after the header (multipart wire mode)
    # Items in all the containers of one message (map entries + list elements), counted while it
    # is read: a message of millions of nils never becomes millions of Python objects.
    max_items: int = 1 << 21
    # Decoding work bounded before it starts: each JPEG scan is a pass over the whole image (a
    # progressive encoder writes about 10), and a PNG's compressed data cannot need to be larger
    # than its raw pixels (+ deflate's worst-case overhead): bytes beyond that are only work.
    max_jpeg_scans: int = 64


DEFAULT_LIMITS = Limits()


class DecodeError(ValueError):
    """A message or value that cannot be decoded; `field` names where ('' = the whole message)."""

    def __init__(self, message: str, field: str = "") -> None:
        super().__init__(message)
        self.message = message
        self.field = field


class MessageTooLarge(DecodeError):
    """The message is larger than the configured limit."""


# ---------------------------------------------------------------------------------------------
# Encoding


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.str not in ALLOWED_DTYPES:
            raise TypeError(f"cannot encode array of dtype {obj.dtype} (allowed: "
                            f"{sorted(str(d) for d in ALLOWED_DTYPES.values())})")
        data = obj if obj.flags.c_contiguous else obj.copy(order="C")  # (ascontiguousarray makes 0-d 1-d)
        # A byte view, not tobytes(): msgpack copies the buffer into its output once; an extra
        # copy here costs ~1 ms per megabyte-sized request.
        return {b"nd": True, b"type": data.dtype.str, b"kind": b"", b"shape": list(data.shape),
                b"data": memoryview(data.reshape(-1)).cast("B") if data.size else b""}
    if isinstance(obj, np.generic):  # numpy scalars travel as plain msgpack scalars
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def packb(obj: Any) -> bytes:
    """Encode a message (maps, lists, scalars, str, bytes, numpy arrays and scalars)."""
    return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def pack_frames(obj: Any) -> list[bytes | memoryview]:
    """Encode a message for the multipart wire mode: [header, array frame 0, array frame 1, ...].

    The frames are byte views of the arrays themselves (C-contiguous ones are not copied), to be
    sent with ``send_multipart(..., copy=False)``; the arrays must not change until sent."""
    buffers: list[bytes | memoryview] = []

    def default(o: Any) -> Any:
        if isinstance(o, np.ndarray):
            encoded = _encode_default(o)
            buffers.append(encoded.pop(b"data"))
            encoded[b"frame"] = len(buffers) - 1
            return encoded
        return _encode_default(o)

    header = msgpack.packb(obj, default=default, use_bin_type=True)
    return [header, *buffers]


# ---------------------------------------------------------------------------------------------
# Decoding


def unpackb(data: bytes | memoryview, limits: Limits = DEFAULT_LIMITS) -> Any:
    """Decode one message safely; raises `DecodeError` (or `MessageTooLarge`)."""
    if len(data) > limits.max_message_bytes:
        raise MessageTooLarge(f"message is {len(data)} bytes, the limit is {limits.max_message_bytes}")
    return _unpack_header(data, limits, None)


class _Frames:
    """The array frames of one multipart message; each must be referenced exactly once."""

    def __init__(self, frames: list[memoryview]) -> None:
        self.frames = frames
        self.used = [False] * len(frames)

    def take(self, index: Any, path: str) -> memoryview:
        if not isinstance(index, int) or isinstance(index, bool):
            raise DecodeError(f"array frame: expected a frame index, got {index!r:.40}", path)
        if not 0 <= index < len(self.frames):
            raise DecodeError(f"array frame {index}: the message has {len(self.frames)} array frames "
                              f"(indices 0..{len(self.frames) - 1})", path)
        if self.used[index]:
            raise DecodeError(f"array frame {index} is referenced twice", path)
        self.used[index] = True
        return self.frames[index]


def unpack_frames(frames: list[Any], limits: Limits = DEFAULT_LIMITS,
                  top_level: Callable[[str], None] | None = None) -> Any:
    """Decode a multipart message [header, array frames...] (bytes, memoryviews or zmq.Frames).

    Arrays are zero-copy, read-only views of their frames. Raises `DecodeError` for a frame that is
    missing, referenced twice or never referenced, and `MessageTooLarge` above the size limit."""
    if not frames:
        raise DecodeError("empty message: expected a msgpack header frame")
    views = [_as_view(f) for f in frames]
    total = sum(v.nbytes for v in views)
    if total > limits.max_message_bytes:
        raise MessageTooLarge(f"message is {total} bytes, the limit is {limits.max_message_bytes}")
    if len(views) - 1 > limits.max_frames:
        raise DecodeError(f"message has {len(views) - 1} array frames, at most {limits.max_frames} accepted")
    arrays = _Frames(views[1:])
    obj = _unpack_header(views[0], limits, arrays, top_level)
    unused = [i for i, used in enumerate(arrays.used) if not used]
    if unused:
        raise DecodeError(f"array frames {unused} are not referenced by the header")
    return obj


def unpack_body(frames: list[Any], limits: Limits = DEFAULT_LIMITS) -> Any:
    """Decode a message's body frames (bytes, memoryviews or zmq.Frames, none copied): one frame
    is plain msgpack, several are the multipart mode (header + array frames)."""
    if len(frames) == 1:
        return unpackb(_as_view(frames[0]), limits)
    return unpack_frames(frames, limits)


def _as_view(frame: Any) -> memoryview:
    buffer = getattr(frame, "buffer", frame)  # zmq.Frame -> its memoryview
    view = memoryview(buffer)
    return view if view.format == "B" and view.ndim == 1 else view.cast("B")


def unpack_message(body: list[Any], limits: Limits = DEFAULT_LIMITS,
                   top_level: Callable[[str], None] | None = None) -> Any:
    """`unpack_body`, with `top_level(key)` called on each top-level map key before its value is
    read: it raises `DecodeError` to refuse the field (a request's unknown field costs nothing to
    refuse). Raises `DecodeError`."""
    if len(body) == 1:
        view = _as_view(body[0])
        if len(view) > limits.max_message_bytes:
            raise MessageTooLarge(f"message is {len(view)} bytes, the limit is {limits.max_message_bytes}")
        return _unpack_header(view, limits, None, top_level)
    return unpack_frames(body, limits, top_level)


def _unpacker(data: bytes | memoryview, limits: Limits) -> msgpack.Unpacker:
    unpacker = msgpack.Unpacker(
        raw=False,
        strict_map_key=False,  # keys are checked below (str or bytes only)
        max_buffer_size=max(len(data), 1),
        max_bin_len=limits.max_message_bytes,
        max_str_len=limits.max_str_len,
        max_array_len=limits.max_array_len,
        max_map_len=limits.max_map_len,
        max_ext_len=0,
        ext_hook=_refuse_ext,
    )
    unpacker.feed(data)
    return unpacker


def _unpack_header(data: bytes | memoryview, limits: Limits, frames: _Frames | None,
                   top_level: Callable[[str], None] | None = None) -> Any:
    if not data:
        raise DecodeError("empty message: expected one msgpack map")
    unpacker = _unpacker(data, limits)
    try:
        if len(data) <= limits.max_items:
            # Every item takes at least a byte: a message this small cannot hold more items than
            # allowed, so msgpack's C unpacker may build it whole.
            obj = _convert(unpacker.unpack(), "", 0, limits, frames, top_level)
        else:
            obj = _Walker(data, unpacker, limits, frames, top_level).value("", 0)
    except msgpack.OutOfData:
        raise DecodeError("not valid msgpack: message ends early") from None
    except DecodeError:
        raise
    except (ValueError, msgpack.UnpackException, TypeError, RecursionError) as exc:
        detail = str(exc) or "malformed, or nested deeper than the decoder's stack"
        raise DecodeError(f"not valid msgpack: {detail}") from None
    if unpacker.tell() != len(data):
        raise DecodeError(f"not valid msgpack: {len(data) - unpacker.tell()} bytes after the message")
    return obj


def _refuse_ext(code: int, data: bytes) -> Any:
    raise DecodeError(f"msgpack extension type {code} is not accepted")


def _join(path: str, key: str | int) -> str:
    key = str(key)
    return f"{path}.{key}" if path else key


def _map_key(key: Any, path: str) -> str:
    if isinstance(key, bytes):
        try:
            return key.decode("utf-8")
        except UnicodeDecodeError:
            raise DecodeError(f"map key {key[:32]!r} is not UTF-8", path) from None
    if not isinstance(key, str):
        raise DecodeError(f"map key {key!r:.40}: expected a string", path)
    return key


def _check_top_level(key: str, top_level: Callable[[str], None] | None) -> None:
    if top_level is not None:
        top_level(key)


def _convert(obj: Any, path: str, depth: int, limits: Limits, frames: _Frames | None = None,
             top_level: Callable[[str], None] | None = None) -> Any:
    """Walk the raw msgpack tree: bound depth, check keys, turn array maps into numpy arrays."""
    if isinstance(obj, dict):
        if depth >= limits.max_depth:
            raise DecodeError(f"nesting deeper than {limits.max_depth} levels", path)
        if depth == 0 and top_level is not None:
            for key in obj:
                _check_top_level(_map_key(key, path), top_level)
        array = _as_array(obj, path, limits, frames)
        if array is not None:
            return array
        out: dict[Any, Any] = {}
        for key, value in obj.items():
            key = _map_key(key, path)
            out[key] = _convert(value, _join(path, key), depth + 1, limits, frames) \
                if isinstance(value, (dict, list)) else value
        return out
    if isinstance(obj, list):
        if depth >= limits.max_depth:
            raise DecodeError(f"nesting deeper than {limits.max_depth} levels", path)
        # Scalars need no conversion and no path: only containers are walked.
        return [_convert(v, _join(path, i), depth + 1, limits, frames) if isinstance(v, (dict, list)) else v
                for i, v in enumerate(obj)]
    return obj


# msgpack type bytes of the containers: fixmap, map16/32; fixarray, array16/32
_MAP_BYTES = frozenset(range(0x80, 0x90)) | {0xDE, 0xDF}
_ARRAY_BYTES = frozenset(range(0x90, 0xA0)) | {0xDC, 0xDD}


class _Walker:
    """Reads a large message one item at a time with msgpack's streaming API, counting every
    container item against `max_items` and the depth against `max_depth` before the item is built;
    values are what `_convert` would make of them."""

    def __init__(self, data: bytes | memoryview, unpacker: msgpack.Unpacker, limits: Limits,
                 frames: _Frames | None, top_level: Callable[[str], None] | None) -> None:
        self.data, self.unpacker, self.limits = data, unpacker, limits
        self.frames, self.top_level = frames, top_level
        self.items = 0

    def _peek(self) -> int:
        pos = self.unpacker.tell()
        if pos >= len(self.data):
            raise msgpack.OutOfData
        return self.data[pos]

    def _count(self, n: int, path: str) -> None:
        self.items += n
        if self.items > self.limits.max_items:
            raise DecodeError(f"message holds more than {self.limits.max_items} items in its maps and lists",
                              path)

    def value(self, path: str, depth: int) -> Any:
        kind = self._peek()
        if (kind in _MAP_BYTES or kind in _ARRAY_BYTES) and depth >= self.limits.max_depth:
            raise DecodeError(f"nesting deeper than {self.limits.max_depth} levels", path)
        if kind in _ARRAY_BYTES:
            n = self.unpacker.read_array_header()
            self._count(n, path)
            return [self.value(_join(path, i), depth + 1) for i in range(n)]
        if kind not in _MAP_BYTES:
            return self.unpacker.unpack()  # a scalar, str or bin: bounded by msgpack's own limits
        n = self.unpacker.read_map_header()
        self._count(n, path)
        raw: dict[Any, Any] = {}
        for _ in range(n):
            if self._peek() in _MAP_BYTES or self._peek() in _ARRAY_BYTES:
                raise DecodeError("map key: expected a string, got a container", path)
            key = _map_key(self.unpacker.unpack(), path)
            if depth == 0:
                _check_top_level(key, self.top_level)
            raw[key] = self.value(_join(path, key), depth + 1)
        array = _as_array(raw, path, self.limits, self.frames)
        return raw if array is None else array


def _get(obj: dict, key: str) -> Any:
    return obj[key] if key in obj else obj.get(key.encode())


def _text(value: Any, what: str, path: str) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if not isinstance(value, str):
        raise DecodeError(f"array {what}: expected a string, got {type(value).__name__}", path)
    return value


def _dtype(value: Any, path: str) -> np.dtype:
    name = _text(value, "dtype", path)
    dtype = ALLOWED_DTYPES.get(name)
    if dtype is None:
        raise DecodeError(f"array dtype {name!r} is not accepted; expected one of "
                          f"{sorted(ALLOWED_DTYPES)} (little-endian plain numbers)", path)
    return dtype


def _shape(value: Any, path: str, limits: Limits) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)) or not all(
            isinstance(d, int) and not isinstance(d, bool) for d in value):
        raise DecodeError(f"array shape: expected a list of integers, got {value!r:.80}", path)
    if len(value) > limits.max_ndim:
        raise DecodeError(f"array has {len(value)} dimensions, at most {limits.max_ndim} accepted", path)
    if any(d < 0 for d in value):
        raise DecodeError(f"array shape {list(value)} has a negative dimension", path)
    count = math.prod(value)  # Python ints: an absurd shape cannot overflow
    if count > limits.max_elements:
        raise DecodeError(f"array shape {list(value)} has {count} elements, at most "
                          f"{limits.max_elements} accepted", path)
    return tuple(value)


def _as_array(obj: dict, path: str, limits: Limits, frames: _Frames | None = None
              ) -> np.ndarray | np.generic | None:
    """The numpy value an array map stands for, or None when `obj` is an ordinary map."""
    if _get(obj, "nd") is True:  # msgpack-numpy array (its data inline, or in a frame)
        kind = _get(obj, "kind")
        if kind not in (b"", "", None):
            raise DecodeError(f"array kind {kind!r} is refused: object and structured arrays are never "
                              "decoded (only plain numeric arrays)", path)
        dtype = _dtype(_get(obj, "type"), path)
        shape = _shape(_get(obj, "shape"), path, limits)
        index = _get(obj, "frame")
        if index is not None:
            if frames is None:
                raise DecodeError(f"array refers to frame {index!r:.40}, but the message is a single "
                                  "msgpack frame (inline arrays carry 'data')", path)
            if _get(obj, "data") is not None:
                raise DecodeError("array has both 'data' and 'frame'; expected one", path)
            return _from_bytes(frames.take(index, path), dtype, shape, path)
        return _from_bytes(_get(obj, "data"), dtype, shape, path)
    if _get(obj, "nd") is False:  # msgpack-numpy scalar
        dtype = _dtype(_get(obj, "type"), path)
        return _from_bytes(_get(obj, "data"), dtype, (), path)[()]
    if _get(obj, "__ndarray__") is True:  # openpi array
        dtype = _dtype(_get(obj, "dtype"), path)
        shape = _shape(_get(obj, "shape"), path, limits)
        return _from_bytes(_get(obj, "data"), dtype, shape, path)
    if _get(obj, "__npgeneric__") is True:  # openpi scalar
        dtype = _dtype(_get(obj, "dtype"), path)
        value = _get(obj, "data")
        if not isinstance(value, (bool, int, float)):
            raise DecodeError("numpy scalar data: expected a number", path)
        try:
            return dtype.type(value)
        except (OverflowError, ValueError) as exc:
            raise DecodeError(f"numpy scalar {value!r} does not fit {dtype}: {exc}", path) from None
    return None


def _from_bytes(data: Any, dtype: np.dtype, shape: tuple[int, ...], path: str) -> np.ndarray:
    if not isinstance(data, (bytes, memoryview)):  # memoryview: an array frame
        raise DecodeError(f"array data: expected bytes, got {type(data).__name__}", path)
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise DecodeError(f"array data is {len(data)} bytes, but shape {list(shape)} of {dtype} needs "
                          f"{expected}", path)
    return np.frombuffer(data, dtype=dtype).reshape(shape)


# ---------------------------------------------------------------------------------------------
# Compressed images

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers carry the frame size (all SOFn except DHT, JPG, DAC).
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def is_compressed_image(data: bytes) -> bool:
    return data.startswith(_PNG_MAGIC) or data.startswith(b"\xff\xd8")


def image_header_size(data: bytes) -> tuple[int, int]:
    """(width, height) read from a PNG or JPEG header without decoding the pixels."""
    if data.startswith(_PNG_MAGIC):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ValueError("PNG without an IHDR header")
        width, height = struct.unpack(">II", data[16:24])
        return width, height
    if data.startswith(b"\xff\xd8"):
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                raise ValueError("JPEG marker expected")
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0x01, *range(0xD0, 0xD8)):  # markers without a length
                i += 2
                continue
            (length,) = struct.unpack(">H", data[i + 2:i + 4])
            if marker in _JPEG_SOF:
                if i + 9 > len(data):
                    break
                height, width = struct.unpack(">HH", data[i + 5:i + 9])
                return width, height
            if marker == 0xDA:  # start of scan before any frame header
                break
            i += 2 + length
        raise ValueError("JPEG without a frame header")
    raise ValueError("neither PNG nor JPEG")


def check_image_work(data: bytes, width: int, height: int, limits: Limits = DEFAULT_LIMITS) -> None:
    """Refuse an image whose decoding would cost more than its size can need (ValueError)."""
    if data.startswith(_PNG_MAGIC):
        # IHDR bit depth / colour type -> bytes per pixel; 8 (RGBA, 16 bit) bounds every PNG.
        raw = height * (1 + width * 8)
        allowed = raw + raw // 1000 + 5 * (raw // 16384 + 1) + 1024  # deflate stored-block overhead
        compressed, i = 0, 8
        while i + 8 <= len(data):
            (length,) = struct.unpack(">I", data[i:i + 4])
            kind = data[i + 4:i + 8]
            if kind == b"IDAT":
                compressed += length
            elif kind == b"IEND":
                break
            i += 12 + length
        if compressed > allowed:
            raise ValueError(f"PNG holds {compressed} compressed bytes, more than a {width}x{height} image "
                             f"can need ({allowed})")
    elif data.startswith(b"\xff\xd8"):
        # Inside entropy-coded data a 0xFF byte is always followed by 0x00 (stuffing) or a restart
        # marker, so every FF DA is a start-of-scan marker.
        scans = data.count(b"\xff\xda")
        if scans > limits.max_jpeg_scans:
            raise ValueError(f"JPEG has {scans} scans, at most {limits.max_jpeg_scans} accepted")


def decode_image(data: bytes, field: str, limits: Limits = DEFAULT_LIMITS) -> np.ndarray:
    """PNG/JPEG bytes -> HxWx3 uint8 RGB; the header size is checked before any pixel is decoded."""
    try:
        width, height = image_header_size(data)
    except ValueError as exc:
        raise DecodeError(f"image bytes: {exc}; expected PNG or JPEG", field) from None
    if width == 0 or height == 0 or width * height > limits.max_image_pixels:
        raise DecodeError(f"image is {width}x{height} pixels, at most {limits.max_image_pixels} "
                          "accepted", field)
    try:
        check_image_work(data, width, height, limits)
    except ValueError as exc:
        raise DecodeError(f"image bytes: {exc}", field) from None
    # EXIF orientation is ignored for every image (a tag would otherwise rotate some images and
    # make others fail the declared-size check): pixels are taken as stored, as from a camera.
    flags = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION
    frame = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if frame is None:
        raise DecodeError("image bytes could not be decoded as PNG/JPEG", field)
    if frame.shape[:2] != (height, width):
        raise DecodeError(f"image decoded to {frame.shape[1]}x{frame.shape[0]}, header said "
                          f"{width}x{height}", field)
    return cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)


def encode_image(frame: np.ndarray, fmt: str = ".png", quality: int = 90) -> bytes:
    """HxWx3 uint8 RGB -> PNG (lossless, default) or JPEG bytes."""
    frame = np.asarray(frame)
    if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"encode_image: expected HxWx3 uint8, got {frame.shape} {frame.dtype}")
    params = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(fmt, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"encode_image: OpenCV could not encode {fmt}")
    return buf.tobytes()
