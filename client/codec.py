"""Safe msgpack codec for the wire protocol (torch-free; shared by client and server).

Encoding writes numpy arrays in msgpack-numpy's wire form
``{b"nd": True, b"type": dtype.str, b"kind": b"", b"shape": [...], b"data": <bin>}`` so any
msgpack-numpy peer can read them. Decoding is our own: it never unpickles (msgpack-numpy's own
hook calls ``pickle.loads`` for object arrays), accepts only plain numeric dtypes, checks that
the byte length matches the shape, and bounds message size, nesting depth, string, bin, array
and map lengths, the items of all containers, ndim and element counts, and the CPU time a message
may take to decode (`Limits.max_decode_cpu_s`). openpi's array form
``{b"__ndarray__": True, b"data", b"dtype", b"shape"}`` is accepted too.

Every decoding error is a `DecodeError` whose `field` is the dotted path of the offending value
(e.g. ``tactile.left_wrist_left``; built only for an error, each key cut to 64 characters), so a
reply can say exactly what was wrong.

The multipart ("frames") wire mode (`pack_frames` / `unpack_frames`) sends the same message as a
msgpack header followed by one ZeroMQ frame per array: each array map in the header carries
``frame: k`` (index into the frames after the header) instead of ``data``, so megabyte-sized images
go from the caller's buffer to the socket and from the socket into a numpy array without being
copied into or out of a msgpack body.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import struct
import time
from collections.abc import Callable, Iterable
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
    # Thread CPU seconds one message may take to decode (None or 0: no limit), looked at every few
    # thousand items: arrays in msgpack-numpy form take well under a millisecond per megabyte, while a
    # message of millions of tiny items within the limits above may hold a decoding thread for longer.
    # A reference client's five 224x224 images as nested lists (1.4 MB) take about 0.4 s here: the
    # budget leaves room for that on a loaded machine.
    max_decode_cpu_s: float | None = 2.0


DEFAULT_LIMITS = Limits()


class DecodeError(ValueError):
    """A message or value that cannot be decoded; `field` names where ('' = the whole message)."""

    def __init__(self, message: str, field: _Path = "") -> None:
        super().__init__(message)
        self.message = message
        self.field = field if isinstance(field, str) else _render(field)  # rendered only when raised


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

    def take(self, index: Any, path: _Path) -> memoryview:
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


_OPTIONS: dict[int, tuple[Limits, dict[str, Any]]] = {}  # by id: a process has a few Limits


def _options(limits: Limits) -> dict[str, Any]:
    """msgpack's unpacking options for `limits` (made once: a small message costs a few us in all)."""
    known = _OPTIONS.get(id(limits))
    if known is None or known[0] is not limits:
        if len(_OPTIONS) > 64:
            _OPTIONS.clear()
        known = _OPTIONS[id(limits)] = (limits, dict(
            raw=False,
            strict_map_key=False,  # keys are checked below (str or bytes only)
            max_bin_len=limits.max_message_bytes,
            max_str_len=limits.max_str_len,
            max_array_len=limits.max_array_len,
            max_map_len=limits.max_map_len,
            max_ext_len=0,
            ext_hook=_refuse_ext,
        ))
    return known[1]


def _unpacker(data: bytes | memoryview, options: dict[str, Any], prefix: bytes = b"") -> msgpack.Unpacker:
    unpacker = msgpack.Unpacker(max_buffer_size=max(len(prefix) + len(data), 1), **options)
    if prefix:
        unpacker.feed(prefix)
    unpacker.feed(data)
    return unpacker


def _unpack_header(data: bytes | memoryview, limits: Limits, frames: _Frames | None,
                   top_level: Callable[[str], None] | None = None) -> Any:
    if not data:
        raise DecodeError("empty message: expected one msgpack map")
    try:
        return _Reader(data, limits, frames, top_level).read()
    except msgpack.OutOfData:
        raise DecodeError("not valid msgpack: message ends early") from None
    except msgpack.ExtraData as exc:
        raise DecodeError(f"not valid msgpack: {len(exc.extra)} bytes after the message") from None
    except DecodeError:
        raise
    except TypeError:  # msgpack's C code building a map whose key is a list or map ("unhashable")
        raise DecodeError("map key: expected a string, got a container") from None
    except (ValueError, msgpack.UnpackException, RecursionError) as exc:
        detail = str(exc) or "malformed, or nested deeper than the decoder's stack"
        if detail.endswith("incomplete input"):  # msgpack.unpackb's OutOfData
            detail = "message ends early"
        raise DecodeError(f"not valid msgpack: {detail}") from None


def _refuse_ext(code: int, data: bytes) -> Any:
    raise DecodeError(f"msgpack extension type {code} is not accepted")


# Where a value is in the message: "" (the whole message) or (the parent's path, map key or list index).
# It is rendered as a dotted name only when an error names it: building "a.b.c" for every item copied
# every ancestor key once per item (hours of CPU for a message of nested 1 MiB keys).
_Path = str | tuple
_KEY_CHARS = 64  # of each key, in a rendered path


def _render(path: _Path) -> str:
    keys: list[str] = []
    while isinstance(path, tuple):
        path, key = path
        key = str(key)
        keys.append(key if len(key) <= _KEY_CHARS else key[:_KEY_CHARS] + "...")
    if path:
        keys.append(path)
    return ".".join(reversed(keys))


def _map_key(key: Any, path: _Path) -> str:
    if isinstance(key, bytes):
        try:
            return key.decode("utf-8")
        except UnicodeDecodeError:
            raise DecodeError(f"map key {key[:32]!r} is not UTF-8", path) from None
    if not isinstance(key, str):
        raise DecodeError(f"map key {key!r:.40}: expected a string", path)
    return key


def _entries(container: list | dict) -> Iterable[tuple[Any, Any]]:
    return enumerate(container) if type(container) is list else container.items()


# msgpack type bytes of the containers: fixmap, map16/32; fixarray, array16/32
_MAP_BYTES = frozenset(range(0x80, 0x90)) | {0xDE, 0xDF}
_ARRAY_BYTES = frozenset(range(0x90, 0xA0)) | {0xDC, 0xDD}
_CONTAINER_BYTES = _MAP_BYTES | _ARRAY_BYTES
# bin32, str32, array32, map32: a 4-byte length follows the type byte
_LENGTH32_BYTES = frozenset({0xC6, 0xDB, 0xDD, 0xDF})
# Sizes of the other values: fixed, or (width of the length that follows, bytes before the data)
_FIXED_SIZES = {0xC0: 1, 0xC1: 1, 0xC2: 1, 0xC3: 1, 0xCA: 5, 0xCB: 9, 0xCC: 2, 0xCD: 3, 0xCE: 5, 0xCF: 9,
                0xD0: 2, 0xD1: 3, 0xD2: 5, 0xD3: 9, 0xD4: 3, 0xD5: 4, 0xD6: 6, 0xD7: 10, 0xD8: 18}
_LENGTH_SIZES = {0xC4: (1, 2), 0xC5: (2, 3), 0xC6: (4, 5), 0xD9: (1, 2), 0xDA: (2, 3), 0xDB: (4, 5),
                 0xC7: (1, 3), 0xC8: (2, 4), 0xC9: (4, 6)}  # bin, str, ext (+ its type byte)
_CONTAINERS = frozenset({list, dict})
_STR = frozenset({str})
_ARRAY_MARKERS = frozenset({"nd", b"nd", "__ndarray__", b"__ndarray__", "__npgeneric__", b"__npgeneric__"})
# Bytes of a large message that msgpack's C code builds at once: memory stays bounded (up to ~70x this
# for empty lists) while the per-item work is C's, not Python's.
_WINDOW = 64 << 10
# Bytes looked at first for a few objects, a single one built at once: an array map's fields or a list
# of a few dozen numbers fit, and at most ~500 tiny containers are built in vain when it is larger.
_SMALL_WINDOW = 512
_FEW = 16  # up to this many objects are counted one by one (not guessed), from a small window first
_CPU_CHECK_ITEMS = 4096  # items counted between two looks at the CPU clock
# Lists and maps of a message checked one by one (~1 us each; level by level is ~5x cheaper for many, a
# few us dearer for a few), before any more are checked level by level.
_ONE_BY_ONE = 256
_SCANNED = 1024  # objects of a message whose headers are looked at, to find that they are few
_NOTHING = object()


def _array_header(n: int) -> bytes:
    return b"\xdd" + n.to_bytes(4, "big")


def _scalar_size(view: memoryview, pos: int) -> int:
    """Bytes of the value at `pos`, not a list or map, from its msgpack header."""
    kind = view[pos]
    if kind <= 0x7F or kind >= 0xE0:  # fixint
        return 1
    if 0xA0 <= kind <= 0xBF:  # fixstr
        return 1 + (kind & 0x1F)
    if kind in _FIXED_SIZES:
        return _FIXED_SIZES[kind]
    width, head = _LENGTH_SIZES[kind]
    if pos + 1 + width > len(view):
        raise msgpack.OutOfData
    return head + int.from_bytes(view[pos + 1:pos + 1 + width], "big")


def _container_header(view: memoryview, pos: int) -> tuple[bool, int, int]:
    """(whether a map, its length, the header's size) of the list or map at `pos`."""
    kind = view[pos]
    size = 1 if kind <= 0x9F else 3 if kind in (0xDC, 0xDE) else 5
    if pos + size > len(view):
        raise msgpack.OutOfData
    n = kind & 0x0F if size == 1 else int.from_bytes(view[pos + 1:pos + size], "big")
    return kind in _MAP_BYTES, n, size


def _skip(view: memoryview, pos: int, count: int, budget: int) -> tuple[int, int]:
    """Where the `count` objects from `pos` end, found from their headers (a str or bin skipped by its
    length), looking at `budget` objects at most: (end, budget left), or (pos, -1) when they are more
    (or the message ends first: its reading says so)."""
    try:
        while count:
            if not budget or pos >= len(view):
                return pos, -1
            if view[pos] in _CONTAINER_BYTES:
                is_map, n, size = _container_header(view, pos)
                count += 2 * n if is_map else n
            else:
                size = _scalar_size(view, pos)
            pos, count, budget = pos + size, count - 1, budget - 1
    except msgpack.OutOfData:
        return pos, -1
    return (pos, budget) if pos <= len(view) else (pos, -1)


class _Reader:
    """Decodes one message within `limits`. `check` checks what msgpack's C code built (depth, keys,
    items counted against `max_items`) and turns array maps into numpy arrays. A message larger than
    `max_items` bytes is read piecewise (`value`), so that millions of nils never become millions of
    Python objects: a list or map larger than a window has its items counted from its header before
    any is built, and is read as runs of items that fit in one window each, built by msgpack's C code.
    (A message of few objects, arrays in msgpack-numpy form, is found to be so from their headers,
    and built value by value.)"""

    def __init__(self, data: bytes | memoryview, limits: Limits, frames: _Frames | None,
                 top_level: Callable[[str], None] | None) -> None:
        self.view = _as_view(data)
        # The thread's CPU time: a loaded machine does not count. (A message of at most a window cannot
        # cost much: the clock is not looked at.)
        self.budget = (limits.max_decode_cpu_s or None) if len(self.view) > _WINDOW else None
        self.started = time.thread_time() if self.budget else 0.0
        self.options = _options(limits)
        self.limits, self.frames, self.top_level = limits, frames, top_level
        self.items = 0
        self.checked = 0  # lists and maps checked one by one
        self.next_check = _CPU_CHECK_ITEMS
        self.pos = 0  # of the piecewise reading
        self.scan = _SCANNED  # objects whose headers may still be looked at, to find that they are few
        self.run_hint = _WINDOW  # objects guessed to fit in the next window (every one takes a byte)

    def read(self) -> Any:
        if len(self.view) <= self.limits.max_items or (self.top_level is None and self._few_objects()):
            # Every item takes at least a byte: a message this small cannot hold more items than
            # allowed (nor one of few objects), so msgpack's C code may build it whole (from the buffer
            # itself, not a copy).
            obj = msgpack.unpackb(self.view, **self.options)
            self.check_cpu("")
            return self.check(obj, "", 0)
        # (a message larger than a window is larger than any window: no need to look)
        obj = self.walk("", 0) if len(self.view) > _WINDOW else self.value("", 0)
        if self.pos != len(self.view):
            raise DecodeError(f"not valid msgpack: {len(self.view) - self.pos} bytes after the message")
        return obj

    def _few_objects(self) -> bool:
        """Whether the message holds few objects (arrays in msgpack-numpy form), found from their headers."""
        _, left = _skip(self.view, 0, 1, self.scan)
        self.scan = max(left, 0)  # (none left when they are many: read by windows)
        return left >= 0

    def check_cpu(self, path: _Path) -> None:
        if self.budget and time.thread_time() - self.started > self.budget:
            raise DecodeError(f"message took more than {self.budget:g} s of CPU to decode "
                              "(max_decode_cpu_s): send arrays in msgpack-numpy form ({'nd': True, 'type', "
                              "'shape', 'data'}, as client.codec.packb writes them), not as nested lists",
                              path)

    def count(self, n: int, path: _Path) -> None:
        self.items += n
        if self.items > self.limits.max_items:
            raise DecodeError(f"message holds more than {self.limits.max_items} items in its maps and lists",
                              path)
        if self.items >= self.next_check:
            self.next_check = self.items + _CPU_CHECK_ITEMS
            self.check_cpu(path)

    # -- what msgpack's C code built

    def check(self, obj: Any, path: _Path, depth: int) -> Any:
        """`obj`, built by msgpack's C code, checked (depth, items, keys) and with its array maps turned
        into numpy arrays (lists are converted in place)."""
        kind = type(obj)
        if kind is not list and kind is not dict:
            return obj
        if depth >= self.limits.max_depth:
            raise DecodeError(f"nesting deeper than {self.limits.max_depth} levels", path)
        self.count(len(obj), path)
        self.checked += 1
        if kind is list:
            self.check_run(obj, lambda i: (path, i), depth + 1, path)
            return obj
        if depth == 0 and self.top_level is not None:
            for key in obj:
                self.top_level(_map_key(key, path))
        if not _ARRAY_MARKERS.isdisjoint(obj):
            array = _as_array(obj, path, self.limits, self.frames)
            if array is not None:
                return array
        if _STR.issuperset(map(type, obj)) and _CONTAINERS.isdisjoint(map(type, obj.values())):
            return obj  # nothing to convert
        keys = [key if type(key) is str else _map_key(key, path) for key in obj]
        values = list(obj.values())
        self.check_run(values, lambda i: (path, keys[i]), depth + 1, path)
        return dict(zip(keys, values, strict=True))

    def check_run(self, run: list, path_of: Callable[[int], _Path], depth: int, where: _Path) -> None:
        """`check` in place the values `run[i]`, at `depth` and at `path_of(i)`, of the list or map at
        `where`: one by one when they are few (and the message has had few), else level by level."""
        if len(run) > _FEW or self.checked > _ONE_BY_ONE:
            self._levels(run, path_of, depth, where)
            return
        for i, value in enumerate(run):
            if type(value) in _CONTAINERS:
                run[i] = self.check(value, path_of(i), depth)

    def _levels(self, run: list, path_of: Callable[[int], _Path], depth: int, where: _Path) -> None:
        """`check_run` level by level, with C builtins doing the work for each container (a recursive
        walk spends ~1 us on each of millions of tiny ones); paths are found only for an error, or for a
        map to convert (an array map, keys that are bytes)."""
        kinds = set(map(type, run))
        if _CONTAINERS.isdisjoint(kinds):
            return  # scalars only
        levels: list[list] = [[run]]  # the containers of each level read, from the run (as one) down
        nodes = run if kinds.issubset(_CONTAINERS) else [v for v in run if type(v) in _CONTAINERS]
        while nodes:
            if depth >= self.limits.max_depth:
                raise DecodeError(f"nesting deeper than {self.limits.max_depth} levels",
                                  self._locate(levels, path_of, nodes[0]))
            items = sum(map(len, nodes))
            if self.items + items > self.limits.max_items:  # name the list or map where it happens
                room = self.limits.max_items - self.items
                tipping = next(i for i, n in enumerate(itertools.accumulate(map(len, nodes))) if n > room)
                where = self._locate(levels, path_of, nodes[tipping])
            self.count(items, where)
            if not items:
                return  # empty lists and maps: nothing below, nothing to convert
            dicts = [v for v in nodes if type(v) is dict]
            if dicts:
                keys = set().union(*dicts)  # the distinct keys of the level
                if not (_ARRAY_MARKERS.isdisjoint(keys) and _STR.issuperset(map(type, keys))):
                    nodes = self._convert_maps(levels, path_of, nodes)
                    dicts = [v for v in nodes if type(v) is dict]
            lists = [v for v in nodes if type(v) is list] if dicts else nodes
            levels.append(nodes)
            children = itertools.chain(itertools.chain.from_iterable(lists),
                                       itertools.chain.from_iterable(map(dict.values, dicts)))
            nodes = [v for v in children if type(v) in _CONTAINERS]
            depth += 1

    def _convert_maps(self, levels: list[list], path_of: Callable[[int], _Path], nodes: list) -> list:
        """Convert, where they are held, the maps of `nodes` that need it; the nodes left to descend
        into (not the array maps, now numpy arrays)."""
        todo = {id(v): i for i, v in enumerate(nodes) if type(v) is dict
                and not (_ARRAY_MARKERS.isdisjoint(v) and _STR.issuperset(map(type, v)))}
        for holder in levels[-1]:
            for key, value in _entries(holder):
                i = todo.pop(id(value), None)
                if i is None:
                    continue
                try:
                    array = None if _ARRAY_MARKERS.isdisjoint(value) else \
                        _as_array(value, "", self.limits, self.frames)
                    converted = array if array is not None else {
                        k if type(k) is str else _map_key(k, ""): v for k, v in value.items()}
                except DecodeError as exc:  # the same error, naming where the map is
                    raise DecodeError(exc.message, self._locate(levels, path_of, value)) from None
                holder[key] = nodes[i] = converted
                if not todo:  # (all found: the rest need not be looked at)
                    return [v for v in nodes if type(v) in _CONTAINERS]
        return [v for v in nodes if type(v) in _CONTAINERS]

    @staticmethod
    def _locate(levels: list[list], path_of: Callable[[int], _Path], obj: Any) -> _Path:
        """The path of `obj`, a child of a container of `levels[-1]`: found by identity, level by level."""
        keys = []
        for holders in reversed(levels):
            holder, key = next((h, k) for h in holders for k, v in _entries(h) if v is obj)
            if holders is levels[0]:
                path = path_of(key)
                break
            keys.append(key)
            obj = holder
        for key in reversed(keys):
            path = (path, key)
        return path

    # -- a message larger than max_items bytes, read piecewise from `pos`

    def value(self, path: _Path, depth: int) -> Any:
        """The next value of the message."""
        if self._peek() not in _CONTAINER_BYTES:
            return self._scalar()
        run = self.window(1)
        return self.check(run[0], path, depth) if run else self.walk(path, depth)

    def walk(self, path: _Path, depth: int) -> Any:
        """The next value, a list or map larger than a window read run by run, its items counted from its
        header (or a scalar, read whole)."""
        if self._peek() not in _CONTAINER_BYTES:
            return self._scalar()
        if depth >= self.limits.max_depth:
            raise DecodeError(f"nesting deeper than {self.limits.max_depth} levels", path)
        is_map, n = self._container()
        limit, name = (self.limits.max_map_len, "max_map_len") if is_map else \
            (self.limits.max_array_len, "max_array_len")
        if n > limit:  # as msgpack's C code says of a list or map it would build
            raise DecodeError(f"not valid msgpack: {n} exceeds {name}({limit})", path)
        self.count(n, path)
        if not is_map:
            out: list = []
            while len(out) < n:
                start = len(out)
                run = self.window(n - start)
                if run:
                    self.check_run(run, lambda i, start=start: (path, start + i), depth + 1, path)
                    out += run
                else:  # an item larger than a window
                    out.append(self.walk((path, start), depth + 1))
            return out
        if depth == 0 and self.top_level is not None:
            raw = self._top_level(n, self.top_level)
        else:
            raw = self._map(n, path, depth)
        array = None if _ARRAY_MARKERS.isdisjoint(raw) else _as_array(raw, path, self.limits, self.frames)
        return raw if array is None else array

    def _top_level(self, n: int, check: Callable[[str], None]) -> dict[str, Any]:
        """The entries of the top-level map, each key checked before its value is read."""
        out: dict[str, Any] = {}
        for _ in range(n):
            key = self._key("")
            check(key)
            out[key] = self.value(("", key), 1)
        return out

    def _map(self, n: int, path: _Path, depth: int) -> dict[str, Any]:
        out: dict[str, Any] = {}
        key: Any = _NOTHING  # a key read, its value not yet
        left = 2 * n  # keys and values to read
        while left:
            run = self.window(left)
            if not run:  # a key or a value larger than a window
                if key is _NOTHING:
                    key = self._key(path)
                else:
                    out[key] = self.walk((path, key), depth + 1)
                    key = _NOTHING
                left -= 1
                continue
            left -= len(run)
            if key is not _NOTHING:  # the run starts with the value of the key read last
                out[key] = self.check(run.pop(0), (path, key), depth + 1)
            keys, values = run[0::2], run[1::2]
            key = keys.pop() if len(keys) > len(values) else _NOTHING
            for i, k in enumerate(keys):  # checked before their values are
                if type(k) is not str:
                    keys[i] = self._checked_key(k, path)
            if key is not _NOTHING:
                key = self._checked_key(key, path)
            self.check_run(values, lambda i, keys=keys: (path, keys[i]), depth + 1, path)
            out.update(zip(keys, values, strict=True))
        return out

    @staticmethod
    def _checked_key(key: Any, path: _Path) -> str:
        if type(key) in _CONTAINERS:
            raise DecodeError("map key: expected a string, got a container", path)
        return _map_key(key, path)

    def _key(self, path: _Path) -> str:
        if self._peek() in _CONTAINER_BYTES:
            raise DecodeError("map key: expected a string, got a container", path)
        return _map_key(self._scalar(), path)

    def _peek(self) -> int:
        if self.pos >= len(self.view):
            raise msgpack.OutOfData
        return self.view[self.pos]

    def _scalar(self) -> Any:
        """The next value, not a list or map, read whole: msgpack bounds the length of a str or bin."""
        end = self.pos + _scalar_size(self.view, self.pos)
        if end > len(self.view):
            raise msgpack.OutOfData
        obj = msgpack.unpackb(self.view[self.pos:end], **self.options)
        self.pos = end
        return obj

    def _container(self) -> tuple[bool, int]:
        """Reads the header of the next list or map: (whether a map, its length)."""
        is_map, n, size = _container_header(self.view, self.pos)
        self.pos += size
        return is_map, n

    def window(self, count: int) -> list:
        """Up to `count` next objects: those that end within one window (all, in a message of few
        objects), built by msgpack's C code; [] when the next one is larger, or refused by msgpack (it
        is then read on its own, and refused with its path)."""
        start = self.pos
        if self.scan:
            run = self._few(count)
            if run is not None:
                return run
        if self._large(start):
            return []
        if count == 1:  # often a small one (an array's shape): built from a small window at once
            window = self.view[start:start + _SMALL_WINDOW]
            try:
                return self._advance([msgpack.unpackb(window, **self.options)], len(window))
            except msgpack.ExtraData as exc:  # (what follows it)
                return self._advance([exc.unpacked], len(window) - len(exc.extra))
            except DecodeError:
                raise
            except (ValueError, TypeError):  # larger, or refused: looked at again below
                pass
        count = min(count, max(self.limits.max_array_len, 1))  # (they are built as one list)
        # A few objects are often small ones before a large one (an array map's fields before its data):
        # a small window first, unless it ends in the middle of the run.
        for size in (_SMALL_WINDOW, _WINDOW) if count <= _FEW else (_WINDOW,):
            fits, end = self._fitting(self.view[start:start + size], count)
            if fits == count or start + size >= len(self.view) or self._large(start + end):
                break
        return self._run(start, fits, end) if fits else []

    def _few(self, count: int) -> list | None:
        """The next `count` objects when the message has few (arrays in msgpack-numpy form, not nested
        lists), found from their headers: each built at once, whatever its bytes (a bin is copied in any
        case); None when they are many (then the message is read by windows from here on)."""
        ends, pos = [], self.pos
        for _ in range(count):
            pos, self.scan = _skip(self.view, pos, 1, self.scan)
            if self.scan < 0:
                self.scan = 0
                return None
            ends.append(pos)
        run: list = []
        try:
            for start, end in zip([self.pos, *ends], ends, strict=False):
                run.append(msgpack.unpackb(self.view[start:end], **self.options))
        except DecodeError:
            raise
        except (ValueError, TypeError):  # a limit, a container as a map key: the objects before it
            pass
        return self._advance(run, (ends[len(run) - 1] if run else self.pos) - self.pos)

    def _run(self, start: int, fits: int, end: int) -> list:
        """The `fits` objects in the `end` bytes from `start`, built in one call."""
        window = self.view[start:start + end]
        try:
            if fits == 1:
                return self._advance([msgpack.unpackb(window, **self.options)], end)
            run = msgpack.unpackb(b"".join((_array_header(fits), window)), **self.options)  # one call
            return self._advance(run, end)
        except DecodeError:
            raise
        except (ValueError, TypeError):  # a limit, a container as a map key: the objects before it
            decoder, run, end = _unpacker(window, self.options), [], 0
            with contextlib.suppress(ValueError, TypeError):
                for _ in range(fits):
                    run.append(decoder.unpack())
                    end = decoder.tell()
            return self._advance(run, end)

    def _large(self, pos: int) -> bool:
        """Whether the object at `pos` is a bin or str longer than a window, or a list or map of more
        items: known from its header, no need to look further."""
        return pos + 5 <= len(self.view) and self.view[pos] in _LENGTH32_BYTES and \
            int.from_bytes(self.view[pos + 1:pos + 5], "big") >= _WINDOW

    def _advance(self, run: list, length: int) -> list:
        self.pos += length
        self.check_cpu("")
        return run

    def _fitting(self, window: memoryview, count: int) -> tuple[int, int]:
        """How many of the next `count` objects end within `window` (many of those that do, maybe not
        all), and their length: found by msgpack's C code skipping them, building none."""
        if count > _FEW:  # all at once, as one list: right for every window of a uniform run
            guess = min(count, self.run_hint)
            header = _array_header(guess)
            probe = _unpacker(window, self.options, header)
            with contextlib.suppress(msgpack.UnpackException, ValueError):
                probe.skip()
                end = probe.tell() - len(header)
                if end < len(window) // 2:
                    self.run_hint = min(2 * guess, _WINDOW)
                return guess, end
        probe = _unpacker(window, self.options)  # one object at a time, ~40 ns each
        fits = end = 0
        with contextlib.suppress(msgpack.UnpackException, ValueError):
            while fits < count:
                probe.skip()
                fits, end = fits + 1, probe.tell()
        if count > _FEW:  # fewer than guessed: this many next time
            self.run_hint = max(fits, 1)
        return fits, end


def _get(obj: dict, key: str) -> Any:
    return obj[key] if key in obj else obj.get(key.encode())


def _text(value: Any, what: str, path: _Path) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    if not isinstance(value, str):
        raise DecodeError(f"array {what}: expected a string, got {type(value).__name__}", path)
    return value


def _dtype(value: Any, path: _Path) -> np.dtype:
    name = _text(value, "dtype", path)
    dtype = ALLOWED_DTYPES.get(name)
    if dtype is None:
        raise DecodeError(f"array dtype {name!r} is not accepted; expected one of "
                          f"{sorted(ALLOWED_DTYPES)} (little-endian plain numbers)", path)
    return dtype


def _shape(value: Any, path: _Path, limits: Limits) -> tuple[int, ...]:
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


def _as_array(obj: dict, path: _Path, limits: Limits, frames: _Frames | None = None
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


def _from_bytes(data: Any, dtype: np.dtype, shape: tuple[int, ...], path: _Path) -> np.ndarray:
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
