"""Kinematics for N0-VTLA deployment: SE(3)/rot6d, the canonical 32-d container, the
chunk-relative transform, packaged URDFs and PlaCo inverse kinematics.

Importing this package needs only numpy. The IK classes (``ArmIK``, ``DualArmIK``,
``IKResult``, ``DualIKResult``, ``IKError``) are loaded on first access and import PlaCo only
when a solver is constructed.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from kinematics.layout import (
    CONTAINER_DIM,
    SLOT_DIM,
    infer_num_arms,
    pack,
    slot_gripper,
    slot_poses,
    unpack,
    validate_container,
)
from kinematics.relative import (
    CONVENTIONS,
    ActionConvention,
    Convention,
    check_convention,
    make_bool_mask,
    parse_convention,
    to_absolute,
    to_relative,
)
from kinematics.robots import ArmSpec, arm_names, arm_spec, urdf_path
from kinematics.se3 import (
    compose,
    invert,
    matrix_from_rot6d,
    pose_from_pos_rot6d,
    pose_matrix,
    rot6d_from_matrix,
    rotation_angle,
    rotation_error,
)

if TYPE_CHECKING:
    from kinematics.ik import ArmIK, DualArmIK, DualIKResult, IKError, IKResult

_IK_NAMES = ("ArmIK", "DualArmIK", "DualIKResult", "IKError", "IKResult")

__all__ = [
    "CONTAINER_DIM",
    "CONVENTIONS",
    "SLOT_DIM",
    "ActionConvention",
    "ArmIK",
    "ArmSpec",
    "Convention",
    "DualArmIK",
    "DualIKResult",
    "IKError",
    "IKResult",
    "arm_names",
    "arm_spec",
    "check_convention",
    "compose",
    "infer_num_arms",
    "invert",
    "make_bool_mask",
    "matrix_from_rot6d",
    "pack",
    "parse_convention",
    "pose_from_pos_rot6d",
    "pose_matrix",
    "rot6d_from_matrix",
    "rotation_angle",
    "rotation_error",
    "slot_gripper",
    "slot_poses",
    "to_absolute",
    "to_relative",
    "unpack",
    "urdf_path",
    "validate_container",
]


def __getattr__(name: str):
    if name in _IK_NAMES:
        from kinematics import ik

        return getattr(ik, name)
    raise AttributeError(f"module 'kinematics' has no attribute {name!r}")
