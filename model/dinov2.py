"""DINOv2 ViT in plain PyTorch (CLS token, layer scale, no registers).

Parameter names follow the Hugging Face `Dinov2Model` checkpoint layout (as stored in
`facebook/dinov2-*` safetensors), so those weights load without renaming:

    embeddings.{cls_token, mask_token, position_embeddings, patch_embeddings.projection}
    encoder.layer.N.{norm1, attention.attention.{query,key,value}, attention.output.dense,
                     layer_scale1.lambda1, norm2, mlp.fc1, mlp.fc2, layer_scale2.lambda1}
    layernorm

`hub_to_hf_keys` converts the torch-hub (facebookresearch/dinov2) layout to these names.
"""

from __future__ import annotations

import re

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.config import DinoConfig


class PatchEmbeddings(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.projection = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch, stride=cfg.patch)

    def forward(self, pixels: Tensor) -> Tensor:
        # (N, 3, H, W) -> (N, gh*gw, D), patches in row-major order
        return self.projection(pixels).flatten(2).transpose(1, 2)


class Embeddings(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.patch = cfg.patch
        self.pos_grid = cfg.pos_grid
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.width))
        # Only used for masked-image pretraining; kept so checkpoints load strictly.
        self.mask_token = nn.Parameter(torch.zeros(1, cfg.width))
        self.patch_embeddings = PatchEmbeddings(cfg)
        self.position_embeddings = nn.Parameter(torch.zeros(1, 1 + cfg.pos_grid**2, cfg.width))

    def interpolate_pos_encoding(self, grid_h: int, grid_w: int) -> Tensor:
        """Position embeddings for a grid_h x grid_w patch grid: (1, 1 + grid_h*grid_w, D).

        As transformers' Dinov2Embeddings: no resampling when the grid matches the trained one,
        otherwise bicubic (align_corners=False, no antialias, target size given directly, no
        +0.1 offset) computed in float32 and cast back.
        """
        pos = self.position_embeddings
        if grid_h == grid_w == self.pos_grid:
            return pos
        dim = pos.shape[-1]
        patch_pos = pos[:, 1:].reshape(1, self.pos_grid, self.pos_grid, dim).permute(0, 3, 1, 2)
        patch_pos = F.interpolate(patch_pos.float(), size=(grid_h, grid_w), mode="bicubic",
                                  align_corners=False).to(pos.dtype)
        patch_pos = patch_pos.permute(0, 2, 3, 1).reshape(1, grid_h * grid_w, dim)
        return torch.cat([pos[:, :1], patch_pos], dim=1)

    def forward(self, pixels: Tensor) -> Tensor:
        n, _, h, w = pixels.shape
        x = self.patch_embeddings(pixels)  # (N, P, D)
        x = torch.cat([self.cls_token.expand(n, -1, -1), x], dim=1)  # (N, 1+P, D)
        return x + self.interpolate_pos_encoding(h // self.patch, w // self.patch)


class SelfAttention(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.heads = cfg.heads
        self.query = nn.Linear(cfg.width, cfg.width)
        self.key = nn.Linear(cfg.width, cfg.width)
        self.value = nn.Linear(cfg.width, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        n, t, d = x.shape
        q, k, v = (proj(x).view(n, t, self.heads, d // self.heads).transpose(1, 2)
                   for proj in (self.query, self.key, self.value))  # (N, heads, T, hd)
        out = F.scaled_dot_product_attention(q, k, v)
        return out.transpose(1, 2).reshape(n, t, d)


class AttentionOutput(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.dense = nn.Linear(cfg.width, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        return self.dense(x)


class Attention(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.attention = SelfAttention(cfg)
        self.output = AttentionOutput(cfg)

    def forward(self, x: Tensor) -> Tensor:
        return self.output(self.attention(x))


class LayerScale(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.lambda1 = nn.Parameter(torch.full((cfg.width,), cfg.layerscale_init))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.lambda1


class MLP(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.fc1 = nn.Linear(cfg.width, cfg.width * cfg.mlp_ratio)
        self.fc2 = nn.Linear(cfg.width * cfg.mlp_ratio, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class Layer(nn.Module):
    """Pre-LN block: x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x)))."""

    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.attention = Attention(cfg)
        self.layer_scale1 = LayerScale(cfg)
        self.norm2 = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.mlp = MLP(cfg)
        self.layer_scale2 = LayerScale(cfg)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.layer_scale1(self.attention(self.norm1(x)))
        return x + self.layer_scale2(self.mlp(self.norm2(x)))


class Encoder(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        self.layer = nn.ModuleList([Layer(cfg) for _ in range(cfg.depth)])

    def forward(self, x: Tensor) -> Tensor:
        for layer in self.layer:
            x = layer(x)
        return x


class Dinov2Model(nn.Module):
    def __init__(self, cfg: DinoConfig):
        super().__init__()
        if cfg.width % cfg.heads:
            raise ValueError(f"dino width {cfg.width} is not divisible by heads {cfg.heads}")
        self.cfg = cfg
        self.embeddings = Embeddings(cfg)
        self.encoder = Encoder(cfg)
        self.layernorm = nn.LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.reset_parameters()

    def reset_parameters(self, std: float = 0.02) -> None:
        """Random init as HF's Dinov2PreTrainedModel does (a model built without weights still computes)."""
        for module in self.modules():
            if isinstance(module, (nn.Linear, nn.Conv2d)):
                nn.init.trunc_normal_(module.weight, std=std)
                nn.init.zeros_(module.bias)
        nn.init.trunc_normal_(self.embeddings.position_embeddings, std=std)
        nn.init.trunc_normal_(self.embeddings.cls_token, std=std)

    def forward(self, pixels: Tensor) -> Tensor:
        """(N, 3, H, W) -> last_hidden_state (N, 1 + (H/p)*(W/p), D), after the final layernorm."""
        if pixels.ndim != 4 or pixels.shape[1] != 3:
            raise ValueError(f"dinov2 input: expected (N, 3, H, W), got {tuple(pixels.shape)}")
        p = self.cfg.patch
        if pixels.shape[2] % p or pixels.shape[3] % p:
            raise ValueError(f"dinov2 input: H and W must be multiples of the patch size {p}, "
                             f"got {tuple(pixels.shape[2:])}")
        x = self.embeddings(pixels.to(self.embeddings.cls_token.dtype))
        return self.layernorm(self.encoder(x))


# torch-hub name -> HF name; qkv is handled separately (one tensor becomes three).
_HUB_BLOCK_RENAMES = {
    "norm1": "norm1",
    "attn.proj": "attention.output.dense",
    "ls1.gamma": "layer_scale1.lambda1",
    "norm2": "norm2",
    "mlp.fc1": "mlp.fc1",
    "mlp.fc2": "mlp.fc2",
    "ls2.gamma": "layer_scale2.lambda1",
}
_HUB_TOP_RENAMES = {
    "cls_token": "embeddings.cls_token",
    "mask_token": "embeddings.mask_token",
    "pos_embed": "embeddings.position_embeddings",
    "patch_embed.proj.weight": "embeddings.patch_embeddings.projection.weight",
    "patch_embed.proj.bias": "embeddings.patch_embeddings.projection.bias",
    "norm.weight": "layernorm.weight",
    "norm.bias": "layernorm.bias",
}
_HUB_BLOCK_KEY = re.compile(r"blocks\.(\d+)\.(.+)\.(weight|bias|gamma)$")


def hub_to_hf_keys(state_dict: dict[str, Tensor]) -> dict[str, Tensor]:
    """Convert a torch-hub DINOv2 state dict (cls_token, pos_embed, blocks.N.attn.qkv, ...) to HF names.

    `attn.qkv` (3D, D) splits into query, key, value in that order. The hub `mask_token` is
    (1, D) like HF's. Unrecognised keys (registers, chunked blocks, heads) are an error naming them.
    """
    out: dict[str, Tensor] = {}
    unknown: list[str] = []
    for key, value in state_dict.items():
        if key in _HUB_TOP_RENAMES:
            out[_HUB_TOP_RENAMES[key]] = value
            continue
        match = _HUB_BLOCK_KEY.fullmatch(key)
        if match is None:
            unknown.append(key)
            continue
        index, name, kind = match.groups()
        prefix = f"encoder.layer.{index}."
        if name == "attn.qkv" and kind in ("weight", "bias"):
            for part, chunk in zip(("query", "key", "value"), value.chunk(3, dim=0), strict=True):
                out[f"{prefix}attention.attention.{part}.{kind}"] = chunk.clone()
        elif kind == "gamma" and name in ("ls1", "ls2"):
            out[prefix + _HUB_BLOCK_RENAMES[f"{name}.gamma"]] = value
        elif name in _HUB_BLOCK_RENAMES and kind in ("weight", "bias"):
            out[f"{prefix}{_HUB_BLOCK_RENAMES[name]}.{kind}"] = value
        else:
            unknown.append(key)
    if unknown:
        raise ValueError(f"hub_to_hf_keys: unrecognised torch-hub DINOv2 keys {sorted(unknown)[:8]} "
                         f"({len(unknown)} in all); expected cls_token, pos_embed, patch_embed.proj, "
                         "blocks.N.{norm1, attn.qkv, attn.proj, ls1.gamma, norm2, mlp.fc1, mlp.fc2, "
                         "ls2.gamma}, norm")
    return out
