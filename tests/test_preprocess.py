"""Images, prompt tokens, normalization statistics and the per-checkpoint Preprocessor."""

from __future__ import annotations

import dataclasses
import json
import shutil

import cv2
import numpy as np
import pytest

from model.assets import build_tiny_tokenizer
from model.config import DeployConfig, preset
from model.preprocess import (
    BUNDLED_TINY_TOKENIZER,
    NormStats,
    Preprocessor,
    PromptTokenizer,
    image_to_model,
    load_norm_stats,
    read_norm_stats_file,
    resize_with_pad,
    save_norm_stats,
)


# ------------------------------------------------------------------------------------------ images
@pytest.mark.parametrize(
    "shape, content",  # content = (top, left, height, width) of the resized image inside the 224 square
    [
        ((480, 640), (28, 0, 168, 224)),  # landscape: bars top and bottom
        ((300, 224), (0, 28, 224, 167)),  # portrait: int(224 / (300/224)) = 167, pads int(57/2) = 28
        ((100, 60), (0, 45, 224, 134)),  # small: enlarged
    ],
)
def test_resize_with_pad_geometry(shape, content):
    image = np.full((*shape, 3), 200, dtype=np.uint8)
    out = resize_with_pad(image, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    top, left, h, w = content
    inside = np.zeros((224, 224), dtype=bool)
    inside[top:top + h, left:left + w] = True
    assert np.all(out[inside] == 200)
    assert np.all(out[~inside] == 0)


def test_resize_with_pad_keeps_content_in_place():
    image = np.zeros((480, 640, 3), dtype=np.uint8)
    image[:240, :320] = (255, 0, 0)  # top-left quadrant red
    out = resize_with_pad(image, 224)
    assert tuple(out[28 + 10, 10]) == (255, 0, 0)  # inside the top-left of the content
    assert tuple(out[28 + 150, 200]) == (0, 0, 0)
    assert np.all(out[:28] == 0)


def test_resize_with_pad_leaves_target_size_unchanged():
    image = np.random.default_rng(0).integers(0, 256, (224, 224, 3), dtype=np.uint8)
    assert np.array_equal(resize_with_pad(image, 224), image)


def test_resize_is_close_to_openpi_pil_bilinear():
    pil = pytest.importorskip("PIL.Image")
    image = np.random.default_rng(1).integers(0, 256, (480, 640, 3), dtype=np.uint8)  # worst case: noise
    ours = resize_with_pad(image, 224)[28:196].astype(int)
    ref = np.asarray(pil.fromarray(image).resize((224, 168), resample=pil.BILINEAR)).astype(int)
    plain_bilinear = cv2.resize(image, (224, 168), interpolation=cv2.INTER_LINEAR).astype(int)
    # PIL low-pass filters when shrinking; so does ours, unlike plain bilinear sampling
    ours_err, plain_err = np.abs(ours - ref).mean(), np.abs(plain_bilinear - ref).mean()
    assert ours_err < 10 and ours_err < 0.5 * plain_err


def test_image_to_model_range_and_layout():
    image = np.zeros((224, 224, 3), dtype=np.uint8)
    image[..., 0] = 255
    out = image_to_model(image, 224)
    assert out.shape == (3, 224, 224) and out.dtype == np.float32
    assert np.all(out[0] == 1.0) and np.all(out[1:] == -1.0)
    mid = image_to_model(np.full((10, 10, 3), 51, dtype=np.uint8), 16)
    assert mid.min() >= -1.0 and mid.max() <= 1.0
    np.testing.assert_allclose(mid[:, 5, 5], 51 / 255 * 2 - 1, rtol=1e-6)


@pytest.mark.parametrize("bad", [np.zeros((224, 224)), np.zeros((224, 224, 3), np.float32),
                                 np.zeros((224, 224, 4), np.uint8), np.zeros((0, 5, 3), np.uint8)])
def test_resize_rejects_bad_images(bad):
    with pytest.raises(ValueError, match="expected HxWx3 uint8"):
        resize_with_pad(bad, 224)


# ---------------------------------------------------------------------------------------- tokenizer
@pytest.fixture(scope="module")
def tok() -> PromptTokenizer:
    return PromptTokenizer.bundled_tiny()


def test_bundled_tokenizer_is_the_built_one(tmp_path, tok):
    assert tok.vocab_size == 1024
    assert (tok.processor.pad_id(), tok.processor.eos_id(), tok.processor.bos_id()) == (0, 1, 2)
    rebuilt = build_tiny_tokenizer.build(tmp_path / "t.model")
    assert rebuilt.read_bytes() == BUNDLED_TINY_TOKENIZER.read_bytes()


def test_pi05_prompt_format_and_bins(tok):
    state = np.array([-1.0, -0.99, 0.0, 0.5, 0.999, 1.0, -1.5, 1.5])
    tokens, mask = tok.encode("  pick_up the\nred cube ", state, max_len=64)
    assert tokens.dtype == np.int64 and mask.dtype == bool and tokens.shape == mask.shape == (64,)
    # bins = digitize(x, linspace(-1, 1, 257)[:-1]) - 1, unclipped as in openpi
    expected = "Task: pick up the red cube, State: 0 1 128 192 255 255 -1 255;\nAction: "
    assert tok.decode(tokens, mask) == expected
    n = int(mask.sum())
    assert tokens[0] == tok.processor.bos_id()
    assert np.all(mask[:n]) and not np.any(mask[n:]) and np.all(tokens[n:] == 0)
    assert list(tokens[1:n]) == tok.processor.encode(expected)


def test_pi0_format_without_state(tok):
    tokens, mask = tok.encode("open the drawer", None, max_len=16)
    n = int(mask.sum())
    ids = [tok.processor.bos_id(), *tok.processor.encode("open the drawer"), *tok.processor.encode("\n")]
    assert list(tokens[:n]) == ids


def test_advantage_tag(tok):
    state = np.zeros(4)
    tokens, mask = tok.encode("fold the towel", state, max_len=64, advantage=True)
    text = "Task: fold the towel, Advantage: positive, State: 128 128 128 128;\nAction: "
    assert tok.decode(tokens, mask) == text
    _, plain_mask = tok.encode("fold the towel", state, max_len=64)
    assert plain_mask.sum() < mask.sum()


def test_too_long_prompt_is_refused(tok):
    state = np.zeros(32)
    tok.encode("stack the cups", state, max_len=96)  # fits
    with pytest.raises(ValueError, match=r"prompt 'stack the cups': \d+ tokens .* max_token_len 20"):
        tok.encode("stack the cups", state, max_len=20)
    n = int(tok.encode("stack the cups", state, max_len=96)[1].sum())
    _, mask = tok.encode("stack the cups", state, max_len=n)  # exactly full is fine
    assert mask.all()


def test_tokenizer_file_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path / "missing.model")):
        PromptTokenizer.from_file(tmp_path / "missing.model")
    bad = tmp_path / "bad.model"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a SentencePiece model"):
        PromptTokenizer.from_file(bad)


def test_encode_rejects_bad_inputs(tok):
    with pytest.raises(ValueError, match="prompt: expected a string"):
        tok.encode(3, np.zeros(2), 32)
    with pytest.raises(ValueError, match="state: expected a 1-D array"):
        tok.encode("x", np.zeros((2, 2)), 32)


# ------------------------------------------------------------------------------------ normalization
def make_stats(dim: int = 3) -> NormStats:
    return NormStats(q01=np.array([0.0, -2.0, 10.0])[:dim], q99=np.array([1.0, 2.0, 20.0])[:dim],
                     mean=np.array([0.5, 0.0, 15.0])[:dim], std=np.array([0.1, 1.0, 2.0])[:dim])


def test_norm_stats_formulas():
    stats = make_stats()
    x = np.array([0.5, 2.0, 10.0])
    y = stats.normalize(x)
    expected = (x - stats.q01) / (stats.q99 - stats.q01 + 1e-6) * 2 - 1
    np.testing.assert_allclose(y, expected, rtol=1e-6)
    np.testing.assert_allclose(y, [0.0, 1.0, -1.0], atol=1e-5)
    np.testing.assert_allclose(stats.unnormalize(y), x, rtol=1e-5, atol=1e-5)
    # -1 -> q01, 1 -> q99 + 1e-6, 0 -> the middle
    np.testing.assert_allclose(stats.unnormalize(np.array([-1.0, 1.0, 0.0])), [0.0, 2.0, 15.0], atol=1e-5)
    assert y.dtype == np.float32 and x[1] == 2.0  # input untouched


def test_norm_stats_shorter_and_longer_inputs():
    stats = make_stats()
    short = stats.normalize(np.array([0.5, 2.0]))
    np.testing.assert_allclose(short, [0.0, 1.0], atol=1e-5)
    longer = stats.normalize(np.array([0.5, 2.0, 10.0, 7.0, -3.0]))
    np.testing.assert_allclose(longer[:3], [0.0, 1.0, -1.0], atol=1e-5)
    assert list(longer[3:]) == [7.0, -3.0]  # beyond the stats: passed through
    chunk = np.tile(np.array([0.5, 2.0, 10.0, 9.0]), (50, 1))  # (H, D) on the last axis
    np.testing.assert_allclose(stats.unnormalize(stats.normalize(chunk)), chunk, atol=1e-5)


def test_norm_stats_validation():
    with pytest.raises(ValueError, match="one length"):
        NormStats(q01=np.zeros(3), q99=np.ones(2), mean=np.zeros(3), std=np.ones(3))
    with pytest.raises(ValueError, match="q99: values must be finite"):
        NormStats(q01=np.zeros(2), q99=np.array([1.0, np.nan]), mean=np.zeros(2), std=np.ones(2))
    identity = NormStats.identity(4)
    x = np.array([-1.0, 0.0, 0.5, 1.0])
    np.testing.assert_allclose(identity.normalize(x), x, atol=1e-5)


def test_norm_stats_save_load_round_trip(tmp_path):
    stats = {"state": make_stats(), "actions": make_stats(2)}
    path = save_norm_stats(tmp_path, "ur5e", stats)
    assert path == tmp_path / "assets" / "ur5e" / "norm_stats.json"
    raw = json.loads(path.read_text())
    assert set(raw["norm_stats"]["state"]) == {"mean", "std", "q01", "q99"}
    save_norm_stats(tmp_path, "org/dual_arm", stats)  # openpi asset ids may be nested
    loaded = load_norm_stats(tmp_path)
    assert sorted(loaded) == ["org/dual_arm", "ur5e"]
    for robot in loaded:
        for key in ("state", "actions"):
            for name in ("q01", "q99", "mean", "std"):
                np.testing.assert_array_equal(getattr(loaded[robot][key], name), getattr(stats[key], name))
    assert load_norm_stats(tmp_path / "nothing_here") == {}


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        (json.dumps({"stats": {}}), "missing key 'norm_stats'"),
        (json.dumps({"norm_stats": {"state": make_stats().to_json()}}), "missing key 'norm_stats.actions'"),
        (json.dumps({"norm_stats": {"state": {"mean": [0], "std": [1], "q01": [0]},
                                    "actions": make_stats().to_json()}}),
         r"key 'norm_stats.state' lacks \['q99'\]"),
        (json.dumps({"norm_stats": {"state": {"mean": [0], "std": [1], "q01": [0], "q99": [[1]]},
                                    "actions": make_stats().to_json()}}),
         "key 'norm_stats.state': norm stats q99: expected a 1-D array"),
    ],
)
def test_norm_stats_file_errors_name_file_and_key(tmp_path, content, message):
    path = tmp_path / "assets" / "bot" / "norm_stats.json"
    path.parent.mkdir(parents=True)
    path.write_text(content)
    with pytest.raises(ValueError, match=message) as info:
        load_norm_stats(tmp_path)
    assert str(path) in str(info.value)
    with pytest.raises(ValueError, match=message):
        read_norm_stats_file(path)


# ------------------------------------------------------------------------------------- preprocessor
@pytest.fixture
def checkpoint(tmp_path):
    """A checkpoint folder with a tokenizer and one robot's stats (state 8-d, actions 32-d)."""
    shutil.copy(BUNDLED_TINY_TOKENIZER, tmp_path / "tokenizer.model")
    rng = np.random.default_rng(0)
    q01 = -rng.uniform(0.5, 1.5, 32).astype(np.float32)
    stats = {"state": NormStats(q01=q01[:8], q99=-q01[:8] * 2, mean=np.zeros(8), std=np.ones(8)),
             "actions": NormStats(q01=q01, q99=-q01 * 3, mean=np.zeros(32), std=np.ones(32))}
    save_norm_stats(tmp_path, "ur5e", stats)
    return tmp_path, stats


def test_preprocessor_end_to_end(checkpoint):
    ckpt, stats = checkpoint
    cfg = preset("tiny")
    pre = Preprocessor.from_checkpoint(ckpt, cfg, DeployConfig(robots={"piper": {}}))
    assert pre.robots == ["piper", "ur5e"]
    assert pre.has_stats("ur5e") and not pre.has_stats("piper")

    cam = pre.camera(np.zeros((480, 640, 3), np.uint8))
    assert cam.shape == (3, cfg.vision.image_size, cfg.vision.image_size) and cam.dtype == np.float32
    tac = pre.tactile(np.full((240, 320, 3), 255, np.uint8))
    size = cfg.tactile.encoder.image_size
    assert tac.shape == (3, size, size) and tac.max() == 1.0 and tac.min() == -1.0  # padding is -1

    state = np.linspace(-0.5, 0.7, 8).astype(np.float32)
    tokens, mask = pre.tokens("pick up the egg", state, "ur5e")
    assert tokens.shape == mask.shape == (cfg.max_token_len,)
    expected = pre.tokenizer.encode("pick up the egg", stats["state"].normalize(state), cfg.max_token_len)
    np.testing.assert_array_equal(tokens, expected[0])
    np.testing.assert_array_equal(mask, expected[1])
    bins = np.digitize(stats["state"].normalize(state), np.linspace(-1, 1, 257)[:-1]) - 1
    assert pre.tokenizer.decode(tokens, mask) == (f"Task: pick up the egg, State: {' '.join(map(str, bins))};"
                                                  "\nAction: ")

    norm = np.random.default_rng(1).uniform(-1, 1, (cfg.action_horizon, 32)).astype(np.float32)
    raw = pre.unnormalize_actions(norm, None)  # the only robot with stats is the default
    np.testing.assert_allclose(raw, stats["actions"].unnormalize(norm))
    np.testing.assert_allclose(stats["actions"].normalize(raw), norm, atol=1e-5)
    # a robot without stats: values pass unchanged
    np.testing.assert_array_equal(pre.unnormalize_actions(norm, "piper"), norm)
    tokens, mask = pre.tokens("pick up the egg", np.array([0.0, -1.0, 0.999]), "piper")
    assert pre.tokenizer.decode(tokens, mask).endswith("State: 128 0 255;\nAction: ")


def test_preprocessor_advantage_and_bundled_tokenizer(checkpoint):
    ckpt, _ = checkpoint
    (ckpt / "tokenizer.model").unlink()  # falls back to the bundled tiny tokenizer (vocab 1024)
    pre = Preprocessor.from_checkpoint(ckpt, preset("tiny"), DeployConfig(advantage_tag=True))
    tokens, mask = pre.tokens("wipe the table", np.zeros(8), None)
    assert ", Advantage: positive, State: " in pre.tokenizer.decode(tokens, mask)
    shutil.copy(BUNDLED_TINY_TOKENIZER, ckpt / "paligemma_tokenizer.model")  # openpi's file name
    assert Preprocessor.from_checkpoint(ckpt, preset("tiny"), DeployConfig()).tokenizer.path \
        == ckpt / "paligemma_tokenizer.model"
    no_dir = Preprocessor.from_checkpoint(None, preset("tiny"), DeployConfig())
    assert no_dir.robots == [] and not no_dir.has_stats(None)
    tokens, mask = no_dir.tokens("wipe the table", np.array([0.0, 1.0]), None)
    assert no_dir.tokenizer.decode(tokens, mask).endswith("State: 128 255;\nAction: ")


def test_preprocessor_errors(checkpoint):
    ckpt, _ = checkpoint
    cfg = preset("tiny")
    pre = Preprocessor.from_checkpoint(ckpt, cfg, DeployConfig())
    with pytest.raises(ValueError, match=r"^camera frame: expected HxWx3 uint8, got \(224, 224\) float64$"):
        pre.camera(np.zeros((224, 224)))
    with pytest.raises(ValueError, match=r"^tactile view 'left_0': expected HxWx3 uint8"):
        pre.tactile(np.zeros((5, 5, 3), np.int16), field="tactile view 'left_0'")
    with pytest.raises(ValueError, match=r"robot: unknown 'franka', expected one of \['ur5e'\]"):
        pre.tokens("x", np.zeros(8), "franka")
    with pytest.raises(ValueError, match=r"state: expected a 1-D float array of 1\.\.32 values"):
        pre.tokens("x", np.zeros(33), "ur5e")
    with pytest.raises(ValueError, match="state: values must be finite"):
        pre.tokens("x", np.array([0.0, np.inf]), "ur5e")
    with pytest.raises(ValueError, match=r"actions: expected shape \(H, 32\)"):
        pre.unnormalize_actions(np.zeros((50, 10)), "ur5e")
    save_norm_stats(ckpt, "franka", {"state": NormStats.identity(8), "actions": NormStats.identity(32)})
    two = Preprocessor.from_checkpoint(ckpt, cfg, DeployConfig())
    with pytest.raises(ValueError, match="no default_robot; name one"):
        two.tokens("x", np.zeros(8), None)
    assert Preprocessor.from_checkpoint(ckpt, cfg, DeployConfig(default_robot="franka")).resolve_robot(None) \
        == "franka"
    big = dataclasses.replace(cfg, vocab_size=257152)
    (ckpt / "tokenizer.model").unlink()
    with pytest.raises(FileNotFoundError, match=r"tokenizer\.model"):
        Preprocessor.from_checkpoint(ckpt, big, DeployConfig())
    shutil.copy(BUNDLED_TINY_TOKENIZER, ckpt / "tokenizer.model")
    with pytest.raises(ValueError, match="1024 pieces exceed the model's vocab_size 512"):
        Preprocessor.from_checkpoint(ckpt, dataclasses.replace(cfg, vocab_size=512), DeployConfig())
