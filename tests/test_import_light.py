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
    "client.runtime",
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
    probe = ("import sys; import training.cli, model.config; "
             "print(sorted(m for m in sys.modules if m.split('.')[0] == 'torch'))")
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip() == "[]"


# The import rules of docs/architecture.md, each checked in a fresh interpreter.
SERVER_MODULES = ["server", "server.config", "server.wire", "server.readers", "server.transport",
                  "server.service", "server.batching", "server.sessions", "server.policy", "server.cli",
                  "server.security", "server.convert", "server.mirror", "server.replica", "server.fleet",
                  "server.front_door"]
ROBOT_RUNTIME = ("client.robot_client", "client.runtime",
                 "client.executor", "client.platforms", "client.sim", "client.safety",
                 "kinematics.ik", "placo", "episodes")
EPISODES_MODULES = ["episodes", "episodes.layout", "episodes.features", "episodes.dataset", "episodes.stats",
                    "episodes.writing", "episodes.recorder", "episodes.check", "episodes.check_video",
                    "episodes.replay"]


def _loaded_after(modules: list[str], prefixes: tuple[str, ...]) -> list[str]:
    probe = ("import importlib, json, sys\n"
             "for name in json.loads(sys.argv[1]): importlib.import_module(name)\n"
             "prefixes = tuple(json.loads(sys.argv[2]))\n"
             "print(json.dumps(sorted(m for m in sys.modules if m == prefixes or m.startswith(prefixes))))")
    out = subprocess.run([sys.executable, "-c", probe, json.dumps(modules), json.dumps(prefixes)], check=True,
                         capture_output=True, text=True, timeout=120)
    return [m for m in json.loads(out.stdout.strip().splitlines()[-1])
            if m in prefixes or any(m.startswith(p + ".") or m == p for p in prefixes)]


def test_server_never_loads_the_robot_side_runtime_or_episodes():
    assert _loaded_after(SERVER_MODULES, ROBOT_RUNTIME) == []


def test_episodes_and_client_never_load_torch_or_the_model():
    assert _loaded_after([*EPISODES_MODULES, *CLIENT_MODULES], ("torch", "model", "server", "training")) == []


def test_model_depends_on_nothing_of_ours():
    import pathlib

    root = pathlib.Path(__file__).resolve().parent.parent / "model"
    ours = ("client", "server", "episodes", "training", "kinematics", "tasks")
    offenders = []
    for path in sorted(root.glob("*.py")):
        for line in path.read_text().splitlines():
            words = line.strip().split()
            if len(words) >= 2 and words[0] in ("import", "from") and words[1].split(".")[0] in ours:
                offenders.append(f"{path.name}: {line.strip()}")
    assert offenders == []


def test_the_wire_names_have_one_home():
    """model.config states the wire's camera and tactile-view names for the network (it imports
    nothing of ours); they are the protocol's."""
    from client import platforms, protocol
    from episodes import features
    from model import config
    from tasks import grasp

    assert config.CAMERAS == protocol.CAMERAS and config.TACTILE_VIEWS == protocol.TACTILE_VIEWS
    assert platforms.DUAL_ARM_CAMERAS == protocol.CAMERAS and features.CAMERAS is protocol.CAMERAS
    assert set(grasp.CAMERAS) <= set(protocol.CAMERAS)
    assert set(grasp.TACTILE_VIEWS) <= set(protocol.TACTILE_VIEWS)
    from server import config as server_config

    assert server_config.COMPILE_MODES == config.COMPILE_MODES  # the door's config, without the model


def test_a_fleet_front_door_loads_no_model():
    """A front door only routes: it imports neither torch nor the model (nor Ray until it starts)."""
    probe = ("import sys; import server.front_door, server.fleet, server.replica, server.mirror; "
             "print(sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'model', 'ray', 'redis'}))")
    out = subprocess.run([sys.executable, "-c", probe], check=True, capture_output=True, text=True,
                         timeout=60)
    assert out.stdout.strip() == "[]", out.stdout
