"""Which dataset key is which: a ``FeatureMap`` from a LeRobot dataset's features to the protocol's
cameras and tactile views, the state and the action, guessed from key names (every entry can be
overridden)."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from client.protocol import CAMERAS, TACTILE_VIEWS
from episodes.layout import DEFAULT_COLUMN_NAMES, INFO_PATH, STATE_KEY, DatasetError


def is_visual_feature(spec: Mapping[str, Any]) -> bool:
    return spec.get("dtype") in ("video", "image")


def feature_image_shape(key: str, spec: Mapping[str, Any]) -> tuple[int, int]:
    """(height, width) of an image/video feature, whichever axis order its 'names' declare."""
    shape = list(spec.get("shape") or [])
    names = list(spec.get("names") or [])
    if len(shape) != 3:
        raise DatasetError(f"{INFO_PATH}: feature {key!r}: expected a 3-d image shape, got {shape}")
    if names and len(names) == 3 and names[0] in ("channels", "channel", "c"):
        return int(shape[1]), int(shape[2])
    return int(shape[0]), int(shape[1])


# --------------------------------------------------------------------------------------------------
# Feature map
# --------------------------------------------------------------------------------------------------

_BASE_CAMERA_WORDS = (
    "base",
    "high",
    "front",
    "top",
    "head",
    "main",
    "scene",
    "third",
    "exterior",
    "global",
    "overhead",
    "agentview",
    "static",
    "table",
    "room",
)
_WRIST_WORDS = ("wrist", "hand", "gripper", "eye_in_hand", "arm")
_TACTILE_WORDS = ("tactile", "tactil", "gelsight", "digit", "visuotactile")


def _key_tokens(key: str) -> list[str]:
    tail = key
    for prefix in ("observation.images.", "observation.image.", "observation.tactile.", "observation."):
        if tail.startswith(prefix):
            tail = tail[len(prefix) :]
            break
    return [t for t in re.split(r"[._\-/ ]+", tail.lower()) if t]


def _is_tactile_key(key: str) -> bool:
    lowered = key.lower()
    return any(word in lowered for word in _TACTILE_WORDS)


def _side_words(tokens: list[str]) -> list[str]:
    sides = []
    for token in tokens:
        for side in ("left", "right"):
            if token == side or token.startswith(side) or token.endswith(side):
                sides.append(side)
                break
    return sides


def _guess_tactile_view(key: str) -> str | None:
    tokens = _key_tokens(key)
    joined = "_".join(tokens)
    for view in TACTILE_VIEWS:
        if view in joined:
            return view
    sides = _side_words(tokens)
    if len(sides) >= 2:  # "<arm side> ... <finger side>", e.g. left_arm_right_finger
        return f"{sides[0]}_wrist_{sides[1]}"
    return None


def _guess_camera(key: str) -> str | None:
    tokens = _key_tokens(key)
    joined = "_".join(tokens)
    for camera in CAMERAS:
        if camera in joined:
            return camera
    is_wrist = any(word in joined for word in _WRIST_WORDS)
    sides = _side_words(tokens)
    if is_wrist:
        return "right_wrist_0_rgb" if sides and sides[0] == "right" else "left_wrist_0_rgb"
    if any(word in tokens for word in _BASE_CAMERA_WORDS) or tokens in (["image"], ["rgb"]):
        return "base_0_rgb"
    return None


@dataclass
class FeatureMap:
    """Which dataset key feeds each protocol camera, tactile view, the state and the action.

    ``cameras`` maps protocol camera name -> dataset key, ``tactile`` maps tactile view -> dataset key.
    ``unmapped`` lists visual keys the guess could not place (they are not decoded).
    """

    cameras: dict[str, str] = field(default_factory=dict)
    tactile: dict[str, str] = field(default_factory=dict)
    state: str | None = None
    action: str | None = None
    unmapped: list[str] = field(default_factory=list)

    @classmethod
    def guess(
        cls,
        features: Mapping[str, Mapping[str, Any]],
        *,
        cameras: Mapping[str, str | None] | None = None,
        tactile: Mapping[str, str | None] | None = None,
        state: str | None = None,
        action: str | None = None,
    ) -> FeatureMap:
        """Guess the map from key names, then apply overrides.

        An override maps a protocol name to a dataset key, or to ``None`` to leave that slot empty.
        Overridden keys are removed from any slot the guess had put them in.
        """
        visual = [k for k, spec in features.items() if is_visual_feature(spec)]
        fmap = cls()
        tactile_keys = [k for k in visual if _is_tactile_key(k)]
        camera_keys = [k for k in visual if k not in tactile_keys]

        leftover_tactile = []
        for key in tactile_keys:
            view = _guess_tactile_view(key)
            if view is not None and view not in fmap.tactile:
                fmap.tactile[view] = key
            else:
                leftover_tactile.append(key)
        # Keys without arm/finger words (e.g. left_tactile, right_tactile) fill free views in canonical
        # order: a single-arm robot's two fingers land in the first (left-arm) slot.
        free_views = [v for v in TACTILE_VIEWS if v not in fmap.tactile]
        for key in sorted(leftover_tactile, key=_tactile_sort_key):
            if free_views:
                fmap.tactile[free_views.pop(0)] = key
            else:
                fmap.unmapped.append(key)

        leftover_cameras = []
        for key in camera_keys:
            camera = _guess_camera(key)
            if camera is not None and camera not in fmap.cameras:
                fmap.cameras[camera] = key
            else:
                leftover_cameras.append(key)
        # A single unrecognised camera with no base camera found is the base camera.
        if "base_0_rgb" not in fmap.cameras and len(leftover_cameras) == 1:
            fmap.cameras["base_0_rgb"] = leftover_cameras.pop()
        fmap.unmapped.extend(leftover_cameras)

        non_visual = [k for k in features
                      if not is_visual_feature(features[k]) and k not in DEFAULT_COLUMN_NAMES]
        if STATE_KEY in features:
            fmap.state = STATE_KEY
        else:
            fmap.state = next((k for k in non_visual if k.startswith("observation.state")), None)
        fmap.action = next((k for k in ("action", "actions") if k in features), None)

        fmap._apply_overrides(features, cameras or {}, tactile or {}, state, action)
        return fmap

    def _apply_overrides(
        self,
        features: Mapping[str, Mapping[str, Any]],
        cameras: Mapping[str, str | None],
        tactile: Mapping[str, str | None],
        state: str | None,
        action: str | None,
    ) -> None:
        for kind, overrides, allowed, slots in (
            ("camera", cameras, CAMERAS, self.cameras),
            ("tactile view", tactile, TACTILE_VIEWS, self.tactile),
        ):
            for name, key in overrides.items():
                if name not in allowed:
                    raise DatasetError(f"feature map: unknown {kind} {name!r}; expected one of {allowed}")
                if key is None:
                    slots.pop(name, None)
                    continue
                if key not in features or not is_visual_feature(features[key]):
                    visual = sorted(k for k, s in features.items() if is_visual_feature(s))
                    raise DatasetError(
                        f"feature map: {kind} {name!r} -> {key!r}: not an image/video feature of this "
                        f"dataset; visual features are {visual}"
                    )
                self._forget_key(key)
                slots[name] = key
        for name, key in (("state", state), ("action", action)):
            if key is None:
                continue
            if key not in features or is_visual_feature(features[key]):
                raise DatasetError(f"feature map: {name} -> {key!r}: not a numeric feature of this dataset")
            setattr(self, name, key)

    def _forget_key(self, key: str) -> None:
        for slots in (self.cameras, self.tactile):
            for name in [n for n, k in slots.items() if k == key]:
                del slots[name]
        if key in self.unmapped:
            self.unmapped.remove(key)

    def visual_keys(self) -> list[str]:
        return list(self.cameras.values()) + list(self.tactile.values())


def _tactile_sort_key(key: str) -> tuple[int, str]:
    # "left" before "right" so left_tactile -> left finger.
    sides = _side_words(_key_tokens(key))
    return (0 if sides[:1] == ["left"] else 1 if sides[:1] == ["right"] else 2, key)
