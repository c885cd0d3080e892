"""The N0VTLA module: attention rules, sampler paths, tactile pathway, inputs, presets."""

from __future__ import annotations

import math

import pytest
import torch

import model as n0
from model.config import apply_overrides, preset
from model.gemma import joint_forward
from model.n0vtla import make_attention_mask, parameter_dtypes, time_embedding


@pytest.fixture(scope="module")
def tiny() -> n0.N0VTLA:
    return n0.load("tiny", seed=0)


def observation(cfg, batch: int = 2, seed: int = 0, lang_len: int = 12):
    g = torch.Generator().manual_seed(seed)
    size = cfg.vision.image_size
    images = [torch.rand(batch, 3, size, size, generator=g) * 2 - 1 for _ in cfg.cameras]
    image_masks = [torch.ones(batch, dtype=torch.bool) for _ in cfg.cameras]
    tokens = torch.randint(1, cfg.vocab_size, (batch, lang_len), generator=g)
    lang_masks = torch.ones(batch, lang_len, dtype=torch.bool)
    if batch > 1:
        lang_masks[1, lang_len - 4:] = False  # padded prompt in row 1
        tokens[1, lang_len - 4:] = 0
    tsize = cfg.tactile.encoder.image_size
    tactile = (torch.rand(batch, len(cfg.tactile_views), 3, tsize, tsize, generator=g) - 0.5) * 2
    noise = torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g)
    return dict(images=images, image_masks=image_masks, lang_tokens=tokens, lang_masks=lang_masks,
                tactile=tactile, noise=noise)


def sample(m, obs, **kw):
    args = {k: obs[k] for k in ("images", "image_masks", "lang_tokens", "lang_masks", "noise")}
    if "tactile" not in kw:
        kw["tactile"] = obs["tactile"]
    return m.sample_actions(**args, **kw)


# ------------------------------------------------------------------ masks, positions, time
def test_mask_pattern_and_positions(tiny):
    h = tiny.config.action_horizon
    pad = torch.tensor([[True, True, False, True]])
    allowed, positions = tiny.attention_layout(pad, n_latent=2)
    p, s = 4, 2 + h
    assert allowed.shape == (1, p + s, p + s)
    a = allowed[0]
    valid_prefix = pad[0]
    # prefix rows see exactly the valid prefix (padded rows see nothing)
    for i in range(p):
        expect = valid_prefix & valid_prefix[i]
        assert torch.equal(a[i, :p], expect) and not a[i, p:].any()
    # z rows: valid prefix + z, not actions
    for i in range(p, p + 2):
        assert torch.equal(a[i, :p], valid_prefix) and a[i, p:p + 2].all() and not a[i, p + 2:].any()
    # action rows: valid prefix, z and all actions
    for i in range(p + 2, p + s):
        assert torch.equal(a[i, :p], valid_prefix) and a[i, p:].all()
    # masked prefix slot repeats the previous index; the suffix starts at sum(prefix_pad)
    assert positions[0, :p].tolist() == [0, 1, 1, 2]
    assert positions[0, p:].tolist() == list(range(3, 3 + s))

    hidden, _ = tiny.attention_layout(pad, n_latent=2, hide_prefix=True)
    assert not hidden[0, p:, :p].any()  # neither z nor the actions see the prefix
    assert torch.equal(hidden[0, :p], a[:p])
    assert torch.equal(hidden[0, :, p:], a[:, p:])


def test_pi05_suffix_layout_without_z(tiny):
    h = tiny.config.action_horizon
    assert tiny.suffix_ar(0) == [1] + [0] * (h - 1)
    assert tiny.suffix_ar(3) == [1, 0, 0, 1] + [0] * (h - 1)


def test_make_attention_mask_matches_block_causal_rule():
    pad = torch.ones(1, 6, dtype=torch.bool)
    ar = torch.tensor([[1, 0, 1, 0, 1, 0]])
    got = make_attention_mask(pad, ar)[0].int()
    expect = torch.tensor([[1, 1, 0, 0, 0, 0], [1, 1, 0, 0, 0, 0], [1, 1, 1, 1, 0, 0],
                           [1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1]])
    assert torch.equal(got, expect)


def test_time_embedding_sine_first_float64_periods():
    t = torch.tensor([0.7], dtype=torch.float32)
    emb = time_embedding(t, 8, 4e-3, 4.0)
    assert emb.dtype == torch.float32
    fraction = torch.linspace(0, 1, 4, dtype=torch.float64)
    period = 4e-3 * (4.0 / 4e-3) ** fraction
    angle = 2 * math.pi / period * t.double()
    torch.testing.assert_close(emb[0], torch.cat([angle.sin(), angle.cos()]).float(), atol=0, rtol=0)


# ------------------------------------------------------------------ attention rules by perturbation
def joint_outputs(m, prefix, z_tokens, x_t, t):
    embeds, cond = m.embed_suffix(z_tokens, x_t, t)
    allowed, positions = m.attention_layout(prefix.pad, z_tokens.shape[1])
    streams = [prefix.embeds, embeds]
    (pre, suf), _ = joint_forward([m.llm, m.expert], streams, [None, cond], allowed, positions)
    return pre, suf


@torch.inference_mode()
def test_attention_rules_by_perturbation(tiny):
    obs = observation(tiny.config)
    prefix = tiny.encode_prefix(obs["images"], obs["image_masks"], obs["lang_tokens"], obs["lang_masks"])
    z = tiny.predict_latent(prefix, obs["tactile"])
    z_tokens = tiny.latent_tokens(z)
    t = torch.full((2,), 0.6)
    x_t = obs["noise"]
    m_lat = z_tokens.shape[1]
    pre, suf = joint_outputs(tiny, prefix, z_tokens, x_t, t)
    pre_z, suf_z = joint_outputs(tiny, prefix, z_tokens + torch.randn_like(z_tokens), x_t, t)
    pre_a, suf_a = joint_outputs(tiny, prefix, z_tokens, x_t + torch.randn_like(x_t), t)
    valid = prefix.pad
    # the prefix sees only the prefix: equal to the prefix-only forward, blind to z and actions
    torch.testing.assert_close(pre[valid], prefix.hidden[valid], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(pre_z[valid], pre[valid], atol=1e-6, rtol=0)
    torch.testing.assert_close(pre_a[valid], pre[valid], atol=1e-6, rtol=0)
    # z sees prefix and z, not the actions
    torch.testing.assert_close(suf_a[:, :m_lat], suf[:, :m_lat], atol=1e-6, rtol=0)
    assert (suf_z[:, :m_lat] - suf[:, :m_lat]).abs().max() > 1e-3
    # actions see z
    assert (suf_z[:, m_lat:] - suf[:, m_lat:]).abs().max() > 1e-3


@torch.inference_mode()
def test_actions_depend_on_prefix_and_z(tiny):
    obs = observation(tiny.config)
    base = sample(tiny, obs)
    other = observation(tiny.config, seed=1)
    images_changed = sample(tiny, {**obs, "images": other["images"]})
    prompt_changed = sample(tiny, {**obs, "lang_tokens": other["lang_tokens"]})
    tactile_changed = sample(tiny, {**obs, "tactile": other["tactile"]})
    for changed in (images_changed, prompt_changed, tactile_changed):
        assert (changed - base).abs().max() > 1e-3
    assert torch.isfinite(base).all() and 0.1 < base.std() < 10


# ------------------------------------------------------------------ sampler paths
def test_cached_sampling_equals_uncached(tiny):
    obs = observation(tiny.config)
    cached, z = sample(tiny, obs, return_latent=True)
    uncached, z2 = sample(tiny, obs, cached=False, return_latent=True)
    assert cached.shape == (2, tiny.config.action_horizon, tiny.config.action_dim)
    assert z.shape == (2, tiny.config.tactile.n_latent, tiny.config.llm.width)
    torch.testing.assert_close(cached, uncached, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(z, z2, atol=0, rtol=0)


def test_batched_equals_unbatched_and_deterministic(tiny):
    obs = observation(tiny.config, batch=3)
    obs["image_masks"][1] = torch.tensor([True, False, True])
    masks = torch.tensor([[1, 1, 0, 0], [1, 0, 1, 0], [0, 0, 0, 0]], dtype=torch.bool)
    batched = sample(tiny, obs, tactile_masks=masks)
    torch.testing.assert_close(sample(tiny, obs, tactile_masks=masks), batched, atol=0, rtol=0)
    for i in range(3):
        row = {k: ([x[i:i + 1] for x in v] if isinstance(v, list) else v[i:i + 1]) for k, v in obs.items()}
        single = sample(tiny, row, tactile_masks=masks[i:i + 1])
        torch.testing.assert_close(single, batched[i:i + 1], atol=1e-5, rtol=1e-5)


def test_euler_steps_and_time_schedule(tiny, monkeypatch):
    obs = observation(tiny.config, batch=1)
    times = []
    original = tiny.denoise_step

    def spy(prefix, z_tokens, x_t, t, **kw):
        times.append(t[0].item())
        return original(prefix, z_tokens, x_t, t, **kw)

    monkeypatch.setattr(tiny, "denoise_step", spy)
    sample(tiny, obs, num_steps=10)
    expect, t = [], torch.tensor(1.0)
    for _ in range(10):
        expect.append(t.item())
        t = t + torch.tensor(-0.1)
    assert times == expect  # fp32 accumulation: 1.0, 0.9, 0.79999995, ...
    times.clear()
    sample(tiny, obs, num_steps=3)
    assert len(times) == 3
    with pytest.raises(ValueError, match="num_steps"):
        sample(tiny, obs, num_steps=0)


def test_tactile_off_is_base_pi05(tiny):
    """A tactile-disabled config with the shared weights is pi0.5: it matches an independent
    openpi-style sampler, and the tactile model with z removed."""
    cfg = apply_overrides(tiny.config, {"tactile": {"enabled": False}})
    base = n0.N0VTLA(cfg).eval()
    shared = {k: v for k, v in tiny.state_dict().items() if k in base.state_dict()}
    assert not any(k.startswith(("tactile_", "z_")) for k in base.state_dict())
    base.load_state_dict(shared, strict=True)
    obs = observation(cfg)
    with torch.inference_mode():
        actions = sample(base, obs, tactile=None)
        # openpi's structure, written out: prefix once, suffix [1] + [0]*(H-1), full forward per step
        prefix_inputs = (obs["images"], obs["image_masks"], obs["lang_tokens"], obs["lang_masks"])
        embeds, pad = base.embed_prefix(*prefix_inputs)
        h = cfg.action_horizon
        pad_all = torch.cat([pad, torch.ones(2, h, dtype=torch.bool)], 1)
        ar = torch.tensor([0] * pad.shape[1] + [1] + [0] * (h - 1))[None].expand(2, -1)
        cum = ar.cumsum(1)
        allowed = (cum[:, None, :] <= cum[:, :, None]) & pad_all[:, None, :] & pad_all[:, :, None]
        positions = pad_all.long().cumsum(1) - 1
        x, t, dt = obs["noise"], torch.tensor(1.0), torch.tensor(-0.1)
        while t >= -dt / 2:
            suffix, cond = base.embed_suffix(None, x, t.expand(2))
            (_, out), _ = joint_forward([base.llm, base.expert], [embeds, suffix], [None, cond],
                                        allowed, positions)
            x = x + dt * base.action_out_proj(out[:, -h:].float())
            t = t + dt
        torch.testing.assert_close(actions, x, atol=1e-5, rtol=1e-5)
        # the tactile model without its z block is the same policy
        prefix = tiny.encode_prefix(obs["images"], obs["image_masks"], obs["lang_tokens"], obs["lang_masks"])
        torch.testing.assert_close(tiny.denoise(prefix, None, obs["noise"]), actions, atol=1e-5, rtol=1e-5)
        assert (sample(tiny, obs) - actions).abs().max() > 1e-3
        out, z = sample(base, obs, tactile=None, return_latent=True)
        assert z is None
    with pytest.raises(ValueError, match="no tactile pathway"):
        sample(base, obs)


# ------------------------------------------------------------------ tactile pathway
class CallCounter:
    def __init__(self, module):
        self.calls, self.rows = 0, 0
        module.register_forward_pre_hook(self)

    def __call__(self, module, args):
        self.calls += 1
        self.rows += args[0].shape[0]


@pytest.fixture()
def counted():
    m = n0.load("tiny", seed=0)
    return m, CallCounter(m.tactile_encoder), CallCounter(m.tactile_encoder.backbone), CallCounter(m.vision)


def test_absent_views_and_cameras_are_not_encoded(counted):
    m, encoder, _, vision = counted
    obs = observation(m.config)
    masks = torch.tensor([[1, 0, 0, 0], [1, 1, 0, 0]], dtype=torch.bool)
    obs["image_masks"][2] = torch.tensor([False, False])
    obs["image_masks"][1] = torch.tensor([True, False])
    a = sample(m, obs, tactile_masks=masks)
    assert (encoder.calls, encoder.rows) == (1, 3)
    assert (vision.calls, vision.rows) == (2, 3)  # camera 0: both rows, camera 1: row 0, camera 2: none
    # what absent views and cameras contain does not matter
    garbage = {**obs, "tactile": obs["tactile"].clone(), "images": [x.clone() for x in obs["images"]]}
    garbage["tactile"][0, 1:] = 1e6
    garbage["tactile"][1, 2:] = float("nan")
    garbage["images"][2][:] = float("nan")
    garbage["images"][1][1] = float("nan")
    torch.testing.assert_close(sample(m, garbage, tactile_masks=masks), a, atol=0, rtol=0)
    sample(m, obs, tactile_masks=torch.zeros(2, 4, dtype=torch.bool))
    assert encoder.calls == 2 - 1 + 1  # no new call for an all-absent batch


def test_null_token_stands_in_without_tactile(tiny):
    obs = observation(tiny.config)
    _, z_none = sample(tiny, obs, tactile=None, return_latent=True)
    _, z_masked = sample(tiny, obs, tactile_masks=torch.zeros(2, 4, dtype=torch.bool), return_latent=True)
    torch.testing.assert_close(z_none, z_masked, atol=1e-6, rtol=0)
    _, z_touch = sample(tiny, obs, return_latent=True)
    assert (z_touch - z_none).abs().max() > 1e-3
    m = n0.load("tiny", seed=0)
    with torch.no_grad():
        m.tactile_predictor.null_g.add_(torch.randn_like(m.tactile_predictor.null_g))
    _, z_other_null = sample(m, obs, tactile=None, return_latent=True)
    assert (z_other_null - z_none).abs().max() > 1e-3  # the null token is what z is made from


def test_tactile_zero_reuses_zero_tokens_and_equals_zero_image(counted):
    m, encoder, backbone, _ = counted
    obs = observation(m.config)
    masks = torch.tensor([[1, 1, 0, 0], [1, 1, 1, 0]], dtype=torch.bool)
    zero = torch.tensor([[False, True, False, False], [True, False, True, False]])
    zeroed = obs["tactile"].clone()
    zeroed[zero] = 0.0
    reference = sample(m, {**obs, "tactile": zeroed}, tactile_masks=masks)  # encodes the zero images
    calls_before = backbone.calls
    encoder_rows = encoder.rows
    got = sample(m, obs, tactile_masks=masks, tactile_zero=zero)  # zero views: stale content ignored
    torch.testing.assert_close(got, reference, atol=1e-5, rtol=1e-5)
    assert encoder.rows - encoder_rows == 2  # only the two non-zero present views
    sample(m, obs, tactile_masks=masks, tactile_zero=zero)
    assert backbone.calls - calls_before == 1 + 2  # zero features once (cached), then one call per predict
    # every present view at its baseline: no tactile tensor needed at all
    all_zero = sample(m, {**obs, "tactile": torch.zeros_like(obs["tactile"])}, tactile_masks=masks)
    no_images = sample(m, obs, tactile=None, tactile_masks=masks, tactile_zero=masks)
    torch.testing.assert_close(no_images, all_zero, atol=1e-5, rtol=1e-5)


def test_zero_token_cache_follows_weights():
    m = n0.load("tiny", seed=0)
    obs = observation(m.config)
    masks = torch.ones(2, 4, dtype=torch.bool)
    before = sample(m, obs, tactile_masks=masks, tactile_zero=masks)
    with torch.no_grad():
        m.tactile_encoder.backbone.layernorm.bias.add_(0.5)
    m.tactile_encoder.clear_cache()
    after = sample(m, obs, tactile_masks=masks, tactile_zero=masks)
    fresh = sample(m, {**obs, "tactile": torch.zeros_like(obs["tactile"])}, tactile_masks=masks)
    assert (after - before).abs().max() > 1e-4
    torch.testing.assert_close(after, fresh, atol=1e-5, rtol=1e-5)


# ------------------------------------------------------------------ input checks
@pytest.mark.parametrize("change, field", [
    (lambda o: o.update(images=o["images"][:2]), "images"),
    (lambda o: o["images"].__setitem__(0, o["images"][0][:, :, :100]), "images\\['base_0_rgb'\\]"),
    (lambda o: o["image_masks"].__setitem__(1, torch.ones(2)), "image_masks\\['left_wrist_0_rgb'\\]"),
    (lambda o: o.update(lang_tokens=o["lang_tokens"].float()), "lang_tokens"),
    (lambda o: o.update(lang_tokens=o["lang_tokens"] + 10_000), "lang_tokens"),
    (lambda o: o.update(lang_masks=o["lang_masks"][:, :3]), "lang_masks"),
    (lambda o: o.update(noise=o["noise"][:, :10]), "noise"),
    (lambda o: o.update(tactile=o["tactile"][:, :3]), "tactile"),
])
def test_bad_inputs_name_the_field(tiny, change, field):
    obs = observation(tiny.config)
    change(obs)
    with pytest.raises(ValueError, match=f"^{field}: expected"):
        sample(tiny, obs)


def test_bad_tactile_flags_name_the_field(tiny):
    obs = observation(tiny.config)
    with pytest.raises(ValueError, match=r"^tactile_masks: expected"):
        sample(tiny, obs, tactile_masks=torch.ones(2, 3, dtype=torch.bool))
    with pytest.raises(ValueError, match=r"^tactile_zero: expected"):
        sample(tiny, obs, tactile_zero=torch.ones(2, 4))
    with pytest.raises(ValueError, match="left_wrist_left"):
        sample(tiny, obs, tactile=None, tactile_masks=torch.ones(2, 4, dtype=torch.bool))


# ------------------------------------------------------------------ presets and precision
def test_presets_are_seeded_and_deterministic():
    a, b, c = n0.load("tiny", seed=0), n0.load("tiny", seed=0), n0.load("tiny", seed=1)
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not torch.equal(sa["llm.layers.0.mlp.up_proj.weight"], sc["llm.layers.0.mlp.up_proj.weight"])
    assert a.checkpoint_dir is None and not a.training and a.config.name == "tiny"
    # init rules: (1 + w) RMSNorm weights 0; adaRMS gate bias 1, scale/shift bias 0
    assert not sa["llm.norm.weight"].any()
    bias = sa["expert.layers.0.input_layernorm.dense.bias"].view(3, -1)
    assert not bias[:2].any() and bool((bias[2] == 1).all())


def test_bf16_keeps_norms_embeddings_and_heads_fp32():
    m = n0.load("tiny", dtype="bfloat16")
    dtypes = {k: v.dtype for k, v in m.state_dict().items()}
    assert dtypes["llm.layers.0.self_attn.q_proj.weight"] == torch.bfloat16
    assert dtypes["vision.encoder.layers.0.mlp.fc1.weight"] == torch.bfloat16
    assert dtypes["llm.embed_tokens.weight"] == torch.bfloat16
    for fp32 in ("llm.layers.0.input_layernorm.weight",
                 "expert.layers.1.post_attention_layernorm.dense.weight",
                 "expert.norm.dense.bias", "vision.embeddings.patch_embedding.weight",
                 "vision.embeddings.position_embedding.weight", "vision.post_layernorm.weight",
                 "action_in_proj.weight", "time_mlp_out.weight", "z_proj.weight",
                 "tactile_encoder.backbone.encoder.layer.0.mlp.fc1.weight"):
        assert dtypes[fp32] == torch.float32, fp32
    assert parameter_dtypes(m, torch.bfloat16).keys() == dtypes.keys()
    obs = observation(m.config)
    reference = sample(n0.load("tiny"), obs)
    actions = sample(m, obs)
    assert actions.dtype == torch.float32 and torch.isfinite(actions).all()
    assert (actions - reference).abs().mean() < 0.1 * reference.abs().mean()


def test_dtype_argument_is_checked():
    with pytest.raises(ValueError, match="dtype"):
        n0.load("tiny", dtype="float16")
    with pytest.raises(ValueError, match="neither a preset"):
        n0.load("no-such-preset-or-dir")


def test_mid_preset_config_is_consistent():
    cfg = preset("mid")
    cfg.validate()
    assert cfg.llm.heads * cfg.llm.head_dim and cfg.expert.head_dim == cfg.llm.head_dim


def test_siglip_position_embeddings_start_as_a_2d_sincos_grid():
    from model.checkpoint import build_model
    from model.config import preset
    from model.n0vtla import sincos_grid

    grid = sincos_grid(64, 8)
    assert grid.shape == (64, 64)
    # Every patch gets its own code, and neighbours are closer than far-apart patches.
    distances = torch.cdist(grid, grid)
    assert torch.all(distances + torch.eye(64) * 1e3 > 1e-3)
    assert distances[0, 1] < distances[0, 7] and distances[0, 8] < distances[0, 56]
    m = build_model(preset("tiny-train"), seed=0)
    torch.testing.assert_close(m.vision.embeddings.position_embedding.weight.detach(), grid)
    with pytest.raises(ValueError, match="multiple of 4"):
        sincos_grid(30, 4)


def test_state_bin_embeddings_start_as_smooth_codes_of_the_bin_value():
    from model.checkpoint import build_model
    from model.n0vtla import INIT_STD, init_state_bin_embeddings, state_bin_codes
    from model.preprocess import PromptTokenizer, discretize_state

    codes = state_bin_codes(64)
    assert codes.shape == (256, 64)
    assert abs(float(codes.pow(2).mean().sqrt()) - INIT_STD) < 1e-3  # the RMS of the other rows
    # Neighbouring bins are closer than distant ones, and every bin keeps its own code.
    distances = torch.cdist(codes, codes)
    assert torch.all(distances + torch.eye(256) * 1e3 > 1e-3)
    assert distances[100, 101] < distances[100, 110] < distances[100, 200]
    assert torch.all(codes[1:, 0] > codes[:-1, 0])  # the slowest channel is monotone in the value

    tokenizer = PromptTokenizer.bundled_tiny()
    ids = tokenizer.state_bin_ids()
    assert ids is not None and len(set(ids)) == 256
    # The prompt's state tokens are exactly these pieces.
    state = torch.linspace(-0.99, 0.99, 32).numpy()
    tokens, mask = tokenizer.encode("pick up the object", state, max_len=96)
    bins = discretize_state(state)
    sent = [int(t) for t in tokens[mask]]
    start = sent.index(tokenizer.processor.piece_to_id("\u2581State")) + 2  # past "State:"
    # (the last bin is glued to the ";" that follows it)
    assert sent[start:start + 31] == [ids[b] for b in bins[:-1]]
    m = build_model(preset("tiny-train"), seed=0)
    table = m.llm.embed_tokens.weight.detach()
    torch.testing.assert_close(table[ids], codes)
    other = torch.ones(1024, dtype=torch.bool)
    other[ids] = False
    assert abs(float(table[other].std()) - INIT_STD) < 2e-3  # the rest stays N(0, 0.02)
    with pytest.raises(ValueError, match="bin_token_ids"):
        init_state_bin_embeddings(m, [0, 5000])
    with pytest.raises(ValueError, match="even"):
        state_bin_codes(63)
