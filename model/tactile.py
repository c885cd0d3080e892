"""The latent tactile pathway: frozen DINOv2 encoder, tactile predictor, Stage-1 reconstruction head.

Per tactile view the encoder turns the contact difference `tac_t - tac_0` into 10 tokens
(CLS + 3x3 adaptive-average-pooled patch grid) and projects them to the backbone width; the
views' tokens concatenated are `g`. The predictor's learned latent queries cross-attend to `g`
only, with the masked mean of the vision-language context added to the queries (the reference
implementation's "tactile_kv" architecture), and emit the latent tactile tokens `z`.

State-dict names match the reference N0-VTLA checkpoints:
    tactile_encoder.{backbone.* (HF Dinov2Model names), tactile_proj}
    tactile_predictor.{latent_queries, null_g, layers.i.{norm_q, norm_kv, attn, norm_ff, ff.0, ff.2},
                       vl_query_adapter}
    tactile_recon_head.mlp.{0, 2}
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.config import TactileConfig
from model.dinov2 import Dinov2Model


def pool_tokens(z: Tensor) -> Tensor:
    """(B, n, D) -> (B, D): mean over tokens (the reference's h(.) before InfoNCE and the recon head)."""
    return z.mean(dim=1)


class TactileEncoder(nn.Module):
    """Frozen DINOv2 over a contact-difference image -> CLS + pool x pool tokens -> trainable projection."""

    def __init__(self, cfg: TactileConfig, out_width: int):
        super().__init__()
        self.cfg = cfg
        self.pool = cfg.pool
        self.image_size = cfg.encoder.image_size
        self.backbone = Dinov2Model(cfg.encoder)
        self.backbone.requires_grad_(False)
        self.backbone.eval()
        self.tactile_proj = nn.Linear(cfg.encoder.width, out_width)
        self._zero_features: Tensor | None = None  # (tokens, enc_width), see zero_tokens

    @property
    def tokens_per_view(self) -> int:
        return 1 + self.pool * self.pool

    def train(self, mode: bool = True) -> TactileEncoder:
        super().train(mode)
        self.backbone.eval()  # frozen: never in training mode
        self.clear_cache()
        return self

    def clear_cache(self) -> None:
        """Drop the cached zero-image encoding (call after loading or changing backbone weights)."""
        self._zero_features = None

    def features(self, diff: Tensor) -> Tensor:
        """(N, 3, h, w) contact difference in [-2, 2] -> (N, 1 + pool^2, enc_width).

        The difference goes in as it is (no ImageNet normalization), as in the reference.
        """
        if diff.ndim != 4 or diff.shape[1] != 3:
            raise ValueError(f"tactile difference: expected (N, 3, h, w), got {tuple(diff.shape)}")
        patch = self.cfg.encoder.patch
        grid_h, grid_w = diff.shape[2] // patch, diff.shape[3] // patch
        with torch.no_grad():
            hidden = self.backbone(diff)  # (N, 1 + gh*gw, E), after the final layernorm
            cls, patches = hidden[:, :1], hidden[:, 1:]
            n, _, width = patches.shape
            grid = patches.transpose(1, 2).reshape(n, width, grid_h, grid_w)
            pooled = F.adaptive_avg_pool2d(grid, self.pool)  # (N, E, pool, pool)
            pooled = pooled.flatten(2).transpose(1, 2)  # (N, pool*pool, E), row-major
            return torch.cat([cls, pooled], dim=1)

    def forward(self, diff: Tensor) -> Tensor:
        """(N, 3, h, w) -> (N, 1 + pool^2, out_width)."""
        return self.tactile_proj(self.features(diff).to(self.tactile_proj.weight.dtype))

    def zero_tokens(self) -> Tensor:
        """(1 + pool^2, out_width): the tokens of a zero difference (no contact) at the configured size.

        The frozen backbone's features of the zero image are computed once per device/dtype and
        cached; the (trainable) projection is applied on every call, so the result always equals
        forward(zeros) for the current weights.
        """
        weight = self.backbone.embeddings.cls_token
        cached = self._zero_features
        # An encoding cached under inference_mode cannot enter autograd later: recompute it then.
        stale = cached is None or cached.device != weight.device or cached.dtype != weight.dtype or (
            cached.is_inference() and not torch.is_inference_mode_enabled())
        if stale:
            size = self.image_size
            zeros = torch.zeros(1, 3, size, size, device=weight.device, dtype=weight.dtype)
            cached = self._zero_features = self.features(zeros)[0]
        return self.tactile_proj(cached.to(self.tactile_proj.weight.dtype))


class CrossAttentionLayer(nn.Module):
    """Pre-LN cross-attention + FFN; the conditioned query steers attention, the residual walks the plain one:

        x = q + MHA(norm_q(q_attn), norm_kv(kv), norm_kv(kv));  x = x + ff(norm_ff(x))
    """

    def __init__(self, width: int, heads: int, ff_mult: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(width)
        self.norm_kv = nn.LayerNorm(width)
        self.attn = nn.MultiheadAttention(width, heads, batch_first=True)
        self.norm_ff = nn.LayerNorm(width)
        self.ff = nn.Sequential(nn.Linear(width, ff_mult * width), nn.GELU(),
                                nn.Linear(ff_mult * width, width))

    def forward(self, q: Tensor, q_attn: Tensor, kv: Tensor, kv_mask: Tensor) -> Tensor:
        kv = self.norm_kv(kv)
        # key_padding_mask: True = ignore. Every row has at least one valid key (see TactilePredictor).
        attn_out, _ = self.attn(self.norm_q(q_attn), kv, kv, key_padding_mask=~kv_mask, need_weights=False)
        x = q + attn_out
        return x + self.ff(self.norm_ff(x))


class TactilePredictor(nn.Module):
    """Latent queries cross-attend to the tactile tokens g (the only keys/values) -> z (B, n_latent, D)."""

    def __init__(self, cfg: TactileConfig, width: int):
        super().__init__()
        if width % cfg.predictor_heads:
            raise ValueError(f"tactile predictor: width {width} is not divisible by "
                             f"predictor_heads {cfg.predictor_heads}")
        self.n_latent = cfg.n_latent
        self.width = width
        self.latent_queries = nn.Parameter(torch.randn(cfg.n_latent, width) * 0.02)
        # Stands in for g in rows with no tactile token at all, so z is always produced.
        self.null_g = nn.Parameter(torch.randn(1, width) * 0.02)
        self.layers = nn.ModuleList([CrossAttentionLayer(width, cfg.predictor_heads, cfg.predictor_ff_mult)
                                     for _ in range(cfg.predictor_layers)])
        self.vl_query_adapter = nn.Linear(width, width)

    def forward(self, g: Tensor, g_mask: Tensor, context: Tensor, context_mask: Tensor) -> Tensor:
        """g (B, T, D), g_mask (B, T) bool, context (B, L, D), context_mask (B, L) bool -> z.

        `context` is the final-norm prefix hidden states. Returns z (B, n_latent, D) in the
        predictor's parameter dtype. T may be 0 (no tactile views).
        """
        b, d = context.shape[0], self.width
        if g.ndim != 3 or g.shape[0] != b or g.shape[2] != d:
            raise ValueError(f"tactile predictor g: expected ({b}, T, {d}), got {tuple(g.shape)}")
        if g_mask.shape != g.shape[:2] or g_mask.dtype != torch.bool:
            raise ValueError(f"tactile predictor g_mask: expected bool {tuple(g.shape[:2])}, "
                             f"got {g_mask.dtype} {tuple(g_mask.shape)}")
        if context.ndim != 3 or context.shape[2] != d:
            raise ValueError(f"tactile predictor context: expected (B, L, {d}), got {tuple(context.shape)}")
        if context_mask.shape != context.shape[:2] or context_mask.dtype != torch.bool:
            raise ValueError(f"tactile predictor context_mask: expected bool {tuple(context.shape[:2])}, "
                             f"got {context_mask.dtype} {tuple(context_mask.shape)}")
        dtype = self.latent_queries.dtype
        g, context = g.to(dtype), context.to(dtype)

        null = self.null_g.to(dtype).expand(b, 1, d)
        if g.shape[1] == 0:
            g, g_mask = null, torch.ones(b, 1, dtype=torch.bool, device=g.device)
        else:
            # Masked tokens are zeroed so that nothing in them (not even inf/nan) can reach z.
            g = torch.where(g_mask[..., None], g, torch.zeros((), dtype=dtype, device=g.device))
            # A row without any valid token gets null_g in slot 0, unmasked (per row, as the reference).
            no_tactile = ~g_mask.any(dim=1)  # (B,)
            first = torch.zeros_like(g_mask)
            first[:, 0] = True
            use_null = first & no_tactile[:, None]  # (B, T)
            g = torch.where(use_null[..., None], null, g)
            g_mask = g_mask | use_null

        weights = context_mask.to(dtype)[..., None]  # (B, L, 1)
        count = weights.sum(dim=1, keepdim=True).clamp(min=1.0)
        pooled = (context * weights).sum(dim=1, keepdim=True) / count  # (B, 1, D) masked mean
        query_cond = self.vl_query_adapter(pooled)  # (B, 1, D): steers attention, never added to z

        q = self.latent_queries.unsqueeze(0).expand(b, -1, -1)
        for layer in self.layers:
            q = layer(q, q + query_cond, g, g_mask)
        return q


class TactileReconHead(nn.Module):
    """Stage-1 only: mean-pooled z -> coarse (field x field) contact-change field."""

    def __init__(self, cfg: TactileConfig, width: int, mlp_ratio: int = 4):
        super().__init__()
        self.field = cfg.recon_field
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(),
                                 nn.Linear(mlp_ratio * width, self.field * self.field))

    def forward(self, z: Tensor) -> Tensor:
        """(B, n, D) -> (B, field, field)."""
        return self.mlp(pool_tokens(z)).view(z.shape[0], self.field, self.field)
