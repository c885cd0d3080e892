"""N0-VTLA in plain PyTorch.

    model.load("tiny")                 a preset, randomly initialized (seeded, deterministic)
    model.load("path/to/checkpoint")   config.json + model.safetensors, loaded strictly
    model.save(m, "path/to/checkpoint", tokenizer_path=..., norm_stats={robot: stats})

Map of the package: siglip.py (vision tower), gemma.py (Gemma stacks and the joint
prefix/suffix attention), tactile.py + dinov2.py (tactile encoder, predictor), n0vtla.py (the
policy: prefix, latent, suffix, masks, sampler), checkpoint.py (safetensors I/O, key layout),
config.py (presets, config.json), preprocess.py (images, prompts, normalization).
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import TYPE_CHECKING, Any

from model.config import PRESETS, ModelConfig, preset

if TYPE_CHECKING:
    import torch

    from model.checkpoint import CheckpointError
    from model.n0vtla import N0VTLA, Prefix

__all__ = ["N0VTLA", "PRESETS", "CheckpointError", "ModelConfig", "Prefix", "load", "save"]

# torch is imported on first use, so that `model.config` (and a CLI's --help) loads without it.
_LAZY = {"N0VTLA": "model.n0vtla", "Prefix": "model.n0vtla", "CheckpointError": "model.checkpoint"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'model' has no attribute {name!r}")


def load(checkpoint_dir_or_preset: str | Path, device: str = "cpu", dtype: torch.dtype | str | None = None,
         seed: int = 0, tactile_backbone: str | Path | None = None, *, action_convention: str | None = None,
         action_space: str | None = None) -> N0VTLA:
    """A preset name builds a randomly initialized model; a directory (this project's, an openpi
    conversion, a LeRobot pi05: model.formats) loads strictly.

    dtype None means bf16 on CUDA and fp32 elsewhere. `action_convention` / `action_space` supply
    what a directory does not record. The module comes back in eval mode with `.config`,
    `.deploy`, `.checkpoint_dir` and `.checkpoint_info` (None for presets) set.
    """
    from model.checkpoint import build_model, load_model

    name = str(checkpoint_dir_or_preset)
    if isinstance(checkpoint_dir_or_preset, str) and name in PRESETS:
        return build_model(preset(name), device=device, dtype=dtype, seed=seed)
    path = Path(checkpoint_dir_or_preset)
    if not path.is_dir():
        raise ValueError(f"checkpoint: {name!r} is neither a preset ({sorted(PRESETS)}) nor a directory")
    return load_model(path, device=device, dtype=dtype, tactile_backbone=tactile_backbone,
                      action_convention=action_convention, action_space=action_space)


def save(model: N0VTLA, directory: str | Path, tokenizer_path: str | Path | None = None,
         norm_stats: dict[str, Any] | None = None) -> None:
    """Write a checkpoint directory that `load` reads back (openpi / LeRobot key layout)."""
    from model.checkpoint import save_model

    save_model(model, directory, tokenizer_path=tokenizer_path, norm_stats=norm_stats)
