"""The safe msgpack codec: round trips, interoperability, and refusal of hostile input."""

from __future__ import annotations

import pickle
import struct
import time

import cv2
import msgpack
import msgpack_numpy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from client.codec import (
    ALLOWED_DTYPES,
    DecodeError,
    Limits,
    MessageTooLarge,
    decode_image,
    encode_image,
    image_header_size,
    pack_frames,
    packb,
    unpack_body,
    unpack_frames,
    unpack_message,
    unpackb,
)

DTYPES = [np.dtype(d) for d in ("bool", "uint8", "int8", "int16", "uint16", "int32", "int64", "float16",
                                "float32", "float64")]


def nd(dtype: str, shape: list[int], data: bytes, kind: bytes = b"") -> dict:
    return {b"nd": True, b"type": dtype, b"kind": kind, b"shape": shape, b"data": data}


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
def test_round_trip_every_allowed_dtype(dtype):
    arr = (np.arange(24) % 7).astype(dtype).reshape(2, 3, 4)
    out = unpackb(packb({"a": arr}))["a"]
    assert out.dtype == dtype and out.shape == (2, 3, 4)
    np.testing.assert_array_equal(out, arr)


def test_allow_list_is_exactly_the_documented_dtypes():
    assert set(ALLOWED_DTYPES) == {d.str for d in DTYPES}


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(st.sampled_from(DTYPES), hnp.array_shapes(min_dims=0, max_dims=4, max_side=5)))
def test_round_trip_property(arr):
    out = unpackb(packb([arr, {"x": arr}]))
    for got in (out[0], out[1]["x"]):
        assert got.dtype == arr.dtype and got.shape == arr.shape
        np.testing.assert_array_equal(got, arr)


def test_encoding_is_msgpack_numpy_wire_form_and_readable_by_it():
    arr = np.asfortranarray(np.arange(12, dtype=np.float32).reshape(3, 4))
    raw = msgpack.unpackb(packb(arr), raw=False)
    assert raw[b"nd"] is True and raw[b"type"] == "<f4" and raw[b"kind"] == b"" and raw[b"shape"] == [3, 4]
    assert raw[b"data"] == np.ascontiguousarray(arr).tobytes()  # C order on the wire
    np.testing.assert_array_equal(msgpack_numpy.unpackb(packb({"a": arr}), raw=False)["a"], arr)


def test_decodes_msgpack_numpy_encoded_arrays_and_scalars():
    arr = np.arange(6, dtype=np.int16).reshape(2, 3)
    msg = msgpack.packb({"a": arr, "s": np.float32(1.5)}, default=msgpack_numpy.encode)
    out = unpackb(msg)
    np.testing.assert_array_equal(out["a"], arr)
    assert out["s"] == np.float32(1.5) and out["s"].dtype == np.float32


def test_decodes_openpi_form():
    arr = np.arange(8, dtype=np.float64).reshape(2, 4)
    msg = msgpack.packb({"a": {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str,
                               b"shape": arr.shape},
                         "s": {b"__npgeneric__": True, b"data": 3, b"dtype": "<i4"}})
    out = unpackb(msg)
    np.testing.assert_array_equal(out["a"], arr)
    assert out["s"] == 3 and out["s"].dtype == np.int32


def test_str_keys_form_is_accepted():
    arr = np.ones(3, np.uint8)
    msg = msgpack.packb({"nd": True, "type": "|u1", "kind": "", "shape": [3], "data": arr.tobytes()})
    np.testing.assert_array_equal(unpackb(msg), arr)


def test_numpy_scalars_encode_as_plain_values():
    assert unpackb(packb({"a": np.int64(3), "b": np.float32(0.5), "c": np.bool_(True)})) == \
        {"a": 3, "b": 0.5, "c": True}


def test_object_array_is_refused_and_never_unpickled(tmp_path):
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    payload = pickle.dumps(Exploit())
    # What msgpack-numpy itself sends for an object array: kind b"O" and pickled data.
    msg = msgpack.packb({"tactile": {"v": nd("|O", [1], payload, kind=b"O")}})
    with pytest.raises(DecodeError) as err:
        unpackb(msg)
    assert err.value.field == "tactile.v" and "refused" in err.value.message
    assert not marker.exists()
    # The same bytes fed to msgpack-numpy's own hook would run the pickle: the reason for our decoder.
    msgpack_numpy.unpackb(msg, raw=False)
    assert marker.exists()


@pytest.mark.parametrize("dtype", [">f4", "|O", "<M8[s]", "|V4", "<c8", "<U3", "f4", 5])
def test_dtype_outside_allow_list_is_refused(dtype):
    with pytest.raises(DecodeError) as err:
        unpackb(msgpack.packb({"x": nd(dtype, [1], b"\0" * 4)}))
    assert err.value.field == "x"


def test_data_length_must_match_shape():
    with pytest.raises(DecodeError, match="needs 16") as err:
        unpackb(msgpack.packb({"noise": nd("<f4", [2, 2], b"\0" * 12)}))
    assert err.value.field == "noise"


@pytest.mark.parametrize("shape", [[10**12, 10**12], [2**62, 2**62, 4], [-1, 4], [1] * 9, ["3"], [True], 3])
def test_absurd_shapes_are_refused_without_allocating(shape):
    with pytest.raises(DecodeError) as err:
        unpackb(msgpack.packb({"img": nd("|u1", shape, b"\0" * 4)}))
    assert err.value.field == "img"


def test_element_limit():
    limits = Limits(max_elements=100)
    with pytest.raises(DecodeError, match="elements"):
        unpackb(packb(np.zeros(101, np.uint8)), limits)
    assert unpackb(packb(np.zeros(100, np.uint8)), limits).shape == (100,)


def test_nesting_depth_is_bounded_with_field_path():
    deep = b"\x81\xa1k" * 40 + b"\xc0"  # {"k": {"k": ... None}}
    with pytest.raises(DecodeError, match="nesting") as err:
        unpackb(deep)
    assert err.value.field.startswith("k.k.k")
    # Far deeper than msgpack's own stack: still a clean DecodeError.
    with pytest.raises(DecodeError):
        unpackb(b"\x91" * 100_000 + b"\xc0")


def test_message_size_and_lengths_are_bounded():
    limits = Limits(max_message_bytes=1000, max_str_len=10, max_array_len=5, max_map_len=3)
    with pytest.raises(MessageTooLarge):
        unpackb(b"\xc0" * 1001, limits)
    for msg in (packb("x" * 11), packb(list(range(6))), packb({str(i): i for i in range(4)})):
        with pytest.raises(DecodeError):
            unpackb(msg, limits)
    # A length prefix claiming more than is there: refused, not allocated.
    with pytest.raises(DecodeError):
        unpackb(b"\xdd\xff\xff\xff\xff", limits)
    with pytest.raises(DecodeError):
        unpackb(b"\xc6\x7f\xff\xff\xff" + b"\0" * 10)


@pytest.mark.parametrize("body", [b"", b"\xc1", b"\x92\x01", b"\x01\x02", b"\xd4\x01\x00",
                                  msgpack.packb({1: 2}), msgpack.packb({b"\xff\xfe": 1})])
def test_malformed_messages_raise_decode_error(body):
    with pytest.raises(DecodeError):
        unpackb(body)


def test_png_and_jpeg_decode_to_rgb():
    rgb = np.zeros((20, 30, 3), np.uint8)
    rgb[..., 0] = 200  # red
    png = encode_image(rgb)
    assert image_header_size(png) == (30, 20)
    np.testing.assert_array_equal(decode_image(png, "images.base"), rgb)
    jpg = encode_image(rgb, ".jpg", quality=95)
    assert image_header_size(jpg) == (30, 20)
    out = decode_image(jpg, "images.base")
    assert out.shape == (20, 30, 3) and abs(int(out[..., 0].mean()) - 200) < 5 and out[..., 2].mean() < 5


def test_image_bomb_is_refused_before_decoding():
    # A real PNG header claiming 100000 x 100000 pixels.
    small = encode_image(np.zeros((2, 2, 3), np.uint8))
    bomb = small[:16] + struct.pack(">II", 100_000, 100_000) + small[24:]
    with pytest.raises(DecodeError, match="pixels") as err:
        decode_image(bomb, "tactile.left_wrist_left")
    assert err.value.field == "tactile.left_wrist_left"
    ok, jpg = cv2.imencode(".jpg", np.zeros((8, 8, 3), np.uint8))
    assert ok
    with pytest.raises(DecodeError, match="pixels"):
        decode_image(jpg.tobytes(), "x", Limits(max_image_pixels=63))


@pytest.mark.parametrize("data", [b"not an image", b"\x89PNG\r\n\x1a\n" + b"\0" * 4, b"\xff\xd8\xff"])
def test_garbage_image_bytes_are_refused(data):
    with pytest.raises(DecodeError) as err:
        decode_image(data, "images.cam")
    assert err.value.field == "images.cam"


def test_encode_refuses_object_arrays():
    with pytest.raises(TypeError):
        packb(np.array([object()], dtype=object))


# ---------------------------------------------------------------------------------------------
# Multipart wire mode: a msgpack header plus one frame per array


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(st.sampled_from(DTYPES), hnp.array_shapes(min_dims=0, max_dims=4, max_side=5)))
def test_frames_round_trip_property(arr):
    frames = pack_frames({"a": [arr, {"x": arr}], "s": "text", "n": 3})
    assert len(frames) == 3  # header + one frame per array
    out = unpack_frames(frames)
    assert out["s"] == "text" and out["n"] == 3
    for got in (out["a"][0], out["a"][1]["x"]):
        assert got.dtype == arr.dtype and got.shape == arr.shape
        np.testing.assert_array_equal(got, arr)


def test_frames_are_views_not_copies():
    arr = np.arange(1 << 16, dtype=np.uint8)
    frames = pack_frames({"a": arr})
    assert np.shares_memory(np.frombuffer(frames[1], np.uint8), arr)  # the send side does not copy
    received = [bytes(f) for f in frames]
    out = unpack_frames(received)["a"]
    assert np.shares_memory(out, np.frombuffer(received[1], np.uint8))  # nor does the receive side
    assert not out.flags.writeable
    np.testing.assert_array_equal(out, arr)


def test_frames_header_is_msgpack_numpy_form_with_a_frame_index():
    header = msgpack.unpackb(pack_frames({"a": np.zeros((2, 3), np.float32)})[0], raw=False)
    assert header["a"] == {b"nd": True, b"type": "<f4", b"kind": b"", b"shape": [2, 3], b"frame": 0}


def _header(**array_fields) -> bytes:
    return msgpack.packb({"a": {"nd": True, "type": "<f4", "kind": b"", "shape": [2], **array_fields}},
                         use_bin_type=True)


@pytest.mark.parametrize("frames, message", [
    ([_header(frame=1), b"\x00" * 8], "array frame 1: the message has 1 array frames"),
    ([_header(frame=-1), b"\x00" * 8], "array frame -1"),
    ([_header(frame="0"), b"\x00" * 8], "expected a frame index"),
    ([_header(frame=True), b"\x00" * 8], "expected a frame index"),
    ([_header(frame=0), b"\x00" * 7], "array data is 7 bytes"),
    ([_header(frame=0), b"\x00" * 8, b"extra"], "array frames [1] are not referenced"),
    ([_header(frame=0, data=b"\x00" * 8), b"\x00" * 8], "both 'data' and 'frame'"),
    ([b"", b"\x00" * 8], "empty message"),
    ([], "empty message"),
])
def test_broken_multipart_messages_are_refused(frames, message):
    with pytest.raises(DecodeError) as err:
        unpack_frames(frames)
    assert message in str(err.value)


def test_a_frame_referenced_twice_is_refused():
    header = msgpack.packb({"a": {"nd": True, "type": "<f4", "kind": b"", "shape": [2], "frame": 0},
                            "b": {"nd": True, "type": "<f4", "kind": b"", "shape": [2], "frame": 0}},
                           use_bin_type=True)
    with pytest.raises(DecodeError, match="referenced twice") as err:
        unpack_frames([header, b"\x00" * 8])
    assert err.value.field == "b"


def test_frame_reference_in_a_single_frame_message_is_refused():
    with pytest.raises(DecodeError, match="single msgpack frame"):
        unpackb(_header(frame=0))


def test_multipart_size_and_frame_count_are_bounded():
    with pytest.raises(MessageTooLarge):
        unpack_frames([_header(frame=0), b"\x00" * 2000], Limits(max_message_bytes=1000))
    with pytest.raises(DecodeError, match="at most 4 accepted"):
        unpack_frames([_header(frame=0)] + [b""] * 5, Limits(max_frames=4))


def test_unpack_body_reads_either_wire_mode():
    msg = {"a": np.arange(6, dtype=np.int16).reshape(2, 3), "s": "x"}
    for frames in ([packb(msg)], [bytes(f) for f in pack_frames(msg)], [memoryview(packb(msg))]):
        out = unpack_body(frames)
        assert out["s"] == "x"
        np.testing.assert_array_equal(out["a"], msg["a"])


def _with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """A JPEG with an APP1 Exif segment whose Orientation tag (0x0112) is `orientation`."""
    tiff = b"MM\x00*" + struct.pack(">I", 8) + struct.pack(">H", 1)
    tiff += struct.pack(">HHIHH", 0x0112, 3, 1, orientation, 0) + struct.pack(">I", 0)
    payload = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload + jpeg[2:]


@pytest.mark.parametrize("shape", [(48, 64, 3), (32, 32, 3)])
def test_exif_orientation_is_ignored_for_every_image(shape):
    frame = np.random.default_rng(1).integers(0, 256, shape, dtype=np.uint8)
    jpeg = bytes(cv2.imencode(".jpg", frame[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1])
    plain = decode_image(jpeg, "img")
    rotated_tag = decode_image(_with_exif_orientation(jpeg, 6), "img")  # "rotate 90°" in EXIF
    assert rotated_tag.shape == shape  # neither refused (non-square) nor rotated (square)
    np.testing.assert_array_equal(rotated_tag, plain)


def test_decoding_work_is_bounded_before_it_starts():
    import zlib

    frame = np.random.default_rng(2).integers(0, 256, (16, 16, 3), dtype=np.uint8)
    png = bytes(cv2.imencode(".png", frame)[1])
    payload = bytes(1 << 20)  # 1 MiB more IDAT than a 16x16 image can need
    crc = struct.pack(">I", zlib.crc32(b"IDAT" + payload))
    idat = struct.pack(">I", len(payload)) + b"IDAT" + payload + crc
    end = png.rfind(b"IEND") - 4
    with pytest.raises(DecodeError, match="compressed bytes, more than a 16x16 image can need") as err:
        decode_image(png[:end] + idat + png[end:], "images.cam")
    assert err.value.field == "images.cam"
    jpeg = bytes(cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1])
    assert decode_image(jpeg, "img").shape == (16, 16, 3)  # a progressive encoder's ~10 scans pass
    empty_scans = b"\xff\xda\x00\x08\x01\x01\x00\x00\x3f\x00" * 20_000
    with pytest.raises(DecodeError, match=r"JPEG has 200\d\d scans, at most 64"):
        decode_image(jpeg[:-2] + empty_scans + jpeg[-2:], "img")


# ---------------------------------------------------------------------------------------------
# Costs bounded while a message is read


def _max_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def test_millions_of_nils_are_refused_while_read_not_built():
    """57 MiB of nils in lists of the maximum length once cost +1 GB and 26 s before any check."""
    lists = b"".join(b"\xdd" + struct.pack(">I", 1 << 22) + b"\xc0" * (1 << 22) for _ in range(14))
    body = b"\x81\xa6images\xdd" + struct.pack(">I", 14) + lists
    before = _max_rss_mb()
    started = time.perf_counter()
    with pytest.raises(DecodeError, match=r"more than 2097152 items"):
        unpack_message([body])
    assert time.perf_counter() - started < 5.0
    assert _max_rss_mb() - before < 150  # the message itself is 57 MiB of bytes


def test_an_unknown_top_level_field_is_refused_before_its_value_is_read():
    refused = []

    def only_cmd(key: str) -> None:
        if key != "cmd":
            refused.append(key)
            raise DecodeError(f"unexpected field {key!r}", key)

    big = {"cmd": "ping", "junk": [[None] * 1000] * 5000}  # 5 M items: past the C-unpack bound
    for body in (packb(big), packb({"cmd": "ping", "junk": [None] * 10})):
        with pytest.raises(DecodeError, match="unexpected field 'junk'") as err:
            unpack_message([body], top_level=only_cmd)
        assert err.value.field == "junk"
    assert refused == ["junk", "junk"]
    assert unpack_message([packb({"cmd": "ping"})], top_level=only_cmd) == {"cmd": "ping"}


@pytest.mark.parametrize("limit", [1 << 22, 64])  # the C unpacker's path, and the item-by-item one
def test_both_read_paths_give_the_same_message(limit):
    rng = np.random.default_rng(0)
    msg = {"cmd": "predict", "images": {"base_0_rgb": rng.integers(0, 255, (20, 30, 3), dtype=np.uint8)},
           "state": [0.5, -1.0, 2], "nested": {"a": [{"b": b"\x00\x01"}, None, True, "text"]},
           "scalar": np.float32(1.5)}
    got = unpack_message([packb(msg)], Limits(max_decode_cpu_s=None, max_items=limit))
    np.testing.assert_array_equal(got["images"]["base_0_rgb"], msg["images"]["base_0_rgb"])
    assert got["state"] == [0.5, -1.0, 2] and got["nested"] == {"a": [{"b": b"\x00\x01"}, None, True, "text"]}
    assert got["scalar"] == 1.5
    framed = unpack_message(pack_frames(msg), Limits(max_decode_cpu_s=None, max_items=limit))
    np.testing.assert_array_equal(framed["images"]["base_0_rgb"], msg["images"]["base_0_rgb"])


def test_the_item_by_item_path_bounds_depth_items_and_keys():
    small = Limits(max_decode_cpu_s=None, max_items=16, max_depth=4)
    with pytest.raises(DecodeError, match="nesting deeper than 4") as err:
        unpack_message([packb({"k": {"k": {"k": {"k": {"k": 1}}}}} | {"pad": "x" * 20})], small)
    assert err.value.field == "k.k.k.k"
    with pytest.raises(DecodeError, match="more than 16 items"):
        unpack_message([packb({"list": list(range(20))})], small)
    with pytest.raises(DecodeError, match="map key: expected a string"):
        unpack_message([msgpack.packb({(1, 2): "x" * 40})], small)
    with pytest.raises(DecodeError, match="ends early"):
        unpack_message([packb({"list": list(range(10)), "pad": "x" * 20})[:-5]], small)


# ---------------------------------------------------------------------------------------------
# Decoding work: paths only for errors, items counted exactly, a CPU budget

WALKER = 1_000  # a `max_items` that sends every message below of more bytes to the piecewise reader
FILLER = ["ten chars!"] * 100_000  # 1.1 MB of 100k items: read piecewise with max_items=200_000


def _render_counter(monkeypatch) -> list:
    import client.codec as codec

    calls: list = []
    render = codec._render

    def counting(path):
        calls.append(path)
        return render(path)

    monkeypatch.setattr(codec, "_render", counting)
    return calls


@pytest.mark.parametrize("max_items", [1 << 21, 50_000])  # the C unpacker's path, and the piecewise one
def test_paths_are_built_only_for_an_error(monkeypatch, max_items):
    """A path string per item once cost hours for a message of nested long keys: none is built now."""
    calls = _render_counter(monkeypatch)
    leaf = [[], [None], {"k": [1]}] * 3_000  # 9k items under two 100k-character keys
    msg = {"k" * 100_000: {"j" * 100_000: leaf, "arr": np.zeros(3, np.uint8)}, "n": [[None]] * 2_000}
    out = unpack_message([packb(msg)], Limits(max_decode_cpu_s=None, max_items=max_items))
    assert out["k" * 100_000]["j" * 100_000] == leaf and out["n"] == [[None]] * 2_000
    assert calls == []
    # An error renders its path once, each key cut to 64 characters.
    bad = {"k" * 100_000: {"j" * 100_000: [*leaf, nd("|O", [1], b"x", kind=b"O")]}}
    with pytest.raises(DecodeError, match="refused") as err:
        unpack_message([packb(bad)], Limits(max_decode_cpu_s=None, max_items=max_items))
    assert err.value.field == f"{'k' * 64}...{'.'}{'j' * 64}....{len(leaf)}"
    assert len(calls) == 1


def test_nested_long_keys_cost_what_their_bytes_cost():
    """2 MiB of nested keys over 10k lists: eager paths would copy 20 GB (tens of seconds of CPU,
    refused by the budget); read, it takes milliseconds (a budget 1000x that is no timing test)."""
    msg = {"a" * (1 << 20): {"b" * (1 << 20): [[]] * 10_000}}
    out = unpackb(packb(msg), Limits(max_decode_cpu_s=30.0))
    assert out["a" * (1 << 20)]["b" * (1 << 20)] == [[]] * 10_000


def test_long_keys_are_cut_in_error_paths_on_both_read_paths():
    msg = {"a" * 1000: {"b" * 65: {"x": nd("|O", [1], b"x", kind=b"O")}}}
    for limits in (Limits(max_decode_cpu_s=None), Limits(max_decode_cpu_s=None, max_items=16)):
        with pytest.raises(DecodeError) as err:
            unpackb(packb(msg), limits)
        assert err.value.field == "a" * 64 + "..." + "." + "b" * 64 + "..." + ".x"
    with pytest.raises(DecodeError) as err:  # a key of exactly 64 characters is kept whole
        unpackb(packb({"c" * 64: {"x": nd("|O", [1], b"x", kind=b"O")}}))
    assert err.value.field == "c" * 64 + ".x"


@pytest.mark.parametrize("build, items", [
    pytest.param(lambda n: {"x": [None] * (n - 1)}, lambda n: n, id="nils"),
    pytest.param(lambda n: {"x": [[None] * 9] * ((n - 1) // 10)}, lambda n: 1 + 10 * ((n - 1) // 10),
                 id="small-lists"),
    pytest.param(lambda n: {"x": [[0] * (n // 3)] * 3}, lambda n: 1 + 3 + 3 * (n // 3), id="large-lists"),
    pytest.param(lambda n: {"m": {f"k{i}": [None] * 36 for i in range(4_000)}}, lambda n: 1 + 37 * 4_000,
                 id="map"),
])
def test_the_item_limit_is_exact_when_read_piecewise(build, items):
    n = 150_000
    msg = packb(build(n))
    limit = items(n)
    assert len(msg) > limit  # read piecewise, not by the C unpacker whole
    assert unpackb(msg, Limits(max_decode_cpu_s=None, max_items=limit)) == msgpack.unpackb(msg)
    with pytest.raises(DecodeError, match=f"more than {limit - 1} items"):
        unpackb(msg, Limits(max_decode_cpu_s=None, max_items=limit - 1))


def test_depth_is_refused_inside_runs_and_across_large_lists():
    def chain(depth: int, leaf):
        for _ in range(depth):
            leaf = [leaf]
        return leaf

    # Built by the C unpacker inside a run of a large list: the path is found for the error.
    ok, deep = ({"x": [*FILLER, chain(depth, None)]} for depth in (30, 31))  # from depth 2
    for limits in (Limits(max_decode_cpu_s=None), Limits(max_decode_cpu_s=None, max_items=200_000)):
        assert unpackb(packb(ok), limits)["x"][-1] == chain(30, None)
        with pytest.raises(DecodeError, match="nesting deeper than 32 levels") as err:
            unpackb(packb(deep), limits)
        assert err.value.field == "x.100000" + ".0" * 30
    # Every level larger than a window: each is read piecewise.
    big = b"\0" * 70_000
    nested = None
    for _ in range(33):
        nested = [big, nested]
    with pytest.raises(DecodeError, match="nesting deeper than 32 levels") as err:
        unpackb(packb(nested), Limits(max_decode_cpu_s=None, max_items=WALKER))
    assert err.value.field == ".".join(["1"] * 32)


def test_a_large_message_read_piecewise_equals_the_c_unpackers():
    """Runs across window boundaries, maps of many entries, bytes keys, arrays inside runs."""
    rng = np.random.default_rng(3)
    arrays = [rng.integers(0, 255, (4, 5), dtype=np.uint8) for _ in range(50)]
    msg = {
        "nils": [None] * 70_000,
        "mixed": [i if i % 7 else {"v": [i, "s" * (i % 50)], b"bk": b"\x01" * (i % 9)}
                  for i in range(30_000)],
        "arrays": [*arrays, *[{"a": a} for a in arrays]],
        "map": {f"key{i}" * (1 + i % 3): [i] * (i % 5) for i in range(4_000)},
        "big": [b"\x02" * 100_000, "t" * 70_000, {"nd": True, "type": "|u1", "kind": b"", "shape": [100_000],
                                                   "data": b"\x03" * 100_000}],
    }
    body = msgpack.packb(msg, use_bin_type=True, default=msgpack_numpy.encode)
    unlimited = Limits(max_decode_cpu_s=None)
    whole = unpackb(body, unlimited)
    piecewise = unpackb(body, Limits(max_decode_cpu_s=None, max_items=500_000))
    assert len(body) > 500_000
    for got in (whole, piecewise):
        assert got["nils"] == msg["nils"] and got["map"] == msg["map"]
        assert got["mixed"][7] == {"v": [7, "s" * 7], "bk": b"\x01" * 7} and got["mixed"][8] == 8
        for a, b in zip(got["arrays"], arrays * 2, strict=True):
            np.testing.assert_array_equal(a if isinstance(a, np.ndarray) else a["a"], b)
        assert got["big"][:2] == msg["big"][:2] and got["big"][2].shape == (100_000,)
    assert piecewise["mixed"] == whole["mixed"]


def test_errors_inside_runs_name_their_path():
    body = packb({"x": [*FILLER, {"ok": 1}, {"img": nd("<f4", [2, 2], b"\0" * 12)}]})
    for limits in (Limits(max_decode_cpu_s=None), Limits(max_decode_cpu_s=None, max_items=200_000)):
        with pytest.raises(DecodeError, match="needs 16") as err:
            unpackb(body, limits)
        assert err.value.field == "x.100001.img"
    bad_key = msgpack.packb({"x": [*FILLER, {"k": {(1, 2): 3}}]})
    with pytest.raises(DecodeError, match="map key: expected a string") as err:
        unpackb(bad_key, Limits(max_decode_cpu_s=None, max_items=200_000))
    assert err.value.field == "x.100000.k"


@pytest.mark.parametrize("max_items", [1 << 21, 80_001])  # 80 kB: whole, or piecewise
def test_the_cpu_budget_refuses_a_costly_message(max_items):
    body = packb({"x": [[None]] * 40_000})
    with pytest.raises(DecodeError, match=r"took more than 1e-06 s of CPU to decode .*msgpack-numpy form"):
        unpackb(body, Limits(max_items=max_items, max_decode_cpu_s=1e-6))
    for off in (None, 0):
        assert len(unpackb(body, Limits(max_items=max_items, max_decode_cpu_s=off))["x"]) == 40_000
    # A message of at most 64 KiB cannot cost much: its decoding is not timed.
    assert unpackb(packb([[None]] * 20_000), Limits(max_decode_cpu_s=1e-6)) == [[None]] * 20_000


def test_the_cpu_budget_is_on_by_default_and_spares_arrays():
    assert Limits().max_decode_cpu_s == 2.0
    rng = np.random.default_rng(4)
    msg = {"cmd": "predict", "images": {f"cam{i}": rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
                                        for i in range(3)}, "state": list(rng.standard_normal(32))}
    out = unpack_message([packb(msg)])  # 2.6 MB: read piecewise
    np.testing.assert_array_equal(out["images"]["cam2"], msg["images"]["cam2"])


def test_a_message_of_few_objects_read_piecewise_equals_the_whole():
    """Above `max_items` bytes, a message of arrays is read value by value (its top-level keys checked
    first), each value built at once; errors name their field as the C unpacker's path does."""
    rng = np.random.default_rng(5)
    msg = {"cmd": "predict", "images": {f"cam{i}": rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
                                        for i in range(3)},
           "state": [float(x) for x in rng.standard_normal(32)], "nested": {"a": [{"b": b"\x00"}, None, "t"]}}
    body = packb(msg)
    for limits in (Limits(max_decode_cpu_s=None), Limits(max_decode_cpu_s=None, max_items=64)):
        seen: list = []
        out = unpack_message([body], limits, top_level=seen.append)
        assert seen == list(msg)
        assert out["state"] == msg["state"] and out["nested"] == msg["nested"]
        np.testing.assert_array_equal(out["images"]["cam2"], msg["images"]["cam2"])

    def read(obj, **limits):
        unpack_message([msgpack.packb(obj, use_bin_type=True)],
                       Limits(max_decode_cpu_s=None, max_items=16, **limits),
                       top_level=lambda key: None)

    pad = {"pad": "p" * 40}
    with pytest.raises(DecodeError, match="map key: expected a string, got a container") as err:
        read({"m": {"k": {(1, 2): 3}}, **pad})
    assert err.value.field == "m.k"
    with pytest.raises(DecodeError, match="exceeds max_str_len"):
        read({"m": {"k": ["s" * 20]}, **pad}, max_str_len=10)
    with pytest.raises(DecodeError, match="nesting deeper than 3 levels") as err:
        read({"m": {"k": [[1]]}, **pad}, max_depth=3)
    assert err.value.field == "m.k.0"
    with pytest.raises(DecodeError, match="extension type"):
        ext = b"\xc7\x00\x05"  # an empty extension of type 5
        unpack_message([b"\x82" + packb("m") + b"\x81" + packb("k") + ext + packb("pad") + packb("p" * 40)],
                       Limits(max_decode_cpu_s=None, max_items=4), top_level=lambda key: None)
