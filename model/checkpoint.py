"""Checkpoint directories: strict safetensors loading, saving, and building models in place.

A checkpoint directory holds

    model.safetensors              weights, openpi / LeRobot pi0.5 key layout (+ tactile modules)
    config.json                    model/config.py dump_config_json
    assets/<robot>/norm_stats.json openpi normalization statistics (model/preprocess.py)
    tokenizer.model                PaliGemma SentencePiece model
    tactile_backbone.safetensors   optional: DINOv2 weights (HF or torch-hub names) when
                                   model.safetensors has no tactile_encoder.backbone.* keys

Models are built on the meta device and every tensor is read straight into place (one tensor
at a time, cast on the way), so loading never holds a second copy of the weights.

Loading is strict: every key must be a parameter of the model and every parameter must be in
the checkpoint, with the same shape. The only tolerated differences are the known layouts of
published checkpoints: LeRobot's `model.` prefix, transformers < 4.52 names, openpi's tied
`paligemma.lm_head` standing in for `embed_tokens`, the unused `gemma_expert.lm_head`, a
Stage-1 `tactile_recon_head` when the config does not build one, and the reference N0-VTLA's
`tactile_prior.*` (the predictor's old name) and `tactile_encoder.imagenet_mean/std` buffers.
"""

from __future__ import annotations

import json
import math
import shutil
import struct
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from model.config import DeployConfig, ModelConfig, dump_config_json
from model.dinov2 import hub_to_hf_keys
from model.formats import CONFIG_FILE, WEIGHTS_FILE, CheckpointFormatError, read_checkpoint
from model.n0vtla import N0VTLA, init_state_bin_embeddings, init_weights, parameter_dtypes
from model.preprocess import TINY_VOCAB_SIZE, NormStats, PromptTokenizer, save_norm_stats

TOKENIZER_FILE = "tokenizer.model"
TACTILE_BACKBONE_FILE = "tactile_backbone.safetensors"

# Our module names -> openpi checkpoint names (prefix pairs; everything else is named alike).
NAME_MAP = (
    ("vision.", "paligemma_with_expert.paligemma.model.vision_tower.vision_model."),
    ("projector.", "paligemma_with_expert.paligemma.model.multi_modal_projector.linear."),
    ("llm.", "paligemma_with_expert.paligemma.model.language_model."),
    ("expert.", "paligemma_with_expert.gemma_expert.model."),
)
_PALI = "paligemma_with_expert.paligemma."
# transformers < 4.52 layout -> the openpi (transformers 4.53) layout.
LEGACY_RENAMES = (
    (_PALI + "language_model.model.", _PALI + "model.language_model."),
    (_PALI + "language_model.lm_head.", _PALI + "lm_head."),
    (_PALI + "vision_tower.", _PALI + "model.vision_tower."),
    (_PALI + "multi_modal_projector.", _PALI + "model.multi_modal_projector."),
)
TIED_LM_HEAD = _PALI + "lm_head.weight"  # tied to embed_tokens in PaliGemma
EMBED_TOKENS = _PALI + "model.language_model.embed_tokens.weight"
EXPERT_LM_HEAD = "paligemma_with_expert.gemma_expert.lm_head.weight"  # never used by pi0.5
LEROBOT_PREFIX = "model."
TACTILE_BACKBONE = "tactile_encoder.backbone."
RECON_HEAD = "tactile_recon_head."
TACTILE_PREDICTOR = "tactile_predictor."
LEGACY_PREDICTOR = "tactile_prior."  # the reference N0-VTLA's earlier name of the predictor
# The reference's tactile encoder saves ImageNet mean/std buffers it uses only for uint8 input; the
# served input is the float contact difference, never normalized (FACTS: no ImageNet normalization).
REFERENCE_BUFFERS = ("tactile_encoder.imagenet_mean", "tactile_encoder.imagenet_std")


class CheckpointError(ValueError):
    """A checkpoint that does not match the model; the message names every offending key."""


def to_checkpoint_name(name: str) -> str:
    for ours, theirs in NAME_MAP:
        if name.startswith(ours):
            return theirs + name[len(ours):]
    return name


def from_checkpoint_name(key: str) -> str:
    for ours, theirs in NAME_MAP:
        if key.startswith(theirs):
            return ours + key[len(theirs):]
    return key


# -------------------------------------------------------------------- safetensors I/O
_DTYPES = {
    "F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
    "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
    "BOOL": torch.bool,
}
_DTYPE_NAMES = {v: k for k, v in _DTYPES.items()}


class SafetensorsFile:
    """Reads one tensor at a time with plain file reads (no memory map, so pages of tensors
    already consumed do not stay resident)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._file = open(self.path, "rb")  # noqa: SIM115 - closed by close()/__exit__
        size = self.path.stat().st_size
        head = self._file.read(8)
        if len(head) != 8:
            raise CheckpointError(f"{self.path}: not a safetensors file (shorter than 8 bytes)")
        (n,) = struct.unpack("<Q", head)
        if n > size - 8:
            raise CheckpointError(f"{self.path}: header length {n} exceeds the file size {size}")
        try:
            header = json.loads(self._file.read(n))
        except json.JSONDecodeError as e:
            raise CheckpointError(f"{self.path}: unreadable safetensors header ({e})") from None
        self.metadata = header.pop("__metadata__", None) or {}
        self._base = 8 + n
        self._info: dict[str, tuple[torch.dtype, tuple[int, ...], int, int]] = {}
        for key, info in header.items():
            if info.get("dtype") not in _DTYPES:
                raise CheckpointError(f"{self.path}: tensor {key!r} has unsupported dtype "
                                      f"{info.get('dtype')!r}")
            dtype, shape = _DTYPES[info["dtype"]], tuple(info["shape"])
            begin, end = info["data_offsets"]
            nbytes = math.prod(shape) * dtype.itemsize
            if end - begin != nbytes or self._base + end > size:
                raise CheckpointError(f"{self.path}: tensor {key!r} has inconsistent offsets "
                                      f"[{begin}, {end}) for shape {shape} {info['dtype']}")
            self._info[key] = (dtype, shape, begin, end)

    def keys(self) -> list[str]:
        return list(self._info)

    def shape(self, key: str) -> tuple[int, ...]:
        return self._info[key][1]

    def read(self, key: str) -> Tensor:
        """The tensor on the CPU in its stored dtype."""
        dtype, shape, begin, end = self._info[key]
        buf = torch.empty(end - begin, dtype=torch.uint8)
        self._file.seek(self._base + begin)
        got = self._file.readinto(memoryview(buf.numpy()))
        if got != end - begin:
            raise CheckpointError(f"{self.path}: tensor {key!r} is truncated ({got} of {end - begin} bytes)")
        return buf.view(dtype).reshape(shape)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> SafetensorsFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_safetensors(path: str | Path, specs: Mapping[str, tuple[tuple[int, ...], torch.dtype]],
                      tensor: Callable[[str], Tensor], metadata: Mapping[str, str] | None = None) -> None:
    """Write a safetensors file tensor by tensor: `specs` gives each name's shape and dtype up
    front (for the header), `tensor(name)` produces it when its turn comes."""
    header: dict[str, Any] = {}
    if metadata:
        header["__metadata__"] = dict(metadata)
    offset = 0
    names = sorted(specs)
    for name in names:
        shape, dtype = specs[name]
        nbytes = math.prod(shape) * dtype.itemsize
        header[name] = {"dtype": _DTYPE_NAMES[dtype], "shape": list(shape),
                        "data_offsets": [offset, offset + nbytes]}
        offset += nbytes
    blob = json.dumps(header, separators=(",", ":")).encode()
    blob += b" " * (-len(blob) % 8)  # keep the data 8-byte aligned, as safetensors does
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(blob)))
        f.write(blob)
        for name in names:
            shape, dtype = specs[name]
            t = tensor(name).detach()
            if tuple(t.shape) != tuple(shape) or t.dtype != dtype:
                raise ValueError(f"write_safetensors: {name!r} produced {tuple(t.shape)} {t.dtype}, "
                                 f"declared {tuple(shape)} {dtype}")
            t = t.to("cpu").contiguous()
            f.write(memoryview(t.reshape(-1).view(torch.uint8).numpy()))


# -------------------------------------------------------------------- building in place
def resolve_dtype(dtype: torch.dtype | str | None, device: str | torch.device) -> torch.dtype:
    """None or 'auto' -> bf16 on CUDA, fp32 elsewhere; strings 'float32'/'fp32'/'bfloat16'/'bf16'."""
    if dtype is None or dtype == "auto":
        return torch.bfloat16 if torch.device(device).type == "cuda" else torch.float32
    names = {"float32": torch.float32, "fp32": torch.float32,
             "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}
    if isinstance(dtype, str):
        if dtype not in names:
            raise ValueError(f"dtype: expected one of {sorted(names)}, got {dtype!r}")
        dtype = names[dtype]
    if dtype not in (torch.float32, torch.bfloat16):
        raise ValueError(f"dtype: expected torch.float32 or torch.bfloat16, got {dtype}")
    return dtype


def _set_parameter(model: nn.Module, name: str, value: Tensor) -> None:
    module_name, _, leaf = name.rpartition(".")
    module = model.get_submodule(module_name) if module_name else model
    setattr(module, leaf, nn.Parameter(value, requires_grad=False))


def _on_meta(cfg: ModelConfig) -> N0VTLA:
    with torch.device("meta"):
        return N0VTLA(cfg)


def _finish(model: N0VTLA, deploy: DeployConfig, checkpoint_dir: Path | None) -> N0VTLA:
    left = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    if left:
        raise CheckpointError(f"tensors left unmaterialized: {left}")
    model.deploy = deploy
    model.checkpoint_dir = checkpoint_dir
    model.checkpoint_info = None  # set by load_model: what model.formats detected
    if model.tactile_enabled:
        model.tactile_encoder.clear_cache()
    return model.eval()


def build_model(cfg: ModelConfig, device: str | torch.device = "cpu", dtype: torch.dtype | str | None = None,
                seed: int = 0, deploy: DeployConfig | None = None) -> N0VTLA:
    """A randomly initialized model (deterministic for a seed), built tensor by tensor."""
    dtype = resolve_dtype(dtype, device)
    model = _on_meta(cfg)
    for name, target in parameter_dtypes(model, dtype).items():
        shape = model.get_parameter(name).shape
        _set_parameter(model, name, torch.empty(shape, dtype=target, device=device))
    init_weights(model, torch.Generator().manual_seed(seed))
    if cfg.vocab_size == TINY_VOCAB_SIZE:  # the bundled tokenizer
        bin_ids = PromptTokenizer.bundled_tiny().state_bin_ids()
        if bin_ids is not None:  # one piece per state bin
            init_state_bin_embeddings(model, bin_ids)
    return _finish(model, deploy or DeployConfig(), None)


# -------------------------------------------------------------------- strict loading
class _Source:
    """Checkpoint names (canonical openpi layout) -> lazily read tensors."""

    def __init__(self):
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.readers: dict[str, Callable[[], Tensor]] = {}
        self.origin: dict[str, str] = {}  # canonical -> name as stored, for messages

    def add(self, key: str, shape: tuple[int, ...], reader: Callable[[], Tensor], stored: str) -> None:
        self.shapes[key], self.readers[key], self.origin[key] = tuple(shape), reader, stored


def _canonical(key: str, lerobot: bool) -> str:
    if lerobot:
        key = key[len(LEROBOT_PREFIX):]
    if key.startswith(LEGACY_PREDICTOR):  # older reference N0-VTLA checkpoints
        return TACTILE_PREDICTOR + key[len(LEGACY_PREDICTOR):]
    for old, new in LEGACY_RENAMES:
        if key.startswith(old):
            return new + key[len(old):]
    return key


def _weights_source(f: SafetensorsFile) -> _Source:
    names = f.keys()
    return weights_source({k: f.shape(k) for k in names}, f.read, str(f.path))


def weights_source(shapes: Mapping[str, tuple[int, ...]], read: Callable[[str], Tensor],
                   where: str) -> _Source:
    """Stored names and shapes (and how to read a tensor by its stored name) -> the canonical
    openpi layout `match_state` checks; e.g. from a safetensors header alone, to check a layout."""
    lerobot = bool(shapes) and all(k.startswith(LEROBOT_PREFIX) for k in shapes)
    source = _Source()
    for stored, shape in shapes.items():
        key = _canonical(stored, lerobot)
        if key in source.shapes:
            raise CheckpointError(f"{where}: {stored!r} and {source.origin[key]!r} both name {key!r}")
        source.add(key, tuple(shape), lambda s=stored: read(s), stored)
    return source


def _add_tactile_backbone(source: _Source, f: SafetensorsFile) -> None:
    """DINOv2 weights from their own file, in HF names or the torch-hub layout."""
    keys = f.keys()
    if any(k in ("cls_token", "pos_embed") or k.startswith("blocks.") for k in keys):
        try:
            converted = hub_to_hf_keys({k: f.read(k) for k in keys})
        except ValueError as e:
            raise CheckpointError(f"{f.path}: {e}") from None
        for k, t in converted.items():
            source.add(TACTILE_BACKBONE + k, t.shape, lambda t=t: t, f"{f.path.name}:{k}")
    else:
        for k in keys:
            source.add(TACTILE_BACKBONE + k, f.shape(k), lambda k=k: f.read(k), f"{f.path.name}:{k}")


def match_state(model: N0VTLA, source: _Source, dtype: torch.dtype, where: str) -> dict[str, str]:
    """Strictly match `source`'s names and shapes to the model's parameters (nothing is read):
    checkpoint name -> parameter name; CheckpointError naming every difference otherwise."""
    expected = {to_checkpoint_name(n): n for n in parameter_dtypes(model, dtype)}
    provided = dict(source.shapes)
    # Known, harmless differences of published checkpoints.
    if EMBED_TOKENS not in provided and TIED_LM_HEAD in provided:
        source.add(EMBED_TOKENS, provided[TIED_LM_HEAD], source.readers[TIED_LM_HEAD],
                   source.origin[TIED_LM_HEAD])
        provided[EMBED_TOKENS] = provided[TIED_LM_HEAD]
    ignored = {TIED_LM_HEAD, EXPERT_LM_HEAD, *REFERENCE_BUFFERS}
    if not any(n.startswith(RECON_HEAD) for n in expected):
        ignored |= {k for k in provided if k.startswith(RECON_HEAD)}
    missing = sorted(set(expected) - set(provided))
    unexpected = sorted(set(provided) - set(expected) - ignored)
    mismatched = []
    for key in sorted(set(expected) & set(provided)):
        want = tuple(model.get_parameter(expected[key]).shape)
        if provided[key] != want:
            mismatched.append(f"{source.origin[key]}: checkpoint {provided[key]} vs model {want}")
    if missing or unexpected or mismatched:
        lines = [f"{where} does not match the model (config {model.config.name!r}, "
                 f"tactile {'on' if model.tactile_enabled else 'off'}):"]
        if missing:
            lines.append(f"  missing ({len(missing)}): " + ", ".join(missing))
        if unexpected:
            names = ", ".join(source.origin[k] for k in unexpected)
            lines.append(f"  unexpected ({len(unexpected)}): {names}")
        if mismatched:
            lines.append(f"  shape mismatch ({len(mismatched)}): " + "; ".join(mismatched))
        raise CheckpointError("\n".join(lines))
    return expected


def load_state(model: N0VTLA, source: _Source, device: str | torch.device, dtype: torch.dtype,
               where: str) -> None:
    """Strictly match `source` to the (meta) model's parameters, then read each tensor into place."""
    expected = match_state(model, source, dtype, where)
    dtypes = parameter_dtypes(model, dtype)
    for key, name in expected.items():
        t = source.readers[key]()
        _set_parameter(model, name, t.to(device=device).to(dtypes[name]))
        del t


def load_model(directory: str | Path, device: str | torch.device = "cpu",
               dtype: torch.dtype | str | None = None, tactile_backbone: str | Path | None = None, *,
               action_convention: str | None = None, action_space: str | None = None) -> N0VTLA:
    """Load a checkpoint directory strictly: this project's, an openpi conversion or a LeRobot pi05
    (model.formats detects which). `action_convention` / `action_space` supply what the directory
    does not record. The module's `checkpoint_info` says what was detected."""
    directory = Path(directory)
    weights_path = directory / WEIGHTS_FILE
    try:
        info = read_checkpoint(directory, action_convention=action_convention, action_space=action_space)
    except CheckpointFormatError as exc:
        raise CheckpointError(str(exc)) from None
    cfg, deploy = info.model, info.deploy
    dtype = resolve_dtype(dtype, device)
    model = _on_meta(cfg)
    files = [SafetensorsFile(weights_path)]
    try:
        source = _weights_source(files[0])
        where = str(weights_path)
        has_backbone = any(k.startswith(TACTILE_BACKBONE) for k in source.shapes)
        needs_backbone = cfg.tactile.enabled and not has_backbone
        backbone_path = Path(tactile_backbone) if tactile_backbone else directory / TACTILE_BACKBONE_FILE
        if needs_backbone and backbone_path.is_file():
            files.append(SafetensorsFile(backbone_path))
            _add_tactile_backbone(source, files[1])
            where += f" + {backbone_path}"
        elif tactile_backbone is not None:
            raise CheckpointError(f"tactile_backbone {tactile_backbone}: "
                                  + ("not a file" if not backbone_path.is_file()
                                     else f"{weights_path.name} already holds {TACTILE_BACKBONE}* weights"))
        load_state(model, source, device, dtype, where)
    finally:
        for f in files:
            f.close()
    model = _finish(model, deploy, directory)
    model.checkpoint_info = info
    return model


# -------------------------------------------------------------------- saving
def write_norm_stats(directory: Path, norm_stats: Mapping[str, Mapping[str, Any]]) -> None:
    """norm_stats: robot -> {"state": NormStats | {mean, std, q01, q99}, "actions": ...}."""
    for robot, stats in norm_stats.items():
        if not isinstance(stats, Mapping):
            raise ValueError(f"norm_stats[{robot!r}]: expected a mapping with 'state' and 'actions', "
                             f"got {type(stats).__name__}")
        parsed = {}
        for key, value in stats.items():
            if isinstance(value, NormStats):
                parsed[key] = value
            elif isinstance(value, Mapping):
                parsed[key] = NormStats(**{k: np.asarray(value[k]) for k in ("q01", "q99", "mean", "std")})
            else:
                raise ValueError(f"norm_stats[{robot!r}][{key!r}]: expected NormStats or a mapping with "
                                 f"mean, std, q01, q99, got {type(value).__name__}")
        save_norm_stats(directory, robot, parsed)


def save_model(model: N0VTLA, directory: str | Path, tokenizer_path: str | Path | None = None,
               norm_stats: Mapping[str, Any] | None = None) -> None:
    """Write `model` as a checkpoint directory in the layout `load_model` reads (openpi names)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {to_checkpoint_name(n): t for n, t in model.state_dict().items()}
    specs = {k: (tuple(t.shape), t.dtype) for k, t in state.items()}
    write_safetensors(directory / WEIGHTS_FILE, specs, state.__getitem__, metadata={"format": "pt"})
    dump_config_json(directory / CONFIG_FILE, model.config, model.deploy)
    if tokenizer_path is not None:
        shutil.copyfile(tokenizer_path, directory / TOKENIZER_FILE)
    if norm_stats:
        write_norm_stats(directory, norm_stats)


def checkpoint_specs(cfg: ModelConfig, dtype: torch.dtype) -> dict[str, tuple[tuple[int, ...], torch.dtype]]:
    """Checkpoint names -> (shape, dtype) of a model built from `cfg` (no memory allocated)."""
    model = _on_meta(cfg)
    return {to_checkpoint_name(n): (tuple(model.get_parameter(n).shape), d)
            for n, d in parameter_dtypes(model, dtype).items()}
