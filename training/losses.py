"""The training losses: openpi's flow matching on the (H, 32) chunk, the symmetric InfoNCE between the
predicted and the observed future latent, the L1 of the coarse contact-change field, and the
module one training step runs (`TrainStep`, one loss per stage).

    flow matching   x_t = t·noise + (1−t)·actions, u = noise − actions, t ~ Beta(1.5, 1)·0.999 + 0.001,
                    MSE over the chunk, padded steps masked out
    stage 1         InfoNCE(h(z), h(z*)) + λ_rec · L1(reconstructed field, observed field)
    stages 2, 3     the flow-matching loss (stage 2 hides the prefix from the suffix queries)
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch import Tensor, nn

from model.n0vtla import N0VTLA, Prefix
from model.tactile import pool_tokens


def sample_time(batch: int, device: torch.device | str) -> Tensor:
    """t ~ Beta(1.5, 1) · 0.999 + 0.001 (openpi): more weight near t = 1 (noise)."""
    beta = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0)).sample((batch,))
    return (beta * 0.999 + 0.001).to(device=device, dtype=torch.float32)


def flow_matching_loss(velocity: Tensor, noise: Tensor, actions: Tensor,
                       is_pad: Tensor | None = None) -> Tensor:
    """MSE of v against u = noise − actions over (B, H, D), padded chunk steps excluded."""
    err = (velocity.float() - (noise - actions).float()).square()
    if is_pad is None:
        return err.mean()
    keep = (~is_pad).to(err.dtype)[..., None]
    return (err * keep).sum() / (keep.sum() * err.shape[-1]).clamp(min=1.0)


def _gather(x: Tensor, differentiable: bool) -> Tensor:
    """Concatenate x over DDP ranks (with gradients flowing back to each rank's part when asked)."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return x
    if differentiable:  # backward sums each rank's gradient: the exact gradient of the global loss
        from torch.distributed.nn.functional import all_gather
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            return torch.cat(all_gather(x.contiguous()), dim=0)
    parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts, dim=0)


def info_nce(z: Tensor, z_star: Tensor, temperature: float = 0.07, valid: Tensor | None = None) -> Tensor:
    """Symmetric InfoNCE between h(z) and h(z*), h = mean over tokens then l2-normalize (paper Eq. 3-4).

    z (B, n, D) and z* (B, m, D) may have different token counts. logits s_ij / temperature; the
    paper's equation is temperature 1, the reference implementation trains with 0.07. Rows with
    valid False are dropped (before the softmax, so they are not negatives either); under DDP the
    pool is the global batch. Fewer than two valid rows: a zero loss that keeps the graph.
    """
    if not math.isfinite(temperature) or temperature <= 0:
        raise ValueError(f"temperature: expected a positive number, got {temperature}")
    hz = F.normalize(pool_tokens(z.float()), dim=-1)
    hs = F.normalize(pool_tokens(z_star.float()), dim=-1).detach()
    if valid is None:
        valid = torch.ones(hz.shape[0], dtype=torch.bool, device=hz.device)
    hz, hs, valid = _gather(hz, True), _gather(hs, False), _gather(valid, False)
    if int(valid.sum()) < 2:
        return hz.sum() * 0.0
    logits = hz[valid] @ hs[valid].T / temperature
    labels = torch.arange(logits.shape[0], device=logits.device)
    return 0.5 * (F.cross_entropy(logits, labels) + F.cross_entropy(logits.T, labels))


def recon_l1(pred: Tensor, target: Tensor, valid: Tensor | None = None) -> Tensor:
    """Mean absolute error of the (B, f, f) predicted field over the valid rows."""
    err = (pred.float() - target.float()).abs().flatten(1).mean(dim=1)
    if valid is None:
        return err.mean()
    keep = valid.to(err.dtype)
    return (err * keep).sum() / keep.sum().clamp(min=1.0)


# ===================================================================================== forward
def to_device(batch: dict[str, Any], device: torch.device | str) -> dict[str, Tensor]:
    return {k: torch.as_tensor(v).to(device, non_blocking=True) for k, v in batch.items()}


def prefix_of(model: N0VTLA, batch: dict[str, Tensor]) -> Prefix:
    images = list(batch["images"].unbind(1))
    masks = list(batch["image_masks"].unbind(1))
    return model.prefix_forward(images, masks, batch["tokens"], batch["token_mask"])


def latent_of(model: N0VTLA, prefix: Prefix, batch: dict[str, Tensor]) -> Tensor | None:
    if not model.tactile_enabled:
        return None
    return model.latent_forward(prefix, batch.get("tactile"), batch.get("tactile_mask"))


def _view_mean(model: N0VTLA, diffs: Tensor, mask: Tensor) -> Tensor:
    """Mean over the present views of f_enc(diff): (B, V, 3, S, S), (B, V) -> (B, 10, D)."""
    b, v = mask.shape
    enc = model.tactile_encoder
    tokens = torch.zeros(b, v, enc.tokens_per_view, model.config.llm.width, device=diffs.device)
    if bool(mask.any()):
        tokens[mask] = enc(diffs[mask].to(enc.tactile_proj.weight.dtype)).float()
    weights = mask.float()[:, :, None, None]
    return (tokens * weights).sum(dim=1) / weights.sum(dim=1).clamp(min=1.0)


@torch.no_grad()
def future_target(model: N0VTLA, batch: dict[str, Tensor]) -> Tensor:
    """z* = mean over present views of f_enc(tac_{τ+H} − tac_τ) (paper Eq. 2), detached (B, 10, D)."""
    return _view_mean(model, batch["tactile_future"], batch["tactile_mask"])


@dataclass
class LossSettings:
    temperature: float = 0.07  # InfoNCE temperature (reference implementation; the paper's Eq. is 1)
    lambda_rec: float = 0.5  # weight of the L1 reconstruction term (reference implementation)


def stage1_loss(model: N0VTLA, batch: dict[str, Tensor], settings: LossSettings) -> tuple[Tensor, dict]:
    """L_1 = InfoNCE(h(z), h(z*)) + λ_rec · L1(r(z), D̄); the base policy runs without gradients."""
    with torch.no_grad():
        prefix = prefix_of(model, batch)
    z = latent_of(model, prefix, batch)
    z_star = future_target(model, batch)
    valid = batch["future_valid"]
    nce = info_nce(z, z_star, settings.temperature, valid)
    rec = recon_l1(model.tactile_recon_head(z), batch["recon_target"], valid)
    loss = nce + settings.lambda_rec * rec
    parts = {"nce": float(nce.detach()), "recon": float(rec.detach()), "valid": float(valid.float().mean())}
    return loss, parts


def action_loss(model: N0VTLA, batch: dict[str, Tensor], stage: str, noise: Tensor | None = None,
                t: Tensor | None = None) -> tuple[Tensor, dict]:
    """Flow-matching loss; Stage 2 hides the prefix from the suffix and computes prefix and z without
    gradients (nothing upstream of z_proj trains there)."""
    upstream_grad = stage != "2"
    with torch.set_grad_enabled(upstream_grad and torch.is_grad_enabled()):
        prefix = prefix_of(model, batch)
        z = latent_of(model, prefix, batch)
    actions = batch["actions"].float()
    noise = torch.randn_like(actions) if noise is None else noise
    t = sample_time(actions.shape[0], actions.device) if t is None else t
    x_t = t[:, None, None] * noise + (1 - t[:, None, None]) * actions
    v = model.action_velocity(prefix, z, x_t, t, hide_prefix=stage == "2")
    loss = flow_matching_loss(v, noise, actions, batch.get("action_is_pad"))
    return loss, {}


class TrainStep(nn.Module):
    """loss(batch) for one stage, as a module so DDP can wrap it and synchronize its gradients."""

    def __init__(self, model: N0VTLA, stage: str, settings: LossSettings):
        super().__init__()
        self.model = model
        self.stage = stage
        self.settings = settings

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        if self.stage == "1":
            return stage1_loss(self.model, batch, self.settings)
        return action_loss(self.model, batch, self.stage)
