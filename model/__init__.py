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

from pathlib import Path
from typing import Any

import torch

from model.checkpoint import CheckpointError, build_model, load_model, save_model
from model.config import PRESETS, ModelConfig, preset
from model.n0vtla import N0VTLA, Prefix

__all__ = ["N0VTLA", "PRESETS", "CheckpointError", "ModelConfig", "Prefix", "load", "save"]


def load(checkpoint_dir_or_preset: str | Path, device: str = "cpu", dtype: torch.dtype | str | None = None,
         seed: int = 0, tactile_backbone: str | Path | None = None) -> N0VTLA:
    """A preset name builds a randomly initialized model; a directory loads strictly.

    dtype None means bf16 on CUDA and fp32 elsewhere. The module comes back in eval mode with
    `.config`, `.deploy` and `.checkpoint_dir` (None for presets) set.
    """
    name = str(checkpoint_dir_or_preset)
    if isinstance(checkpoint_dir_or_preset, str) and name in PRESETS:
        return build_model(preset(name), device=device, dtype=dtype, seed=seed)
    path = Path(checkpoint_dir_or_preset)
    if not path.is_dir():
        raise ValueError(f"checkpoint: {name!r} is neither a preset ({sorted(PRESETS)}) nor a directory")
    return load_model(path, device=device, dtype=dtype, tactile_backbone=tactile_backbone)


def save(model: N0VTLA, directory: str | Path, tokenizer_path: str | Path | None = None,
         norm_stats: dict[str, Any] | None = None) -> None:
    """Write a checkpoint directory that `load` reads back (openpi / LeRobot key layout)."""
    save_model(model, directory, tokenizer_path=tokenizer_path, norm_stats=norm_stats)
