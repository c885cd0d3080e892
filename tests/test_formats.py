"""Checkpoint directories as openpi and LeRobot write them: detected by their own files, their
config fields mapped or refused by name, their statistics read from where those projects put them,
their weights' names matched strictly; and tiny models in each layout served by `n0-serve`."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from model.config import CAMERAS
from model.formats import (
    GEMMA_VARIANTS,
    LEROBOT_ROBOT,
    CheckpointFormatError,
    find_tokenizer,
    read_checkpoint,
    tokenizer_candidates,
)

SAMPLES = Path(__file__).parent / "data" / "formats"


def sample(tmp_path: Path, name: str) -> Path:
    """A copy of a sample directory with a placeholder weights file (its header is beside it)."""
    out = tmp_path / name
    shutil.copytree(SAMPLES / name, out)
    (out / "model.safetensors").write_bytes(b"")
    return out


def header_shapes(directory: Path) -> dict[str, tuple[int, ...]]:
    header = json.loads((directory / "model.safetensors.header.json").read_text())
    return {k: tuple(v["shape"]) for k, v in header.items() if k != "__metadata__"}


def assert_weights_match(info) -> None:
    """Every stored name and shape of the real file maps onto the model strictly."""
    from model.checkpoint import match_state, weights_source
    from model.n0vtla import N0VTLA

    with torch.device("meta"):
        model = N0VTLA(info.model)
    source = weights_source(header_shapes(info.directory), lambda name: None, "header")
    matched = match_state(model, source, torch.float32, "header")
    assert len(matched) == sum(1 for _ in model.parameters())


def test_openpi_conversion_is_read_as_openpi(tmp_path):
    info = read_checkpoint(sample(tmp_path, "openpi_pi05"))
    assert info.family == "openpi"
    m = info.model
    assert (m.llm.width, m.llm.depth, m.llm.mlp, m.llm.heads, m.llm.kv_heads, m.llm.head_dim) == \
        GEMMA_VARIANTS["gemma_2b"]
    assert (m.expert.width, m.expert.depth, m.expert.mlp) == GEMMA_VARIANTS["gemma_300m"][:3]
    assert m.expert.adarms
    assert (m.vision.width, m.vision.depth, m.vision.heads, m.vision.image_size) == (1152, 27, 16, 224)
    assert not m.tactile.enabled and m.cameras == list(CAMERAS) and m.action_horizon == 50
    # the asset id names the robot and, through openpi's pi05_aloha config, the actions
    assert info.deploy.default_robot == "trossen"
    assert (info.deploy.action_convention, info.deploy.action_space) == ("elementwise:6,-1,6,-1", "joint")
    assert "trossen" in info.describe() and "openpi" in info.describe()
    assert_weights_match(info)


def test_lerobot_pi05_is_read_as_lerobot(tmp_path):
    info = read_checkpoint(sample(tmp_path, "lerobot_pi05"))
    assert info.family == "lerobot"
    assert info.model.cameras == ["base_0_rgb", "left_wrist_0_rgb"]  # its image features, in order
    assert info.model.max_token_len == 200 and info.model.num_steps == 10 and info.model.action_horizon == 50
    assert info.deploy.action_convention == "absolute" and info.deploy.action_space == "unspecified"
    from safetensors.numpy import load_file

    saved = load_file(str(SAMPLES / "lerobot_pi05" /
                          "policy_preprocessor_step_2_normalizer_processor.safetensors"))
    stats = info.norm_stats[LEROBOT_ROBOT]
    np.testing.assert_array_equal(stats["state"].q01, saved["observation.state.q01"])
    np.testing.assert_array_equal(stats["actions"].q99, saved["action.q99"])
    assert stats["actions"].dim == 14
    assert_weights_match(info)  # keys under LeRobot's "model." prefix


@pytest.mark.parametrize("field, value, message", [
    ("bogus_field", 1, r"unknown field\(s\) \['bogus_field'\]"),
    ("paligemma_variant", "gemma_2b_lora", "LoRA variants are not supported"),
    ("paligemma_variant", "gemma_7b", "unknown Gemma variant 'gemma_7b'"),
    ("action_dim", 24, "expected 32"),
    ("precision", "float16", "precision"),
])
def test_openpi_config_fields_are_checked_by_name(tmp_path, field, value, message):
    directory = sample(tmp_path, "openpi_pi05")
    config = json.loads((directory / "config.json").read_text())
    config[field] = value
    (directory / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointFormatError, match=message):
        read_checkpoint(directory)


@pytest.mark.parametrize("field, value, message", [
    ("bogus_field", 1, r"unknown field\(s\) \['bogus_field'\]"),
    ("type", "pi0", "'pi0' is not served"),
    ("n_obs_steps", 2, "n_obs_steps: only 1"),
    ("normalization_mapping", {"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "QUANTILES"},
     "normalization_mapping.STATE"),
    ("use_relative_actions", True, "does not record its action convention: pass --action-convention"),
    ("image_resolution", [224, 160], "square"),
])
def test_lerobot_config_fields_are_checked_by_name(tmp_path, field, value, message):
    directory = sample(tmp_path, "lerobot_pi05")
    config = json.loads((directory / "config.json").read_text())
    config[field] = value
    (directory / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointFormatError, match=message):
        read_checkpoint(directory)


def test_what_a_directory_does_not_record_must_be_given(tmp_path):
    directory = sample(tmp_path, "openpi_pi05")
    shutil.move(directory / "assets" / "trossen", directory / "assets" / "my_robot")  # an unknown asset id
    with pytest.raises(CheckpointFormatError, match=r"does not record its action convention.*pi05_aloha"):
        read_checkpoint(directory)
    info = read_checkpoint(directory, action_convention="elementwise:7,-1", action_space="joint")
    assert (info.deploy.action_convention, info.deploy.action_space) == ("elementwise:7,-1", "joint")
    trossen = sample(tmp_path / "again", "openpi_pi05")
    with pytest.raises(CheckpointFormatError, match=r"records 'elementwise:6,-1,6,-1'"):
        read_checkpoint(trossen, action_convention="absolute")  # contradicts what the asset says


def test_own_config_refuses_unknown_fields_and_a_missing_model(tmp_path):
    from model.config import DeployConfig, dump_config_json, preset

    directory = tmp_path / "ours"
    directory.mkdir()
    (directory / "model.safetensors").write_bytes(b"")
    dump_config_json(directory / "config.json", preset("tiny"), DeployConfig())
    assert read_checkpoint(directory).family == "n0-vtla"
    config = json.loads((directory / "config.json").read_text())
    (directory / "config.json").write_text(json.dumps({**config, "n_latnet": 5}))
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['n_latnet'\]"):
        read_checkpoint(directory)
    (directory / "config.json").write_text(json.dumps({"action_convention": "world_delta"}))
    with pytest.raises(CheckpointFormatError, match="not a checkpoint config this project knows"):
        read_checkpoint(directory)
    (directory / "config.json").write_text(json.dumps({"n_latent": 5, "predictor_arch": "tactile_kv"}))
    assert read_checkpoint(directory, action_convention="absolute").family == "reference"


def test_tokenizer_lookup_order(tmp_path, monkeypatch):
    hf = tmp_path / "hf"
    snapshot = hf / "hub" / "models--google--paligemma-3b-pt-224" / "snapshots" / "abc123"
    snapshot.mkdir(parents=True)
    monkeypatch.setenv("HF_HOME", str(hf))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.setenv("OPENPI_DATA_HOME", str(tmp_path / "openpi"))
    checkpoint = tmp_path / "ckpt"
    checkpoint.mkdir()
    assert find_tokenizer(checkpoint) is None
    openpi = tmp_path / "openpi" / "big_vision" / "paligemma_tokenizer.model"
    openpi.parent.mkdir(parents=True)
    openpi.write_bytes(b"x")
    assert find_tokenizer(checkpoint) == openpi
    (snapshot / "tokenizer.model").write_bytes(b"x")
    assert find_tokenizer(checkpoint) == snapshot / "tokenizer.model"  # the HF cache before openpi's
    (checkpoint / "tokenizer.model").write_bytes(b"x")
    assert find_tokenizer(checkpoint) == checkpoint / "tokenizer.model"  # the folder first
    assert tokenizer_candidates(checkpoint)[0] == checkpoint / "tokenizer.model"
    explicit = tmp_path / "mine.model"
    with pytest.raises(CheckpointFormatError, match=r"--tokenizer .*mine\.model: no such file"):
        find_tokenizer(checkpoint, explicit)
    explicit.write_bytes(b"x")
    assert find_tokenizer(checkpoint, explicit) == explicit


# ------------------------------------------------------------------ served end to end
@pytest.fixture(scope="module")
def pi05_dummy_state():
    """A pi0.5 with openpi's `dummy` Gemma variants (SigLIP So400m, as every openpi / LeRobot pi0.5
    has), seeded random weights, as openpi-named bf16 tensors: the tied embedding stored once as
    `paligemma.lm_head` and the expert's unused lm_head present, as openpi's save_model leaves them."""
    from model.checkpoint import EMBED_TOKENS, EXPERT_LM_HEAD, TIED_LM_HEAD, build_model, to_checkpoint_name
    from model.formats import gemma_variant, pi05_config

    llm, expert = gemma_variant("dummy", "llm", False), gemma_variant("dummy", "expert", True)
    cfg = pi05_config("openpi-pi05", llm, expert, 50, 32, "test")
    model = build_model(cfg, dtype=torch.bfloat16, seed=3)
    state = {to_checkpoint_name(n): t.detach().contiguous() for n, t in model.state_dict().items()}
    del model
    state[TIED_LM_HEAD] = state.pop(EMBED_TOKENS)
    state[EXPERT_LM_HEAD] = torch.zeros(state[TIED_LM_HEAD].shape[0], 64, dtype=torch.bfloat16)
    return state


def _stats_json(dim: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    q01 = -1.0 - rng.random(32)
    return {"mean": [0.0] * 32, "std": [1.0] * 32, "q01": q01.tolist(), "q99": (-q01).tolist()}


def _serve_and_compare(directory: Path, convention: str, cameras: list[str], extra_args=()):
    from client.local_server import start_server
    from client.protocol import predict_request, reset_request
    from kinematics.relative import to_absolute
    from tests.conftest import call

    with start_server("--checkpoint", str(directory), "--log-interval-s", "3600", *extra_args,
                      timeout_s=300) as server:
        info = call(server.address, {"cmd": "info"}, timeout_s=60)
        assert info["action_convention"] == convention and info["cameras"] == cameras, info
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
        state = np.linspace(-0.4, 0.4, 14).astype(np.float32)
        noise = rng.standard_normal((50, 32)).astype(np.float32)
        assert call(server.address, reset_request("native"))["status"] == "ok"
        native = call(server.address, predict_request("native", images={cameras[0]: image}, state=state,
                                                      prompt="fold the towel", noise=noise), timeout_s=120)
        assert native["status"] == "ok", native
        assert native["actions"].shape == (50, 32) and np.all(np.isfinite(native["actions"]))
        reply = call(server.address, {"session": "reference", "state": state.tolist(), "noise": noise,
                                      "prompt": "fold the towel", "observation/image": image}, timeout_s=120)
        assert reply["status"] == "ok", reply
        padded = np.zeros(32)
        padded[:14] = state
        expected = to_absolute(native["actions"], padded, convention)
        np.testing.assert_allclose(reply["actions"], expected, atol=1e-4)
        log = server.log()
        server.stop()
    return info, log


@pytest.fixture(scope="module")
def openpi_dir(tmp_path_factory, pi05_dummy_state):
    """The dummy pi0.5 as openpi's converter lays it out, with trossen (ALOHA) statistics."""
    from safetensors.torch import save_file

    directory = tmp_path_factory.mktemp("openpi") / "pi05_aloha_dummy"
    (directory / "assets" / "trossen").mkdir(parents=True)
    save_file(pi05_dummy_state, str(directory / "model.safetensors"), metadata={"format": "pt"})
    (directory / "config.json").write_text(json.dumps({
        "action_dim": 32, "action_horizon": 50, "paligemma_variant": "dummy",
        "action_expert_variant": "dummy", "precision": "bfloat16"}))
    (directory / "assets" / "trossen" / "norm_stats.json").write_text(json.dumps(
        {"norm_stats": {"state": _stats_json(32, 1), "actions": _stats_json(32, 2)}}))
    return directory


@pytest.mark.slow
def test_openpi_conversion_is_served(openpi_dir):
    from model.preprocess import BUNDLED_TINY_TOKENIZER

    directory = openpi_dir
    # openpi does not ship the tokenizer with a checkpoint: here it is given by path (any SentencePiece
    # model serves the test; the real one is PaliGemma's)
    info, log = _serve_and_compare(directory, "elementwise:6,-1,6,-1", list(CAMERAS),
                                   ("--tokenizer", str(BUNDLED_TINY_TOKENIZER)))
    assert info["action_space"] == "joint" and info["robots"] == ["trossen"] and not info["tactile"]
    assert info["checkpoint_format"] == "openpi"
    assert "detected openpi checkpoint" in log and "llm 64x4" in log and "pi05_aloha" in log


@pytest.mark.slow
def test_lerobot_pi05_directory_is_served(tmp_path, pi05_dummy_state, monkeypatch):
    from safetensors.numpy import save_file as save_numpy
    from safetensors.torch import save_file

    from model.preprocess import BUNDLED_TINY_TOKENIZER

    directory = tmp_path / "lerobot_pi05_dummy"
    shutil.copytree(SAMPLES / "lerobot_pi05", directory)
    (directory / "model.safetensors.header.json").unlink()
    save_file({"model." + k: v for k, v in pi05_dummy_state.items()}, str(directory / "model.safetensors"))
    config = json.loads((directory / "config.json").read_text())
    config.update(paligemma_variant="dummy", action_expert_variant="dummy")  # LeRobot's smallest is 300m
    (directory / "config.json").write_text(json.dumps(config))
    rng = np.random.default_rng(4)
    stats = {}
    for key, dim in (("observation.state", 14), ("action", 14)):
        q01 = (-1.0 - rng.random(dim)).astype(np.float32)
        stats.update({f"{key}.q01": q01, f"{key}.q99": -q01, f"{key}.mean": np.zeros(dim, np.float32),
                      f"{key}.std": np.ones(dim, np.float32)})
    save_numpy(stats, str(directory / "policy_preprocessor_step_2_normalizer_processor.safetensors"))
    # LeRobot fetches the tokenizer by name: it is found in the local Hugging Face cache
    snapshot = tmp_path / "hf" / "hub" / "models--google--paligemma-3b-pt-224" / "snapshots" / "0123abcd"
    snapshot.mkdir(parents=True)
    shutil.copyfile(BUNDLED_TINY_TOKENIZER, snapshot / "tokenizer.model")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    info, log = _serve_and_compare(directory, "absolute", ["base_0_rgb", "left_wrist_0_rgb"])
    assert info["action_space"] == "unspecified" and info["robots"] == ["lerobot"]
    assert info["checkpoint_format"] == "lerobot"
    assert "detected lerobot checkpoint" in log


@pytest.mark.slow
def test_convert_writes_the_own_layout_which_loads_back_identically(openpi_dir, tmp_path):
    import model as n0
    from model.preprocess import BUNDLED_TINY_TOKENIZER, load_norm_stats
    from server.convert import main as convert_main

    out = tmp_path / "converted"
    assert convert_main([str(openpi_dir), str(out), "--tokenizer", str(BUNDLED_TINY_TOKENIZER)]) == 0
    converted = read_checkpoint(out)
    assert converted.family == "n0-vtla"
    deploy = converted.deploy
    assert (deploy.action_convention, deploy.action_space) == ("elementwise:6,-1,6,-1", "joint")
    assert (out / "tokenizer.model").read_bytes() == BUNDLED_TINY_TOKENIZER.read_bytes()
    original, again = load_norm_stats(openpi_dir)["trossen"], load_norm_stats(out)["trossen"]
    np.testing.assert_array_equal(original["actions"].q99, again["actions"].q99)
    a = n0.load(openpi_dir, dtype=torch.bfloat16)
    b = n0.load(out, dtype=torch.bfloat16)
    assert a.config == b.config
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    with pytest.raises(SystemExit):  # a second conversion into the same place is refused
        convert_main([str(openpi_dir), str(out), "--tokenizer", str(BUNDLED_TINY_TOKENIZER)])


# ------------------------------------------------------------------ the reference N0-VTLA release
REFERENCE_CONFIG = {
    # N0VTLAConfig fields as the reference's sim_single_arm_tactile config sets them (dummy Gemma here)
    "action_dim": 32, "action_horizon": 50, "max_token_len": 200, "paligemma_variant": "dummy",
    "action_expert_variant": "dummy", "pi05": True, "dtype": "bfloat16", "tactile_predictor_enabled": True,
    "tactile_mode": "latent", "n_latent": 5, "tactile_pool_grid": 3, "predictor_n_layers": 2,
    "predictor_n_heads": 8, "predictor_arch": "tactile_kv", "z_gate_zero_init": False,
    "tactile_image_keys": ["tactile_a", "tactile_b"], "vl_dropout_prob": 0.0, "predictor_loss_weight": 0.0,
}


def reference_dir(root: Path, config: dict | None = None) -> Path:
    directory = root / "n0_VTLA_insert_hole"
    (directory / "assets" / "n0_insert_hole_norm").mkdir(parents=True)
    (directory / "config.json").write_text(json.dumps(config or REFERENCE_CONFIG))
    (directory / "model.safetensors").write_bytes(b"")
    (directory / "assets" / "n0_insert_hole_norm" / "norm_stats.json").write_text(json.dumps(
        {"norm_stats": {"state": _stats_json(32, 5), "actions": _stats_json(32, 6)}}))
    return directory


def reference_names(cfg) -> dict[str, tuple[int, ...]]:
    """The stored names of a reference checkpoint of `cfg`: the predictor under its older name
    `tactile_prior.`, the encoder's ImageNet buffers, the tied embedding as openpi stores it."""
    from model.checkpoint import EMBED_TOKENS, TIED_LM_HEAD, checkpoint_specs

    names = {k: shape for k, (shape, _) in checkpoint_specs(cfg, torch.float32).items()}
    names[TIED_LM_HEAD] = names.pop(EMBED_TOKENS)
    names = {k.replace("tactile_predictor.", "tactile_prior.", 1): v for k, v in names.items()}
    names.update({f"tactile_encoder.imagenet_{k}": (1, 3, 1, 1) for k in ("mean", "std")})
    return names


def test_reference_release_is_read_as_reference(tmp_path):
    from model.checkpoint import match_state, weights_source
    from model.n0vtla import N0VTLA

    info = read_checkpoint(reference_dir(tmp_path))
    assert info.family == "reference"
    tac = info.model.tactile
    assert tac.enabled and (tac.n_latent, tac.pool, tac.predictor_layers, tac.predictor_heads) == (5, 3, 2, 8)
    assert not tac.z_gate and tac.encoder.width == 768  # DINOv2-base
    assert info.model.tactile_views == ["tactile_a", "tactile_b"]
    assert (info.deploy.action_convention, info.deploy.action_space) == ("elementwise:7,-1", "joint")
    with torch.device("meta"):
        model = N0VTLA(info.model)
    source = weights_source(reference_names(info.model), lambda name: None, "reference")
    assert len(match_state(model, source, torch.float32, "reference")) == sum(1 for _ in model.parameters())


@pytest.mark.parametrize("field, value, message", [
    ("predictor_arch", "joint_kv", "only 'tactile_kv'"),
    ("tactile_mode", "vlm_concat", "tactile_mode: only 'latent'"),
    ("g_to_expert", True, "g_to_expert"),
    ("input_res_mode", "uniform10", "input_res_mode"),
    ("n_latnet", 5, r"unknown field\(s\) \['n_latnet'\]"),
])
def test_reference_fields_are_mapped_or_refused_by_name(tmp_path, field, value, message):
    with pytest.raises(CheckpointFormatError, match=message):
        read_checkpoint(reference_dir(tmp_path, {**REFERENCE_CONFIG, field: value}))


@pytest.mark.slow
def test_reference_release_is_served(tmp_path):
    from safetensors.torch import save_file

    from model.checkpoint import EMBED_TOKENS, TIED_LM_HEAD, build_model, to_checkpoint_name
    from model.preprocess import BUNDLED_TINY_TOKENIZER

    directory = reference_dir(tmp_path)
    info = read_checkpoint(directory)
    model = build_model(info.model, dtype=torch.bfloat16, seed=5)
    state = {to_checkpoint_name(n): t.detach().contiguous() for n, t in model.state_dict().items()}
    del model
    state[TIED_LM_HEAD] = state.pop(EMBED_TOKENS)
    state = {k.replace("tactile_predictor.", "tactile_prior.", 1): v for k, v in state.items()}
    state["tactile_encoder.imagenet_mean"] = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    state["tactile_encoder.imagenet_std"] = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    save_file(state, str(directory / "model.safetensors"))
    info, log = _serve_and_compare(directory, "elementwise:7,-1", list(CAMERAS),
                                   ("--tokenizer", str(BUNDLED_TINY_TOKENIZER)))
    assert info["tactile"] and info["tactile_views"] == ["tactile_a", "tactile_b"]
    assert info["checkpoint_format"] == "reference" and info["action_space"] == "joint"
    assert "detected reference checkpoint" in log and "5 latents" in log
