"""The one place the server touches the model: raw observations -> tensors -> actions.

`Policy.frames()` (reader threads) preprocesses a request's images; `Policy.tokens()` its prompt
and state; the service core (`server.service`) puts them together with the session's tactile
differences into `ModelInputs`. `Policy.infer()` (inference worker) stacks observations into one
batch, calls `sample_actions` once and unnormalizes each row's chunk. No session logic lives here.

`Policy.compile()` (`--compile`) swaps the eager sampler for `model.compiled.CompiledSampler`:
batches are padded up to a bucket of rows (1, 2, 4, ... up to `--max-batch`), each bucket compiled
and warmed up before the server takes requests.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

import model
from client.protocol import ModelSpec, PredictRequest, bad_request
from kinematics.relative import check_convention
from model.checkpoint import resolve_dtype
from model.compiled import CompiledSampler, buckets_for
from model.config import COMPILE_MODES
from model.preprocess import Preprocessor
from server.config import ADVANTAGE_TAGS
from server.sessions import TactileDifferences

log = logging.getLogger(__name__)

# Fields a preprocessing ValueError may name at the start of its message ("state: ...").
_PREPROCESS_FIELDS = ("state", "prompt", "robot")


@dataclass
class ModelInputs:
    """One request, preprocessed: a row of the batch."""

    images: list[np.ndarray | None]  # per camera in config order: (3, S, S) float32, None = absent
    tokens: np.ndarray  # (L,) int64
    token_mask: np.ndarray  # (L,) bool
    tactile: TactileDifferences | None  # None: the model has no tactile pathway
    noise: np.ndarray  # (H, action_dim) float32
    robot: str | None
    prompt: str
    probe: str | None = None  # the touch-removed counterfactual to run beside it (PROBE_MODES)

    @property
    def rows(self) -> int:
        """Batch rows this observation takes: a probe adds its touch-removed twin."""
        return 2 if self.probe else 1


@dataclass
class Frames:
    """A request's frames preprocessed, before any session is touched."""

    images: list[np.ndarray | None]  # per camera in config order: (3, S, S) float32, None = absent
    tactile: dict[str, np.ndarray]  # view -> (3, S, S) float32, not yet differenced

    @property
    def nbytes(self) -> int:
        return (sum(a.nbytes for a in self.images if a is not None)
                + sum(a.nbytes for a in self.tactile.values()))


@dataclass
class Outcome:
    actions: np.ndarray  # (H, action_dim) float32, chunk-relative, unnormalized
    probe: dict[str, Any] | None = None  # latent_divergence, action_divergence


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: CUDA is not available on this machine")
    return device


class Policy:
    def __init__(self, module: Any, preprocessor: Preprocessor, name: str, device: str,
                 dtype: torch.dtype, advantage_tag: str = "checkpoint") -> None:
        """`advantage_tag`: ADVANTAGE_TAGS, the tag ending every prompt."""
        if advantage_tag not in ADVANTAGE_TAGS:
            raise ValueError(f"advantage_tag: expected one of {list(ADVANTAGE_TAGS)}, got {advantage_tag!r}")
        self.module = module
        self.pre = preprocessor
        self.config = module.config
        self.deploy = module.deploy
        self.name = name
        self.device = device
        self.dtype = dtype
        self.tactile_enabled = bool(self.config.tactile.enabled)
        try:  # the convention's one definition is kinematics'; the model package only stores it
            self.deploy.action_convention = check_convention(self.deploy.action_convention)
        except ValueError as exc:
            raise ValueError(f"config.json action_convention: {exc}") from None
        if advantage_tag == "checkpoint":
            advantage_tag = "positive" if module.deploy.advantage_tag else "none"
        # model.preprocess's form: the tag's name, or False for the plain prompt
        self.advantage: str | bool = False if advantage_tag == "none" else advantage_tag
        self.spec = ModelSpec(
            cameras=tuple(self.config.cameras),
            tactile_views=tuple(self.config.tactile_views) if self.tactile_enabled else (),
            state_dim=self.config.action_dim,
            action_horizon=self.config.action_horizon,
            action_dim=self.config.action_dim,
            robots=tuple(self.pre.robots),
            default_robot=self.deploy.default_robot,
            model=name,
            # which family's directory it was read from (model.formats), "preset" for a preset
            checkpoint_format=(module.checkpoint_info.family if module.checkpoint_info is not None
                               else "preset"),
            action_convention=self.deploy.action_convention,
            action_space=self.deploy.action_space,
            advantage_tag=self.advantage or None,
            num_steps=self.config.num_steps,
            device=device,
            dtype=str(dtype).removeprefix("torch."),
        )
        self._camera_size = self.config.vision.image_size
        self._tactile_size = self.config.tactile.encoder.image_size
        self.compile_mode = "off"
        self.sampler: CompiledSampler | None = None  # None: the eager `sample_actions`

    @classmethod
    def load(cls, source: str, device: str = "auto", dtype: str = "auto", seed: int = 0, *,
             tokenizer: str | None = None, action_convention: str | None = None,
             action_space: str | None = None, advantage_tag: str = "checkpoint") -> Policy:
        """`source`: a checkpoint folder (any family model.formats reads) or a preset name;
        `tokenizer`, `action_convention`, `action_space`: what the folder does not hold or say;
        `advantage_tag`: the tag ending every prompt (ADVANTAGE_TAGS)."""
        device = resolve_device(device)
        torch_dtype = resolve_dtype(dtype, device)
        if action_convention is not None:
            action_convention = check_convention(action_convention)
        module = model.load(source, device=device, dtype=torch_dtype, seed=seed,
                            action_convention=action_convention, action_space=action_space)
        module.eval()
        info = module.checkpoint_info
        if info is None:  # a preset records nothing: what is given is what it serves
            if action_convention is not None:
                module.deploy.action_convention = action_convention
            if action_space is not None:
                module.deploy.action_space = action_space
        pre = Preprocessor.from_checkpoint(module.checkpoint_dir, module.config, module.deploy,
                                           tokenizer=tokenizer,
                                           norm_stats=info.norm_stats if info is not None else None)
        name = Path(source).name if module.checkpoint_dir is not None else source
        return cls(module, pre, name, device, torch_dtype, advantage_tag)

    def compile(self, mode: str, max_batch: int) -> dict[int, float]:
        """Serve through the compiled sampler (`mode`: COMPILE_MODES; "off" keeps the eager one):
        one bucket per power of two up to `max_batch` rows, each compiled and run once now, the time
        logged. -> seconds per bucket. A batch wider than `max_batch` (one probe at --max-batch 1)
        still runs, eagerly."""
        if mode not in COMPILE_MODES:
            raise ValueError(f"compile: expected one of {list(COMPILE_MODES)}, got {mode!r}")
        if mode == "off":
            self.compile_mode, self.sampler = "off", None
            return {}
        sampler = CompiledSampler(self.module, mode, buckets_for(max_batch))
        started = time.perf_counter()
        log.info("compiling %s (torch.compile mode %s) for batch buckets %s", self.name, sampler.torch_mode,
                 list(sampler.buckets))
        seconds = sampler.warm_up(log.info)
        log.info("compiled and warmed up in %.1f s", time.perf_counter() - started)
        self.compile_mode, self.sampler = mode, sampler
        return seconds

    def describe(self) -> dict[str, Any]:
        """The model half of the `info` reply (`compiled`: whether predicts run compiled graphs)."""
        compiled = {"mode": "off"} if self.sampler is None else self.sampler.describe()
        return {**self.spec.to_info(), "compiled": self.sampler is not None, "compile": compiled}

    # ---- request readers ---------------------------------------------------------------------
    def frames(self, request: PredictRequest) -> Frames:
        """The request's camera and tactile frames as the network takes them: the costly half of
        preprocessing, which touches no session (any thread, no lock)."""
        images = [self.pre.camera(request.images[cam], field=f"images.{cam}") if cam in request.images
                  else None for cam in self.config.cameras]
        if not self.tactile_enabled:
            if request.tactile:
                raise bad_request("this model has no tactile pathway; send no tactile views", "tactile")
            return Frames(images, {})
        return Frames(images, {view: self.pre.tactile(frame, field=f"tactile.{view}")
                               for view, frame in request.tactile.items()})

    def tokens(self, prompt: str, state: np.ndarray, robot: str | None) -> tuple[str | None, np.ndarray,
                                                                                np.ndarray]:
        """(the robot's norm-stat schema, prompt tokens, their mask): the prompt with the discretized
        state, for that schema (default: the checkpoint's). Raises `bad_request` naming the field."""
        try:
            robot = self.pre.resolve_robot(robot)
            tokens, token_mask = self.pre.tokens(prompt, state, robot, advantage=self.advantage)
        except ValueError as exc:
            raise _preprocess_error(exc) from None
        return robot, tokens, token_mask

    @staticmethod
    def inputs(frames: Frames, tokens: np.ndarray, token_mask: np.ndarray, tactile: TactileDifferences | None,
               noise: np.ndarray, robot: str | None, prompt: str, probe: str | None) -> ModelInputs:
        """One row of a batch, from its parts."""
        return ModelInputs(images=frames.images, tokens=tokens, token_mask=token_mask, tactile=tactile,
                           noise=noise, robot=robot, prompt=prompt, probe=probe)

    # ---- inference worker --------------------------------------------------------------------
    def infer(self, batch: list[ModelInputs]) -> list[Outcome]:
        """One `sample_actions` call for the whole batch (probe twins included)."""
        # A probe's touch-removed twin is a second row with the same observation: it shares the
        # prefix encoding (prefix_rows) and differs only in its tactile input.
        rows: list[tuple[ModelInputs, str | None]] = []  # (observation, counterfactual or None)
        prefix_rows: list[int] = []
        for k, obs in enumerate(batch):
            rows.append((obs, None))
            prefix_rows.append(k)
            if obs.probe:
                rows.append((obs, obs.probe))
                prefix_rows.append(k)
        n = len(rows)
        cams = self.config.cameras
        s = self._camera_size
        images = np.zeros((len(cams), len(batch), 3, s, s), np.float32)
        image_masks = np.zeros((len(cams), len(batch)), bool)
        for k, obs in enumerate(batch):
            for c, pixels in enumerate(obs.images):
                if pixels is not None:
                    images[c, k] = pixels
                    image_masks[c, k] = True
        device = self.device
        kwargs: dict[str, Any] = {}
        if self.tactile_enabled:
            views = self.spec.tactile_views
            t = self._tactile_size
            tactile = np.zeros((n, len(views), 3, t, t), np.float32)
            masks = np.zeros((n, len(views)), bool)
            zero = np.zeros((n, len(views)), bool)
            for r, (obs, counterfactual) in enumerate(rows):
                diffs = obs.tactile
                if counterfactual == "null":
                    continue  # no view present: the predictor's null token stands in
                for v, view in enumerate(views):
                    if view not in diffs.views:
                        continue
                    masks[r, v] = True
                    if counterfactual == "zero_contact" or view in diffs.zero:
                        zero[r, v] = True
                    else:
                        tactile[r, v] = diffs.diffs[view]
            kwargs = {"tactile": torch.from_numpy(tactile).to(device),
                      "tactile_masks": torch.from_numpy(masks).to(device),
                      "tactile_zero": torch.from_numpy(zero).to(device)}
        any_probe = any(obs.probe for obs in batch)
        sample = self.module.sample_actions if self.sampler is None else self.sampler.sample_actions
        result = sample(
            [torch.from_numpy(images[c]).to(device) for c in range(len(cams))],
            [torch.from_numpy(image_masks[c]).to(device) for c in range(len(cams))],
            # Tokens go in on the CPU: the model range-checks them there (no device sync) and moves them.
            torch.from_numpy(np.stack([obs.tokens for obs in batch])),
            torch.from_numpy(np.stack([obs.token_mask for obs in batch])),
            noise=torch.from_numpy(np.stack([obs.noise for obs, _ in rows])).to(device),
            num_steps=self.config.num_steps,
            return_latent=any_probe,
            prefix_rows=torch.tensor(prefix_rows, dtype=torch.int64) if any_probe else None,
            **kwargs,
        )
        actions, z = result if any_probe else (result, None)
        normalized = actions.float().cpu().numpy()
        pooled = z.float().mean(dim=1).cpu().numpy() if z is not None else None

        outcomes = []
        r = 0
        for obs in batch:
            chunk = self.pre.unnormalize_actions(normalized[r], obs.robot).astype(np.float32)
            probe = None
            if obs.probe:
                probe = {"action_divergence": np.linalg.norm(normalized[r] - normalized[r + 1], axis=-1)
                         .astype(np.float32),
                         "latent_divergence": _cosine_distance(pooled, r, r + 1)}
            outcomes.append(Outcome(actions=chunk, probe=probe))
            r += obs.rows
        return outcomes


def _cosine_distance(pooled: np.ndarray | None, a: int, b: int) -> float:
    """1 - cos(mean-pooled z with touch, without); 0 for a model without z."""
    if pooled is None:
        return 0.0
    u, v = pooled[a].astype(np.float64), pooled[b].astype(np.float64)
    denom = np.linalg.norm(u) * np.linalg.norm(v)
    return float(1.0 - u @ v / denom) if denom > 0 else 0.0


def _preprocess_error(exc: ValueError):
    message = str(exc)
    head = message.split(maxsplit=1)[0].rstrip(":") if message else ""
    return bad_request(message, head if head in _PREPROCESS_FIELDS else "")
