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
    got = unpack_message([packb(msg)], Limits(max_items=limit))
    np.testing.assert_array_equal(got["images"]["base_0_rgb"], msg["images"]["base_0_rgb"])
    assert got["state"] == [0.5, -1.0, 2] and got["nested"] == {"a": [{"b": b"\x00\x01"}, None, True, "text"]}
    assert got["scalar"] == 1.5
    framed = unpack_message(pack_frames(msg), Limits(max_items=limit))
    np.testing.assert_array_equal(framed["images"]["base_0_rgb"], msg["images"]["base_0_rgb"])


def test_the_item_by_item_path_bounds_depth_items_and_keys():
    small = Limits(max_items=16, max_depth=4)
    with pytest.raises(DecodeError, match="nesting deeper than 4") as err:
        unpack_message([packb({"k": {"k": {"k": {"k": {"k": 1}}}}} | {"pad": "x" * 20})], small)
    assert err.value.field == "k.k.k.k"
    with pytest.raises(DecodeError, match="more than 16 items"):
        unpack_message([packb({"list": list(range(20))})], small)
    with pytest.raises(DecodeError, match="map key: expected a string"):
        unpack_message([msgpack.packb({(1, 2): "x" * 40})], small)
    with pytest.raises(DecodeError, match="ends early"):
        unpack_message([packb({"list": list(range(10)), "pad": "x" * 20})[:-5]], small)
