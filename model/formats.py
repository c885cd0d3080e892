"""Checkpoint directories as the projects that wrote them lay them out, detected by their own files.

- `n0-vtla` (this project): config.json with `model` or `preset`; statistics in
  assets/<robot>/norm_stats.json.
- `openpi` (a PyTorch conversion): config.json holding exactly openpi's converter fields; the
  network from `paligemma_variant` and `action_expert_variant`; statistics in
  assets/<asset_id>/norm_stats.json (openpi's own format).
- `lerobot` (a LeRobot `pi05` policy directory): config.json with `"type": "pi05"`; the network
  from the PI05Config fields; statistics from the normalizer step that policy_preprocessor.json
  names.

openpi's converter (`examples/convert_jax_model_to_pytorch.py`) writes only action_dim,
action_horizon, the two Gemma variants and the precision; the vision tower of every openpi and
LeRobot pi0.5 is SigLIP So400m/14 at 224 px and the cameras are openpi's three. Neither family
records its action convention or action space: for openpi they follow from the asset id (the
training config's robot, `OPENPI_ASSETS`), for LeRobot the convention is absolute unless the
config asks for relative actions. What the files do not say must be given (`n0-serve
--action-convention / --action-space`); nothing falls back to a preset. Every config field a
family does not define, or that this project cannot honour, is an error that names it.

Torch-free: a server reads this before it builds anything.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.config import (
    CAMERAS,
    DeployConfig,
    GemmaConfig,
    ModelConfig,
    VisionConfig,
    load_config_json,
)
from model.preprocess import NormStats

CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
UNSPECIFIED = "unspecified"  # an action space the checkpoint does not state

# openpi `models/gemma.py` get_config (width, depth, mlp, heads, kv heads, head dim).
GEMMA_VARIANTS = {
    "dummy": (64, 4, 128, 8, 1, 16),
    "gemma_300m": (1024, 18, 4096, 8, 1, 256),
    "gemma_2b": (2048, 18, 16384, 8, 1, 256),
}
PALIGEMMA_VOCAB = 257_152
SIGLIP_SO400M = VisionConfig(width=1152, depth=27, mlp=4304, heads=16, patch=14, image_size=224)

# openpi's training configs by asset id: what their actions are (src/openpi/training/config.py).
OPENPI_ASSETS: dict[str, tuple[str, str, str]] = {
    "trossen": ("elementwise:6,-1,6,-1", "joint", "pi05_aloha: two 6-joint arms + grippers, joint deltas"),
}
OPENPI_FIELDS = ("action_dim", "action_horizon", "paligemma_variant", "action_expert_variant", "precision")
# Fields that mean a reference N0-VTLA training config rather than an openpi conversion.
REFERENCE_FIELDS = (
    "n_latent",
    "predictor_arch",
    "z_gate_zero_init",
    "tactile_predictor_enabled",
    "tactile_mode",
    "tactile_pool_grid",
    "predictor_n_layers",
    "tactile_image_keys",
)

# LeRobot PI05Config (src/lerobot/policies/pi05/configuration_pi05.py) + PreTrainedConfig fields.
# Read: used to build the model or the deployment; checked: must hold the value given; training:
# only affect training and are accepted as they are.
LEROBOT_READ = (
    "type",
    "paligemma_variant",
    "action_expert_variant",
    "chunk_size",
    "max_state_dim",
    "max_action_dim",
    "num_inference_steps",
    "min_period",
    "max_period",
    "image_resolution",
    "empty_cameras",
    "tokenizer_max_length",
    "input_features",
    "output_features",
    "normalization_mapping",
    "use_relative_actions",
    "relative_exclude_joints",
    "action_feature_names",
    "dtype",
    "n_action_steps",
)
LEROBOT_CHECKED: dict[str, Any] = {
    "n_obs_steps": 1,
    "use_visual_memory": False,
    "use_proprioceptive_memory": False,
    "rtc_config": None,
}
LEROBOT_TRAINING = (
    "device",
    "use_amp",
    "use_peft",
    "push_to_hub",
    "repo_id",
    "private",
    "tags",
    "license",
    "pretrained_path",
    "pretrained_revision",
    "time_sampling_beta_alpha",
    "time_sampling_beta_beta",
    "time_sampling_scale",
    "time_sampling_offset",
    "gradient_checkpointing",
    "compile_model",
    "compile_mode",
    "freeze_vision_encoder",
    "train_expert_only",
    "optimizer_lr",
    "optimizer_betas",
    "optimizer_eps",
    "optimizer_weight_decay",
    "optimizer_grad_clip_norm",
    "scheduler_warmup_steps",
    "scheduler_decay_steps",
    "scheduler_decay_lr",
    "memory_frames",
    "memory_stride",
    "memory_temporal_attention_every",
    "rtc_training_max_delay",
)
LEROBOT_IMAGE_PREFIX = "observation.images."
LEROBOT_PREPROCESSOR = "policy_preprocessor.json"
LEROBOT_ROBOT = "lerobot"  # the statistics' name: a LeRobot directory names no robot


class CheckpointFormatError(ValueError):
    """A checkpoint directory this project cannot read as it is; the message says what and why."""


@dataclass
class CheckpointInfo:
    """What a checkpoint directory says, whatever family wrote it."""

    family: str
    directory: Path
    model: ModelConfig
    deploy: DeployConfig
    norm_stats: dict[str, dict[str, NormStats]] | None = None  # None: read assets/ (n0-vtla, openpi)
    details: dict[str, Any] = field(default_factory=dict)  # for the start-up log line

    def describe(self) -> str:
        m, d = self.model, self.deploy
        tactile = (
            f"tactile on ({len(m.tactile_views)} views, {m.tactile.n_latent} latents)"
            if m.tactile.enabled
            else "tactile off"
        )
        extra = "".join(f", {k} {v}" for k, v in self.details.items())
        return (
            f"{self.family} checkpoint {self.directory}: llm {m.llm.width}x{m.llm.depth}, expert "
            f"{m.expert.width}x{m.expert.depth}, vision {m.vision.width}x{m.vision.depth} at "
            f"{m.vision.image_size} px, {tactile}, cameras {list(m.cameras)}, horizon {m.action_horizon}, "
            f"convention {d.action_convention}, action space {d.action_space}{extra}"
        )


def read_checkpoint(
    directory: str | Path, *, action_convention: str | None = None, action_space: str | None = None
) -> CheckpointInfo:
    """Detect the family of `directory` and read its configuration (no weights are read).

    `action_convention` / `action_space` supply what the directory does not record (and must
    agree with what it does record)."""
    directory = Path(directory)
    config_path = directory / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointFormatError(f"checkpoint {directory}: missing {CONFIG_FILE}")
    if not (directory / WEIGHTS_FILE).is_file():
        raise CheckpointFormatError(f"checkpoint {directory}: missing {WEIGHTS_FILE}")
    try:
        data = json.loads(config_path.read_text())
    except json.JSONDecodeError as exc:
        raise CheckpointFormatError(f"{config_path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict):
        raise CheckpointFormatError(f"{config_path}: expected a JSON object")
    if "type" in data:
        info = _lerobot(directory, data)
    elif "model" in data or "preset" in data:
        info = _n0(directory, config_path)
    elif any(k in data for k in REFERENCE_FIELDS):
        info = _reference(directory, data)
    elif "paligemma_variant" in data:
        info = _openpi(directory, data)
    else:
        raise CheckpointFormatError(
            f"{config_path}: not a checkpoint config this project knows (expected this project's 'model'/"
            f"'preset', openpi's {list(OPENPI_FIELDS)}, or LeRobot's 'type': 'pi05'); "
            f"it has {sorted(data)[:12]}"
        )
    _apply_deploy_overrides(info, action_convention, action_space)
    return info


# ------------------------------------------------------------------------------------ families
def _n0(directory: Path, config_path: Path) -> CheckpointInfo:
    model_cfg, deploy = load_config_json(config_path)
    return CheckpointInfo("n0-vtla", directory, model_cfg, deploy)


def gemma_variant(variant: Any, what: str, adarms: bool) -> GemmaConfig:
    if isinstance(variant, str) and variant.endswith("_lora"):
        raise CheckpointFormatError(
            f"{what} {variant!r}: LoRA variants are not supported (merge the adapters "
            f"into the weights and name the base variant)"
        )
    if variant not in GEMMA_VARIANTS:
        raise CheckpointFormatError(
            f"{what}: unknown Gemma variant {variant!r}, expected one of {sorted(GEMMA_VARIANTS)}"
        )
    width, depth, mlp, heads, kv_heads, head_dim = GEMMA_VARIANTS[variant]
    return GemmaConfig(
        width=width, depth=depth, mlp=mlp, heads=heads, kv_heads=kv_heads, head_dim=head_dim, adarms=adarms
    )


def pi05_config(
    name: str, llm: GemmaConfig, expert: GemmaConfig, horizon: Any, action_dim: Any, where: str
) -> ModelConfig:
    if not isinstance(horizon, int) or isinstance(horizon, bool) or horizon < 1:
        raise CheckpointFormatError(f"{where} action horizon: expected a positive integer, got {horizon!r}")
    if action_dim != 32:
        raise CheckpointFormatError(
            f"{where} action dim: expected 32 (the pi0.5 container), got {action_dim!r}"
        )
    cfg = ModelConfig(
        name=name,
        vision=VisionConfig(**vars(SIGLIP_SO400M)),
        llm=llm,
        expert=expert,
        vocab_size=PALIGEMMA_VOCAB,
        action_horizon=horizon,
        action_dim=32,
        cameras=list(CAMERAS),
    )
    cfg.tactile.enabled = False
    cfg.tactile_views = []
    cfg.validate()
    return cfg


def _check_fields(
    data: dict[str, Any], where: str, known: tuple[str, ...], checked: dict[str, Any], what: str
) -> None:
    """Refuse a field the family does not define (`known` + `checked`), and a checked field whose
    value is not the one this project serves."""
    unknown = sorted(k for k in data if k not in known and k not in checked)
    if unknown:
        raise CheckpointFormatError(f"{where}: unknown field(s) {unknown} (not {what})")
    for key, expected in checked.items():
        if key in data and data[key] != expected:
            raise CheckpointFormatError(f"{where} {key}: only {expected!r} is supported, got {data[key]!r}")


def _pi05_from(data: dict[str, Any], name: str, where: str, horizon_key: str, dim_key: str) -> ModelConfig:
    """The pi0.5 network a family's config names: its two Gemma variants, horizon and action dim."""
    return pi05_config(
        name,
        gemma_variant(data.get("paligemma_variant", "gemma_2b"), f"{where} paligemma_variant", False),
        gemma_variant(
            data.get("action_expert_variant", "gemma_300m"), f"{where} action_expert_variant", True
        ),
        data.get(horizon_key, 50),
        data.get(dim_key, 32),
        where,
    )


def _openpi(directory: Path, data: dict[str, Any]) -> CheckpointInfo:
    where = f"{directory / CONFIG_FILE} (openpi)"
    _check_fields(data, where, OPENPI_FIELDS, {}, "one of the fields openpi's converter writes")
    missing = [k for k in OPENPI_FIELDS if k not in data]
    if missing:
        raise CheckpointFormatError(f"{where}: missing field(s) {missing}")
    if data["precision"] not in ("float32", "bfloat16"):
        raise CheckpointFormatError(
            f"{where} precision: expected 'float32' or 'bfloat16', got {data['precision']!r}"
        )
    cfg = _pi05_from(data, "openpi-pi05", where, "action_horizon", "action_dim")
    deploy, details = _asset_actions(directory, OPENPI_ASSETS)
    return CheckpointInfo("openpi", directory, cfg, deploy, None, details)


def _lerobot(directory: Path, data: dict[str, Any]) -> CheckpointInfo:
    where = f"{directory / CONFIG_FILE} (LeRobot)"
    if data["type"] != "pi05":
        raise CheckpointFormatError(
            f"{where} type: {data['type']!r} is not served (this project serves LeRobot's 'pi05' policies)"
        )
    _check_fields(
        data,
        where,
        (*LEROBOT_READ, *LEROBOT_TRAINING),
        LEROBOT_CHECKED,
        "a PI05Config field this project knows",
    )
    if data.get("max_state_dim", 32) != 32:
        raise CheckpointFormatError(f"{where} max_state_dim: expected 32, got {data['max_state_dim']!r}")
    resolution = data.get("image_resolution", [224, 224])
    if not (isinstance(resolution, list) and len(resolution) == 2 and resolution[0] == resolution[1]):
        raise CheckpointFormatError(f"{where} image_resolution: expected a square [S, S], got {resolution!r}")
    cfg = _pi05_from(data, "lerobot-pi05", where, "chunk_size", "max_action_dim")
    cfg.vision.image_size = int(resolution[0])
    cfg.max_token_len = int(data.get("tokenizer_max_length", 200))
    cfg.num_steps = int(data.get("num_inference_steps", 10))
    cfg.time_min_period = float(data.get("min_period", 4e-3))
    cfg.time_max_period = float(data.get("max_period", 4.0))
    features = data.get("input_features") or {}
    cameras = [
        k[len(LEROBOT_IMAGE_PREFIX) :]
        for k, v in features.items()
        if k.startswith(LEROBOT_IMAGE_PREFIX) and isinstance(v, dict) and v.get("type") == "VISUAL"
    ]
    cameras += [f"empty_camera_{i}" for i in range(int(data.get("empty_cameras", 0)))]
    if not cameras:
        raise CheckpointFormatError(f"{where} input_features: no observation.images.* camera")
    cfg.cameras = cameras
    mapping = data.get("normalization_mapping", {"STATE": "QUANTILES", "ACTION": "QUANTILES"})
    for kind in ("STATE", "ACTION"):
        if mapping.get(kind) != "QUANTILES":
            raise CheckpointFormatError(
                f"{where} normalization_mapping.{kind}: only QUANTILES (pi0.5's) is "
                f"supported, got {mapping.get(kind)!r}"
            )
    convention = "absolute"
    if data.get("use_relative_actions"):
        convention = ""  # its mask is defined by feature names: must be given
    action_dim = ((data.get("output_features") or {}).get("action") or {}).get("shape", [None])[0]
    deploy = DeployConfig(action_convention=convention, action_space=UNSPECIFIED, default_robot=LEROBOT_ROBOT)
    stats = _lerobot_stats(directory)
    details = {"robot action dims": action_dim, "statistics": f"{LEROBOT_PREPROCESSOR} normalizer"}
    return CheckpointInfo("lerobot", directory, cfg, deploy, {LEROBOT_ROBOT: stats}, details)


def _lerobot_stats(directory: Path) -> dict[str, NormStats]:
    """state / actions quantiles from the normalizer step named in policy_preprocessor.json."""
    from safetensors.numpy import load_file

    pipeline_path = directory / LEROBOT_PREPROCESSOR
    if not pipeline_path.is_file():
        raise CheckpointFormatError(
            f"{directory}: missing {LEROBOT_PREPROCESSOR} (LeRobot saves the normalizer "
            f"statistics with the policy's pre-processor)"
        )
    pipeline = json.loads(pipeline_path.read_text())
    steps = [s for s in pipeline.get("steps", []) if s.get("registry_name") == "normalizer_processor"]
    if len(steps) != 1 or not steps[0].get("state_file"):
        raise CheckpointFormatError(
            f"{pipeline_path}: expected one normalizer_processor step with a state_file"
        )
    state_file = directory / steps[0]["state_file"]
    if not state_file.is_file():
        raise CheckpointFormatError(f"{pipeline_path}: its normalizer state {state_file.name} is missing")
    tensors = load_file(str(state_file))
    out = {}
    for ours, theirs in (("state", "observation.state"), ("actions", "action")):
        try:
            q01, q99 = tensors[f"{theirs}.q01"], tensors[f"{theirs}.q99"]
        except KeyError as exc:
            raise CheckpointFormatError(
                f"{state_file}: no {exc.args[0]!r} (QUANTILES needs q01 and q99)"
            ) from None
        mean = tensors.get(f"{theirs}.mean", np.zeros_like(q01))
        std = tensors.get(f"{theirs}.std", np.ones_like(q01))
        out[ours] = NormStats(
            q01=q01.reshape(-1), q99=q99.reshape(-1), mean=mean.reshape(-1), std=std.reshape(-1)
        )
    return out


def _apply_deploy_overrides(info: CheckpointInfo, convention: str | None, space: str | None) -> None:
    deploy = info.deploy
    for name, given in (("action_convention", convention), ("action_space", space)):
        if given is None:
            continue
        recorded = getattr(deploy, name)
        if recorded not in ("", UNSPECIFIED) and recorded != given:
            raise CheckpointFormatError(
                f"--{name.replace('_', '-')} {given}: the {info.family} checkpoint records {recorded!r}"
            )
        setattr(deploy, name, given)
    if not deploy.action_convention:
        hint = (
            "; openpi's configs: pi05_aloha elementwise:6,-1,6,-1, DROID joint position elementwise:7,-1, "
            "pi05_droid and pi05_libero absolute"
            if info.family == "openpi"
            else ""
        )
        raise CheckpointFormatError(
            f"the {info.family} checkpoint {info.directory} does not record its action "
            f"convention: pass --action-convention (world_delta, body, absolute or "
            f"elementwise:MASK){hint}"
        )


# The reference N0-VTLA's N0VTLAConfig (a Pi0Config) as its config.json spells it. Read: mapped onto
# the network; checked: only the given value is served; training: accepted as they are.
REFERENCE_READ = (
    "action_dim",
    "action_horizon",
    "max_token_len",
    "paligemma_variant",
    "action_expert_variant",
    "tactile_predictor_enabled",
    "n_latent",
    "tactile_pool_grid",
    "predictor_n_layers",
    "predictor_n_heads",
    "predictor_arch",
    "z_gate_zero_init",
    "tactile_image_keys",
    "stage1_pretrain_enabled",
    "stage1_recon_grid",
)
REFERENCE_CHECKED: dict[str, Any] = {
    "pi05": True,
    "tactile_mode": "latent",
    "g_to_expert": False,
    "use_tactile": False,
    "tactile_single_token": False,
    "discrete_state_input": True,
    "input_res_mode": "off",
    "expert_vision_type": None,
    "expert_vision_path": None,
}
REFERENCE_TRAINING = (
    "dtype",
    "predictor_loss_weight",
    "vl_dropout_prob",
    "use_prefix_cache",
    "stage1_lambda_rec",
    "stage1_temperature",
    "pytorch_compile_mode",
    "low_cpu_mem_usage",
    "input_res_content_box",
    "input_res_topq",
    "input_res_pool",
    "input_res_tau",
    "input_res_tau_floor",
    "input_res_na_hist",
    "input_res_stats",
    "input_res_sibling",
    "model_type",
)
# The reference's training configs by asset id (its n0vtla/training/config.py).
REFERENCE_ASSETS: dict[str, tuple[str, str, str]] = {
    "flexiv_vision_reference": ("elementwise:9,-1", "ee_pose", "Flexiv single arm, end-effector deltas"),
    "canonical_tactile_task": ("elementwise:9,-1,9,-1", "ee_pose", "vtla_tactile_posttrain, two arms"),
    "sim_single_arm_norm": ("elementwise:7,-1", "joint", "sim_single_arm_tactile, 7 joints + gripper"),
    "n0_insert_hole_norm": ("elementwise:7,-1", "joint", "sim_single_arm_tactile, 7 joints + gripper"),
    "sim_dual_arm_norm": ("elementwise:7,-1,7,-1", "joint", "sim_dual_arm_tactile, 2 x (7 joints + gripper)"),
    "n0_dual_bowl_place_stack_norm": ("elementwise:7,-1,7,-1", "joint", "sim_dual_arm_tactile"),
}


def _asset_actions(directory: Path, table: dict[str, tuple[str, str, str]]) -> tuple[DeployConfig, dict]:
    """The statistics' asset ids, and the actions a known asset id's training config defines."""
    assets = directory / "assets"
    ids = (
        sorted(p.parent.relative_to(assets).as_posix() for p in assets.rglob("norm_stats.json"))
        if assets.is_dir()
        else []
    )
    deploy = DeployConfig(
        action_convention="", action_space=UNSPECIFIED, default_robot=ids[0] if len(ids) == 1 else None
    )
    known = [table[i] for i in ids if i in table]
    details: dict[str, Any] = {"robots": ids or "none (assets/<asset_id>/norm_stats.json missing)"}
    if len({k[:2] for k in known}) == 1:
        deploy.action_convention, deploy.action_space = known[0][0], known[0][1]
        details["actions"] = known[0][2]
    return deploy, details


def _reference(directory: Path, data: dict[str, Any]) -> CheckpointInfo:
    where = f"{directory / CONFIG_FILE} (reference N0-VTLA)"
    _check_fields(
        data,
        where,
        (*REFERENCE_READ, *REFERENCE_TRAINING),
        REFERENCE_CHECKED,
        "an N0VTLAConfig field this project knows",
    )
    arch = data.get("predictor_arch", "joint_kv")
    if data.get("tactile_predictor_enabled", False) and arch != "tactile_kv":
        raise CheckpointFormatError(
            f"{where} predictor_arch: only 'tactile_kv' (K/V = g, the released configs') "
            f"is served, got {arch!r}"
        )
    cfg = _pi05_from(data, "reference-n0-vtla", where, "action_horizon", "action_dim")
    cfg.max_token_len = int(data.get("max_token_len", cfg.max_token_len))
    tac = cfg.tactile
    tac.enabled = bool(data.get("tactile_predictor_enabled", False))
    tac.n_latent = int(data.get("n_latent", 5))
    tac.pool = int(data.get("tactile_pool_grid", 3))
    tac.predictor_layers = int(data.get("predictor_n_layers", 2))
    tac.predictor_heads = int(data.get("predictor_n_heads", 8))
    tac.z_gate = bool(data.get("z_gate_zero_init", False))
    tac.recon_head = bool(data.get("stage1_pretrain_enabled", False))
    tac.recon_field = int(data.get("stage1_recon_grid", tac.recon_field))
    if "tactile_image_keys" in data:
        cfg.tactile_views = [str(k) for k in data["tactile_image_keys"]]
    cfg.validate()
    deploy, details = _asset_actions(directory, REFERENCE_ASSETS)
    return CheckpointInfo("reference", directory, cfg, deploy, None, details)


# ------------------------------------------------------------------------------------ tokenizer
TOKENIZER_NAMES = ("tokenizer.model", "paligemma_tokenizer.model", "tokenizer/tokenizer.model")
HF_TOKENIZER_REPO = "models--google--paligemma-3b-pt-224"


def tokenizer_candidates(directory: Path | None) -> list[Path]:
    """Where a PaliGemma SentencePiece model is looked for, in order: the checkpoint directory,
    the local Hugging Face cache of google/paligemma-3b-pt-224 (what LeRobot fetches), openpi's
    download cache (gs://big_vision/paligemma_tokenizer.model)."""
    out = [directory / name for name in TOKENIZER_NAMES] if directory is not None else []
    hf_home = Path(
        os.environ.get("HF_HUB_CACHE")
        or Path(os.environ.get("HF_HOME", Path.home() / ".cache" / "huggingface")) / "hub"
    )
    out += sorted((hf_home / HF_TOKENIZER_REPO / "snapshots").glob("*/tokenizer.model"))
    openpi_home = Path(os.environ.get("OPENPI_DATA_HOME", Path.home() / ".cache" / "openpi"))
    out.append(openpi_home / "big_vision" / "paligemma_tokenizer.model")
    return out


def find_tokenizer(directory: Path | None, explicit: str | Path | None = None) -> Path | None:
    """The tokenizer file to use: `explicit` (must exist), else the first candidate that exists."""
    if explicit is not None:
        path = Path(explicit)
        if not path.is_file():
            raise CheckpointFormatError(f"--tokenizer {path}: no such file (a SentencePiece .model file)")
        return path
    return next((p for p in tokenizer_candidates(directory) if p.is_file()), None)
