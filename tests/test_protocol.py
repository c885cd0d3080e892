"""Request validation, error codes, builders, and the reference N0-VTLA format adapter."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from client.codec import Limits, encode_image, packb
from client.protocol import (
    BAD_REQUEST,
    ERROR_CODES,
    TOO_LARGE,
    UNKNOWN_CMD,
    ModelSpec,
    PredictRequest,
    ProtocolError,
    ResetRequest,
    ServerError,
    check_reply,
    close_request,
    decode_message,
    error_reply,
    info_request,
    parse_request,
    ping_request,
    predict_request,
    reference_tactile_map,
    reset_request,
    to_reference_reply,
)

CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
VIEWS = ("left_wrist_left", "left_wrist_right", "right_wrist_left", "right_wrist_right")
SPEC = ModelSpec(cameras=CAMERAS, tactile_views=VIEWS, state_dim=32, action_horizon=4, action_dim=32,
                 robots=("ur5e", "fr3"))
RNG = np.random.default_rng(0)


def frame(h=12, w=16):
    return RNG.integers(0, 256, (h, w, 3), dtype=np.uint8)


def parse(msg, spec=SPEC):
    """Through the wire: encode, decode, validate."""
    return parse_request(decode_message(packb(msg)), spec)


def refused(msg, code=BAD_REQUEST, spec=SPEC) -> ProtocolError:
    with pytest.raises(ProtocolError) as err:
        parse(msg, spec)
    assert err.value.code == code
    return err.value


def test_client_package_does_not_import_torch():
    code = "import sys, client, client.codec, client.protocol; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_builders_round_trip_through_validation():
    img, tac = frame(), frame(8, 8)
    noise = RNG.standard_normal((4, 32)).astype(np.float32)
    req = parse(predict_request("s1", images={"base_0_rgb": img}, tactile={"left_wrist_left": tac},
                                state=[0.1, 0.2], prompt="pick", robot="ur5e", noise=noise, probe=True,
                                request_id=7))
    assert isinstance(req, PredictRequest) and req.cmd == "predict" and req.id == 7 and req.session == "s1"
    np.testing.assert_array_equal(req.images["base_0_rgb"], img)
    np.testing.assert_array_equal(req.tactile["left_wrist_left"], tac)
    assert req.state.dtype == np.float32 and req.state.tolist() == pytest.approx([0.1, 0.2])
    np.testing.assert_array_equal(req.noise, noise)
    assert (req.prompt, req.robot, req.probe, req.reference) == ("pick", "ur5e", "zero_contact", False)

    reset = parse(reset_request("s1", robot="fr3", prompt="p", tactile_views=["left_wrist_left"]))
    assert isinstance(reset, ResetRequest) and reset.tactile_views == ("left_wrist_left",)
    assert (reset.robot, reset.prompt) == ("fr3", "p")
    for msg, cmd in ((info_request(1), "info"), (ping_request(), "ping"), (close_request("s1"), "close")):
        assert parse(msg).cmd == cmd


def test_session_absent_means_routing_identity():
    assert parse({"cmd": "reset"}).session is None


def test_not_a_map_and_unknown_cmd():
    assert "map" in refused([1, 2]).message
    err = refused({"cmd": "fly"}, UNKNOWN_CMD)
    assert err.field == "cmd" and "predict" in err.message
    assert refused({"cmd": 3}).field == "cmd"


def test_unknown_fields_are_refused_not_ignored():
    err = refused({"cmd": "ping", "sesion": "x"})
    assert err.field == "sesion"


@pytest.mark.parametrize("bad", [np.zeros((12, 16, 3), np.float64), np.zeros((12, 16), np.uint8),
                                 np.zeros((12, 16, 4), np.uint8), np.zeros((0, 16, 3), np.uint8), "img", 5])
def test_frames_must_be_hxwx3_uint8(bad):
    err = refused({"cmd": "predict", "state": [0.0], "tactile": {"left_wrist_left": bad}})
    assert err.field == "tactile.left_wrist_left" and "HxWx3 uint8" in err.message
    err = refused({"cmd": "predict", "state": [0.0], "images": {"base_0_rgb": bad}})
    assert err.field == "images.base_0_rgb"


def test_unknown_camera_and_view_list_the_expected_names():
    err = refused({"cmd": "predict", "state": [0.0], "images": {"front": frame()}})
    assert err.field == "images.front" and all(c in err.message for c in CAMERAS)
    err = refused({"cmd": "predict", "state": [0.0], "tactile": {"left_0": frame()}})
    assert err.field == "tactile.left_0" and all(v in err.message for v in VIEWS)
    err = refused(reset_request("s", tactile_views=["left_0"]))
    assert err.field == "tactile_views"


def test_png_bytes_are_accepted_as_frames():
    img = frame()
    req = parse({"cmd": "predict", "state": [0.0], "images": {"base_0_rgb": encode_image(img)}})
    np.testing.assert_array_equal(req.images["base_0_rgb"], img)
    err = refused({"cmd": "predict", "state": [0.0], "images": {"base_0_rgb": b"\x89PNG junk"}})
    assert err.field == "images.base_0_rgb"


@pytest.mark.parametrize("state, needle", [
    ([0.0, float("nan")], "nan at index 1"),
    ([float("inf")], "inf at index 0"),
    ([0.0] * 33, "33 values"),
    (np.zeros(33, np.float32), "33 values"),
    (np.zeros((2, 2), np.float32), "1-D"),
    (["a"], "str"),
    ([True], "bool"),
    ("1,2", "str"),
    ([1e300], "1e+300 at index 0"),  # does not fit float32: refused, not turned into inf silently
])
def test_state_is_finite_and_never_truncated(state, needle):
    err = refused({"cmd": "predict", "state": state})
    assert err.field == "state" and needle in err.message


def test_state_is_required():
    assert refused({"cmd": "predict"}).field == "state"


@pytest.mark.parametrize("field, value", [("prompt", 3), ("prompt", ["a"]), ("robot", 1), ("robot", "ur10"),
                                          ("probe", 1), ("session", ""), ("session", 5), ("id", 1.5),
                                          ("id", [1])])
def test_scalar_fields_are_typed(field, value):
    assert refused({"cmd": "predict", "state": [0.0], field: value}).field == field


@pytest.mark.parametrize("noise", [np.zeros((4, 32), np.float64), np.zeros((5, 32), np.float32),
                                   np.full((4, 32), np.nan, np.float32), [[0.0] * 32] * 4])
def test_noise_is_h_by_32_finite_float32(noise):
    assert refused({"cmd": "predict", "state": [0.0], "noise": noise}).field == "noise"


def test_too_large_and_undecodable_map_to_codes():
    with pytest.raises(ProtocolError) as err:
        decode_message(b"\xc0" * 200, Limits(max_message_bytes=100))
    assert err.value.code == TOO_LARGE
    with pytest.raises(ProtocolError) as err:
        decode_message(b"\xc1")
    assert err.value.code == BAD_REQUEST


def test_error_reply_shape_and_client_check():
    reply = error_reply(BAD_REQUEST, "state: expected ...", "state", request_id=4)
    assert reply == {"status": "error", "code": BAD_REQUEST, "message": "state: expected ...",
                     "field": "state", "id": 4}
    with pytest.raises(ServerError) as err:
        check_reply(reply)
    assert (err.value.code, err.value.field) == (BAD_REQUEST, "state")
    assert check_reply({"status": "ok", "x": 1})["x"] == 1
    with pytest.raises(ValueError):
        check_reply([1])
    assert set(ERROR_CODES) == {"bad_request", "unknown_cmd", "too_large", "overloaded", "not_ready",
                                "internal"}


# ---- reference N0-VTLA format ---------------------------------------------------------------


def test_reference_predict_maps_keys_and_decodes_png_and_lists():
    base, wrist, second, tac = frame(), frame(), frame(), frame(6, 6)
    msg = {"state": [0.5, 0.5, 0.5, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.5], "prompt": "insert",
           "observation/image": encode_image(base),
           "observation/wrist_image": wrist.tolist(),
           "observation/secondary_image": np.ascontiguousarray(second.transpose(2, 0, 1)).tolist(),  # CHW
           "observation/left_tactile": encode_image(tac),
           "observation/right_tactile": tac.tolist()}
    req = parse(msg)
    assert isinstance(req, PredictRequest) and req.reference and req.session is None
    np.testing.assert_array_equal(req.images["base_0_rgb"], base)
    np.testing.assert_array_equal(req.images["left_wrist_0_rgb"], wrist)
    np.testing.assert_array_equal(req.images["right_wrist_0_rgb"], second)
    assert set(req.tactile) == {"left_wrist_left", "left_wrist_right"}
    np.testing.assert_array_equal(req.tactile["left_wrist_left"], tac)
    assert req.prompt == "insert" and len(req.state) == 10


def test_reference_tactile_names_map_to_model_views():
    table = reference_tactile_map(SPEC)
    assert table["observation/left_tactile"] == "left_wrist_left"
    assert table["observation/right_tactile"] == "left_wrist_right"
    for view in VIEWS:
        assert table[f"observation/{view}_tactile"] == view
    # A model with other view names: the reference's positional order.
    other = ModelSpec(cameras=CAMERAS, tactile_views=("a", "b"))
    table = reference_tactile_map(other)
    assert table["observation/left_tactile"] == "a" and table["observation/right_tactile"] == "b"
    assert table["observation/left_wrist_right_tactile"] == "b" and table["observation/a_tactile"] == "a"
    assert "observation/right_wrist_left_tactile" not in table  # only 2 views


def test_reference_errors():
    assert refused({"state": [0.0], "observation/foo": frame()}).field == "observation/foo"
    err = refused({"state": [0.0], "observation/left_tactile": frame(),
                   "observation/left_wrist_left_tactile": frame()})
    assert "both" in err.message
    assert refused({"state": [0.0], "observation/image": [[1, 2], [3]]}).field == "observation/image"
    assert refused({"state": [0.0], "observation/image": [[[300, 0, 0]]]}).field == "observation/image"
    assert refused({"state": [0.0] * 40, "observation/image": frame()}).field == "state"


def test_reference_reset_is_the_plain_reset():
    req = parse({"cmd": "reset"})
    assert isinstance(req, ResetRequest) and req.session is None and not req.reference


def test_reference_reply_has_lists_and_infer_time():
    actions = np.ones((4, 32), np.float32)
    reply = to_reference_reply({"status": "ok", "actions": actions, "timing": {"total_ms": 12.5}})
    assert reply["actions"] == actions.tolist() and reply["infer_time_ms"] == 12.5


@pytest.mark.parametrize("convention",
                         ["elementwise:9,-1", "elementwise:6,-1,6,-1", "absolute", "world_delta"])
def test_reference_reply_actions_are_absolute_under_the_checkpoint_convention(convention):
    from kinematics.relative import to_absolute

    rng = np.random.default_rng(1)
    actions = rng.normal(size=(4, 32)).astype(np.float32) * 0.1
    actions[:, 3:9] += [1, 0, 0, 0, 1, 0]
    state = np.zeros(32, np.float32)
    state[:10] = [0.4, 0.1, 0.3, 1, 0, 0, 0, 1, 0, 0.5]
    reply = to_reference_reply({"status": "ok", "actions": actions, "timing": {"total_ms": 1.0}}, state[:10],
                               convention)
    np.testing.assert_allclose(reply["actions"], to_absolute(actions, state, convention), atol=1e-6)
    if convention.startswith("elementwise:9"):  # element-wise: the state added on dims 0-8 only
        np.testing.assert_allclose(np.array(reply["actions"])[:, 9], actions[:, 9])
        np.testing.assert_allclose(np.array(reply["actions"])[:, :9], actions[:, :9] + state[:9], atol=1e-6)


def test_a_peer_cannot_name_another_connections_implicit_session():
    """Implicit sessions are named from a connection's routing identity ("zmq:<hex>"); a request
    naming one is refused, so no peer can reset another's session or capture its baselines."""
    for cmd in ("reset", "predict", "close"):
        with pytest.raises(ProtocolError, match="the server's own") as err:
            parse_request({"cmd": cmd, "session": "zmq:00800041a7"}, SPEC)
        assert err.value.field == "session"


def test_model_spec_round_trips_through_the_info_reply():
    spec = ModelSpec(cameras=CAMERAS, tactile_views=VIEWS, action_horizon=10, robots=("ur5e",),
                     default_robot="ur5e", model="grasp-tiny", checkpoint_format="n0-vtla",
                     action_convention="elementwise:6,-1", action_space="joint", advantage_tag="negative",
                     num_steps=5, device="cuda:0", dtype="bfloat16")
    info = spec.to_info()
    assert info["tactile"] is True and info["cameras"] == list(CAMERAS)
    assert ModelSpec.from_info({**info, "protocol_version": 1, "wire_modes": ["msgpack"]}) == spec
    # A model without touch takes no views, whatever the reply lists.
    assert ModelSpec.from_info({**info, "tactile": False}).tactile_views == ()


@pytest.mark.parametrize(("change", "message"), [
    ({"action_horizon": None}, r"info.action_horizon: missing"),
    ({"action_horizon": "50"}, r"info.action_horizon: expected int, got '50'"),
    ({"action_horizon": True}, r"info.action_horizon: expected int"),
    ({"action_dim": 0}, r"info.action_dim: expected a positive int, got 0"),
    ({"cameras": "base_0_rgb"}, r"info.cameras: expected list/tuple"),
    ({"tactile_views": [1, 2]}, r"info.tactile_views: expected a list of names"),
    ({"action_convention": "sideways"}, r"info.action_convention: .*sideways"),
    ({"default_robot": 3}, r"info.default_robot: expected str, got 3"),
    ({"advantage_tag": "neutral"}, r"info.advantage_tag: expected 'positive', 'negative' or null"),
])
def test_model_spec_names_the_malformed_info_field(change, message):
    info = {**ModelSpec(cameras=CAMERAS, tactile_views=VIEWS).to_info(), **change}
    with pytest.raises(ValueError, match=message):
        ModelSpec.from_info(info)


def test_model_spec_defaults_what_a_minimal_server_leaves_out():
    spec = ModelSpec.from_info({"action_horizon": 50, "action_dim": 32})
    assert (spec.cameras, spec.tactile_views, spec.action_convention, spec.action_space) == \
        ((), (), "world_delta", "ee_pose")
    assert spec.advantage_tag is None


@pytest.mark.parametrize("convention", ["world_delta", "body"])
@pytest.mark.parametrize(("slot", "columns"), [(0, "zero"), (0, "parallel"), (1, "zero"), (1, "parallel")])
def test_a_reference_state_the_convention_cannot_compose_with_is_refused(convention, slot, columns):
    """The reference reply is made absolute from the request's state: a degenerate rotation in any
    pose slot is refused at parse time (before inference), naming `state`."""
    pose = [0.4, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.5]
    state = pose + pose
    base = 10 * slot
    if columns == "zero":
        state[base + 3:base + 6] = [0.0, 0.0, 0.0]
    else:
        state[base + 6:base + 9] = state[base + 3:base + 6]
    spec = ModelSpec(cameras=CAMERAS, tactile_views=VIEWS, action_convention=convention)
    with pytest.raises(ProtocolError) as err:
        parse({"state": state, "observation/image": encode_image(frame())}, spec)
    assert err.value.code == BAD_REQUEST and err.value.field == "state"
    assert f"slot {slot} rot6d" in err.value.message and convention in err.value.message
    # The same state in a native v1 predict is the client's to interpret: accepted.
    assert parse({"cmd": "predict", "state": state}, spec).state.shape == (20,)
    # Under element-wise deltas nothing is composed: accepted in the reference format too.
    flat = ModelSpec(cameras=CAMERAS, tactile_views=VIEWS, action_convention="elementwise:9,-1,9,-1")
    assert parse({"state": state, "observation/image": encode_image(frame())}, flat).reference


@pytest.mark.parametrize(("field", "limit"), [("prompt", 2000), ("robot", 128)])
def test_strings_are_bounded_before_they_are_stored(field, limit):
    spec = ModelSpec(cameras=CAMERAS, tactile_views=VIEWS)  # no robot list: any name, within bounds
    assert getattr(parse({"cmd": "reset", field: "x" * limit}, spec), field) == "x" * limit
    too_long = ({"cmd": "reset", field: "x" * (limit + 1)},
                {"cmd": "predict", "state": [0.0], field: "y" * 10**6})
    for msg in too_long:
        with pytest.raises(ProtocolError) as err:
            parse(msg, spec)
        assert err.value.code == BAD_REQUEST and err.value.field == field
        assert f"at most {limit}" in err.value.message and len(err.value.message) < 200
