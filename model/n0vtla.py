"""N0-VTLA: the pi0.5 backbone plus the latent tactile pathway, in plain PyTorch.

    images ─ SigLIP ─ projector ─┐
    prompt+state ─ embed x√w ────┴─ prefix ─ Gemma 2B (llm) ─ final-norm context ─┐
    tactile diffs ─ DINOv2 ─ proj ─ g ─────────────────────── predictor ─ z ───────┤
    noise x_t, time t ─ action_in_proj, time MLP ─ [z_proj(z) ; action tokens] ─ Gemma 300M (expert,
        adaRMS on t), jointly attending the llm's per-layer K/V ─ action_out_proj ─ velocity v

Attention (DESIGN §6): the prefix sees only the prefix; z sees the prefix and z; the actions see
the prefix, z and the actions. With the tactile pathway disabled the suffix is pi0.5's alone.

Sampling runs the prefix once (K/V cached after RoPE), the predictor once, then `num_steps`
Euler steps of the expert alone against the cache, from t=1 (noise) to t=0.

Precision: the backbone (vision, projector, llm, expert) runs in the serving dtype, except the
norms and SigLIP's patch/position embeddings, which stay fp32 (openpi's
`to_bfloat16_for_selected_params`); the action/time projections and the tactile pathway stay
fp32, as openpi keeps its top-level projections.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from model.config import DeployConfig, ModelConfig
from model.gemma import AdaRMSNorm, GemmaModel, KVCache, RMSNorm, joint_forward
from model.siglip import LayerNorm, SiglipVision
from model.tactile import TactileEncoder, TactilePredictor, TactileReconHead

BACKBONE = ("vision.", "projector.", "llm.", "expert.")  # the parts that run in the serving dtype


def make_attention_mask(pad: Tensor, ar: Tensor) -> Tensor:
    """pad (B, L) bool, ar (B, L) int -> allowed (B, L, L) bool (big_vision / openpi make_att_2d_masks).

    A token may attend to valid tokens whose cumulative ar is <= its own: ar=1 opens a block
    that earlier tokens cannot see.
    """
    cum = torch.cumsum(ar, dim=1)
    return (cum[:, None, :] <= cum[:, :, None]) & (pad[:, None, :] & pad[:, :, None])


def time_embedding(t: Tensor, dim: int, min_period: float, max_period: float) -> Tensor:
    """t (B,) -> (B, dim) sin-cos embedding [sin, cos], computed in float64 then cast to fp32."""
    if dim % 2:
        raise ValueError(f"time embedding dimension must be even, got {dim}")
    float64 = torch.float64 if t.device.type != "mps" else torch.float32
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    angle = (1.0 / period * 2 * math.pi)[None, :] * t[:, None]
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=1).to(torch.float32)


@dataclass
class Prefix:
    """The encoded observation, reused by every denoising step."""

    embeds: Tensor  # (B, P, D_llm) prefix input embeddings (kept for the uncached reference path)
    pad: Tensor  # (B, P) bool
    hidden: Tensor  # (B, P, D_llm) final-norm llm hidden states (the predictor's context)
    kv: KVCache  # per llm layer (keys after RoPE, values), (B, kv_heads, P, head_dim)

    def select(self, rows: Tensor) -> Prefix:
        """The prefix of each of `rows` (B',) int: rows sharing one observation share one encoding."""
        return Prefix(self.embeds[rows], self.pad[rows], self.hidden[rows],
                      [(k[rows], v[rows]) for k, v in self.kv])


class N0VTLA(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.config = cfg
        self.deploy = DeployConfig()
        self.checkpoint_dir = None
        self.vision = SiglipVision(cfg.vision)
        self.projector = nn.Linear(cfg.vision.width, cfg.llm.width)
        self.llm = GemmaModel(cfg.llm, cfg.vocab_size)
        self.expert = GemmaModel(cfg.expert)
        width = cfg.expert.width
        self.action_in_proj = nn.Linear(cfg.action_dim, width)
        self.action_out_proj = nn.Linear(width, cfg.action_dim)
        self.time_mlp_in = nn.Linear(width, width)
        self.time_mlp_out = nn.Linear(width, width)
        tac = cfg.tactile
        if tac.enabled:
            self.tactile_encoder = TactileEncoder(tac, cfg.llm.width)
            self.tactile_predictor = TactilePredictor(tac, cfg.llm.width)
            self.z_proj = nn.Linear(cfg.llm.width, width)
            self.z_gate = nn.Parameter(torch.ones(1)) if tac.z_gate else None
            self.tactile_recon_head = TactileReconHead(tac, cfg.llm.width) if tac.recon_head else None

    # ---------------------------------------------------------------- properties
    @property
    def tactile_enabled(self) -> bool:
        return self.config.tactile.enabled

    @property
    def n_latent(self) -> int:
        return self.config.tactile.n_latent if self.tactile_enabled else 0

    @property
    def device(self) -> torch.device:
        return self.action_in_proj.weight.device

    @property
    def compute_dtype(self) -> torch.dtype:
        """The backbone's activation dtype (bf16 or fp32)."""
        return self.llm.layers[0].self_attn.q_proj.weight.dtype

    # ---------------------------------------------------------------- prefix
    def embed_prefix(self, images: list[Tensor], image_masks: list[Tensor], lang_tokens: Tensor,
                     lang_masks: Tensor) -> tuple[Tensor, Tensor]:
        """-> embeddings (B, P, D_llm), pad (B, P) with P = n_cameras * 256 + L.

        Rows of an absent camera (mask False) are not encoded; their tokens are zeros and masked.
        """
        dtype = self.compute_dtype
        batch = lang_tokens.shape[0]
        embeds, pads = [], []
        for pixels, mask in zip(images, image_masks, strict=True):
            if bool(mask.all()):
                tokens = self.projector(self.vision(pixels)).to(dtype)
            else:
                tokens = torch.zeros(batch, self.vision.num_tokens, self.config.llm.width,
                                     dtype=dtype, device=self.device)
                if bool(mask.any()):
                    tokens[mask] = self.projector(self.vision(pixels[mask])).to(dtype)
            embeds.append(tokens)
            pads.append(mask[:, None].expand(batch, tokens.shape[1]))
        embeds.append(self.llm.embed(lang_tokens).to(dtype))
        pads.append(lang_masks)
        return torch.cat(embeds, dim=1), torch.cat(pads, dim=1)

    def embed_prefix_static(self, images: list[Tensor], image_masks: list[Tensor], lang_tokens: Tensor,
                            lang_masks: Tensor) -> tuple[Tensor, Tensor]:
        """`embed_prefix` with no data-dependent branch, for the compiled path (model.compiled).

        Every row of every camera goes through one SigLIP call (cameras stacked along the batch)
        and an absent camera's tokens are zeroed afterwards, so the shapes depend only on B.
        """
        dtype = self.compute_dtype
        batch = lang_tokens.shape[0]
        tokens = self.projector(self.vision(torch.cat(images, dim=0))).to(dtype)  # (n_cams * B, 256, D)
        zero = torch.zeros((), dtype=dtype, device=tokens.device)
        embeds, pads = [], []
        for cam, mask in enumerate(image_masks):
            cam_tokens = tokens[cam * batch:(cam + 1) * batch]
            embeds.append(torch.where(mask[:, None, None], cam_tokens, zero))
            pads.append(mask[:, None].expand(batch, cam_tokens.shape[1]))
        embeds.append(self.llm.embed(lang_tokens).to(dtype))
        pads.append(lang_masks)
        return torch.cat(embeds, dim=1), torch.cat(pads, dim=1)

    @torch.inference_mode()
    def encode_prefix(self, images: list[Tensor], image_masks: list[Tensor], lang_tokens: Tensor,
                      lang_masks: Tensor) -> Prefix:
        """Run the llm over the prefix once; inputs as in `sample_actions` (validated here)."""
        return self.prefix_forward(images, image_masks, lang_tokens, lang_masks)

    def prefix_forward(self, images: list[Tensor], image_masks: list[Tensor], lang_tokens: Tensor,
                       lang_masks: Tensor) -> Prefix:
        """`encode_prefix` without inference mode, so training can backpropagate through it."""
        images, image_masks, lang_tokens, lang_masks = self._check_prefix_inputs(
            images, image_masks, lang_tokens, lang_masks)
        embeds, pad = self.embed_prefix(images, image_masks, lang_tokens, lang_masks)
        allowed, positions = self.attention_layout(pad)
        hidden, kv = self.llm(embeds, allowed, positions)
        return Prefix(embeds=embeds, pad=pad, hidden=hidden, kv=kv)

    # ---------------------------------------------------------------- masks and positions
    def suffix_ar(self, n_latent: int) -> list[int]:
        """Block starts of the suffix: z block [1, 0, ...] (if any), action block [1, 0, ...].

        Without z this is pi0.5's [1] + [0] * (H - 1).
        """
        h = self.config.action_horizon
        z_block = [1] + [0] * (n_latent - 1) if n_latent else []
        return z_block + [1] + [0] * (h - 1)

    def attention_layout(self, prefix_pad: Tensor, n_latent: int | None = None,
                         hide_prefix: bool = False) -> tuple[Tensor, Tensor]:
        """-> allowed (B, L, L) bool and positions (B, L) over the prefix alone (n_latent None)
        or over [prefix ; z (n_latent tokens) ; actions].

        Positions are cumsum(pad) - 1: masked prefix slots repeat the previous index and the
        suffix starts at sum(prefix_pad). `hide_prefix` (the paper's Stage-2 alignment) removes
        the prefix keys/values from every suffix query, z positions included: were only the
        action queries masked, prefix information would reach them through the z positions'
        hidden states one layer later. (z itself is still computed from the prefix context.)
        """
        batch, p = prefix_pad.shape
        ar = torch.zeros(batch, p, dtype=torch.int64, device=prefix_pad.device)
        pad = prefix_pad
        if n_latent is not None:
            suffix_ar = torch.tensor(self.suffix_ar(n_latent), dtype=torch.int64, device=prefix_pad.device)
            ar = torch.cat([ar, suffix_ar[None].expand(batch, -1)], dim=1)
            pad = torch.cat([pad, torch.ones(batch, len(suffix_ar), dtype=torch.bool, device=pad.device)], 1)
        allowed = make_attention_mask(pad, ar)
        if n_latent is not None and hide_prefix:
            allowed[:, p:, :p] = False
        positions = torch.cumsum(pad.long(), dim=1) - 1
        return allowed, positions

    # ---------------------------------------------------------------- tactile pathway
    def encode_tactile(self, batch: int, tactile: Tensor | None, tactile_masks: Tensor | None,
                       tactile_zero: Tensor | None) -> tuple[Tensor, Tensor]:
        """-> g (B, V*T, D_llm), g_mask (B, V*T) over the config's tactile views (T=10 per view).

        Present views with a non-zero difference are encoded (one batched encoder call); present
        views flagged in `tactile_zero` reuse the encoder's cached zero-image tokens; absent
        views are never encoded and are masked out.
        """
        views = len(self.config.tactile_views)
        present, zero = self._check_tactile_inputs(batch, tactile, tactile_masks, tactile_zero)
        encoder = self.tactile_encoder
        per_view = encoder.tokens_per_view
        width = self.config.llm.width
        dtype = encoder.tactile_proj.weight.dtype
        tokens = torch.zeros(batch, views, per_view, width, dtype=dtype, device=self.device)
        encode = present & ~zero
        if bool(encode.any()):
            tokens[encode] = encoder(tactile[encode].to(device=self.device, dtype=dtype)).to(dtype)
        if bool(zero.any()):
            tokens[zero] = encoder.zero_tokens().to(dtype)
        g_mask = present[:, :, None].expand(batch, views, per_view).reshape(batch, views * per_view)
        return tokens.reshape(batch, views * per_view, width), g_mask

    def encode_tactile_static(self, tactile: Tensor, present: Tensor, zero: Tensor) -> tuple[Tensor, Tensor]:
        """`encode_tactile` with no data-dependent branch (the compiled path): tactile (B, V, 3, S, S),
        present and zero (B, V) bool, all given. Every view is encoded; a zero-flagged or absent
        view's image is replaced by zeros first (a zero difference encodes to `zero_tokens`), and
        an absent view's tokens are zeroed and masked, as in `encode_tactile`."""
        batch, views = present.shape
        encoder = self.tactile_encoder
        dtype = encoder.tactile_proj.weight.dtype
        encode = (present & ~zero).reshape(-1)[:, None, None, None]
        images = torch.where(encode, tactile.flatten(0, 1).to(dtype), torch.zeros((), dtype=dtype,
                                                                                  device=tactile.device))
        tokens = encoder(images).to(dtype).view(batch, views, encoder.tokens_per_view, -1)
        tokens = torch.where(present[:, :, None, None], tokens, torch.zeros((), dtype=dtype,
                                                                            device=tokens.device))
        g_mask = present[:, :, None].expand(batch, views, encoder.tokens_per_view).reshape(batch, -1)
        return tokens.reshape(batch, g_mask.shape[1], -1), g_mask

    @torch.inference_mode()
    def predict_latent(self, prefix: Prefix, tactile: Tensor | None = None,
                       tactile_masks: Tensor | None = None,
                       tactile_zero: Tensor | None = None) -> Tensor | None:
        """-> z (B, n_latent, D_llm), or None when the tactile pathway is disabled.

        With no present view the predictor's learned null token stands in for g.
        """
        return self.latent_forward(prefix, tactile, tactile_masks, tactile_zero)

    def latent_forward(self, prefix: Prefix, tactile: Tensor | None = None,
                       tactile_masks: Tensor | None = None,
                       tactile_zero: Tensor | None = None) -> Tensor | None:
        """`predict_latent` without inference mode (training)."""
        if not self.tactile_enabled:
            if tactile is not None and (tactile_masks is None or bool(tactile_masks.any())):
                raise ValueError("tactile: this model has no tactile pathway (config.tactile.enabled is "
                                 "false); send no tactile views")
            return None
        batch = prefix.pad.shape[0]
        g, g_mask = self.encode_tactile(batch, tactile, tactile_masks, tactile_zero)
        return self.tactile_predictor(g, g_mask, prefix.hidden, prefix.pad)

    # ---------------------------------------------------------------- suffix
    def latent_tokens(self, z: Tensor | None) -> Tensor | None:
        """z (B, n_latent, D_llm) -> expert-width tokens z_proj(z) (* z_gate), in the compute dtype."""
        if z is None:
            return None
        tokens = self.z_proj(z.to(self.z_proj.weight.dtype))
        if self.z_gate is not None:
            tokens = tokens * self.z_gate
        return tokens.to(self.compute_dtype)

    def embed_suffix(self, z_tokens: Tensor | None, x_t: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """-> suffix embeddings (B, n_latent + H, W) [z tokens ; action tokens] and adaRMS cond (B, W)."""
        temb = time_embedding(t, self.action_in_proj.out_features, self.config.time_min_period,
                              self.config.time_max_period)
        cond = nn.functional.silu(self.time_mlp_in(temb.to(self.time_mlp_in.weight.dtype)))
        cond = nn.functional.silu(self.time_mlp_out(cond))
        actions = self.action_in_proj(x_t.to(self.action_in_proj.weight.dtype)).to(self.compute_dtype)
        embeds = actions if z_tokens is None else torch.cat([z_tokens, actions], dim=1)
        return embeds, cond

    def velocity(self, suffix_out: Tensor) -> Tensor:
        """Expert output (B, S, W) -> velocity (B, H, action_dim); z positions are sliced off."""
        h = self.config.action_horizon
        return self.action_out_proj(suffix_out[:, -h:].float())

    def denoise_step(self, prefix: Prefix, z_tokens: Tensor | None, x_t: Tensor, t: Tensor,
                     cached: bool = True, hide_prefix: bool = False) -> Tensor:
        """v(x_t, t) -> (B, H, action_dim). Cached: the expert alone against the prefix K/V.

        Uncached (reference): a joint forward of prefix and suffix through both stacks.
        """
        embeds, cond = self.embed_suffix(z_tokens, x_t, t)
        n_latent = 0 if z_tokens is None else z_tokens.shape[1]
        allowed, positions = self.attention_layout(prefix.pad, n_latent, hide_prefix)
        p = prefix.pad.shape[1]
        if cached:
            (_, out), _ = joint_forward([self.llm, self.expert], [None, embeds], [None, cond],
                                        allowed[:, p:], positions[:, p:], past=prefix.kv)
        else:
            (_, out), _ = joint_forward([self.llm, self.expert], [prefix.embeds, embeds], [None, cond],
                                        allowed, positions)
        return self.velocity(out)

    def action_velocity(self, prefix: Prefix, z: Tensor | None, x_t: Tensor, t: Tensor,
                        hide_prefix: bool = False) -> Tensor:
        """Training-time v(x_t, t) (B, H, action_dim), differentiable: the expert over
        [z_proj(z) ; action tokens] against the prefix K/V of `prefix_forward`. Equal to a joint
        prefix+suffix forward (openpi's training path) because the prefix never attends to the
        suffix. `hide_prefix`: Stage 2, see `attention_layout`."""
        return self.denoise_step(prefix, self.latent_tokens(z), x_t, t, cached=True, hide_prefix=hide_prefix)

    @torch.inference_mode()
    def denoise(self, prefix: Prefix, z: Tensor | None, noise: Tensor, num_steps: int = 10,
                cached: bool = True) -> Tensor:
        """Euler from t=1 (noise) to t=0: x += dt * v with dt = -1/num_steps, t accumulated in fp32."""
        if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
            raise ValueError(f"num_steps: expected a positive integer, got {num_steps!r}")
        batch = noise.shape[0]
        z_tokens = self.latent_tokens(z)
        dt = torch.tensor(-1.0 / num_steps, dtype=torch.float32, device=self.device)
        t = torch.tensor(1.0, dtype=torch.float32, device=self.device)
        x_t = noise
        while t >= -dt / 2:
            v = self.denoise_step(prefix, z_tokens, x_t, t.expand(batch), cached=cached)
            x_t = x_t + dt * v
            t = t + dt
        return x_t

    # ---------------------------------------------------------------- entry points
    @torch.inference_mode()
    def sample_actions(self, images: list[Tensor], image_masks: list[Tensor], lang_tokens: Tensor,
                       lang_masks: Tensor, tactile: Tensor | None = None, tactile_masks: Tensor | None = None,
                       noise: Tensor | None = None, num_steps: int = 10, tactile_zero: Tensor | None = None,
                       return_latent: bool = False, cached: bool = True,
                       prefix_rows: Tensor | None = None) -> Tensor | tuple[Tensor, Tensor | None]:
        """One action chunk per row: (B, H, action_dim) normalized actions.

        images: list of (B, 3, S, S) float in [-1, 1], one per camera in config.cameras order;
        image_masks: list of (B,) bool; lang_tokens (B, L) int64; lang_masks (B, L) bool;
        tactile (B, V, 3, S_t, S_t) contact differences or None; tactile_masks (B, V) bool;
        tactile_zero (B, V) bool: present views known to equal their baseline; noise (B, H, 32).
        With return_latent: (actions, z (B, n_latent, D_llm) or None without the tactile pathway).
        `cached=False` is the reference path: a full joint forward in every step.
        prefix_rows (B,) int64: when given, images and lang_* hold B' <= B distinct observations and
        row i uses observation prefix_rows[i] (e.g. a probe's touch-removed twin reuses the prefix).
        """
        prefix = self.encode_prefix(images, image_masks, lang_tokens, lang_masks)
        if prefix_rows is not None:
            prefix = prefix.select(prefix_rows.to(self.device))
        z = self.predict_latent(prefix, tactile, tactile_masks, tactile_zero)
        noise = self._check_noise(noise, prefix.pad.shape[0])
        actions = self.denoise(prefix, z, noise, num_steps, cached=cached)
        return (actions, z) if return_latent else actions

    # ---------------------------------------------------------------- input checks
    def _check_prefix_inputs(self, images, image_masks, lang_tokens, lang_masks):
        cams = self.config.cameras
        size = self.config.vision.image_size
        if not isinstance(images, (list, tuple)) or len(images) != len(cams):
            got = len(images) if isinstance(images, (list, tuple)) else type(images).__name__
            raise ValueError(f"images: expected a list of {len(cams)} tensors (one per camera {cams}), "
                             f"got {got}")
        if not isinstance(image_masks, (list, tuple)) or len(image_masks) != len(cams):
            got = len(image_masks) if isinstance(image_masks, (list, tuple)) else type(image_masks).__name__
            raise ValueError(f"image_masks: expected a list of {len(cams)} (B,) bool tensors, got {got}")
        if not torch.is_tensor(lang_tokens) or lang_tokens.ndim != 2 or lang_tokens.dtype.is_floating_point \
                or lang_tokens.dtype == torch.bool:
            raise ValueError(f"lang_tokens: expected (B, L) int64, got {_describe(lang_tokens)}")
        batch = lang_tokens.shape[0]
        if batch < 1 or lang_tokens.shape[1] < 1:
            raise ValueError(f"lang_tokens: expected (B, L) with B, L >= 1, got {tuple(lang_tokens.shape)}")
        if int(lang_tokens.min()) < 0 or int(lang_tokens.max()) >= self.config.vocab_size:
            raise ValueError(f"lang_tokens: expected ids in [0, {self.config.vocab_size}), got range "
                             f"[{int(lang_tokens.min())}, {int(lang_tokens.max())}]")
        if not torch.is_tensor(lang_masks) or lang_masks.dtype != torch.bool \
                or tuple(lang_masks.shape) != tuple(lang_tokens.shape):
            raise ValueError(f"lang_masks: expected bool {tuple(lang_tokens.shape)}, "
                             f"got {_describe(lang_masks)}")
        out_images, out_masks = [], []
        for cam, pixels, mask in zip(cams, images, image_masks, strict=True):
            if not torch.is_tensor(pixels) or not pixels.dtype.is_floating_point \
                    or tuple(pixels.shape) != (batch, 3, size, size):
                raise ValueError(f"images[{cam!r}]: expected ({batch}, 3, {size}, {size}) float in [-1, 1], "
                                 f"got {_describe(pixels)}")
            if not torch.is_tensor(mask) or mask.dtype != torch.bool or tuple(mask.shape) != (batch,):
                raise ValueError(f"image_masks[{cam!r}]: expected ({batch},) bool, got {_describe(mask)}")
            out_images.append(pixels.to(self.device))
            out_masks.append(mask.to(self.device))
        return out_images, out_masks, lang_tokens.to(self.device, torch.int64), lang_masks.to(self.device)

    def _check_tactile_inputs(self, batch, tactile, tactile_masks, tactile_zero) -> tuple[Tensor, Tensor]:
        views = self.config.tactile_views
        size = self.config.tactile.encoder.image_size
        v = len(views)
        for name, flags in (("tactile_masks", tactile_masks), ("tactile_zero", tactile_zero)):
            if flags is not None and (not torch.is_tensor(flags) or flags.dtype != torch.bool
                                      or tuple(flags.shape) != (batch, v)):
                raise ValueError(f"{name}: expected ({batch}, {v}) bool over views {views}, "
                                 f"got {_describe(flags)}")
        if tactile is not None and (not torch.is_tensor(tactile) or not tactile.dtype.is_floating_point
                                    or tuple(tactile.shape) != (batch, v, 3, size, size)):
            raise ValueError(f"tactile: expected ({batch}, {v}, 3, {size}, {size}) float contact differences "
                             f"over views {views}, got {_describe(tactile)}")
        if tactile_masks is None:
            full = tactile is not None or tactile_zero is not None
            present = torch.full((batch, v), full, dtype=torch.bool, device=self.device)
        else:
            present = tactile_masks.to(self.device)
        zero = torch.zeros_like(present) if tactile_zero is None else present & tactile_zero.to(self.device)
        if tactile is None and bool((present & ~zero).any()):
            missing = sorted({views[i] for i in (present & ~zero).nonzero()[:, 1].tolist()})
            raise ValueError(f"tactile: views {missing} are marked present and not zero, but tactile is None")
        return present, zero

    def _check_noise(self, noise: Tensor | None, batch: int) -> Tensor:
        shape = (batch, self.config.action_horizon, self.config.action_dim)
        if noise is None:
            return torch.randn(shape, dtype=torch.float32, device=self.device)
        if not torch.is_tensor(noise) or not noise.dtype.is_floating_point or tuple(noise.shape) != shape:
            raise ValueError(f"noise: expected {shape} float, got {_describe(noise)}")
        return noise.to(self.device, torch.float32)


def _describe(x) -> str:
    if torch.is_tensor(x):
        return f"{tuple(x.shape)} {x.dtype}"
    return type(x).__name__


# -------------------------------------------------------------------- dtypes and initialization
def parameter_dtypes(model: N0VTLA, dtype: torch.dtype) -> dict[str, torch.dtype]:
    """Serving dtype of every parameter: `dtype` for the backbone except norms and SigLIP's
    patch/position embeddings; fp32 for everything else."""
    norm_prefixes = tuple(f"{name}." for name, m in model.named_modules()
                          if isinstance(m, (RMSNorm, AdaRMSNorm, LayerNorm)))
    out = {}
    for name, _ in model.named_parameters():
        keep_fp32 = name.startswith(norm_prefixes) or name.startswith("vision.embeddings.")
        out[name] = dtype if name.startswith(BACKBONE) and not keep_fp32 else torch.float32
    return out


INIT_STD = 0.02


def sincos_grid(width: int, grid: int, amplitude: float = 0.5) -> Tensor:
    """(grid*grid, width) 2-D sin-cos position codes, row-major like the patch sequence.

    Half the channels encode the row, half the column, each as sin/cos over geometric frequencies.
    A from-scratch ViT starts out knowing where each patch is, which small models trained on little
    data otherwise learn slowly. `amplitude` keeps them on the scale of the patch embeddings."""
    if width % 4:
        raise ValueError(f"sincos_grid: width {width} must be a multiple of 4")
    quarter = width // 4
    freqs = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter))
    coords = torch.arange(grid, dtype=torch.float64)
    rows, cols = torch.meshgrid(coords, coords, indexing="ij")
    parts = []
    for axis in (rows.reshape(-1), cols.reshape(-1)):
        angle = axis[:, None] * freqs[None]
        parts += [torch.sin(angle), torch.cos(angle)]
    return (amplitude * torch.cat(parts, dim=1)).float()


def state_bin_codes(width: int, bins: int = 256, amplitude: float = INIT_STD * math.sqrt(2.0)) -> Tensor:
    """(bins, width) smooth codes of the state bins 0..bins-1: sin/cos of the bin's value over
    geometric frequencies, from a quarter turn across the whole range (monotone, near linear) to
    a period of about 4 bins (neighbours stay apart).

    pi0.5 reads the state as number tokens, whose embeddings in a pretrained Gemma already lie
    on a curve ordered by value. Randomly initialized, every bin is an unrelated vector, and a
    small model trained on little data learns each one from the few frames whose state fell
    into it: its actions then jump when the state crosses a bin. `amplitude` gives the codes the
    RMS of the other token embeddings."""
    if width % 2:
        raise ValueError(f"state_bin_codes: width {width} must be even")
    half = width // 2
    value = torch.arange(bins, dtype=torch.float64)[:, None] / (bins - 1)
    freqs = (math.pi / 2) * 2.0 ** torch.linspace(0.0, math.log2(bins / 2), half, dtype=torch.float64)
    angle = value * freqs[None]
    return (amplitude * torch.cat([torch.sin(angle), torch.cos(angle)], dim=1)).float()


@torch.no_grad()
def init_state_bin_embeddings(model: N0VTLA, bin_token_ids: Sequence[int]) -> None:
    """Set the token embeddings of the state bins (``bin_token_ids[b]`` is bin b's token) to
    `state_bin_codes`. For randomly initialized models whose tokenizer has one piece per bin."""
    table = model.llm.embed_tokens.weight
    ids = torch.as_tensor(list(bin_token_ids), dtype=torch.int64)
    if ids.ndim != 1 or ids.numel() < 2 or int(ids.min()) < 0 or int(ids.max()) >= table.shape[0]:
        raise ValueError(f"bin_token_ids: expected {table.shape[0]}-vocabulary ids, one per bin, "
                         f"got {ids.numel()} ids in [{int(ids.min())}, {int(ids.max())}]")
    table[ids] = state_bin_codes(table.shape[1], ids.numel()).to(table)


@torch.no_grad()
def init_weights(model: N0VTLA, generator: torch.Generator) -> None:
    """Random init like the real models, tensor by tensor, deterministic for a generator.

    Linear/conv weights ~ N(0, 1/fan_in) (std ~0.02 at the real widths, and still
    signal-preserving in the small presets), embeddings and learned tokens ~ N(0, 0.02) (SigLIP's
    position embeddings: a 2-D sin-cos grid, `sincos_grid`), biases
    0; (1 + w) RMSNorm weights 0; LayerNorm 1/0; adaRMS dense weight N(0, 0.02) with bias
    (scale 0, shift 0, gate 1) so each residual branch starts open; DINOv2 layer scale at its
    configured init; z_gate 1.
    Values are drawn on the CPU in fp32 so a seed gives the same model on every device.
    """
    tac = model.config.tactile

    def normal(t: Tensor, std: float = INIT_STD) -> None:
        t.copy_(torch.randn(t.shape, generator=generator) * std)

    for mname, module in model.named_modules():
        params = dict(module.named_parameters(recurse=False))
        if not params:
            continue
        if isinstance(module, RMSNorm):
            module.weight.zero_()
        elif isinstance(module, nn.LayerNorm):
            module.weight.fill_(1.0)
            module.bias.zero_()
        elif isinstance(module, nn.Embedding):
            if mname.endswith("position_embedding"):  # SigLIP: a 2-D sin-cos grid, as MAE starts from
                module.weight.copy_(sincos_grid(module.weight.shape[1], round(module.weight.shape[0] ** 0.5)))
            else:
                normal(module.weight)
        elif isinstance(module, (nn.Linear, nn.Conv2d)):
            if mname.endswith("layernorm.dense"):  # adaRMS modulation: (scale, shift, gate)
                normal(module.weight)
                module.bias.zero_()
                module.bias.view(3, -1)[2].fill_(1.0)
                continue
            normal(module.weight, module.weight[0].numel() ** -0.5)
            if module.bias is not None:
                module.bias.zero_()
        else:
            for pname, p in params.items():
                if pname in ("in_proj_bias", "mask_token"):
                    p.zero_()
                elif pname == "lambda1":
                    p.fill_(tac.encoder.layerscale_init)
                elif pname == "z_gate":
                    p.fill_(1.0)
                elif pname in ("in_proj_weight", "cls_token", "position_embeddings", "latent_queries",
                               "null_g"):
                    normal(p)
                else:
                    raise ValueError(f"init_weights: no init rule for parameter {mname}.{pname} "
                                     f"of {type(module).__name__}")
