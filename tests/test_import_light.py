"""The robot-side client stays light: importing it (and the kinematics it uses) never imports torch."""

from __future__ import annotations

import json
import subprocess
import sys

CLIENT_MODULES = [
    "client",
    "client.codec",
    "client.protocol",
    "client.n0_client",
    "client.executor",
    "client.safety",
    "client.platforms",
    "client.robot_client",
    "client.sim",
    "client.cli",
    "kinematics",
    "kinematics.se3",
    "kinematics.layout",
    "kinematics.relative",
    "kinematics.robots",
    "kinematics.ik",
]
HEAVY = ("torch", "transformers", "model", "server")

# Run in a fresh interpreter: this test process may already hold torch from other tests.
PROBE = """
import importlib, json, sys
modules, heavy = json.loads(sys.argv[1]), tuple(json.loads(sys.argv[2]))
for name in modules:
    importlib.import_module(name)
# Building the IK and a simulated robot loads placo; still no torch.
from client.platforms import get_platform
from client.sim import SimRobot
SimRobot(get_platform("dual_piper")).observe()
print(json.dumps({
    "loaded": [m for m in modules if m in sys.modules],
    "heavy": sorted(m for m in sys.modules if m.split(".")[0] in heavy),
}))
"""


def test_client_and_kinematics_import_without_torch():
    out = subprocess.run([sys.executable, "-c", PROBE, json.dumps(CLIENT_MODULES), json.dumps(HEAVY)],
                         check=True, capture_output=True, text=True, timeout=120)
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["loaded"] == CLIENT_MODULES  # the check ran with everything imported
    assert report["heavy"] == [], f"robot-side import pulled in {report['heavy']}"


def test_command_lines_parse_without_torch():
    """The n0-train / n0-stats parsers and the model config load without torch (instant --help)."""
    probe = ("import sys; import model.train_cli, model.config; "
             "print(sorted(m for m in sys.modules if m.split('.')[0] == 'torch'))")
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip() == "[]"
