"""`TrainConfig` and the `n0-train` / `n0-stats` command lines derived from it.

Torch-free on purpose: `--help` and argument errors answer at once, and a robot-side install
(no torch) gets a one-line hint instead of a traceback. The training loop is `training.train`.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import TYPE_CHECKING

from client.cli import (
    HelpFormatter,
    add_options,
    fail,
    interrupted,
    option,
    options_from,
    require_server_extra,
)
from kinematics.relative import check_convention
from model.config import PRESETS

if TYPE_CHECKING:
    from model.config import ModelConfig

STAGES = ("1", "2", "3", "free")
RECON_MODES = ("magnitude", "signed")
# What a sample's action chunk is: the actions executed after the frame, or the chunk recorded on it
# (a planner's or a relabelling expert's, which needs no executed future: DAgger-style data).
TARGETS = ("executed", "recorded")
# Which frames of a dataset are samples: all, or only where a chunk started (a policy served with
# full-chunk execution is asked there; a corrector's takeover starts one too): the frames a
# deployment's own decisions were made at.
FRAMES = ("all", "chunk-starts")
NORM_STATS = ("data", "init")


def check_frames(text: str) -> str:
    """`--frames`: one of FRAMES, or a comma-separated list of them."""
    for frames in text.split(","):
        if frames not in FRAMES:
            raise argparse.ArgumentTypeError(f"expected {' or '.join(FRAMES)} (or a comma-separated list, "
                                             f"one per --data), got {frames!r}")
    return text


def per_dataset(text: str, datasets: int, flag: str) -> list[str]:
    """One value of a per-dataset option (`--target`, `--frames`) for each of `datasets` datasets."""
    values = text.split(",")
    if len(values) == 1:
        return values * datasets
    if len(values) != datasets:
        raise ValueError(f"{flag}: {len(values)} values given ({text!r}) for {datasets} --data; give one, or "
                         "one per --data")
    return values


def check_targets(text: str) -> str:
    """`--target`: one of TARGETS, or a comma-separated list of them."""
    for target in text.split(","):
        if target not in TARGETS:
            raise argparse.ArgumentTypeError(f"expected {' or '.join(TARGETS)} (or a comma-separated list, "
                                             f"one per --data), got {target!r}")
    return text


def targets_for(target: str, datasets: int) -> list[str]:
    """The target of each of `datasets` datasets from `--target` (one value, or one per dataset)."""
    targets = target.split(",")
    if len(targets) == 1:
        return targets * datasets
    if len(targets) != datasets:
        raise ValueError(f"target: {len(targets)} targets given ({target!r}) for {datasets} --data; give "
                         "one, or one per --data")
    for t in targets:
        if t not in TARGETS:
            raise ValueError(f"target: expected one of {TARGETS} each, got {t!r}")
    return targets


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C during `train`: the steps done and the checkpoint that keeps them (None: none yet)."""

    def __init__(self, step: int, checkpoint: str | None) -> None:
        super().__init__(step, checkpoint)
        self.step, self.checkpoint = step, checkpoint

    def __str__(self) -> str:
        if self.checkpoint is None:
            return f"after {self.step} steps, before any checkpoint; nothing saved"
        return (f"after {self.step} steps; checkpoint {self.checkpoint} keeps them; the same command with "
                "--resume continues from it")


ADVANTAGE_DROPOUT = 0.3  # ALTER: the share of samples trained without their advantage tag


def _convention(text: str) -> str:
    try:
        return check_convention(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _on_off(value: str) -> bool:
    return value == "on"


def _data_roots(roots: list[str]) -> str | list[str]:
    return roots[0] if len(roots) == 1 else roots


@dataclass
class TrainConfig:
    """One training run (one stage of the recipe, or free-latent training). See docs/training.md."""

    data: str | list[str] = option(
        help="LeRobot dataset root (v3.0 or v2.1); repeat to train on several together (statistics of "
             "their union; --holdout applies to each)", action="append", convert=_data_roots)
    out: str = option(help="output checkpoint directory")
    stage: str = option("3", "recipe stage: 1 (tactile latent: InfoNCE + reconstruction), 2 (expert "
                        "reads z), 3 (joint fine-tuning) or free (actions only, z free)", choices=STAGES)
    # preset, checkpoint dir, or a ModelConfig (random init)
    init: str | ModelConfig = option("tiny", f"what to start from: a preset {sorted(PRESETS)}, a config "
                                     "JSON (random init) or a checkpoint directory")
    steps: int = option(1000, "optimizer steps")
    batch_size: int = option(8, "samples per step, per process")
    # openpi's fine-tuning peak; from-scratch small models want ~3e-4
    lr: float = option(2.5e-5, "peak learning rate (after warmup)")
    min_lr_ratio: float = option(0.1, "the cosine schedule decays to lr * this at the last step")
    warmup: int = option(100, "linear warmup steps")
    weight_decay: float = option(1e-10, "AdamW weight decay (openpi's)")
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = option(1.0, "clip the gradient norm to this")
    tactile: bool = option(True, "train with the tactile pathway (off: the base pi0.5 policy)",
                           choices=("on", "off"), convert=_on_off, cli_default="on")
    tactile_backbone: str | None = option(None, "DINOv2 safetensors for a freshly grafted tactile pathway")
    robot: str | None = option(None, "asset id the statistics are stored under (default: the dataset's "
                               "info.json robot_type)")
    # None: the init checkpoint's, else world_delta
    convention: str | None = option(None, "chunk-relative convention of the targets: world_delta, body, "
                                    "absolute or elementwise:MASK (openpi's delta mask, e.g. "
                                    "elementwise:9,-1; default: the init checkpoint's, world_delta for "
                                    "a preset)", type=_convention)
    # None: the action horizon (paper H = 50)
    future_offset: int | None = option(None, "frames ahead of the future tactile target z* (Stage 1; "
                                       "default: the action horizon)", type=int)
    temperature: float = option(0.07, "InfoNCE temperature (Stage 1)")
    lambda_rec: float = option(0.5, "weight of the tactile reconstruction loss (Stage 1)")
    recon_mode: str = option("magnitude", "reconstruction target: the contact field's magnitude or its "
                             "signed value (Stage 1)", flag="--recon", choices=RECON_MODES)
    holdout: float = option(0.0, "fraction of each dataset's episodes held out for evaluation")
    cache_dir: str | None = option(None, "decoded-frame cache directory (default: in memory)")
    workers: int = option(0, "DataLoader worker processes")
    log_every: int = option(10, "log a line every N steps")
    save_every: int = option(0, "also save a checkpoint every N steps (0: only at the end)")
    bf16: str = option("auto", "bfloat16 autocast: auto = on CUDA only", choices=("auto", "on", "off"))
    device: str = option("auto", "auto, cpu, cuda or cuda:N")
    seed: int = option(0, "seed of the initialization, sampling and noise")
    max_stats_frames: int | None = option(200_000, "frames sampled for the normalization statistics",
                                          type=int)
    eval_retrieval: bool = option(False, "after training, Stage-1 retrieval top-1 on the held-out episodes")
    pool_size: int = option(32, "candidate pool of the retrieval evaluation")
    # A policy served with full-chunk execution is only ever asked at the frames where the
    # demonstrator planned; between them a chunk target also holds the next plan's start.
    chunk_weight: int = option(1, "repeat the frames carrying a recorded action.chunk this many times per "
                               "epoch")
    target: str = option("executed", "action target: the actions executed after each frame, or the chunk "
                         "recorded on it (action.chunk; only frames carrying one are trained on); one for "
                         "every --data, or a comma-separated list, one per --data in order (e.g. "
                         "recorded,executed: demonstrations' labels, a deployment's own actions)",
                         type=lambda text: check_targets(text))
    advantage: bool = option(False, "ALTER: advantage-conditioned training from each dataset's labels "
                             "(meta/n0_advantage.parquet, from n0-alter label): every sample's prompt ends "
                             "with 'Advantage: positive' or 'Advantage: negative'; the checkpoint then asks "
                             "n0-serve for the positive tag at deployment")
    advantage_dropout: float = option(ADVANTAGE_DROPOUT, "with --advantage, the probability that a sample "
                                      "is trained without its tag (the plain prompt)", type=float)
    frames: str = option("all", "the frames that are samples: all, or chunk-starts (where a chunk began: "
                         "the policy's decisions under full-chunk execution and each takeover tick, from the "
                         "episode's notes); one for every --data, or a comma-separated list, one per --data",
                         type=lambda text: check_frames(text))
    norm_stats: str = option("data", "normalization statistics: computed on the training data, or the --init "
                             "checkpoint's own (every fine-tune of one base then sees its action scale)",
                             choices=NORM_STATS)
    resume: bool = option(False, "continue an interrupted run from its last checkpoint in "
                          "OUT/checkpoints/step_N (Ctrl-C saves one there; so does --save-every): weights "
                          "and optimizer state, up to the same --steps (or a new total); the data order "
                          "after it is a fresh shuffle")


STATS_OPTIONS = ("data", "out", "init", "convention", "robot", "holdout", "max_stats_frames", "target")


def train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="n0-train", formatter_class=HelpFormatter,
                                description="Train N0-VTLA (the three-stage recipe, or free-latent).")
    add_options(p, TrainConfig)
    p.add_argument("--stats-only", action="store_true",
                   help="write assets/<robot>/norm_stats.json into --out and exit")
    return p


def stats_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="n0-stats", formatter_class=HelpFormatter,
                                description="Write assets/<robot>/norm_stats.json (chunk-relative actions "
                                            "and state) for one or several LeRobot datasets.")
    add_options(p, TrainConfig, only=STATS_OPTIONS)
    p.add_argument("--horizon", type=int, default=None,
                   help="action horizon of the chunks (default: the --init model's)")
    return p


def _run(prog: str, action: str, args: argparse.Namespace) -> None:
    require_server_extra(prog)
    from episodes.dataset import DatasetError
    from training import train

    try:
        if action == "stats":
            train.write_stats_cli(args)
        else:
            train.train(TrainConfig(**options_from(args, TrainConfig)))
    except (DatasetError, FileNotFoundError, ValueError) as exc:
        fail(prog, str(exc))
    except TrainingInterrupted as exc:
        interrupted(prog, str(exc))
    except KeyboardInterrupt:
        interrupted(prog, "nothing written" if action == "stats" else "before the first step; nothing saved")


def main(argv: list[str] | None = None) -> None:
    """n0-train."""
    args = train_parser().parse_args(argv)
    _run("n0-train", "stats" if args.stats_only else "train", args)


def stats_main(argv: list[str] | None = None) -> None:
    """n0-stats: chunk-relative normalization statistics only."""
    _run("n0-stats", "stats", stats_parser().parse_args(argv))
