"""Numerical parity of the PaliGemma half (SigLIP + projector + Gemma) with Hugging Face transformers.

A tiny random `PaliGemmaForConditionalGeneration` is written under the openpi checkpoint names
(the installed transformers' own key names, prefixed) and loaded through our strict loader;
then the vision features and language-model hidden states are compared in fp32.
"""

from __future__ import annotations

import json

import pytest
import torch

transformers = pytest.importorskip("transformers")
from safetensors.torch import save_file  # noqa: E402

import model as n0  # noqa: E402
from model.checkpoint import to_checkpoint_name  # noqa: E402
from model.config import GemmaConfig, ModelConfig, VisionConfig, config_to_dict  # noqa: E402

VISION = VisionConfig(width=32, depth=2, mlp=64, heads=2, patch=14, image_size=28)
LLM = GemmaConfig(width=32, depth=2, mlp=64, heads=2, kv_heads=1, head_dim=16)
EXPERT = GemmaConfig(width=16, depth=2, mlp=32, heads=2, kv_heads=1, head_dim=16, adarms=True)
VOCAB = 100


def hf_to_openpi(key: str) -> str:
    """transformers 5.x PaliGemma names -> openpi (transformers 4.53) names.

    openpi's vision tower keeps SigLIP's `vision_model.` level, which transformers 5 drops.
    """
    if key == "lm_head.weight":
        return "paligemma_with_expert.paligemma.lm_head.weight"
    if key.startswith("model.vision_tower."):
        key = "model.vision_tower.vision_model." + key[len("model.vision_tower."):]
    return "paligemma_with_expert.paligemma." + key


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    torch.manual_seed(0)
    hf_cfg = transformers.PaliGemmaConfig(
        text_config=dict(hidden_size=LLM.width, intermediate_size=LLM.mlp, num_hidden_layers=LLM.depth,
                         num_attention_heads=LLM.heads, num_key_value_heads=LLM.kv_heads,
                         head_dim=LLM.head_dim, vocab_size=VOCAB, rms_norm_eps=LLM.rms_eps,
                         hidden_activation="gelu_pytorch_tanh"),
        vision_config=dict(hidden_size=VISION.width, intermediate_size=VISION.mlp,
                           num_hidden_layers=VISION.depth, num_attention_heads=VISION.heads,
                           patch_size=VISION.patch, image_size=VISION.image_size,
                           projection_dim=LLM.width, vision_use_head=False, layer_norm_eps=1e-6),
        projection_dim=LLM.width,
        vocab_size=VOCAB,
    )
    hf_cfg.text_config._attn_implementation = "eager"
    hf_cfg.vision_config._attn_implementation = "eager"
    hf = transformers.PaliGemmaForConditionalGeneration(hf_cfg).eval()
    with torch.no_grad():  # move every weight off its init (norm weights included) so all of them matter
        for p in hf.parameters():
            p.add_(torch.randn_like(p) * 0.05)

    cfg = ModelConfig(name="hf-parity", vision=VISION, llm=LLM, expert=EXPERT, vocab_size=VOCAB,
                      cameras=["base_0_rgb"], action_horizon=4)
    cfg.tactile.enabled = False
    ours_random = n0.N0VTLA(cfg)
    tensors = {to_checkpoint_name(k): v for k, v in ours_random.state_dict().items()}
    hf_tensors = {hf_to_openpi(k): v.contiguous() for k, v in hf.state_dict().items()}
    backbone = {k for k in tensors if k.startswith("paligemma_with_expert.paligemma.")}
    assert backbone == set(hf_tensors) - {"paligemma_with_expert.paligemma.lm_head.weight"}
    tensors.update(hf_tensors)
    # transformers ties lm_head to embed_tokens: safetensors refuses shared storage, so clone.
    tensors = {k: v.clone() for k, v in tensors.items()}

    directory = tmp_path_factory.mktemp("hf_parity")
    save_file(tensors, str(directory / "model.safetensors"))
    (directory / "config.json").write_text(json.dumps({"preset": "tiny", "model": config_to_dict(cfg)}))
    ours = n0.load(directory)
    return hf, ours


def test_siglip_and_projector_match_transformers(pair):
    hf, ours = pair
    pixels = torch.rand(3, 3, VISION.image_size, VISION.image_size) * 2 - 1
    with torch.no_grad():
        hf_hidden = hf.model.vision_tower(pixel_values=pixels).last_hidden_state
        hf_features = hf.model.multi_modal_projector(hf_hidden)
        hidden = ours.vision(pixels)
        features = ours.projector(hidden)
    assert hidden.shape == (3, (VISION.image_size // VISION.patch) ** 2, VISION.width)
    torch.testing.assert_close(hidden, hf_hidden, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(features, hf_features, atol=1e-5, rtol=1e-5)


def test_gemma_language_model_matches_transformers(pair):
    hf, ours = pair
    ids = torch.randint(0, VOCAB, (2, 9))
    valid = torch.ones(2, 9, dtype=torch.bool)
    valid[1, 6:] = False  # right padding
    with torch.no_grad():
        hf_out = hf.model.language_model(input_ids=ids, attention_mask=valid.long()).last_hidden_state
        positions = torch.arange(9)[None].expand(2, -1)
        causal = torch.tril(torch.ones(9, 9, dtype=torch.bool))[None] & valid[:, None, :]
        out, kv = ours.llm(ours.llm.embed(ids), causal, positions)
    assert len(kv) == LLM.depth and kv[0][0].shape == (2, LLM.kv_heads, 9, LLM.head_dim)
    torch.testing.assert_close(out[valid], hf_out[valid], atol=1e-5, rtol=1e-5)


def test_embeddings_are_tied_to_lm_head_in_hf_and_loaded(pair):
    hf, ours = pair
    torch.testing.assert_close(ours.llm.embed_tokens.weight, hf.model.language_model.embed_tokens.weight)
