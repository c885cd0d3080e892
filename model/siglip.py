"""SigLIP So400m/14 vision tower (pre-LN ViT, learned position embeddings, no CLS, no head).

Parameter names mirror Hugging Face `SiglipVisionTransformer` (`embeddings.patch_embedding`,
`encoder.layers.N.{layer_norm1, self_attn.{q,k,v,out}_proj, layer_norm2, mlp.fc1, mlp.fc2}`,
`post_layernorm`). PaliGemma's `multi_modal_projector.linear` lives in the N0VTLA module; image
features are projected but not rescaled.
"""

from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn

from model.config import VisionConfig


class LayerNorm(nn.LayerNorm):
    """LayerNorm computed in fp32 whatever the activation dtype (norms stay fp32 in bf16 serving)."""

    def forward(self, x: Tensor) -> Tensor:
        y = F.layer_norm(x.float(), self.normalized_shape, self.weight.float(), self.bias.float(), self.eps)
        return y.to(x.dtype)


class SiglipEmbeddings(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.grid = cfg.image_size // cfg.patch
        self.patch_embedding = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch, stride=cfg.patch)
        self.position_embedding = nn.Embedding(self.grid * self.grid, cfg.width)

    def forward(self, pixels: Tensor) -> Tensor:
        """pixels (N, 3, S, S) in [-1, 1] -> (N, grid*grid, width), in the patch weights' dtype (fp32)."""
        x = self.patch_embedding(pixels.to(self.patch_embedding.weight.dtype))  # (N, width, grid, grid)
        x = x.flatten(2).transpose(1, 2)
        return x + self.position_embedding.weight[None]


class SiglipAttention(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.heads = cfg.heads
        self.q_proj = nn.Linear(cfg.width, cfg.width)
        self.k_proj = nn.Linear(cfg.width, cfg.width)
        self.v_proj = nn.Linear(cfg.width, cfg.width)
        self.out_proj = nn.Linear(cfg.width, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        n, l, w = x.shape
        q, k, v = (p(x).view(n, l, self.heads, w // self.heads).transpose(1, 2)
                   for p in (self.q_proj, self.k_proj, self.v_proj))
        out = F.scaled_dot_product_attention(q, k, v)  # (N, heads, L, head_dim)
        return self.out_proj(out.transpose(1, 2).reshape(n, l, w))


class SiglipMLP(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.fc1 = nn.Linear(cfg.width, cfg.mlp)
        self.fc2 = nn.Linear(cfg.mlp, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SiglipLayer(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.layer_norm1 = LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.self_attn = SiglipAttention(cfg)
        self.layer_norm2 = LayerNorm(cfg.width, eps=cfg.layer_norm_eps)
        self.mlp = SiglipMLP(cfg)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class SiglipEncoder(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.layers = nn.ModuleList([SiglipLayer(cfg) for _ in range(cfg.depth)])


class SiglipVision(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.cfg = cfg
        self.embeddings = SiglipEmbeddings(cfg)
        self.encoder = SiglipEncoder(cfg)
        self.post_layernorm = LayerNorm(cfg.width, eps=cfg.layer_norm_eps)

    @property
    def num_tokens(self) -> int:
        return self.embeddings.grid ** 2

    def forward(self, pixels: Tensor) -> Tensor:
        """pixels (N, 3, S, S) -> last hidden state (N, grid*grid, width) in the layers' dtype."""
        size = self.cfg.image_size
        if pixels.ndim != 4 or tuple(pixels.shape[1:]) != (3, size, size):
            raise ValueError(f"image: expected (N, 3, {size}, {size}) float in [-1, 1], "
                             f"got {tuple(pixels.shape)} {pixels.dtype}")
        x = self.embeddings(pixels)
        x = x.to(self.encoder.layers[0].mlp.fc1.weight.dtype) if len(self.encoder.layers) else x
        for layer in self.encoder.layers:
            x = layer(x)
        return self.post_layernorm(x)
