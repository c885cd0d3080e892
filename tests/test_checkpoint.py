"""Checkpoint directories: round trip, strict errors, the known layouts of published checkpoints."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import model as n0
from model.checkpoint import (
    EMBED_TOKENS,
    EXPERT_LM_HEAD,
    TACTILE_BACKBONE_FILE,
    TIED_LM_HEAD,
    CheckpointError,
    SafetensorsFile,
    checkpoint_specs,
    from_checkpoint_name,
    to_checkpoint_name,
    write_safetensors,
)
from model.config import DeployConfig, dump_config_json


@pytest.fixture(scope="module")
def tiny() -> n0.N0VTLA:
    m = n0.load("tiny", seed=3)
    m.deploy = DeployConfig(action_convention="body", advantage_tag=True, default_robot="ur5e")
    return m


def observation(cfg, batch: int = 2):
    g = torch.Generator().manual_seed(11)
    size, tsize = cfg.vision.image_size, cfg.tactile.encoder.image_size
    return dict(
        images=[torch.rand(batch, 3, size, size, generator=g) * 2 - 1 for _ in cfg.cameras],
        image_masks=[torch.ones(batch, dtype=torch.bool) for _ in cfg.cameras],
        lang_tokens=torch.randint(1, cfg.vocab_size, (batch, 10), generator=g),
        lang_masks=torch.ones(batch, 10, dtype=torch.bool),
        tactile=torch.rand(batch, len(cfg.tactile_views), 3, tsize, tsize, generator=g) - 0.5,
        noise=torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g),
    )


def checkpoint_tensors(m: n0.N0VTLA) -> dict[str, torch.Tensor]:
    return {to_checkpoint_name(k): v.clone() for k, v in m.state_dict().items()}


def write_dir(directory, m: n0.N0VTLA, tensors: dict[str, torch.Tensor]):
    directory.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(directory / "model.safetensors"))
    dump_config_json(directory / "config.json", m.config, m.deploy)
    return directory


def same_weights(a: n0.N0VTLA, b: n0.N0VTLA) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_names_follow_the_openpi_layout(tiny):
    names = set(checkpoint_tensors(tiny))
    for key in (
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.embeddings.patch_embedding.weight",
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.encoder.layers.1.self_attn.out_proj.bias",
        "paligemma_with_expert.paligemma.model.vision_tower.vision_model.post_layernorm.weight",
        "paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight",
        EMBED_TOKENS,
        "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.gate_proj.weight",
        "paligemma_with_expert.paligemma.model.language_model.norm.weight",
        "paligemma_with_expert.gemma_expert.model.layers.1.input_layernorm.dense.weight",
        "paligemma_with_expert.gemma_expert.model.layers.0.post_attention_layernorm.dense.bias",
        "paligemma_with_expert.gemma_expert.model.norm.dense.weight",
        "action_in_proj.weight", "action_out_proj.bias", "time_mlp_in.weight", "time_mlp_out.bias",
        "tactile_encoder.backbone.embeddings.cls_token", "tactile_encoder.tactile_proj.weight",
        "tactile_predictor.latent_queries", "tactile_predictor.null_g",
        "tactile_predictor.vl_query_adapter.weight",
        "tactile_predictor.layers.1.attn.in_proj_weight", "z_proj.weight",
    ):
        assert key in names, key
    assert all(from_checkpoint_name(to_checkpoint_name(k)) == k for k in tiny.state_dict())


def test_save_load_round_trip_gives_identical_actions(tiny, tmp_path):
    tokenizer = tmp_path / "src.model"
    tokenizer.write_bytes(b"sentencepiece bytes")
    stats = {"ur5e": {"state": {"mean": [0.0] * 3, "std": [1.0] * 3, "q01": [-1.0] * 3, "q99": [1.0] * 3},
                      "actions": {"mean": [0.0], "std": [1.0], "q01": [-1.0], "q99": [1.0]}}}
    n0.save(tiny, tmp_path / "ckpt", tokenizer_path=tokenizer, norm_stats=stats)
    ckpt = tmp_path / "ckpt"
    assert (ckpt / "tokenizer.model").read_bytes() == b"sentencepiece bytes"
    written = json.loads((ckpt / "assets" / "ur5e" / "norm_stats.json").read_text())
    assert written == {"norm_stats": stats["ur5e"]}
    with safe_open(str(ckpt / "model.safetensors"), "pt") as f:  # readable by the reference library
        assert set(f.keys()) == set(checkpoint_tensors(tiny))
        torch.testing.assert_close(f.get_tensor("z_proj.weight"), tiny.z_proj.weight, atol=0, rtol=0)

    loaded = n0.load(ckpt)
    assert loaded.checkpoint_dir == ckpt and not loaded.training
    assert loaded.config == tiny.config and loaded.deploy == tiny.deploy
    assert same_weights(loaded, tiny)
    obs = observation(tiny.config)
    masks = torch.tensor([[1, 1, 0, 0], [1, 0, 0, 0]], dtype=torch.bool)
    zero = torch.tensor([[False, True, False, False], [False, False, False, False]])
    expect = tiny.sample_actions(**obs, tactile_masks=masks, tactile_zero=zero)
    got = loaded.sample_actions(**obs, tactile_masks=masks, tactile_zero=zero)
    torch.testing.assert_close(got, expect, atol=0, rtol=0)


def test_bf16_load_casts_per_parameter(tiny, tmp_path):
    n0.save(tiny, tmp_path)
    m = n0.load(tmp_path, dtype=torch.bfloat16)
    assert m.llm.layers[0].mlp.up_proj.weight.dtype == torch.bfloat16
    assert m.llm.layers[0].input_layernorm.weight.dtype == torch.float32
    up, tiny_up = m.llm.layers[0].mlp.up_proj.weight, tiny.llm.layers[0].mlp.up_proj.weight
    torch.testing.assert_close(up.float(), tiny_up, atol=1e-2, rtol=1e-2)
    assert torch.equal(m.action_out_proj.weight, tiny.action_out_proj.weight)


def test_missing_unexpected_and_shape_errors_name_the_keys(tiny, tmp_path):
    tensors = checkpoint_tensors(tiny)
    removed = "paligemma_with_expert.gemma_expert.model.layers.1.mlp.down_proj.weight"
    del tensors[removed]
    tensors["paligemma_with_expert.paligemma.model.language_model.layers.0.extra.weight"] = torch.zeros(2)
    tensors["something_else"] = torch.zeros(1)
    bad = "tactile_predictor.null_g"
    tensors[bad] = torch.zeros(1, 7)
    write_dir(tmp_path, tiny, tensors)
    with pytest.raises(CheckpointError) as err:
        n0.load(tmp_path)
    msg = str(err.value)
    assert f"missing (1): {removed}" in msg
    assert "unexpected (2)" in msg and "layers.0.extra.weight" in msg and "something_else" in msg
    assert f"{bad}: checkpoint (1, 7) vs model (1, 64)" in msg


def test_lerobot_prefix_loads(tiny, tmp_path):
    tensors = {"model." + k: v for k, v in checkpoint_tensors(tiny).items()}
    assert same_weights(n0.load(write_dir(tmp_path, tiny, tensors)), tiny)


def test_mixed_lerobot_prefix_is_rejected(tiny, tmp_path):
    tensors = checkpoint_tensors(tiny)
    tensors["model.action_in_proj.weight"] = tensors.pop("action_in_proj.weight")
    with pytest.raises(CheckpointError, match=r"missing \(1\): action_in_proj.weight"):
        n0.load(write_dir(tmp_path, tiny, tensors))


def test_openpi_tied_lm_head_and_unused_expert_head_load(tiny, tmp_path):
    tensors = checkpoint_tensors(tiny)
    tensors[TIED_LM_HEAD] = tensors.pop(EMBED_TOKENS)  # openpi's save_model keeps only the tied name
    tensors[EXPERT_LM_HEAD] = torch.randn(tiny.config.vocab_size, tiny.config.expert.width)
    tensors["tactile_recon_head.mlp.0.weight"] = torch.zeros(3, 3)  # Stage-1 head, unused when serving
    assert same_weights(n0.load(write_dir(tmp_path, tiny, tensors)), tiny)


def test_lm_head_beside_embed_tokens_is_accepted(tiny, tmp_path):
    tensors = checkpoint_tensors(tiny)
    tensors[TIED_LM_HEAD] = tensors[EMBED_TOKENS].clone()
    assert same_weights(n0.load(write_dir(tmp_path, tiny, tensors)), tiny)


def test_older_transformers_names_load(tiny, tmp_path):
    pali = "paligemma_with_expert.paligemma."
    renamed = {}
    for k, v in checkpoint_tensors(tiny).items():
        for new, old in ((pali + "model.language_model.", pali + "language_model.model."),
                         (pali + "model.vision_tower.", pali + "vision_tower."),
                         (pali + "model.multi_modal_projector.", pali + "multi_modal_projector.")):
            if k.startswith(new):
                k = old + k[len(new):]
                break
        renamed[k] = v
    embed = renamed.pop(pali + "language_model.model.embed_tokens.weight")
    renamed[pali + "language_model.lm_head.weight"] = embed
    assert same_weights(n0.load(write_dir(tmp_path, tiny, renamed)), tiny)


def hf_to_hub(hf: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """HF Dinov2 names -> torch-hub names (the inverse of model.dinov2.hub_to_hf_keys), for the test."""
    out = {}
    top = {"embeddings.cls_token": "cls_token", "embeddings.mask_token": "mask_token",
           "embeddings.position_embeddings": "pos_embed", "layernorm.weight": "norm.weight",
           "layernorm.bias": "norm.bias",
           "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
           "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias"}
    block = {"norm1": "norm1", "attention.output.dense": "attn.proj", "norm2": "norm2", "mlp.fc1": "mlp.fc1",
             "mlp.fc2": "mlp.fc2"}
    layers = sorted({int(k.split(".")[2]) for k in hf if k.startswith("encoder.layer.")})
    for k, v in hf.items():
        if k in top:
            out[top[k]] = v
    for i in layers:
        p = f"encoder.layer.{i}."
        for kind in ("weight", "bias"):
            out[f"blocks.{i}.attn.qkv.{kind}"] = torch.cat(
                [hf[f"{p}attention.attention.{n}.{kind}"] for n in ("query", "key", "value")])
            for name, hub in block.items():
                out[f"blocks.{i}.{hub}.{kind}"] = hf[f"{p}{name}.{kind}"]
        out[f"blocks.{i}.ls1.gamma"] = hf[f"{p}layer_scale1.lambda1"]
        out[f"blocks.{i}.ls2.gamma"] = hf[f"{p}layer_scale2.lambda1"]
    assert len(out) == len(hf) - 4 * len(layers)  # q, k, v (weight, bias) fuse into qkv
    return out


@pytest.mark.parametrize("layout", ["hf", "hub"])
def test_separate_dinov2_weights(tiny, tmp_path, layout):
    tensors = checkpoint_tensors(tiny)
    prefix = "tactile_encoder.backbone."
    backbone = {k[len(prefix):]: tensors.pop(k) for k in list(tensors) if k.startswith(prefix)}
    directory = write_dir(tmp_path, tiny, tensors)
    with pytest.raises(CheckpointError, match=r"missing .*tactile_encoder\.backbone\.embeddings\.cls_token"):
        n0.load(directory)
    save_file(backbone if layout == "hf" else hf_to_hub(backbone), str(directory / TACTILE_BACKBONE_FILE))
    assert same_weights(n0.load(directory), tiny)


def test_missing_files_and_bad_headers(tmp_path, tiny):
    with pytest.raises(CheckpointError, match=r"missing config\.json"):
        n0.load(tmp_path)
    n0.save(tiny, tmp_path)
    path = tmp_path / "model.safetensors"
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(CheckpointError, match="inconsistent offsets"):
        n0.load(tmp_path)
    path.write_bytes(b"\x01")
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        n0.load(tmp_path)


def test_streaming_writer_and_reader_agree_with_safetensors(tmp_path):
    tensors = {"a": torch.randn(3, 5), "b": torch.randn(7).to(torch.bfloat16), "c": torch.arange(4),
               "d": torch.tensor(2.5), "e": torch.zeros(0, 3)}
    specs = {k: (tuple(v.shape), v.dtype) for k, v in tensors.items()}
    write_safetensors(tmp_path / "ours.safetensors", specs, tensors.__getitem__, metadata={"format": "pt"})
    with safe_open(str(tmp_path / "ours.safetensors"), "pt") as f:
        assert f.metadata() == {"format": "pt"}
        for k, v in tensors.items():
            assert torch.equal(f.get_tensor(k), v) and f.get_tensor(k).dtype == v.dtype
    save_file(tensors, str(tmp_path / "theirs.safetensors"))
    with SafetensorsFile(tmp_path / "theirs.safetensors") as f:
        assert sorted(f.keys()) == sorted(tensors)
        for k, v in tensors.items():
            assert f.shape(k) == tuple(v.shape) and torch.equal(f.read(k), v) and f.read(k).dtype == v.dtype
    with pytest.raises(ValueError, match="declared"):
        write_safetensors(tmp_path / "bad.safetensors", {"a": ((2,), torch.float32)},
                          lambda k: torch.zeros(3))


def test_checkpoint_specs_match_a_built_model(tiny):
    specs = checkpoint_specs(tiny.config, torch.bfloat16)
    state = checkpoint_tensors(tiny)
    assert specs.keys() == state.keys()
    assert all(specs[k][0] == tuple(v.shape) for k, v in state.items())
    assert specs["paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight"][1] \
        == torch.bfloat16
    assert specs["action_in_proj.weight"][1] == torch.float32
