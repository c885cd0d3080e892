"""The compiled sampler (model.compiled): static shapes, buckets, parity with the eager sampler.

The quick tests run the static-shape graphs eagerly (what the compiled path computes, without
compiling). The slow ones compile for real (inductor, C++ on this machine; minutes on a cold
cache): `fullgraph=True` succeeding is the check that no graph breaks and no host sync is left,
and every bucket must match the eager `sample_actions` within 1e-5 in fp32.
"""

from __future__ import annotations

import threading

import numpy as np
import pytest
import torch

import model as n0
from model.assets import GRASP_CHECKPOINT
from model.compiled import CompiledSampler, buckets_for, flow_times, torch_mode
from model.config import apply_overrides

TOL = 1e-5
INPUTS = ("images", "image_masks", "lang_tokens", "lang_masks")


def observation(cfg, batch: int, seed: int = 0, views: str = "mixed") -> dict:
    """A batch at the configured prompt length; row 1 misses a camera and has a shorter prompt.

    views: "all" (every view with contact), "mixed" (absent, at-baseline and contact views), "none"
    (no tactile input at all), for a model with the tactile pathway.
    """
    g = torch.Generator().manual_seed(seed)
    size, length = cfg.vision.image_size, cfg.max_token_len
    obs = {
        "images": [torch.rand(batch, 3, size, size, generator=g) * 2 - 1 for _ in cfg.cameras],
        "image_masks": [torch.ones(batch, dtype=torch.bool) for _ in cfg.cameras],
        "lang_tokens": torch.randint(1, cfg.vocab_size, (batch, length), generator=g),
        "lang_masks": torch.zeros(batch, length, dtype=torch.bool),
        "noise": torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g),
    }
    obs["lang_masks"][:, :20] = True
    if batch > 1:
        obs["image_masks"][-1][1] = False
        obs["lang_masks"][1, 12:] = False
    if cfg.tactile.enabled and views != "none":
        v, s = len(cfg.tactile_views), cfg.tactile.encoder.image_size
        obs["tactile"] = (torch.rand(batch, v, 3, s, s, generator=g) - 0.5) * 2
        if views == "mixed":
            masks = torch.ones(batch, v, dtype=torch.bool)
            masks[0, 1] = False
            zero = torch.zeros(batch, v, dtype=torch.bool)
            zero[-1, v - 1] = True
            obs["tactile_masks"], obs["tactile_zero"] = masks, zero
    return obs


def with_probe_rows(obs: dict, cfg) -> dict:
    """Every observation twice (row 2k: as given, row 2k + 1: its touch-removed twin), as
    Policy.infer builds a probe batch: the twin shares the prefix and has no tactile view."""
    batch = obs["lang_tokens"].shape[0]
    out = {k: obs[k] for k in INPUTS}
    out["prefix_rows"] = torch.arange(batch).repeat_interleave(2)
    g = torch.Generator().manual_seed(1)
    out["noise"] = torch.randn(2 * batch, cfg.action_horizon, cfg.action_dim, generator=g)
    v, s = len(cfg.tactile_views), cfg.tactile.encoder.image_size
    tactile = torch.zeros(2 * batch, v, 3, s, s)
    masks = torch.zeros(2 * batch, v, dtype=torch.bool)
    if "tactile" in obs:
        tactile[0::2] = obs["tactile"]
        masks[0::2] = obs.get("tactile_masks", torch.ones(batch, v, dtype=torch.bool))
    out["tactile"], out["tactile_masks"] = tactile, masks
    out["return_latent"] = True
    return out


def compare(eager_model, sampler, kwargs: dict) -> float:
    """Max |eager - sampler| over the actions (and z where returned)."""
    ref = eager_model.sample_actions(**kwargs)
    out = sampler.sample_actions(**kwargs)
    if isinstance(ref, tuple):
        assert out[0].shape == ref[0].shape
        diffs = [(ref[0] - out[0]).abs().max().item()]
        if ref[1] is not None:
            diffs.append((ref[1] - out[1]).abs().max().item())
        return max(diffs)
    assert out.shape == ref.shape
    return (ref - out).abs().max().item()


@pytest.fixture(scope="module")
def tiny() -> n0.N0VTLA:
    return n0.load("tiny", seed=0).eval()


@pytest.fixture(scope="module")
def tiny_off(tiny) -> n0.N0VTLA:
    """tiny without the tactile pathway (a pi0.5): same backbone weights."""
    off = n0.N0VTLA(apply_overrides(tiny.config, {"tactile": {"enabled": False}})).eval()
    off.load_state_dict({k: v for k, v in tiny.state_dict().items() if k in off.state_dict()})
    return off


# ------------------------------------------------------------------ buckets, modes, flags
def test_buckets_cover_every_batch_up_to_max():
    assert buckets_for(1) == (1,)
    assert buckets_for(8) == (1, 2, 4, 8)
    assert buckets_for(6) == (1, 2, 4, 6)
    for bad in (0, -1, True, 2.0):
        with pytest.raises(ValueError, match="max_rows: expected a positive integer"):
            buckets_for(bad)


def test_torch_modes_per_device():
    assert torch_mode("default", "cuda") == "reduce-overhead"  # CUDA graphs
    assert torch_mode("max-autotune", "cuda:1") == "max-autotune"
    assert torch_mode("default", "cpu") == "default"
    assert torch_mode("max-autotune", "cpu") == "max-autotune-no-cudagraphs"
    with pytest.raises(ValueError, match=r"compile: expected one of \['default', 'max-autotune'\]"):
        torch_mode("off", "cpu")


def test_flow_times_are_the_eager_loops():
    for steps in (1, 3, 10):
        times = [t.item() for t in flow_times(steps)]
        assert len(times) == steps and times[0] == 1.0
        # accumulated in fp32 exactly as N0VTLA.denoise does
        t = torch.tensor(1.0)
        for expected in times:
            assert t.item() == expected
            t = t + torch.tensor(-1.0 / steps)


def test_compile_field_is_validated():
    from server.cli import build_parser
    from server.config import ServerConfig

    assert ServerConfig().compile == "off"
    assert ServerConfig(compile="max-autotune").compile == "max-autotune"
    with pytest.raises(ValueError, match=r"compile: expected one of \['off', 'default', 'max-autotune'\], "
                                         r"got 'fast'"):
        ServerConfig(compile="fast")
    assert build_parser().parse_args(["--compile", "default"]).compile == "default"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--compile", "fast"])


def test_bad_buckets_and_modes_are_refused(tiny):
    with pytest.raises(ValueError, match="buckets: expected positive integers"):
        CompiledSampler(tiny, None, buckets=(0, 2))
    with pytest.raises(ValueError, match="compile: expected one of"):
        CompiledSampler(tiny, "fast")


# ------------------------------------------------------------------ static shapes, not compiled
@pytest.mark.parametrize("views", ["all", "mixed", "none"])
@pytest.mark.parametrize("batch", [1, 2, 3, 4])
def test_static_graphs_equal_the_eager_sampler(tiny, batch, views):
    """The static-shape path (every camera row and view encoded, masks instead of branches, the
    batch padded to its bucket) computes what the eager sampler does."""
    sampler = CompiledSampler(tiny, None, buckets=(1, 2, 4))
    assert compare(tiny, sampler, observation(tiny.config, batch, views=views)) <= TOL
    probe = with_probe_rows(observation(tiny.config, min(batch, 2), views=views), tiny.config)
    assert compare(tiny, sampler, probe) <= TOL


def test_static_graphs_without_the_tactile_pathway(tiny_off):
    sampler = CompiledSampler(tiny_off, None, buckets=(1, 4))
    for batch in (1, 3):
        assert compare(tiny_off, sampler, observation(tiny_off.config, batch)) <= TOL


def test_inputs_are_checked_as_the_eager_sampler_checks_them(tiny, tiny_off):
    sampler = CompiledSampler(tiny, None, buckets=(1, 2))
    obs = observation(tiny.config, 2)
    with pytest.raises(ValueError, match=r"noise: expected \(2, 50, 32\) float"):
        sampler.sample_actions(**{**obs, "noise": torch.zeros(2, 50, 31)})
    with pytest.raises(ValueError, match="lang_tokens: expected ids in"):
        sampler.sample_actions(**{**obs, "lang_tokens": obs["lang_tokens"] + tiny.config.vocab_size})
    with pytest.raises(ValueError, match=r"prefix_rows: expected \(B,\) int64 indices in \[0, 2\)"):
        sampler.sample_actions(**{k: obs[k] for k in INPUTS}, prefix_rows=torch.tensor([0, 2]))
    with pytest.raises(ValueError, match="this model has no tactile pathway"):
        CompiledSampler(tiny_off, None, buckets=(2,)).sample_actions(**obs)


def test_a_batch_wider_than_every_bucket_runs_eagerly(tiny):
    sampler = CompiledSampler(tiny, None, buckets=(1, 2))
    obs = observation(tiny.config, 3)
    assert torch.equal(sampler.sample_actions(**obs), tiny.sample_actions(**obs))
    assert sampler.describe()["eager_batches"] == 1


# ------------------------------------------------------------------ compiled (inductor on this CPU)
# Each bucket costs a compile (about a minute cold here), so the tests use two buckets, and pad
# into bucket 2 where a padded row is what they check; the bucket logic itself is covered above
# without compiling (buckets_for, the static graphs run eagerly for batches 1 to 4).
@pytest.fixture(scope="module")
def compiled_tiny(tiny) -> CompiledSampler:
    sampler = CompiledSampler(tiny, "default", buckets=(1, 2))
    seconds = sampler.warm_up()
    assert sorted(seconds) == [1, 2]
    return sampler


@pytest.mark.slow
@pytest.mark.parametrize("views", ["all", "mixed", "none"])
@pytest.mark.parametrize("batch", [1, 2])
def test_compiled_equals_eager_in_every_bucket(tiny, compiled_tiny, batch, views):
    assert compare(tiny, compiled_tiny, observation(tiny.config, batch, seed=batch, views=views)) <= TOL


@pytest.mark.slow
def test_compiled_probe_rows_equal_eager(tiny, compiled_tiny):
    """A probe's twin row reuses its observation's prefix (two rows: bucket 2)."""
    probe = with_probe_rows(observation(tiny.config, 1, views="mixed"), tiny.config)
    assert compare(tiny, compiled_tiny, probe) <= TOL


@pytest.mark.slow
def test_a_padded_batch_returns_the_rows_it_would_alone(tiny, compiled_tiny):
    """One observation padded into bucket 2 (a sampler with that bucket only) returns the row it
    returns alone in bucket 1, and two observations in bucket 2 each return their own row."""
    padded = CompiledSampler(tiny, "default", buckets=(2,))  # the bucket-2 graphs again: cached
    padded.warm_up()
    obs = observation(tiny.config, 2, seed=7)
    together = compiled_tiny.sample_actions(**obs)
    for r in range(2):
        alone = {k: [x[r:r + 1] for x in v] if isinstance(v, list) else v[r:r + 1] for k, v in obs.items()}
        in_bucket_1 = compiled_tiny.sample_actions(**alone)
        assert (padded.sample_actions(**alone) - in_bucket_1).abs().max().item() <= TOL
        assert (in_bucket_1[0] - together[r]).abs().max().item() <= TOL


@pytest.mark.slow
def test_compiled_steps_take_the_flow_time_as_an_input(tiny, compiled_tiny):
    """Another step count needs no new graph (t and dt are inputs): after warm-up a call that would
    compile again raises, so this passing means it reused the bucket's graphs."""
    obs = observation(tiny.config, 2)
    assert compare(tiny, compiled_tiny, {**obs, "num_steps": 4}) <= TOL
    assert sorted(compiled_tiny.describe()["warmup_s"]) == ["1", "2"]


@pytest.mark.slow
def test_compiled_without_the_tactile_pathway(tiny_off):
    sampler = CompiledSampler(tiny_off, "default", buckets=(2,))  # batch 1 padded, batch 2 exact
    sampler.warm_up()
    for batch in (1, 2):
        assert compare(tiny_off, sampler, observation(tiny_off.config, batch, seed=3)) <= TOL


@pytest.mark.slow
@pytest.mark.skipif(not (GRASP_CHECKPOINT / "model.safetensors").is_file(), reason="no bundled checkpoint")
def test_compiled_grasp_tiny_equals_eager():
    m = n0.load(str(GRASP_CHECKPOINT)).eval()
    sampler = CompiledSampler(m, "default", buckets=(2,))  # batch 1 padded, batch 2 and a probe exact
    sampler.warm_up()
    for batch in (1, 2):
        for views in ("all", "mixed", "none"):
            assert compare(m, sampler, observation(m.config, batch, seed=batch, views=views)) <= TOL
    probe = with_probe_rows(observation(m.config, 1, views="all"), m.config)
    assert compare(m, sampler, probe) <= TOL


@pytest.mark.slow
def test_n0_serve_core_serves_compiled_and_says_so():
    """A real server core (in this process, real sockets) over a policy compiled for --max-batch 2:
    `info` reports it, predicts are answered, and the policy's rows equal the eager policy's."""
    import zmq

    from client.codec import packb, unpackb
    from server.config import ServerConfig
    from server.policy import Policy
    from server.transport import Server

    eager = Policy.load("tiny", device="cpu")
    policy = Policy.load("tiny", device="cpu")
    assert policy.describe()["compiled"] is False and policy.describe()["compile"] == {"mode": "off"}
    seconds = policy.compile("default", max_batch=2)
    assert sorted(seconds) == [1, 2]

    server = Server(policy, ServerConfig(bind="tcp://127.0.0.1:0", batch_wait_ms=0.0, log_interval_s=3600,
                                         max_batch=2, compile="default"))
    thread = threading.Thread(target=server.serve, daemon=True)
    thread.start()
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(server.address)
    try:
        def ask(message):
            sock.send(packb(message))
            assert sock.poll(120_000), f"no reply to {message['cmd']}"
            return unpackb(sock.recv())

        info = ask({"cmd": "info"})
        assert info["compiled"] is True
        assert info["compile"]["mode"] == "default" and info["compile"]["buckets"] == [1, 2]
        rng = np.random.default_rng(0)
        images = {cam: rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for cam in policy.config.cameras}
        for k in range(3):
            reply = ask({"cmd": "predict", "session": f"s{k}", "images": images, "state": [0.1] * 10,
                         "prompt": "pick up the cube"})
            assert reply.get("code") is None, reply
            assert np.asarray(reply["actions"]).shape == (policy.config.action_horizon,
                                                          policy.config.action_dim)
    finally:
        sock.close()
        server.stop()
        thread.join(60)

    # The same rows through both policies' infer: a batch of two (bucket 2) and one of one, with a
    # contact view, a view at its baseline and an absent one.
    from server.policy import Frames
    from server.sessions import TactileDifferences

    cams, views = policy.config.cameras, policy.spec.tactile_views
    frames = Frames([policy.pre.camera(images[cam], field=cam) for cam in cams], {})
    robot, tokens, mask = policy.tokens("pick up the cube", np.full(10, 0.1, np.float32), None)
    size = policy.config.tactile.encoder.image_size
    diffs = TactileDifferences(views=views[:3], zero=frozenset(views[1:2]), captured=[],
                               diffs={v: rng.uniform(-1, 1, (3, size, size)).astype(np.float32)
                                      for v in (views[0], views[2])})
    noise = rng.standard_normal((2, policy.config.action_horizon, policy.config.action_dim), np.float32)
    plain = [policy.inputs(frames, tokens, mask, diffs, noise[i], robot, "p", None) for i in range(2)]
    probed = policy.inputs(frames, tokens, mask, diffs, noise[0], robot, "p", "zero_contact")
    for rows in (plain[:1], plain, [probed]):
        for a, b in zip(policy.infer(rows), eager.infer(rows), strict=True):
            assert np.abs(a.actions - b.actions).max() <= 1e-4 * max(1.0, np.abs(b.actions).max())
            if b.probe is not None:
                assert abs(a.probe["latent_divergence"] - b.probe["latent_divergence"]) <= 1e-5


@pytest.mark.slow
def test_n0_serve_compile_flag_compiles_before_serving():
    """`n0-serve --compile default` as a real process: each bucket's warm-up is logged with its time
    before the server answers, `info` says it is compiled, and a predict is served."""
    from client.local_server import call, start_server

    server = start_server("--preset", "tiny", "--compile", "default", "--max-batch", "1", "--batch-wait-ms",
                          "0", timeout_s=1800.0)
    try:
        info = call(server.address, {"cmd": "info"}, timeout_s=60.0)
        assert info["compiled"] is True and info["compile"]["buckets"] == [1]
        assert "compiled bucket 1 (default) in " in server.log()
        image = np.zeros((48, 64, 3), np.uint8)
        reply = call(server.address, {"cmd": "predict", "session": "a", "images": {"base_0_rgb": image},
                                      "state": [0.0] * 10}, timeout_s=120.0)
        assert reply.get("code") is None, reply
        assert np.asarray(reply["actions"]).shape == (50, 32)
    finally:
        assert server.stop() == 0
