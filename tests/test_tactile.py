"""Tactile encoder, predictor and reconstruction head (model/tactile.py)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
import torch.nn.functional as F

from model.config import DinoConfig, TactileConfig
from model.tactile import TactileEncoder, TactilePredictor, TactileReconHead, pool_tokens

WIDTH = 32


def tiny_tactile(**overrides) -> TactileConfig:
    cfg = TactileConfig(encoder=DinoConfig(width=24, depth=2, heads=2, image_size=56, pos_grid=6),
                        n_latent=5, predictor_heads=2)
    return dataclasses.replace(cfg, **overrides)


@pytest.fixture(scope="module")
def encoder() -> TactileEncoder:
    torch.manual_seed(0)
    return TactileEncoder(tiny_tactile(), WIDTH)


def diffs(n: int, size: int = 56, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 3, size, size, generator=g) * 4 - 2


# ------------------------------------------------------------------ encoder
def test_encoder_tokens_are_cls_plus_pooled_patches(encoder):
    x = diffs(2)
    feats = encoder.features(x)
    assert feats.shape == (2, 10, 24)
    hidden = encoder.backbone(x)  # (2, 1 + 4*4, 24), after the final layernorm
    grid = hidden[:, 1:].reshape(2, 4, 4, 24).permute(0, 3, 1, 2)
    expected = torch.cat([hidden[:, :1], F.adaptive_avg_pool2d(grid, 3).flatten(2).transpose(1, 2)], dim=1)
    torch.testing.assert_close(feats, expected)
    # row-major: pooled token 1 covers the top-left 2x2 patches ((4 -> 3) pooling windows overlap by 1)
    torch.testing.assert_close(feats[:, 1], hidden[:, 1:].reshape(2, 4, 4, 24)[:, :2, :2].mean(dim=(1, 2)))
    out = encoder(x)
    assert out.shape == (2, 10, WIDTH)
    torch.testing.assert_close(out, encoder.tactile_proj(feats))


def test_encoder_is_frozen_and_projection_trains(encoder):
    assert all(not p.requires_grad for p in encoder.backbone.parameters())
    assert encoder.tactile_proj.weight.requires_grad
    encoder.train()
    assert not encoder.backbone.training  # the backbone stays in eval mode
    encoder.zero_grad(set_to_none=True)
    x = diffs(2).requires_grad_(True)
    encoder(x).square().sum().backward()
    assert encoder.tactile_proj.weight.grad is not None and encoder.tactile_proj.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in encoder.backbone.parameters())
    assert x.grad is None  # no graph through the backbone
    encoder.eval()


def test_state_dict_names(encoder):
    names = set(encoder.state_dict())
    assert {"tactile_proj.weight", "tactile_proj.bias", "backbone.embeddings.cls_token",
            "backbone.encoder.layer.0.attention.attention.query.weight", "backbone.layernorm.bias"} <= names
    assert all(n.startswith(("backbone.", "tactile_proj.")) for n in names)


def test_zero_tokens_equal_forward_of_zeros_and_cache(encoder):
    with torch.no_grad():
        expected = encoder(torch.zeros(1, 3, 56, 56))[0]
        torch.testing.assert_close(encoder.zero_tokens(), expected)
        cached = encoder._zero_features
        assert cached is not None
        encoder.zero_tokens()
        assert encoder._zero_features is cached  # computed once
        # the projection is applied on every call, so new projection weights are honoured at once
        encoder.tactile_proj.bias.add_(1.0)
        torch.testing.assert_close(encoder.zero_tokens(), expected + 1.0)
        encoder.tactile_proj.bias.sub_(1.0)
        # new backbone weights need clear_cache (the loader calls it)
        encoder.backbone.layernorm.bias.add_(0.5)
        stale = encoder.zero_tokens()
        encoder.clear_cache()
        fresh = encoder.zero_tokens()
        assert not torch.allclose(stale, fresh)
        torch.testing.assert_close(fresh, encoder(torch.zeros(1, 3, 56, 56))[0])
        encoder.backbone.layernorm.bias.sub_(0.5)
    encoder.zero_tokens()
    encoder.train()
    assert encoder._zero_features is None  # train() drops the cache
    encoder.eval()


def test_zero_tokens_follow_dtype():
    torch.manual_seed(0)
    enc = TactileEncoder(tiny_tactile(), WIDTH)
    enc.zero_tokens()
    enc.to(torch.float64)
    z = enc.zero_tokens()
    assert z.dtype == torch.float64
    torch.testing.assert_close(z, enc(torch.zeros(1, 3, 56, 56, dtype=torch.float64))[0])


def test_zero_tokens_cached_in_inference_mode_still_train():
    torch.manual_seed(0)
    enc = TactileEncoder(tiny_tactile(), WIDTH)
    with torch.inference_mode():
        served = enc.zero_tokens()
    enc.zero_tokens().sum().backward()  # gradients reach the projection
    assert enc.tactile_proj.weight.grad is not None
    torch.testing.assert_close(enc.zero_tokens().detach(), served)


def test_encoder_rejects_bad_shapes(encoder):
    with pytest.raises(ValueError, match="tactile difference"):
        encoder(torch.zeros(2, 1, 56, 56))


# ---------------------------------------------------------------- predictor
def predictor_inputs(b: int = 3, t: int = 20, length: int = 7, seed: int = 2):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(b, t, WIDTH, generator=g), torch.ones(b, t, dtype=torch.bool),
            torch.randn(b, length, WIDTH, generator=g), torch.ones(b, length, dtype=torch.bool))


@pytest.fixture(scope="module")
def predictor() -> TactilePredictor:
    torch.manual_seed(3)
    p = TactilePredictor(tiny_tactile(), WIDTH).eval()
    with torch.no_grad():  # make the learned tokens and the adapter matter
        p.null_g.normal_()
        p.latent_queries.normal_()
        p.vl_query_adapter.weight.normal_(std=0.5)
    return p


def test_predictor_state_dict_names(predictor):
    names = set(predictor.state_dict())
    expected = {"latent_queries", "null_g", "vl_query_adapter.weight", "vl_query_adapter.bias"}
    for i in range(2):
        for n in ("norm_q", "norm_kv", "norm_ff", "attn.out_proj", "ff.0", "ff.2"):
            expected |= {f"layers.{i}.{n}.weight", f"layers.{i}.{n}.bias"}
        expected |= {f"layers.{i}.attn.in_proj_weight", f"layers.{i}.attn.in_proj_bias"}
    assert names == expected
    assert predictor.latent_queries.shape == (5, WIDTH) and predictor.null_g.shape == (1, WIDTH)
    assert predictor.layers[0].ff[0].weight.shape == (4 * WIDTH, WIDTH)


def reference_forward(p: TactilePredictor, g, g_mask, ctx, ctx_mask):
    """The reference's tactile_kv recursion written out step by step (null_g in slot 0 of empty rows)."""
    g, g_mask = g.clone(), g_mask.clone()
    empty = ~g_mask.any(dim=1)
    g[empty, 0] = p.null_g[0]
    g_mask[empty, 0] = True
    m = ctx_mask.float()[..., None]
    cond = p.vl_query_adapter((ctx * m).sum(1, keepdim=True) / m.sum(1, keepdim=True).clamp(min=1))
    q = p.latent_queries.expand(g.shape[0], -1, -1)
    for layer in p.layers:
        kv = layer.norm_kv(g)
        a, _ = layer.attn(layer.norm_q(q + cond), kv, kv, key_padding_mask=~g_mask, need_weights=False)
        q = q + a
        q = q + layer.ff(layer.norm_ff(q))
    return q


def test_predictor_matches_reference_recursion(predictor):
    g, g_mask, ctx, ctx_mask = predictor_inputs()
    g_mask[1, 10:] = False
    g_mask[2] = False
    ctx_mask[0, 5:] = False
    with torch.no_grad():
        z = predictor(g, g_mask, ctx, ctx_mask)
        torch.testing.assert_close(z, reference_forward(predictor, g, g_mask, ctx, ctx_mask))
    assert z.shape == (3, 5, WIDTH)


def test_null_token_used_without_tactile(predictor):
    g, g_mask, ctx, ctx_mask = predictor_inputs(b=2)
    g_mask[:] = False
    with torch.no_grad():
        z1 = predictor(g, g_mask, ctx, ctx_mask)
        z2 = predictor(torch.randn_like(g) * 10, g_mask, ctx, ctx_mask)
        # no tactile views at all (T = 0) gives the same z as all views masked
        z3 = predictor(g[:, :0], g_mask[:, :0], ctx, ctx_mask)
        torch.testing.assert_close(z1, z2)
        torch.testing.assert_close(z1, z3)
        # and it really is null_g that stands in
        predictor.null_g.add_(1.0)
        z4 = predictor(g, g_mask, ctx, ctx_mask)
        predictor.null_g.sub_(1.0)
    assert not torch.allclose(z1, z4)


def test_masked_tokens_do_not_affect_output(predictor):
    g, g_mask, ctx, ctx_mask = predictor_inputs(b=2)
    g_mask[:, 10:] = False  # e.g. a placeholder view
    ctx_mask[:, 4:] = False  # prefix padding
    with torch.no_grad():
        z = predictor(g, g_mask, ctx, ctx_mask)
        g2, ctx2 = g.clone(), ctx.clone()
        g2[:, 10:] = torch.randn_like(g2[:, 10:]) * 100
        g2[0, 12] = float("nan")
        ctx2[:, 4:] = torch.randn_like(ctx2[:, 4:]) * 100
        torch.testing.assert_close(predictor(g2, g_mask, ctx2, ctx_mask), z)
        # valid tokens and the context do matter
        g3 = g.clone()
        g3[:, 0] += 1.0
        assert not torch.allclose(predictor(g3, g_mask, ctx, ctx_mask), z)
        ctx3 = ctx.clone()
        ctx3[:, 0] += 1.0
        assert not torch.allclose(predictor(g, g_mask, ctx3, ctx_mask), z)


def test_batch_rows_are_independent(predictor):
    g, g_mask, ctx, ctx_mask = predictor_inputs(b=4)
    g_mask[1, 10:] = False
    g_mask[2] = False
    ctx_mask[3, 2:] = False
    with torch.no_grad():
        batched = predictor(g, g_mask, ctx, ctx_mask)
        for i in range(4):
            single = predictor(g[i:i + 1], g_mask[i:i + 1], ctx[i:i + 1], ctx_mask[i:i + 1])
            torch.testing.assert_close(batched[i:i + 1], single, atol=1e-6, rtol=1e-5)
        # Other tactile tokens in row 0 change row 0 and leave the others alone. (A uniform
        # shift of g would not do: norm_kv's LayerNorm removes it, by design.)
        g2 = g.clone()
        g2[0] = torch.randn(g.shape[1:], generator=torch.Generator().manual_seed(7))
        other = predictor(g2, g_mask, ctx, ctx_mask)
    torch.testing.assert_close(other[1:], batched[1:])
    assert (other[0] - batched[0]).abs().max() > 1e-2


def test_predictor_ignores_a_uniform_shift_of_g(predictor):
    """norm_kv normalizes each tactile token, so adding a constant to all of its features is a no-op."""
    g, g_mask, ctx, ctx_mask = predictor_inputs(b=2)
    with torch.no_grad():
        base = predictor(g, g_mask, ctx, ctx_mask)
        shifted = predictor(g + 1.0, g_mask, ctx, ctx_mask)
    torch.testing.assert_close(shifted, base, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("n_latent, layers", [(10, 2), (3, 1)])
def test_predictor_sizes_follow_config(n_latent, layers):
    p = TactilePredictor(tiny_tactile(n_latent=n_latent, predictor_layers=layers), WIDTH)
    g, g_mask, ctx, ctx_mask = predictor_inputs(b=2)
    assert p(g, g_mask, ctx, ctx_mask).shape == (2, n_latent, WIDTH)
    assert len(p.layers) == layers


def test_predictor_rejects_bad_inputs(predictor):
    g, g_mask, ctx, ctx_mask = predictor_inputs(b=2)
    with pytest.raises(ValueError, match="g_mask"):
        predictor(g, g_mask.float(), ctx, ctx_mask)
    with pytest.raises(ValueError, match="tactile predictor g:"):
        predictor(g[:, :, :8], g_mask, ctx, ctx_mask)
    with pytest.raises(ValueError, match="context_mask"):
        predictor(g, g_mask, ctx, ctx_mask[:, :3])


def test_predictor_trains_end_to_end():
    torch.manual_seed(0)
    p = TactilePredictor(tiny_tactile(), WIDTH)
    g, g_mask, ctx, ctx_mask = predictor_inputs(b=2)
    g_mask[1] = False
    p(g, g_mask, ctx, ctx_mask).sum().backward()
    for name, param in p.named_parameters():
        assert param.grad is not None and torch.isfinite(param.grad).all(), name
    assert p.null_g.grad.abs().sum() > 0


# ------------------------------------------------------------- recon head
def test_recon_head_pools_latents():
    torch.manual_seed(0)
    head = TactileReconHead(tiny_tactile(), WIDTH)
    assert set(head.state_dict()) == {"mlp.0.weight", "mlp.0.bias", "mlp.2.weight", "mlp.2.bias"}
    assert head.mlp[0].weight.shape == (4 * WIDTH, WIDTH) and head.mlp[2].weight.shape == (64, 4 * WIDTH)
    z = torch.randn(3, 5, WIDTH)
    out = head(z)
    assert out.shape == (3, 8, 8)
    torch.testing.assert_close(pool_tokens(z), z.mean(dim=1))
    torch.testing.assert_close(out, head.mlp(z.mean(dim=1)).view(3, 8, 8))
    # permuting the latent tokens does not change the field (mean pooling)
    torch.testing.assert_close(head(z.flip(1)), out)
