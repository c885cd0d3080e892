"""The touch-removed counterfactual probe through a real server: zero at the baseline, positive at
contact, both counterfactuals, the server-wide flag, and no effect on the returned actions."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import call, start_server

pytestmark = pytest.mark.slow  # real server processes or long episodes: not in the quick subset

H, D = 50, 32
NOISE = np.random.default_rng(3).standard_normal((H, D)).astype(np.float32)


def _frame(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (48, 64, 3), dtype=np.uint8)


BASELINE = {"left_wrist_left": _frame(1), "left_wrist_right": _frame(2)}
CONTACT = {"left_wrist_left": _frame(11), "left_wrist_right": _frame(2)}


def _predict(address: str, session: str, tactile: dict, probe=None) -> dict:
    msg = {"cmd": "predict", "session": session, "images": {"base_0_rgb": _frame(50)}, "tactile": tactile,
           "state": np.linspace(-0.3, 0.3, 10).astype(np.float32), "noise": NOISE,
           "prompt": "press the button"}
    if probe is not None:
        msg["probe"] = probe
    reply = call(address, msg)
    assert reply["status"] == "ok", reply
    return reply


@pytest.fixture(scope="module")
def server():
    with start_server("--preset", "tiny") as proc:
        yield proc


@pytest.mark.parametrize("mode", [True, "zero_contact", "null"])
def test_probe_modes(server, mode):
    session = f"probe-{mode}"
    assert call(server.address, {"cmd": "reset", "session": session})["status"] == "ok"
    at_baseline = _predict(server.address, session, BASELINE, probe=mode)
    contact = _predict(server.address, session, CONTACT, probe=mode)
    plain = _predict(server.address, session, CONTACT)
    # the probe never changes the chunk the robot gets
    np.testing.assert_allclose(contact["actions"], plain["actions"], atol=1e-5)
    for reply in (at_baseline, contact):
        assert len(reply["probe"]["action_divergence"]) == H
        assert np.all(np.asarray(reply["probe"]["action_divergence"]) >= 0)
    if mode == "null":
        # no tactile at all differs from "no contact": the null token is not a zero-difference view
        assert at_baseline["probe"]["latent_divergence"] > 0
    else:
        assert at_baseline["probe"]["latent_divergence"] == pytest.approx(0.0, abs=1e-6)
        assert np.max(at_baseline["probe"]["action_divergence"]) == pytest.approx(0.0, abs=1e-5)
        assert contact["probe"]["latent_divergence"] > 1e-6
        assert np.max(contact["probe"]["action_divergence"]) > 1e-5


def test_bad_probe_value_names_the_field(server):
    call(server.address, {"cmd": "reset", "session": "bad-probe"})
    msg = {"cmd": "predict", "session": "bad-probe", "images": {"base_0_rgb": _frame(50)},
           "state": np.zeros(10, np.float32), "probe": "sideways"}
    reply = call(server.address, msg)
    assert reply["status"] == "error" and reply["code"] == "bad_request" and reply["field"] == "probe"
    assert "zero_contact" in reply["message"]


def test_server_flag_probes_every_request(server):
    with start_server("--preset", "tiny", "--probe", "null") as probing:
        call(probing.address, {"cmd": "reset", "session": "s"})
        reply = _predict(probing.address, "s", CONTACT)
        assert reply["probe"]["latent_divergence"] > 0
        # the same server weights and noise: identical actions to the non-probing server
        call(server.address, {"cmd": "reset", "session": "flagless"})
        _predict(server.address, "flagless", CONTACT)  # captures the same baseline frames first
        call(probing.address, {"cmd": "reset", "session": "t"})
        _predict(probing.address, "t", CONTACT)
        np.testing.assert_allclose(_predict(probing.address, "t", BASELINE)["actions"],
                                   _predict(server.address, "flagless", BASELINE)["actions"], atol=1e-5)
