"""Registry of supported arms: URDF file, joint names, end-effector frame, limits.

Joint position and velocity limits are read from the URDF (the single source of truth) with
the standard library's XML parser, so this module needs neither placo nor pinocchio.
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

URDF_DIR = Path(__file__).resolve().parent / "urdf"


@dataclass(frozen=True)
class ArmSpec:
    """One arm model. Poses are expressed in ``base_frame``, the URDF's root link."""

    name: str
    description: str
    urdf_file: str
    base_frame: str
    ee_frame: str
    joint_names: tuple[str, ...]

    @property
    def urdf_path(self) -> Path:
        return URDF_DIR / self.urdf_file

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def lower_limits(self) -> np.ndarray:
        """(dof,) joint position lower limits, rad."""
        return _urdf_limits(self.urdf_file, self.joint_names)[0].copy()

    @property
    def upper_limits(self) -> np.ndarray:
        """(dof,) joint position upper limits, rad."""
        return _urdf_limits(self.urdf_file, self.joint_names)[1].copy()

    @property
    def velocity_limits(self) -> np.ndarray:
        """(dof,) joint velocity limits, rad/s."""
        return _urdf_limits(self.urdf_file, self.joint_names)[2].copy()


def _numbered(prefix: str, count: int) -> tuple[str, ...]:
    return tuple(f"{prefix}{i}" for i in range(1, count + 1))


ARMS: dict[str, ArmSpec] = {
    spec.name: spec
    for spec in (
        ArmSpec(
            name="ur5e",
            description="Universal Robots UR5e (standard DH; base = DH base frame)",
            urdf_file="ur5e.urdf",
            base_frame="base",
            ee_frame="flange",
            joint_names=(
                "shoulder_pan_joint",
                "shoulder_lift_joint",
                "elbow_joint",
                "wrist_1_joint",
                "wrist_2_joint",
                "wrist_3_joint",
            ),
        ),
        ArmSpec(
            name="fr3",
            description="Franka Research 3",
            urdf_file="fr3.urdf",
            base_frame="fr3_link0",
            ee_frame="flange",
            joint_names=_numbered("fr3_joint", 7),
        ),
        ArmSpec(
            name="panda",
            description="Franka Emika Panda",
            urdf_file="panda.urdf",
            base_frame="panda_link0",
            ee_frame="flange",
            joint_names=_numbered("panda_joint", 7),
        ),
        ArmSpec(
            name="rizon4",
            description="Flexiv Rizon 4",
            urdf_file="rizon4.urdf",
            base_frame="base_link",
            ee_frame="flange",
            joint_names=_numbered("joint", 7),
        ),
        ArmSpec(
            name="piper",
            description="AgileX Piper",
            urdf_file="piper.urdf",
            base_frame="base_link",
            ee_frame="flange",
            joint_names=_numbered("joint", 6),
        ),
        ArmSpec(
            name="x5",
            description="ARX X5",
            urdf_file="x5.urdf",
            base_frame="base_link",
            ee_frame="flange",
            joint_names=_numbered("joint", 6),
        ),
    )
}


def arm_names() -> tuple[str, ...]:
    """Names of the registered arms."""
    return tuple(ARMS)


def arm_spec(name: str) -> ArmSpec:
    """The :class:`ArmSpec` for ``name``; ValueError listing the known arms otherwise."""
    try:
        return ARMS[name]
    except (KeyError, TypeError):
        raise ValueError(f"arm: expected one of {list(ARMS)}, got {name!r}") from None


def urdf_path(name: str) -> Path:
    """Path of the arm's packaged URDF file."""
    return arm_spec(name).urdf_path


@functools.cache
def _urdf_limits(urdf_file: str, joint_names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    path = URDF_DIR / urdf_file
    root = ET.parse(path).getroot()
    joints = {j.get("name"): j for j in root.iter("joint")}
    lower, upper, velocity = [], [], []
    for name in joint_names:
        joint = joints.get(name)
        if joint is None:
            raise ValueError(f"{path.name}: joint {name!r} not found")
        limit = joint.find("limit")
        if limit is None or any(limit.get(k) is None for k in ("lower", "upper", "velocity")):
            raise ValueError(f"{path.name}: joint {name!r} needs <limit lower upper velocity>")
        lower.append(float(limit.get("lower")))
        upper.append(float(limit.get("upper")))
        velocity.append(float(limit.get("velocity")))
    arrays = (np.array(lower), np.array(upper), np.array(velocity))
    for arr in arrays:
        arr.setflags(write=False)
    return arrays
