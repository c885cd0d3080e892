"""Gemma decoder pieces and the joint prefix/suffix attention of pi0.5.

The PaliGemma language model (prefix stream) and the action expert (suffix stream) are two
Gemma stacks of equal depth and head shape. In every layer each stream normalizes and projects
its own tokens, the queries/keys/values of both streams are concatenated along the sequence
and attend together under one mask, and each stream then applies its own output projection
and MLP. Parameter names inside a stack mirror Hugging Face `GemmaModel` (`layers.N.self_attn.
q_proj`, `mlp.gate_proj`, `input_layernorm`, ...), so checkpoints map by prefix only.

Numerics follow openpi's PyTorch port: RMSNorm statistics in fp32 and scaling by (1 + weight);
adaptive RMSNorm (pi0.5 expert) modulates with (scale, shift, gate) = dense(cond) in that
order and gates the residual; RoPE in the rotate-half convention with cos/sin computed in fp32;
additive mask value -2.3819763e38.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.config import GemmaConfig

MASK_VALUE = -2.3819763e38  # openpi's additive "minus infinity" (finite, so fully masked rows stay NaN-free)

KVCache = list[tuple[Tensor, Tensor]]  # per layer: (keys after RoPE, values), each (B, kv_heads, L, head_dim)


class RMSNorm(nn.Module):
    """Gemma RMSNorm: x * rsqrt(mean(x^2) + eps) * (1 + weight), statistics in fp32."""

    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, None]:
        var = x.float().square().mean(dim=-1, keepdim=True)
        y = x * torch.rsqrt(var + self.eps) * (1.0 + self.weight.float())
        return y.to(x.dtype), None


class AdaRMSNorm(nn.Module):
    """pi0.5 adaptive RMSNorm: scale, shift, gate = dense(cond); y = norm(x) * (1 + scale) + shift.

    Returns the gate for the residual that follows (x + f(y) * gate).
    """

    def __init__(self, dim: int, cond_dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.dense = nn.Linear(cond_dim, 3 * dim)

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, Tensor]:
        if cond is None:
            raise ValueError("AdaRMSNorm: cond (the time condition) is required")
        var = x.float().square().mean(dim=-1, keepdim=True)
        normed = x * torch.rsqrt(var + self.eps)
        modulation = self.dense(cond.to(self.dense.weight.dtype))  # (B, 3*dim)
        if x.ndim == 3:
            modulation = modulation[:, None, :]
        scale, shift, gate = modulation.chunk(3, dim=-1)
        y = normed * (1 + scale.float()) + shift.float()
        return y.to(x.dtype), gate.to(x.dtype)


def gated_residual(x: Tensor, y: Tensor, gate: Tensor | None) -> Tensor:
    return x + y if gate is None else x + y * gate


def rope_cos_sin(positions: Tensor, head_dim: int, theta: float, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    """positions (B, L) int -> cos, sin (B, L, head_dim), computed in fp32 then cast."""
    exponents = torch.arange(0, head_dim, 2, device=positions.device, dtype=torch.int64).float() / head_dim
    inv_freq = 1.0 / theta**exponents
    freqs = positions.float()[:, :, None] * inv_freq[None, None, :]  # (B, L, head_dim/2)
    emb = torch.cat([freqs, freqs], dim=-1)
    return emb.cos().to(dtype), emb.sin().to(dtype)


def rotate_half(x: Tensor) -> Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([-x2, x1], dim=-1)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """x (B, heads, L, head_dim); cos/sin (B, L, head_dim)."""
    cos, sin = cos[:, None], sin[:, None]
    return x * cos + rotate_half(x) * sin


def additive_mask(allowed: Tensor, dtype: torch.dtype) -> Tensor:
    """Boolean (B, Lq, Lk) 'may attend' -> additive (B, 1, Lq, Lk) bias."""
    zero = torch.zeros((), dtype=dtype, device=allowed.device)
    neg = torch.full((), MASK_VALUE, dtype=dtype, device=allowed.device)
    return torch.where(allowed[:, None], zero, neg)


def attention(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None) -> Tensor:
    """q (B, H, Lq, d), k/v (B, KV, Lk, d), bias (B, 1, Lq, Lk) -> (B, Lq, H*d)."""
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, enable_gqa=k.shape[1] != q.shape[1])
    b, h, lq, d = out.shape
    return out.transpose(1, 2).reshape(b, lq, h * d)


class GemmaAttention(nn.Module):
    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.heads, self.kv_heads, self.head_dim = cfg.heads, cfg.kv_heads, cfg.head_dim
        self.q_proj = nn.Linear(cfg.width, cfg.heads * cfg.head_dim, bias=False)
        self.k_proj = nn.Linear(cfg.width, cfg.kv_heads * cfg.head_dim, bias=False)
        self.v_proj = nn.Linear(cfg.width, cfg.kv_heads * cfg.head_dim, bias=False)
        self.o_proj = nn.Linear(cfg.heads * cfg.head_dim, cfg.width, bias=False)

    def project(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """x (B, L, width) -> q (B, heads, L, d), k and v (B, kv_heads, L, d)."""
        b, l, _ = x.shape
        q = self.q_proj(x).view(b, l, self.heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(b, l, self.kv_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(b, l, self.kv_heads, self.head_dim).transpose(1, 2)
        return q, k, v


class GemmaMLP(nn.Module):
    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.gate_proj = nn.Linear(cfg.width, cfg.mlp, bias=False)
        self.up_proj = nn.Linear(cfg.width, cfg.mlp, bias=False)
        self.down_proj = nn.Linear(cfg.mlp, cfg.width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


def make_norm(cfg: GemmaConfig, cond_dim: int | None) -> RMSNorm | AdaRMSNorm:
    return AdaRMSNorm(cfg.width, cond_dim, cfg.rms_eps) if cfg.adarms else RMSNorm(cfg.width, cfg.rms_eps)


class GemmaLayer(nn.Module):
    def __init__(self, cfg: GemmaConfig, cond_dim: int | None = None):
        super().__init__()
        self.self_attn = GemmaAttention(cfg)
        self.mlp = GemmaMLP(cfg)
        self.input_layernorm = make_norm(cfg, cond_dim)
        self.post_attention_layernorm = make_norm(cfg, cond_dim)


class GemmaModel(nn.Module):
    """A Gemma stack. `vocab_size=None` builds it without token embeddings (the action expert).

    The expert's adaRMS condition has the expert's own width (openpi: adarms_cond_dim = width).
    """

    def __init__(self, cfg: GemmaConfig, vocab_size: int | None = None):
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(vocab_size, cfg.width) if vocab_size is not None else None
        cond_dim = cfg.width if cfg.adarms else None
        self.layers = nn.ModuleList([GemmaLayer(cfg, cond_dim) for _ in range(cfg.depth)])
        self.norm = make_norm(cfg, cond_dim)

    def embed(self, tokens: Tensor) -> Tensor:
        """Token ids -> embeddings scaled by sqrt(width) (the only embedding normalizer)."""
        if self.embed_tokens is None:
            raise ValueError("this Gemma stack has no token embeddings")
        emb = self.embed_tokens(tokens)
        return emb * math.sqrt(emb.shape[-1])

    def forward(self, x: Tensor, allowed: Tensor, positions: Tensor,
                cond: Tensor | None = None) -> tuple[Tensor, KVCache]:
        """One stream alone: x (B, L, width), allowed (B, L, L) bool, positions (B, L).

        Returns the final-norm hidden states and the per-layer K/V (keys after RoPE).
        """
        (out,), cache = joint_forward([self], [x], [cond], allowed, positions)
        return out, cache


def joint_layer(
    layers: Sequence[GemmaLayer],
    streams: Sequence[Tensor | None],
    conds: Sequence[Tensor | None],
    cos: Tensor,
    sin: Tensor,
    bias: Tensor,
    past: tuple[Tensor, Tensor] | None = None,
) -> tuple[list[Tensor | None], tuple[Tensor, Tensor]]:
    """One layer of joint attention over the present streams (None = stream absent).

    cos/sin cover the concatenated present streams; `past` holds cached K/V (already rotated)
    that the queries attend to ahead of the new keys, in the mask's column order.
    Returns the new stream states and this layer's new (k, v) (after RoPE).
    """
    qs, ks, vs, gates, lengths = [], [], [], [], []
    for layer, x, cond in zip(layers, streams, conds, strict=True):
        if x is None:
            continue
        h, gate = layer.input_layernorm(x, cond)
        q, k, v = layer.self_attn.project(h)
        qs.append(q)
        ks.append(k)
        vs.append(v)
        gates.append(gate)
        lengths.append(x.shape[1])
    q, k, v = torch.cat(qs, dim=2), torch.cat(ks, dim=2), torch.cat(vs, dim=2)
    q, k = apply_rope(q, cos, sin), apply_rope(k, cos, sin)
    new_kv = (k, v)
    if past is not None:
        k, v = torch.cat([past[0], k], dim=2), torch.cat([past[1], v], dim=2)
    attn = attention(q, k, v, bias.to(q.dtype))  # (B, L_total, heads*head_dim)

    outs: list[Tensor | None] = []
    start, i = 0, 0
    for layer, x, cond in zip(layers, streams, conds, strict=True):
        if x is None:
            outs.append(None)
            continue
        part = attn[:, start:start + lengths[i]]
        start += lengths[i]
        y = layer.self_attn.o_proj(part.to(layer.self_attn.o_proj.weight.dtype))
        x = gated_residual(x, y, gates[i])
        h, gate = layer.post_attention_layernorm(x, cond)
        x = gated_residual(x, layer.mlp(h.to(layer.mlp.up_proj.weight.dtype)), gate)
        outs.append(x)
        i += 1
    return outs, new_kv


def joint_forward(
    models: Sequence[GemmaModel],
    streams: Sequence[Tensor | None],
    conds: Sequence[Tensor | None],
    allowed: Tensor,
    positions: Tensor,
    past: KVCache | None = None,
) -> tuple[list[Tensor | None], KVCache]:
    """All layers of joint attention, then each present stream's final norm.

    allowed (B, L_new, L_past + L_new) bool, positions (B, L_new) for the new tokens.
    """
    ref = next(x for x in streams if x is not None)
    head_cfg = models[0].cfg
    cos, sin = rope_cos_sin(positions, head_cfg.head_dim, head_cfg.rope_theta, ref.dtype)
    bias = additive_mask(allowed, ref.dtype)
    cache: KVCache = []
    for i in range(head_cfg.depth):
        layers = [m.layers[i] for m in models]
        layer_past = past[i] if past is not None else None
        streams, kv = joint_layer(layers, streams, conds, cos, sin, bias, layer_past)
        cache.append(kv)
    outs = [None if x is None else m.norm(x, c)[0] for m, x, c in zip(models, streams, conds, strict=True)]
    return outs, cache
