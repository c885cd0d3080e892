"""Model configuration and presets.

One `ModelConfig` describes an N0-VTLA (or, with `tactile.enabled = False`, a plain pi0.5)
network. Numbers of the full-size presets come from openpi's `gemma_2b` / `gemma_300m`,
SigLIP So400m/14 and DINOv2 ViT-B/14; see the project's FACTS notes.

A checkpoint's `config.json` names a preset and nested overrides, plus the deployment
fields (cameras, tactile views, action convention, advantage tag, robots):

    {"preset": "n0-vtla", "overrides": {"tactile": {"n_latent": 5}}, "cameras": [...], ...}
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

CAMERAS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
# Canonical 4-view order: two sensors per gripper, left arm first.
TACTILE_VIEWS = ("left_wrist_left", "left_wrist_right", "right_wrist_left", "right_wrist_right")
# What the action container holds: end-effector poses per arm slot (served through IK), or joint
# targets per arm followed by its gripper (no IK).
# "unspecified": a checkpoint that does not say (openpi, LeRobot): it serves, but a robot client
# refuses to drive it until the server is told (`n0-serve --action-space`).
ACTION_SPACES = ("ee_pose", "joint", "unspecified")
# How predicts run (`n0-serve --compile`, model.compiled): eager, or torch.compile in one of two modes.
COMPILE_MODES = ("off", "default", "max-autotune")


@dataclass
class VisionConfig:
    """SigLIP ViT (pre-LN, learned position embeddings, no CLS token)."""

    width: int = 1152
    depth: int = 27
    mlp: int = 4304
    heads: int = 16
    patch: int = 14
    image_size: int = 224
    layer_norm_eps: float = 1e-6


@dataclass
class GemmaConfig:
    """A Gemma decoder stack; the action expert uses the same class with `adarms=True`."""

    width: int = 2048
    depth: int = 18
    mlp: int = 16384
    heads: int = 8
    kv_heads: int = 1
    head_dim: int = 256
    rms_eps: float = 1e-6
    rope_theta: float = 10000.0
    adarms: bool = False  # pi0.5 expert: adaptive RMSNorm conditioned on the flow time


@dataclass
class DinoConfig:
    """DINOv2 ViT (CLS token, layer scale, no registers)."""

    width: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: int = 4
    patch: int = 14
    image_size: int = 224  # input resolution: 16x16 patch grid
    pos_grid: int = 37  # grid the position embeddings were trained at (518 px)
    layer_norm_eps: float = 1e-6
    layerscale_init: float = 1.0


@dataclass
class TactileConfig:
    enabled: bool = True
    encoder: DinoConfig = field(default_factory=DinoConfig)
    pool: int = 3  # CLS + pool x pool adaptive-average-pooled patch tokens per view
    n_latent: int = 10  # latent tactile tokens z (paper: 10; reference configs: 5)
    predictor_layers: int = 2
    predictor_heads: int = 8
    predictor_ff_mult: int = 4
    z_gate: bool = False  # optional learned scalar gate on z_proj(z)
    recon_field: int = 8  # Stage-1 reconstruction head predicts an 8x8 contact-change field
    recon_head: bool = False  # build tactile_recon_head (Stage-1 training only; unused when serving)

    @property
    def tokens_per_view(self) -> int:
        return 1 + self.pool * self.pool


@dataclass
class ModelConfig:
    name: str = "n0-vtla"
    vision: VisionConfig = field(default_factory=VisionConfig)
    llm: GemmaConfig = field(default_factory=GemmaConfig)
    expert: GemmaConfig = field(
        default_factory=lambda: GemmaConfig(width=1024, depth=18, mlp=4096, heads=8, kv_heads=1,
                                            head_dim=256, adarms=True)
    )
    tactile: TactileConfig = field(default_factory=TactileConfig)
    vocab_size: int = 257152
    action_horizon: int = 50
    action_dim: int = 32
    max_token_len: int = 200
    num_steps: int = 10
    time_min_period: float = 4e-3
    time_max_period: float = 4.0
    cameras: list[str] = field(default_factory=lambda: list(CAMERAS))
    tactile_views: list[str] = field(default_factory=lambda: list(TACTILE_VIEWS))

    def validate(self) -> None:
        if self.llm.depth != self.expert.depth:
            raise ValueError(f"llm.depth {self.llm.depth} != expert.depth {self.expert.depth}: "
                             "joint attention pairs layers one to one")
        for k in ("heads", "kv_heads", "head_dim"):
            if getattr(self.llm, k) != getattr(self.expert, k):
                raise ValueError(f"llm.{k} != expert.{k}: joint attention needs equal head shapes")
        if not self.expert.adarms:
            raise ValueError("expert.adarms must be true (pi0.5 time conditioning)")
        if not self.cameras:
            raise ValueError("cameras: at least one camera is required")


@dataclass
class DeployConfig:
    """What a checkpoint says about how it is served (beyond the network itself)."""

    # chunk-relative transform: a kinematics.relative spec ("world_delta", "elementwise:9,-1", ...),
    # checked by the server and every client (this package does not import kinematics)
    action_convention: str = "world_delta"
    action_space: str = "ee_pose"  # see ACTION_SPACES
    advantage_tag: bool = False  # ALTER: append "Advantage: positive" to the task prompt
    default_robot: str | None = None
    robots: dict[str, dict[str, Any]] = field(default_factory=dict)  # robot -> schema description

    def validate(self) -> None:
        if not isinstance(self.action_convention, str) or not self.action_convention:
            raise ValueError(f"action_convention: expected a convention such as 'world_delta' or "
                             f"'elementwise:9,-1', got {self.action_convention!r}")
        if self.action_space not in ACTION_SPACES:
            raise ValueError(f"action_space: expected one of {list(ACTION_SPACES)}, "
                             f"got {self.action_space!r}")


def _tiny() -> ModelConfig:
    return ModelConfig(
        name="tiny",
        vision=VisionConfig(width=64, depth=2, mlp=128, heads=2),
        llm=GemmaConfig(width=64, depth=2, mlp=128, heads=2, kv_heads=1, head_dim=16),
        expert=GemmaConfig(width=32, depth=2, mlp=64, heads=2, kv_heads=1, head_dim=16, adarms=True),
        tactile=TactileConfig(encoder=DinoConfig(width=48, depth=2, heads=2), n_latent=5,
                              predictor_heads=2),
        vocab_size=1024,  # the bundled tiny SentencePiece model
        max_token_len=96,
    )


def _tiny_train() -> ModelConfig:
    """`tiny` sized to train on a CPU: 112 px cameras and tactile (64 patches per camera, an 8x8
    tactile grid) and a 128-wide action expert.

    At `tiny`'s expert width of 32, equal to the action dim, the RMS norms in front of every expert
    block leave each action token little more than its direction, and the flow-matching loss
    stalls (8 fixed samples: 0.22 after 400 full-batch steps, against 0.03 at width 128)."""
    cfg = _tiny()
    cfg.name = "tiny-train"
    cfg.vision.image_size = 112
    cfg.tactile.encoder.image_size = 112
    cfg.expert.width = 128
    cfg.expert.mlp = 256
    return cfg


def _mid() -> ModelConfig:
    """Big enough for CPU benchmarks to mean something, small enough to run them here."""
    return ModelConfig(
        name="mid",
        vision=VisionConfig(width=384, depth=6, mlp=1536, heads=6),
        llm=GemmaConfig(width=512, depth=6, mlp=2048, heads=8, kv_heads=1, head_dim=64),
        expert=GemmaConfig(width=256, depth=6, mlp=1024, heads=8, kv_heads=1, head_dim=64, adarms=True),
        tactile=TactileConfig(encoder=DinoConfig(width=384, depth=12, heads=6), n_latent=10,
                              predictor_heads=8),
        vocab_size=1024,
    )


def _n0vtla() -> ModelConfig:
    return ModelConfig(name="n0-vtla")


def _pi05() -> ModelConfig:
    cfg = ModelConfig(name="pi05")
    cfg.tactile.enabled = False
    return cfg


PRESETS = {"tiny": _tiny, "tiny-train": _tiny_train, "mid": _mid, "n0-vtla": _n0vtla, "pi05": _pi05}


def preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        raise ValueError(f"preset: unknown {name!r}, expected one of {sorted(PRESETS)}")
    return PRESETS[name]()


def apply_overrides(obj: Any, overrides: dict[str, Any], path: str = "") -> Any:
    """Return a copy of dataclass `obj` with nested `overrides` applied; unknown keys are errors."""
    obj = copy.deepcopy(obj)
    names = {f.name for f in dataclasses.fields(obj)}
    for key, value in overrides.items():
        where = f"{path}{key}"
        if key not in names:
            raise ValueError(f"config override {where!r}: no such field (expected one of {sorted(names)})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, dict):
                raise ValueError(f"config override {where!r}: expected an object, got {value!r}")
            value = apply_overrides(current, value, where + ".")
        setattr(obj, key, value)
    return obj


def config_to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def _from_dict(cls: type, data: dict[str, Any]) -> Any:
    return apply_overrides(cls(), data)


def load_config_json(path: str | Path) -> tuple[ModelConfig, DeployConfig]:
    """Read a checkpoint's config.json into the network and deployment configs."""
    data = json.loads(Path(path).read_text())
    deploy_keys = {f.name for f in dataclasses.fields(DeployConfig)}
    unknown = sorted(set(data) - {"preset", "model", "overrides", "cameras", "tactile_views"} - deploy_keys)
    if unknown:
        raise ValueError(f"{path}: unknown field(s) {unknown}")
    if "preset" not in data and "model" not in data:
        raise ValueError(f"{path}: expected 'model' (the written-out network) or 'preset'")
    # a fully written-out config wins over preset + overrides (its "preset" is then only its name)
    model_cfg = _from_dict(ModelConfig, data["model"]) if "model" in data else preset(data["preset"])
    model_cfg = apply_overrides(model_cfg, data.get("overrides", {}))
    for key in ("cameras", "tactile_views"):
        if key in data:
            setattr(model_cfg, key, list(data[key]))
    deploy = _from_dict(DeployConfig, {k: v for k, v in data.items() if k in deploy_keys})
    model_cfg.validate()
    deploy.validate()
    return model_cfg, deploy


def dump_config_json(path: str | Path, cfg: ModelConfig, deploy: DeployConfig) -> None:
    data = {"preset": cfg.name, "model": config_to_dict(cfg), **config_to_dict(deploy)}
    Path(path).write_text(json.dumps(data, indent=2) + "\n")
