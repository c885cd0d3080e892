"""ALTER's pairwise progress model A_θ(x_a, x_b) ∈ [-1, 1], its training, and scoring episodes with it.

    model = PairwiseProgress.from_policy(n0.load("model/assets/grasp-tiny"))   # the policy's prefix
    a = model(images_a, masks_a, images_b, masks_b, tokens, token_mask)        # (B,) in [-1, 1]

The encoder is the policy's own vision-language prefix (SigLIP, projector, Gemma) over both
observations' cameras and the task prompt, one sequence [cameras of x_a; cameras of x_b; prompt],
with a learned embedding telling the two observations' image tokens apart; tactile is not an input
(it only builds the targets). The Gemma hidden states of each observation's image tokens are
mean-pooled (h_a, h_b), and [h_a, h_b, h_a - h_b] goes through a three-layer MLP and a tanh.

The loss (the report's L_prog):

    L = E_stage[(A(x_a, x_b) - (φ_a - φ_b))²] + λ_event · E_event[max(0, m - y A(x_a, x_b))²]

with demonstration pairs drawn uniformly within a clean demonstration (a quarter of them with one
observation at the episode's start, where the labels anchor global progress), event pairs about
`event_fraction` = 5 % of the pairs with λ_event = 0.1 per sample and m = 0.02, and each event
pair's input order reversed at random (y flips with it) so no input slot becomes a shortcut.
"""

from __future__ import annotations

import copy
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from model.checkpoint import build_model
from model.config import dump_config_json, load_config_json
from model.n0vtla import N0VTLA

MARGIN = 0.02
EVENT_FRACTION = 0.05
EVENT_WEIGHT = 0.1
ANCHOR_FRACTION = 0.25  # measured on the grasp task's validation range (docs/training.md)


class PairwiseProgress(nn.Module):
    def __init__(self, backbone: N0VTLA) -> None:
        super().__init__()
        self.backbone = backbone
        width = backbone.config.llm.width
        self.slot = nn.Parameter(0.02 * torch.randn(2, width))  # added to x_a's image tokens, x_b's
        self.head = nn.Sequential(nn.Linear(3 * width, width), nn.GELU(), nn.Linear(width, width), nn.GELU(),
                                  nn.Linear(width, 1))

    @classmethod
    def from_policy(cls, policy: N0VTLA) -> PairwiseProgress:
        """A progress model whose encoder starts as `policy`'s prefix (copied; the policy is kept)."""
        backbone = copy.deepcopy(policy)
        for name in ("expert", "action_out_proj", "time_mlp_in", "time_mlp_out",
                     "tactile_encoder", "tactile_predictor", "z_proj", "tactile_recon_head"):
            if hasattr(backbone, name):
                setattr(backbone, name, None)  # the suffix and the tactile pathway are not used
        return cls(backbone)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.backbone.config.cameras)

    def forward(self, images_a: Sequence[Tensor], masks_a: Sequence[Tensor], images_b: Sequence[Tensor],
                masks_b: Sequence[Tensor], tokens: Tensor, token_mask: Tensor) -> Tensor:
        """Per camera: images (B, 3, S, S) in [-1, 1] and masks (B,) bool; tokens (B, L) -> (B,)."""
        bb = self.backbone
        embeds, pad = bb.embed_prefix([*images_a, *images_b], [*masks_a, *masks_b], tokens, token_mask)
        per_obs = len(images_a) * bb.vision.num_tokens
        slot = torch.cat([self.slot[0].expand(per_obs, -1), self.slot[1].expand(per_obs, -1),
                          self.slot.new_zeros(embeds.shape[1] - 2 * per_obs, self.slot.shape[1])])
        embeds = embeds + slot.to(embeds.dtype)
        allowed, positions = bb.attention_layout(pad)
        hidden, _ = bb.llm(embeds, allowed, positions)  # one joint sequence: the two attend to each other

        def pool(part: slice) -> Tensor:
            w = pad[:, part].to(hidden.dtype)[..., None]
            return ((hidden[:, part] * w).sum(1) / w.sum(1).clamp(min=1.0)).float()

        h_a, h_b = pool(slice(0, per_obs)), pool(slice(per_obs, 2 * per_obs))
        return torch.tanh(self.head(torch.cat([h_a, h_b, h_a - h_b], dim=-1))).squeeze(-1)


WEIGHTS_FILE = "progress.safetensors"
CONFIG_FILE = "config.json"  # the encoder's model config (the policy's it started from)
INFO_FILE = "progress.json"  # how it was trained


def save_progress_model(model: PairwiseProgress, directory: str | Path, info: dict[str, Any]) -> Path:
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    dump_config_json(directory / CONFIG_FILE, model.backbone.config, model.backbone.deploy)
    weights = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(weights, directory / WEIGHTS_FILE)
    (directory / INFO_FILE).write_text(json.dumps(info, indent=2) + "\n")
    return directory


def load_progress_model(directory: str | Path, device: str = "cpu") -> PairwiseProgress:
    """A progress model saved by `save_progress_model` (strict: every weight present, no extra)."""
    from safetensors.torch import load_file

    directory = Path(directory)
    if not (directory / WEIGHTS_FILE).is_file():
        raise FileNotFoundError(f"{directory}: no {WEIGHTS_FILE} (train one with n0-alter train-progress)")
    cfg, deploy = load_config_json(directory / CONFIG_FILE)
    policy = build_model(cfg, device=device)
    policy.deploy = deploy
    model = PairwiseProgress.from_policy(policy)
    model.load_state_dict(load_file(directory / WEIGHTS_FILE, device=device), strict=True)
    return model.eval()


def progress_loss(a: Tensor, target: Tensor, is_event: Tensor, y: Tensor, margin: float = MARGIN,
                  event_weight: float = EVENT_WEIGHT) -> tuple[Tensor, dict[str, float]]:
    """L_prog over a batch mixing demonstration pairs (`target` = φ_a - φ_b) and event pairs
    (`y` = ±1); event samples weigh `event_weight` each."""
    dense = (a - target) ** 2
    hinge = torch.clamp(margin - y * a, min=0.0) ** 2
    per_sample = torch.where(is_event, event_weight * hinge, dense)
    terms = {"dense": float(dense[~is_event].detach().mean()) if bool((~is_event).any()) else 0.0,
             "event": float(hinge[is_event].detach().mean()) if bool(is_event.any()) else 0.0}
    return per_sample.mean(), terms


# ---------------------------------------------------------------------------------------------
# Pairs


@dataclass(frozen=True)
class Pair:
    dataset: int
    episode: int
    a: int
    b: int
    target: float  # φ_a - φ_b (demonstration pairs)
    y: int = 0  # ±1 for event pairs, 0 for demonstration pairs

    @property
    def is_event(self) -> bool:
        return self.y != 0


def sample_pairs(rng: np.random.Generator, demos: Sequence[tuple[int, int, np.ndarray]],
                 events: Sequence[tuple[int, int, int, int, int]], count: int,
                 event_fraction: float = EVENT_FRACTION, anchor_fraction: float = ANCHOR_FRACTION
                 ) -> list[Pair]:
    """`count` pairs: demonstration pairs (dataset, episode, φ per frame) drawn uniformly within an
    episode, and about `event_fraction` event pairs (dataset, episode, a, b, y), each reversed at
    random. A share `anchor_fraction` of the demonstration pairs has one observation at the
    episode's first frame (in either slot at random): the labels read φ̂_t as A(x_t, x_0), and two
    uniform frames are rarely a start and a completed hold."""
    pairs: list[Pair] = []
    for _ in range(count):
        if events and rng.random() < event_fraction:
            d, e, a, b, y = events[int(rng.integers(len(events)))]
            if rng.random() < 0.5:
                a, b, y = b, a, -y
            pairs.append(Pair(d, e, a, b, 0.0, y))
        else:
            d, e, phi = demos[int(rng.integers(len(demos)))]
            a, b = (int(v) for v in rng.integers(0, phi.size, 2))
            if rng.random() < anchor_fraction:
                a, b = (a, 0) if rng.random() < 0.5 else (0, b)
            pairs.append(Pair(d, e, a, b, float(phi[a] - phi[b])))
    return pairs


# ---------------------------------------------------------------------------------------------
# Observations


class Observations:
    """Camera frames of the episodes of some datasets, preprocessed for the model on demand."""

    def __init__(self, datasets: Sequence[Any], pre: Any, cameras: Sequence[str], cache_dir: str | None = None
                 ) -> None:
        from training.data import FrameCache

        self.datasets = list(datasets)
        self.pre = pre
        self.cameras = list(cameras)
        self.size = pre.cfg.vision.image_size
        self.caches = [FrameCache(ds, cache_dir) for ds in self.datasets]
        self._tokens: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._episode_frames: dict[str, Any] = {}  # the cameras of one episode, preprocessed

    def present(self, dataset: int) -> list[str]:
        return [c for c in self.cameras if c in self.datasets[dataset].feature_map.cameras]

    def prepare(self, dataset: int, episode: int) -> None:
        cache = self.caches[dataset]
        names = [(c, self.size) for c in self.present(dataset)]
        if not cache.has(episode, names):
            cache.decode(episode, names)

    def tokens(self, dataset: int, episode: int) -> tuple[np.ndarray, np.ndarray]:
        key = (dataset, episode)
        if key not in self._tokens:
            task = self.datasets[dataset].episode(episode).task
            self._tokens[key] = self.pre.tokenizer.encode(task, None, self.pre.cfg.max_token_len)
        return self._tokens[key]

    def _model_frames(self, dataset: int, episode: int, cam: str, frames: Sequence[int]) -> np.ndarray:
        """The model's input for these frames; when scoring, a whole episode's frames are made
        once (scoring asks for x_0 with every frame, and for most frames twice)."""
        raw = self.caches[dataset].get(episode, cam, self.size)
        if len(frames) == 1:  # training: random single frames, nothing to reuse
            return self.pre.camera(raw[frames[0]])[None]
        if self._episode_frames.get("key") != (dataset, episode):
            self._episode_frames = {"key": (dataset, episode)}
        if cam not in self._episode_frames:
            self._episode_frames[cam] = np.stack([self.pre.camera(f) for f in raw])
        return self._episode_frames[cam][np.asarray(frames)]

    def images(self, dataset: int, episode: int, frames: Sequence[int]) -> tuple[list[Tensor], list[Tensor]]:
        """Per model camera: (N, 3, S, S) float32 and (N,) bool for these frames of one episode."""
        self.prepare(dataset, episode)
        present = set(self.present(dataset))
        out, masks = [], []
        for cam in self.cameras:
            if cam in present:
                pixels = self._model_frames(dataset, episode, cam, frames)
                out.append(torch.from_numpy(np.ascontiguousarray(pixels)))
                masks.append(torch.ones(len(frames), dtype=torch.bool))
            else:
                out.append(torch.zeros(len(frames), 3, self.size, self.size))
                masks.append(torch.zeros(len(frames), dtype=torch.bool))
        return out, masks

    def batch(self, pairs: Sequence[Pair]) -> dict[str, Any]:
        """The model inputs and targets of a batch of pairs."""
        cams = len(self.cameras)
        a_imgs: list[list[Tensor]] = [[] for _ in range(cams)]
        b_imgs: list[list[Tensor]] = [[] for _ in range(cams)]
        a_mask: list[list[Tensor]] = [[] for _ in range(cams)]
        b_mask: list[list[Tensor]] = [[] for _ in range(cams)]
        tokens, token_mask = [], []
        for p in pairs:
            ia, ma = self.images(p.dataset, p.episode, [p.a])
            ib, mb = self.images(p.dataset, p.episode, [p.b])
            for c in range(cams):
                a_imgs[c].append(ia[c])
                b_imgs[c].append(ib[c])
                a_mask[c].append(ma[c])
                b_mask[c].append(mb[c])
            t, m = self.tokens(p.dataset, p.episode)
            tokens.append(t)
            token_mask.append(m)
        return {
            "images_a": [torch.cat(x) for x in a_imgs], "masks_a": [torch.cat(x) for x in a_mask],
            "images_b": [torch.cat(x) for x in b_imgs], "masks_b": [torch.cat(x) for x in b_mask],
            "tokens": torch.from_numpy(np.stack(tokens)),
            "token_mask": torch.from_numpy(np.stack(token_mask)),
            "target": torch.tensor([p.target for p in pairs], dtype=torch.float32),
            "is_event": torch.tensor([p.is_event for p in pairs]),
            "y": torch.tensor([float(p.y) for p in pairs]),
        }


@torch.no_grad()
def score_pairs(model: PairwiseProgress, obs: Observations, dataset: int, episode: int, a: np.ndarray,
                b: np.ndarray, batch_size: int = 32) -> np.ndarray:
    """A(x_a, x_b) for frame index arrays `a`, `b` of one episode."""
    model.eval()
    out = []
    tokens, token_mask = obs.tokens(dataset, episode)
    for start in range(0, len(a), batch_size):
        fa, fb = a[start:start + batch_size], b[start:start + batch_size]
        ia, ma = obs.images(dataset, episode, fa)
        ib, mb = obs.images(dataset, episode, fb)
        n = len(fa)
        t = torch.from_numpy(np.repeat(tokens[None], n, 0))
        m = torch.from_numpy(np.repeat(token_mask[None], n, 0))
        out.append(model(ia, ma, ib, mb, t, m).float().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def train_progress_model(model: PairwiseProgress, obs: Observations,
                         demos: Sequence[tuple[int, int, np.ndarray]],
                         events: Sequence[tuple[int, int, int, int, int]], *, steps: int,
                         batch_size: int = 16, lr: float = 1e-4, seed: int = 0,
                         event_fraction: float = EVENT_FRACTION, margin: float = MARGIN,
                         event_weight: float = EVENT_WEIGHT, anchor_fraction: float = ANCHOR_FRACTION,
                         progress: bool | None = None) -> list[dict[str, float]]:
    """Optimize L_prog for `steps` steps (AdamW; the encoder and the head train); returns the log."""
    for name, share in (("event_fraction", event_fraction), ("anchor_fraction", anchor_fraction)):
        if not 0.0 <= share <= 1.0:
            raise ValueError(f"{name}: expected a share in [0, 1], got {share}")
    for name, value in (("margin", margin), ("event_weight", event_weight)):
        if not value >= 0.0:
            raise ValueError(f"{name}: expected a number >= 0, got {value}")
    from tqdm import tqdm

    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    log = []
    bar = tqdm(range(steps), desc="progress model", disable=True if progress is False else None)
    started = time.perf_counter()
    for step in bar:
        batch = obs.batch(sample_pairs(rng, demos, events, batch_size, event_fraction, anchor_fraction))
        a = model(batch["images_a"], batch["masks_a"], batch["images_b"], batch["masks_b"], batch["tokens"],
                  batch["token_mask"])
        loss, terms = progress_loss(a, batch["target"], batch["is_event"], batch["y"], margin, event_weight)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()
        log.append({"step": step + 1, "loss": float(loss.detach()), **terms,
                    "events": int(batch["is_event"].sum()), "s": time.perf_counter() - started})
        bar.set_postfix(loss=f"{log[-1]['loss']:.4f}")
    model.eval()
    return log
