"""Exactly one reply, `bad_request` naming the field, nobody else touched: the catalogue of
tests/invariant.py against a real `n0-serve` under each kind of checkpoint convention."""

from __future__ import annotations

import pytest

from tests.conftest import call, start_server
from tests.invariant import check_invariant

pytestmark = pytest.mark.slow


@pytest.mark.parametrize(("convention", "space", "pose"), [
    ("world_delta", "ee_pose", True),
    ("body", "ee_pose", True),
    ("elementwise:9,-1,9,-1", "ee_pose", False),  # openpi's element-wise deltas: no rotation composed
    ("absolute", "ee_pose", False),
    ("elementwise:7,-1", "joint", False),  # joint space
])
def test_every_bad_value_gets_one_bad_request_naming_its_field(convention, space, pose):
    proc = start_server("--preset", "tiny", "--device", "cpu", "--action-convention", convention,
                        "--action-space", space, "--max-message-mb", "8")
    try:
        info = call(proc.address, {"cmd": "info"})
        assert info["action_convention"].split(":")[0] == convention.split(":")[0]
        # The whole catalogue under the default convention; under the others, the requests whose
        # reply depends on it (the reference format's absolute actions).
        everything = convention == "world_delta"
        seen = check_invariant(proc.address, tuple(info["tactile_views"]), pose_convention=pose,
                               skip=lambda case: not (everything or case.reference))
        assert len(seen) > (50 if everything else 8)
        assert proc.proc.poll() is None  # still serving
    finally:
        proc.kill()
