"""Numerical parity of model.dinov2 with transformers' Dinov2Model, and the torch-hub key conversion."""

from __future__ import annotations

import pytest
import torch

from model.config import DinoConfig
from model.dinov2 import Dinov2Model, hub_to_hf_keys

transformers = pytest.importorskip("transformers")

# transformers 5.x names the attention projections q_proj/k_proj/v_proj/o_proj in memory and maps
# the checkpoint names (the ones our module uses) on load; map them back here.
_HF_RUNTIME_TO_CHECKPOINT = {
    "attention.q_proj.": "attention.attention.query.",
    "attention.k_proj.": "attention.attention.key.",
    "attention.v_proj.": "attention.attention.value.",
    "attention.o_proj.": "attention.output.dense.",
}


def hf_checkpoint_state_dict(hf_model) -> dict[str, torch.Tensor]:
    out = {}
    for key, value in hf_model.state_dict().items():
        for runtime, stored in _HF_RUNTIME_TO_CHECKPOINT.items():
            key = key.replace(runtime, stored)
        out[key] = value
    return out


def make_pair(pos_grid: int, width: int = 48, depth: int = 2, heads: int = 2, seed: int = 0):
    """A random HF Dinov2Model and ours with its weights; norms and layer scales randomised too."""
    torch.manual_seed(seed)
    hf_cfg = transformers.Dinov2Config(
        hidden_size=width, num_hidden_layers=depth, num_attention_heads=heads, mlp_ratio=4,
        image_size=14 * pos_grid, patch_size=14, layer_norm_eps=1e-6, layerscale_value=1.0,
        attn_implementation="eager",
    )
    hf = transformers.Dinov2Model(hf_cfg).eval()
    with torch.no_grad():
        for name, p in hf.named_parameters():
            if "norm" in name or "lambda1" in name or name.endswith("bias"):
                centre = 1.0 if name.endswith("weight") or "lambda1" in name else 0.0
                p.copy_(torch.randn_like(p) * 0.3 + centre)
            elif "position_embeddings" in name or "cls_token" in name:
                p.copy_(torch.randn_like(p))
    ours = Dinov2Model(DinoConfig(width=width, depth=depth, heads=heads, pos_grid=pos_grid)).eval()
    ours.load_state_dict(hf_checkpoint_state_dict(hf), strict=True)
    return hf, ours


def hf_last_hidden(hf, pixels: torch.Tensor) -> torch.Tensor:
    with torch.no_grad():
        return hf(pixel_values=pixels).last_hidden_state


@pytest.mark.parametrize(
    "pos_grid, height, width",
    [
        (16, 224, 224),  # trained grid == input grid: no interpolation
        (37, 224, 224),  # the DINOv2 case: 37x37 trained grid, 16x16 input grid
        (10, 224, 168),  # upsampling to a non-square grid
    ],
)
def test_last_hidden_state_matches_transformers(pos_grid, height, width):
    hf, ours = make_pair(pos_grid)
    pixels = torch.rand(2, 3, height, width) * 4 - 2  # contact differences live in [-2, 2]
    expected = hf_last_hidden(hf, pixels)
    with torch.no_grad():
        got = ours(pixels)
    assert got.shape == expected.shape == (2, 1 + (height // 14) * (width // 14), 48)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)


def test_interpolation_is_exercised():
    # Guard: the interpolated embeddings differ from a plain truncation, so the parity above means something.
    _, ours = make_pair(37)
    pos = ours.embeddings.interpolate_pos_encoding(16, 16)
    assert pos.shape == (1, 257, 48)
    torch.testing.assert_close(pos[:, :1], ours.embeddings.position_embeddings[:, :1])
    assert not torch.allclose(pos[:, 1:], ours.embeddings.position_embeddings[:, 1:257])


def test_state_dict_names_are_the_hf_checkpoint_names():
    hf, ours = make_pair(16)
    assert set(ours.state_dict()) == set(hf_checkpoint_state_dict(hf))
    names = set(ours.state_dict())
    for expected in ("embeddings.cls_token", "embeddings.mask_token", "embeddings.position_embeddings",
                     "embeddings.patch_embeddings.projection.weight",
                     "encoder.layer.1.attention.attention.query.weight",
                     "encoder.layer.1.attention.output.dense.bias", "encoder.layer.0.layer_scale1.lambda1",
                     "encoder.layer.0.layer_scale2.lambda1", "encoder.layer.0.mlp.fc2.weight",
                     "layernorm.weight"):
        assert expected in names


def to_hub_layout(hf_sd: dict[str, torch.Tensor], depth: int) -> dict[str, torch.Tensor]:
    """The facebookresearch/dinov2 torch-hub layout, written out independently of hub_to_hf_keys."""
    hub = {
        "cls_token": hf_sd["embeddings.cls_token"],
        "mask_token": hf_sd["embeddings.mask_token"],
        "pos_embed": hf_sd["embeddings.position_embeddings"],
        "patch_embed.proj.weight": hf_sd["embeddings.patch_embeddings.projection.weight"],
        "patch_embed.proj.bias": hf_sd["embeddings.patch_embeddings.projection.bias"],
        "norm.weight": hf_sd["layernorm.weight"],
        "norm.bias": hf_sd["layernorm.bias"],
    }
    for i in range(depth):
        src, dst = f"encoder.layer.{i}.", f"blocks.{i}."
        for kind in ("weight", "bias"):
            hub[f"{dst}attn.qkv.{kind}"] = torch.cat(
                [hf_sd[f"{src}attention.attention.{p}.{kind}"] for p in ("query", "key", "value")], dim=0)
            hub[f"{dst}attn.proj.{kind}"] = hf_sd[f"{src}attention.output.dense.{kind}"]
            for name in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                hub[f"{dst}{name}.{kind}"] = hf_sd[f"{src}{name}.{kind}"]
        hub[f"{dst}ls1.gamma"] = hf_sd[f"{src}layer_scale1.lambda1"]
        hub[f"{dst}ls2.gamma"] = hf_sd[f"{src}layer_scale2.lambda1"]
    return hub


def test_hub_round_trip_is_exact_and_loads_strictly():
    hf, _ = make_pair(37, depth=3)
    hf_sd = hf_checkpoint_state_dict(hf)
    converted = hub_to_hf_keys(to_hub_layout(hf_sd, depth=3))
    assert set(converted) == set(hf_sd)
    for key, value in hf_sd.items():
        assert torch.equal(converted[key], value), key
    fresh = Dinov2Model(DinoConfig(width=48, depth=3, heads=2, pos_grid=37)).eval()
    fresh.load_state_dict(converted, strict=True)
    pixels = torch.rand(1, 3, 224, 224)
    with torch.no_grad():
        torch.testing.assert_close(fresh(pixels), hf_last_hidden(hf, pixels), atol=1e-5, rtol=1e-5)


def test_hub_conversion_rejects_unknown_keys():
    hub = to_hub_layout(hf_checkpoint_state_dict(make_pair(16, depth=1)[0]), depth=1)
    hub["register_tokens"] = torch.zeros(1, 4, 48)
    with pytest.raises(ValueError, match="register_tokens"):
        hub_to_hf_keys(hub)


def test_bad_input_shape_is_an_error():
    model = Dinov2Model(DinoConfig(width=48, depth=1, heads=2, pos_grid=16))
    with pytest.raises(ValueError, match=r"expected \(N, 3, H, W\)"):
        model(torch.zeros(1, 224, 224))
    with pytest.raises(ValueError, match="multiples of the patch size 14"):
        model(torch.zeros(1, 3, 220, 224))
