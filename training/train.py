"""Training: the paper's three-stage latent-tactile recipe (and the free-latent variant) on LeRobot data.

    stage 1     only the tactile predictor, tactile_proj and the reconstruction head train:
                symmetric InfoNCE between h(z) and h(z*) + λ_rec · L1 of the coarse contact-change field
    stage 2     only z_proj and the action expert train; the prefix is hidden from the expert's suffix
                queries, so the action loss must go through z
    stage 3     everything but the frozen DINOv2 backbone trains on the action loss, prefix visible
    free        one joint stage like 3 (no Stage-1 terms, no masking), usually from a fresh pathway

The action loss is openpi's flow matching: x_t = t·noise + (1−t)·actions, target u = noise − actions,
t ~ Beta(1.5, 1)·0.999 + 0.001, MSE over the (H, 32) chunk with padded steps masked out.

    n0-train --data DATASET --out DIR --stage 1|2|3|free --init PRESET_OR_DIR --steps N ...
    n0-stats --data DATASET --out DIR            (normalization statistics only)
    torchrun --nproc_per_node=N -m training.train ...  (DDP; see docs/training.md)
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn
from tqdm import tqdm

import model as n0
from client.cli import interrupts_deferred
from episodes.dataset import DatasetError, LeRobotDataset, open_dataset
from kinematics.relative import DEFAULT_CONVENTION
from model.checkpoint import SafetensorsFile, build_model
from model.config import PRESETS, DeployConfig, ModelConfig, load_config_json, preset
from model.dinov2 import hub_to_hf_keys
from model.n0vtla import N0VTLA
from model.preprocess import NormStats, Preprocessor, PromptTokenizer, save_norm_stats
from model.tactile import TactileReconHead, pool_tokens
from training.cli import STAGES, TrainConfig, TrainingInterrupted, per_dataset, targets_for
from training.data import TrainingData, compute_norm_stats, split_episodes
from training.losses import LossSettings, TrainStep, future_target, latent_of, prefix_of, to_device

LOG_FILE = "train_log.jsonl"
STATE_FILE = "train_state.pt"  # beside an intermediate checkpoint: the step and the optimizer, for --resume
CHECKPOINTS = "checkpoints"

# Parameter-name prefixes that train in each stage; the DINOv2 backbone is never among them.
STAGE1_TRAINABLE = ("tactile_predictor.", "tactile_encoder.tactile_proj.", "tactile_recon_head.")
# The action expert = the Gemma expert stack with its flow-matching input/output and time projections.
EXPERT = ("expert.", "action_in_proj.", "action_out_proj.", "time_mlp_in.", "time_mlp_out.")
STAGE2_TRAINABLE = ("z_proj.", "z_gate", *EXPERT)
FROZEN_ALWAYS = ("tactile_encoder.backbone.",)


# ===================================================================================== stages
def is_trainable(name: str, stage: str) -> bool:
    """Whether parameter `name` trains in `stage`."""
    if stage not in STAGES:
        raise ValueError(f"stage: expected one of {STAGES}, got {stage!r}")
    if name.startswith(FROZEN_ALWAYS):
        return False
    if stage == "1":
        return name.startswith(STAGE1_TRAINABLE)
    if stage == "2":
        return name.startswith(STAGE2_TRAINABLE)
    return not name.startswith("tactile_recon_head.")  # 3 / free: no loss reaches the Stage-1 head


def set_stage(model: N0VTLA, stage: str) -> list[str]:
    """Set requires_grad for `stage`; returns the trainable parameter names."""
    names = []
    for name, p in model.named_parameters():
        p.requires_grad_(is_trainable(name, stage))
        if p.requires_grad:
            names.append(name)
    if not names:
        raise ValueError(f"stage {stage}: no trainable parameters in this model")
    return names


def _load_backbone(model: N0VTLA, path: str | Path) -> None:
    """DINOv2 weights (HF or torch-hub names) into the tactile encoder's frozen backbone."""
    with SafetensorsFile(path) as f:
        names = f.keys()
        state = {k: f.read(k) for k in names}
    if any(k in ("cls_token", "pos_embed") or k.startswith("blocks.") for k in state):
        state = hub_to_hf_keys(state)
    backbone = model.tactile_encoder.backbone
    backbone.load_state_dict({k: v.to(backbone.embeddings.cls_token.dtype) for k, v in state.items()})
    model.tactile_encoder.clear_cache()


def _graft_tactile(base: N0VTLA, device: str, seed: int) -> N0VTLA:
    """A fresh tactile pathway grafted onto a checkpoint trained without one (the paper's setting)."""
    cfg = base.config
    cfg.tactile.enabled = True
    model = build_model(cfg, device=device, dtype=torch.float32, seed=seed, deploy=base.deploy)
    missing, unexpected = model.load_state_dict(base.state_dict(), strict=False)
    new = ("tactile_", "z_proj.", "z_gate")
    if unexpected or any(not k.startswith(new) for k in missing):
        raise ValueError(f"grafting a tactile pathway: unexpected {unexpected}, missing "
                         f"{[k for k in missing if not k.startswith(new)]}")
    if model.z_gate is not None:
        # The reference's z_gate_zero_init: a grafted pathway starts muted, so the first step's
        # suffix is exactly the base policy's and touch enters only as the gate learns to open.
        with torch.no_grad():
            model.z_gate.zero_()
    model.checkpoint_dir = base.checkpoint_dir
    return model


def build_for_stage(init: str | Path | ModelConfig, stage: str, *, tactile: bool = True,
                    device: str = "cpu", seed: int = 0,
                    tactile_backbone: str | Path | None = None) -> N0VTLA:
    """The model a stage starts from, in fp32, train mode, requires_grad set for the stage.

    `init`: a preset, a config JSON file (as a checkpoint's config.json: preset + overrides + cameras ...)
    or a ModelConfig (random init), or a checkpoint dir. Stage 1 adds a reconstruction
    head if there is none; the other stages drop it (Stage-1-only, never served). A checkpoint
    without a tactile pathway gets a freshly initialized one when the stage trains it.
    """
    if stage not in STAGES:
        raise ValueError(f"stage: expected one of {STAGES}, got {stage!r}")
    if isinstance(init, (str, Path)) and str(init).endswith(".json") and Path(init).is_file():
        init = load_config_json(init)[0]
    if isinstance(init, ModelConfig) or (isinstance(init, str) and init in PRESETS):
        cfg = copy.deepcopy(init) if isinstance(init, ModelConfig) else preset(init)
        cfg.tactile.enabled = tactile
        cfg.tactile.recon_head = stage == "1" and tactile
        model = build_model(cfg, device=device, dtype=torch.float32, seed=seed)
    else:
        model = n0.load(init, device=device, dtype=torch.float32)
        if tactile and not model.tactile_enabled:
            if stage == "2":
                raise ValueError(f"stage 2 needs a tactile pathway trained in stage 1; {init} has none")
            model = _graft_tactile(model, device, seed)
        elif not tactile and model.tactile_enabled:
            raise ValueError(f"--tactile off: {init} has a tactile pathway; start from a preset or a "
                             "checkpoint trained without one")
    if stage in ("1", "2") and not model.tactile_enabled:
        raise ValueError(f"stage {stage} trains the tactile pathway; it needs --tactile on")
    if tactile_backbone is not None and model.tactile_enabled:
        _load_backbone(model, tactile_backbone)
    tac = model.config.tactile
    if stage == "1" and model.tactile_recon_head is None:
        tac.recon_head = True
        model.tactile_recon_head = TactileReconHead(tac, model.config.llm.width).to(device)
    elif stage != "1" and model.tactile_enabled and model.tactile_recon_head is not None:
        tac.recon_head = False
        model.tactile_recon_head = None
    set_stage(model, stage)
    return model.train()


# ===================================================================================== evaluation
def retrieval_top1(queries: Tensor, targets: Tensor, pool_size: int, seed: int = 0) -> float:
    """Top-1 accuracy of matching each query to its own target by cosine similarity, within random
    pools of `pool_size` (queries[i] belongs to targets[i]); chance is 1 / pool_size."""
    n = queries.shape[0]
    if pool_size < 2 or n < pool_size:
        raise ValueError(f"retrieval: need pool_size >= 2 and at least pool_size samples, got "
                         f"pool_size {pool_size}, {n} samples")
    q = F.normalize(queries.float(), dim=-1)
    k = F.normalize(targets.float(), dim=-1)
    order = torch.randperm(n, generator=torch.Generator().manual_seed(seed))
    hits = []
    for start in range(0, n - pool_size + 1, pool_size):
        idx = order[start:start + pool_size]
        sims = q[idx] @ k[idx].T
        hits.append((sims.argmax(dim=1) == torch.arange(pool_size)).float())
    return float(torch.cat(hits).mean())


@torch.no_grad()
def stage1_retrieval(model: N0VTLA, data: TrainingData, pool_size: int = 32, batch_size: int = 16,
                     seed: int = 0, device: str = "cpu") -> dict[str, float]:
    """Held-out retrieval (paper: 92.3% predictor vs 57% current encoding vs 3.2% chance).

    Pooled z (the predictor) and pooled g (the current tactile encoding alone, masked mean over
    its tokens) each rank the pooled future targets z*; rows whose future is clamped are skipped.
    """
    was_training = model.training
    model.eval()
    zs, gs, ts = [], [], []
    loader = torch.utils.data.DataLoader(data, batch_size=batch_size, shuffle=False)
    for raw in loader:
        batch = to_device(raw, device)
        valid = batch["future_valid"]
        if not bool(valid.any()):
            continue
        prefix = prefix_of(model, batch)
        z = latent_of(model, prefix, batch)
        g, g_mask = model.encode_tactile(valid.shape[0], batch["tactile"], batch["tactile_mask"], None)
        w = g_mask.float()[..., None]
        g_pooled = (g.float() * w).sum(1) / w.sum(1).clamp(min=1.0)
        zs.append(pool_tokens(z.float())[valid].cpu())
        gs.append(g_pooled[valid].cpu())
        ts.append(pool_tokens(future_target(model, batch))[valid].cpu())
    model.train(was_training)
    if not zs:
        raise ValueError("retrieval: no held-out sample has an unclamped future target")
    z, g, t = torch.cat(zs), torch.cat(gs), torch.cat(ts)
    return {"pool_size": pool_size, "samples": int(z.shape[0]), "chance": 1.0 / pool_size,
            "top1_predictor": retrieval_top1(z, t, pool_size, seed),
            "top1_current_encoding": retrieval_top1(g, t, pool_size, seed)}


# ===================================================================================== loop
def lr_at(step: int, cfg: TrainConfig) -> float:
    """Linear warmup to cfg.lr, then cosine decay to cfg.lr * min_lr_ratio at cfg.steps."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = min(1.0, (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup))
    floor = cfg.lr * cfg.min_lr_ratio
    return floor + (cfg.lr - floor) * 0.5 * (1 + math.cos(math.pi * progress))


def _distributed() -> tuple[int, int, int]:
    """(rank, local_rank, world_size); initializes the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0")), world


def _barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def _device(cfg: TrainConfig, local_rank: int) -> str:
    if cfg.device != "auto":
        return cfg.device
    if torch.cuda.is_available():
        torch.cuda.set_device(local_rank)
        return f"cuda:{local_rank}"
    return "cpu"


def open_datasets(roots: str | Path | list[str]) -> list[LeRobotDataset]:
    """The dataset(s) a run trains on; several must agree on robot type and frame rate."""
    datasets = [open_dataset(r) for r in ([roots] if isinstance(roots, (str, Path)) else roots)]
    if not datasets:
        raise ValueError("data: expected at least one dataset root")
    first = datasets[0]
    for ds in datasets[1:]:
        for what, mine, theirs in (("robot_type", ds.info.get("robot_type"), first.info.get("robot_type")),
                                   ("fps", ds.fps, first.fps)):
            if mine != theirs:
                raise DatasetError(f"{ds.root}: {what} {mine!r} differs from {first.root}'s {theirs!r}; "
                                   "datasets trained on together must share robot type and frame rate")
    return datasets


def dataset_robot(dataset_root: str | Path, robot: str | None = None) -> str:
    """The asset id the stats are filed under: given, else info.json robot_type, else the folder name."""
    if robot:
        return robot
    ds = open_dataset(dataset_root)
    return str(ds.info.get("robot_type") or ds.root.name)


def write_stats(dataset_root: str | Path | list[str], out: str | Path, horizon: int, convention: str,
                robot: str | None = None, max_frames: int | None = None,
                episodes: list[int] | list[list[int]] | None = None,
                target: str = "executed") -> tuple[str, dict[str, NormStats], Path]:
    """Compute chunk-relative statistics and write <out>/assets/<robot>/norm_stats.json (several
    dataset roots: the statistics of their union, ``episodes`` one list per root)."""
    robot = dataset_robot(dataset_root if isinstance(dataset_root, (str, Path)) else dataset_root[0], robot)
    stats = compute_norm_stats(dataset_root, horizon, convention, episodes=episodes, max_frames=max_frames,
                               target=target)
    return robot, stats, save_norm_stats(out, robot, stats)


def _tokenizer_for(model: N0VTLA) -> PromptTokenizer:
    return Preprocessor.from_checkpoint(model.checkpoint_dir, model.config, model.deploy).tokenizer


def _batches(loader: torch.utils.data.DataLoader, sampler: Any) -> Iterator[dict]:
    epoch = 0
    while True:
        if hasattr(sampler, "set_epoch"):
            sampler.set_epoch(epoch)
        yield from loader
        epoch += 1


def save_checkpoint(model: N0VTLA, directory: str | Path, tokenizer: PromptTokenizer, robot: str,
                    stats: dict[str, NormStats]) -> None:
    n0.save(model, directory, tokenizer_path=tokenizer.path, norm_stats={robot: stats})


@dataclass
class _Corpus:
    """The datasets of one run with what is derived from them: per-dataset train/held-out episodes,
    the robot name, the convention, the normalization statistics and the preprocessor."""

    cfg: TrainConfig
    datasets: list[LeRobotDataset]
    splits: list[tuple[list[int], list[int]]]
    robot: str
    convention: str
    stats: dict[str, Any]
    tokenizer: PromptTokenizer
    pre: Preprocessor

    def part(self, i: int, *, future: bool, chunk_weight: int = 1, target: str = "executed",
             held: bool = False, frames: str = "all") -> TrainingData:
        """Dataset ``i``'s training samples (``held``: its held-out episodes, or its training ones
        when it holds none out)."""
        cfg = self.cfg
        train_eps, held_eps = self.splits[i]
        return TrainingData(self.datasets[i], self.pre, self.robot, convention=self.convention,
                            episodes=(held_eps or train_eps) if held else train_eps, tactile=cfg.tactile,
                            future=future, future_offset=cfg.future_offset, recon_mode=cfg.recon_mode,
                            cache_dir=cfg.cache_dir, decode=False, chunk_weight=chunk_weight, target=target,
                            advantage=cfg.advantage and not held, advantage_dropout=cfg.advantage_dropout,
                            frames=frames)


def _open_corpus(cfg: TrainConfig, model: N0VTLA) -> _Corpus:
    """Open the datasets, compute the statistics over the training episodes, and give the model the
    deployment config it will be saved with."""
    convention = cfg.convention or model.deploy.action_convention
    datasets = open_datasets(cfg.data)
    robot = dataset_robot(datasets[0].root, cfg.robot)
    splits = [split_episodes(ds.episodes, cfg.holdout) for ds in datasets]
    if cfg.norm_stats == "init":
        stats = _init_stats(model, robot)
    else:
        stats = compute_norm_stats(datasets, model.config.action_horizon, convention,
                                   episodes=[train for train, _ in splits], max_frames=cfg.max_stats_frames,
                                   seed=cfg.seed, target=cfg.target)
    # Trained advantage-conditioned, the checkpoint asks for the positive tag at deployment.
    model.deploy = DeployConfig(
        action_convention=convention, advantage_tag=model.deploy.advantage_tag or cfg.advantage,
        default_robot=robot,
        robots={robot: {"dataset": "+".join(ds.root.name for ds in datasets), "fps": datasets[0].fps,
                        "dims": stats["actions"].dim, "horizon": model.config.action_horizon}})
    tokenizer = _tokenizer_for(model)
    pre = Preprocessor(model.config, model.deploy, tokenizer, {robot: stats})
    return _Corpus(cfg, datasets, splits, robot, convention, stats, tokenizer, pre)


def _init_stats(model: N0VTLA, robot: str) -> dict[str, NormStats]:
    """The --init checkpoint's own statistics for `robot` (--norm-stats init)."""
    from model.preprocess import load_norm_stats

    if model.checkpoint_dir is None:
        raise ValueError("--norm-stats init: --init is not a checkpoint (a preset or a config has no "
                         "statistics)")
    stored = load_norm_stats(model.checkpoint_dir)
    if robot not in stored:
        raise ValueError(f"--norm-stats init: {model.checkpoint_dir} has statistics for {sorted(stored)}, "
                         f"not for robot {robot!r}")
    return stored[robot]


def _prepared(parts: list[TrainingData], main: bool, cache_dir: str | None) -> torch.utils.data.Dataset:
    """Decode every part once (rank 0 fills the disk cache, the others then read it; in memory each
    rank its own) and join them."""
    for part in parts:
        if main or cache_dir is None:
            part.prepare(progress=main)
    _barrier()
    return _joined(parts)


def _joined(parts: list[TrainingData]) -> torch.utils.data.Dataset:
    for part in parts:
        part.prepare()
    return parts[0] if len(parts) == 1 else torch.utils.data.ConcatDataset(parts)


def _loader(data: torch.utils.data.Dataset, cfg: TrainConfig, world: int, device: str, seed: int
            ) -> tuple[torch.utils.data.DataLoader, Any]:
    if len(data) < cfg.batch_size * world:
        raise ValueError(f"dataset has {len(data)} frames, fewer than one global batch "
                         f"({cfg.batch_size} x {world})")
    if world > 1:
        sampler = torch.utils.data.distributed.DistributedSampler(data, shuffle=True, seed=seed)
    else:
        sampler = torch.utils.data.RandomSampler(data, generator=torch.Generator().manual_seed(seed))
    loader = torch.utils.data.DataLoader(data, batch_size=cfg.batch_size, sampler=sampler, drop_last=True,
                                         num_workers=cfg.workers, pin_memory=device.startswith("cuda"),
                                         persistent_workers=cfg.workers > 0)
    return loader, sampler


def last_checkpoint(out: str | Path) -> tuple[Path, int] | None:
    """The newest intermediate checkpoint under ``out`` that --resume can continue from (its state
    file is written last, so a checkpoint cut off while saving is not one), with its step."""
    found = []
    for state in Path(out, CHECKPOINTS).glob(f"step_*/{STATE_FILE}"):
        try:
            found.append((int(state.parent.name.removeprefix("step_")), state.parent))
        except ValueError:
            continue
    if not found:
        return None
    step, directory = max(found)
    return directory, step


def _resume_point(cfg: TrainConfig) -> tuple[Path, int] | None:
    if not cfg.resume:
        return None
    out = Path(cfg.out)
    if (out / "train_config.json").is_file():
        raise ValueError(f"--resume: {out} holds a finished run (train_config.json); nothing to resume")
    found = last_checkpoint(out)
    if found is None:
        raise ValueError(f"--resume: {out} has no checkpoint to continue from ({CHECKPOINTS}/step_N/"
                         f"{STATE_FILE}); run without --resume")
    if found[1] >= cfg.steps:
        raise ValueError(f"--steps {cfg.steps}: {found[0]} is at step {found[1]} already; give a larger "
                         "total to train on")
    return found


def train(cfg: TrainConfig) -> Path:
    """Run one stage; returns the output checkpoint directory (also written every save_every steps,
    and at Ctrl-C, to <out>/checkpoints/step_NNNNNN with the optimizer state, which --resume
    continues from). A run that fails or is interrupted before anything is saved leaves no --out
    behind (if it created it)."""
    out = Path(cfg.out)
    created = not out.exists()
    saved: list[Path] = []
    try:
        return _train(cfg, saved)
    except BaseException:
        if created and not saved and int(os.environ.get("RANK", "0")) == 0:
            shutil.rmtree(out, ignore_errors=True)
        raise


def _train(cfg: TrainConfig, saved: list[Path]) -> Path:
    rank, local_rank, world = _distributed()
    main = rank == 0
    device = _device(cfg, local_rank)
    resume = _resume_point(cfg)
    start = 0 if resume is None else resume[1]
    # A resumed run draws new noise and a new data order (the saved run's are not replayed).
    torch.manual_seed(cfg.seed + rank + 7919 * start)
    np.random.seed(cfg.seed + rank + 7919 * start)
    out = Path(cfg.out)
    if main:
        out.mkdir(parents=True, exist_ok=True)

    if resume is None:
        model = build_for_stage(cfg.init, cfg.stage, tactile=cfg.tactile, device=device, seed=cfg.seed,
                                tactile_backbone=cfg.tactile_backbone)
    else:
        model = build_for_stage(resume[0], cfg.stage, tactile=cfg.tactile, device=device, seed=cfg.seed)
    corpus = _open_corpus(cfg, model)
    targets = targets_for(cfg.target, len(corpus.datasets))
    frames = per_dataset(cfg.frames, len(corpus.datasets), "--frames")
    parts = [corpus.part(i, future=cfg.stage == "1", chunk_weight=cfg.chunk_weight, target=targets[i],
                         frames=frames[i]) for i in range(len(corpus.datasets))]
    data = _prepared(parts, main, cfg.cache_dir)
    loader, sampler = _loader(data, cfg, world, device, seed=cfg.seed + start)

    step_module: nn.Module = TrainStep(model, cfg.stage, LossSettings(cfg.temperature, cfg.lambda_rec))
    if world > 1:
        step_module = nn.parallel.DistributedDataParallel(
            step_module, device_ids=[local_rank] if device.startswith("cuda") else None)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay,
                                  eps=1e-8)
    if resume is not None:
        state = torch.load(resume[0] / STATE_FILE, map_location=device, weights_only=True)
        optimizer.load_state_dict(state["optimizer"])
    bf16 = cfg.bf16 == "on" or (cfg.bf16 == "auto" and device.startswith("cuda"))
    if main:
        frames = sum(ep.length for part in parts for ep in part.episodes)
        weighting = (f", {len(data)} samples an epoch (chunk frames x{cfg.chunk_weight})"
                     if cfg.chunk_weight > 1 else
                     f", {len(data)} samples (recorded chunks, or frames, per --target {cfg.target})"
                     if "recorded" in targets else "")
        episodes = sum(len(part.episodes) for part in parts)
        print(f"stage {cfg.stage}: {sum(p.numel() for p in params):,} trainable parameters, {frames} frames"
              f"{weighting} ({episodes} episodes of {len(parts)} dataset(s)), robot {corpus.robot!r}, "
              f"convention {corpus.convention}, device {device}{' bf16' if bf16 else ''}, world {world}"
              + ("" if resume is None else f"; resuming {resume[0]} at step {start}"), flush=True)

    def save(directory: Path) -> None:
        save_checkpoint(model, directory, corpus.tokenizer, corpus.robot, corpus.stats)

    def save_step(steps_done: int) -> Path:
        """An intermediate checkpoint with what --resume needs, its state file last (a checkpoint
        cut off while saving has none, and --resume passes it by)."""
        directory = out / CHECKPOINTS / f"step_{steps_done:06d}"
        with interrupts_deferred():
            save(directory)
            tmp = directory / f".{STATE_FILE}.tmp"
            torch.save({"step": steps_done, "optimizer": optimizer.state_dict()}, tmp)
            tmp.replace(directory / STATE_FILE)
        saved.append(directory)
        return directory

    log_file = (out / LOG_FILE).open("a") if main else None
    # Rank 0 only, and there on a terminal only (disable=None).
    bar = tqdm(total=cfg.steps, initial=start, disable=True if not main else None, desc=f"stage {cfg.stage}")
    batches = _batches(loader, sampler)
    window_start, window_loss, window_n = time.perf_counter(), 0.0, 0
    done = start
    try:
        for step in range(start, cfg.steps):
            for group in optimizer.param_groups:
                group["lr"] = lr_at(step, cfg)
            batch = to_device(next(batches), device)
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
                loss, loss_terms = step_module(batch)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip))
            optimizer.step()
            done = step + 1
            window_loss += float(loss.detach())
            window_n += 1
            bar.update(1)
            bar.set_postfix(loss=f"{window_loss / window_n:.4f}")
            last = step + 1 == cfg.steps
            if main and ((step + 1) % cfg.log_every == 0 or last):
                elapsed = time.perf_counter() - window_start
                record = {"step": step + 1, "loss": window_loss / window_n, "lr": lr_at(step, cfg),
                          "grad_norm": grad_norm, "steps_per_s": window_n / elapsed,
                          "samples_per_s": window_n * cfg.batch_size * world / elapsed, **loss_terms}
                log_file.write(json.dumps(record) + "\n")
                log_file.flush()
                window_start, window_loss, window_n = time.perf_counter(), 0.0, 0
            if main and cfg.save_every and (step + 1) % cfg.save_every == 0 and not last:
                save_step(step + 1)
    except KeyboardInterrupt:
        bar.close()
        kept = None
        if main:
            log_file.close()
            # The steps done since the last save are kept; with none, the last checkpoint holds them.
            if done > start and not (saved and saved[-1].name == f"step_{done:06d}"):
                kept = save_step(done)
            elif saved:
                kept = saved[-1]
            elif resume is not None:
                kept = resume[0]
        raise TrainingInterrupted(done, None if kept is None else str(kept)) from None
    bar.close()
    if main:
        with interrupts_deferred():
            save(out)
            (out / "train_config.json").write_text(json.dumps(asdict(cfg), indent=2) + "\n")
        saved.append(out)
        print(f"saved checkpoint {out} (step {done} of {cfg.steps}; log {out / LOG_FILE})", flush=True)
        if cfg.eval_retrieval:
            held_out = [corpus.part(i, future=True, held=True) for i in range(len(corpus.datasets))]
            result = stage1_retrieval(model, _joined(held_out), cfg.pool_size, device=device)  # rank 0 only
            result["held_out"] = all(bool(held_eps) for _, held_eps in corpus.splits)
            (out / "retrieval.json").write_text(json.dumps(result, indent=2) + "\n")
            print(json.dumps(result))
        log_file.close()
    _barrier()
    return out


# ===================================================================================== CLI
def write_stats_cli(args: argparse.Namespace) -> Path:
    """n0-stats and n0-train --stats-only (parsed by training.cli)."""
    horizon = args.horizon if getattr(args, "horizon", None) else None
    convention = args.convention
    if horizon is None or convention is None:
        if args.init in PRESETS:
            horizon = horizon or preset(args.init).action_horizon
            convention = convention or DEFAULT_CONVENTION
        else:
            path = Path(args.init)
            m_cfg, deploy = load_config_json(path if path.suffix == ".json" else path / "config.json")
            horizon = horizon or m_cfg.action_horizon
            convention = convention or deploy.action_convention
    roots = args.data if isinstance(args.data, list) else [args.data]
    train_eps = [split_episodes(ds.episodes, args.holdout)[0] for ds in open_datasets(roots)]
    robot, stats, path = write_stats(roots if len(roots) > 1 else roots[0], args.out, horizon, convention,
                                     args.robot, args.max_stats_frames,
                                     train_eps if len(roots) > 1 else train_eps[0], args.target)
    a = stats["actions"]
    print(f"{path}: robot {robot!r}, {a.dim} dims, horizon {horizon}, {convention}; "
          f"actions q01 {np.round(a.q01, 4).tolist()} q99 {np.round(a.q99, 4).tolist()}")
    return path


if __name__ == "__main__":  # torchrun --nproc_per_node=N -m training.train ...
    from training.cli import main

    main()
