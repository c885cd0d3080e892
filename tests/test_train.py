"""Training: samples, stats, losses, stage parameter sets, Stage-2 masking, the loop, checkpoints."""

from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import model as n0
from episodes.dataset import open_dataset
from episodes.labels import LABELS_PARQUET, write_labels
from kinematics.relative import to_relative
from model.checkpoint import build_model
from model.config import preset
from model.preprocess import Preprocessor, PromptTokenizer, read_norm_stats_file
from tests.synthetic import SyntheticConfig, write_synthetic_dataset, write_v21_dataset
from training.cli import TrainConfig, main, stats_main
from training.data import TrainingData, compute_norm_stats, contact_change_field, dataset_fingerprint
from training.losses import (
    LossSettings,
    TrainStep,
    action_loss,
    flow_matching_loss,
    info_nce,
    latent_of,
    prefix_of,
    recon_l1,
    stage1_loss,
    to_device,
)
from training.train import build_for_stage, is_trainable, retrieval_top1, stage1_retrieval, train

H = 8  # action horizon of the test model
FUTURE = 4  # z* horizon in the tests
ROBOT = "synthetic_arm"


def small_config():
    """The tiny preset at 56 px (16 image tokens, a 4x4 tactile grid) and H = 8: fast on a CPU."""
    cfg = preset("tiny")
    cfg.vision.image_size = 56
    cfg.tactile.encoder.image_size = 56
    cfg.action_horizon = H
    return cfg


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = write_synthetic_dataset(tmp_path_factory.mktemp("train") / "ds", episodes=2, length=32,
                                   baseline_s=0.2)
    ds = open_dataset(root)
    cfg = small_config()
    stats = compute_norm_stats(ds, H)
    base = build_model(cfg, seed=0)
    pre = Preprocessor(cfg, base.deploy, PromptTokenizer.bundled_tiny(), {ROBOT: stats})
    data = TrainingData(ds, pre, ROBOT, future=True, future_offset=FUTURE)
    return SimpleNamespace(root=root, ds=ds, cfg=cfg, stats=stats, pre=pre, data=data)


def batch_of(data, indices):
    return to_device(torch.utils.data.default_collate([data[i] for i in indices]), "cpu")


# ------------------------------------------------------------------------------ data
def test_norm_stats_are_chunk_relative(env, tmp_path):
    rel, states = [], []
    for e in env.ds.episodes:
        ep = env.ds.episode(e)
        for t in range(ep.length):
            stop = min(t + H, ep.length)  # padding steps excluded
            rel.append(to_relative(ep.actions[t:stop], ep.state[t], "world_delta"))
        states.append(ep.state)
    rel, states = np.concatenate(rel), np.concatenate(states)
    a, s = env.stats["actions"], env.stats["state"]
    assert a.dim == s.dim == 10  # single-arm: slot 0 only, the zero rest passes through
    np.testing.assert_allclose(a.q01, np.quantile(rel[:, :10], 0.01, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.q99, np.quantile(rel[:, :10], 0.99, axis=0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.mean, rel[:, :10].mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(s.std, states[:, :10].std(0), rtol=1e-5, atol=1e-6)
    assert abs(a.mean[0]) < 0.05 < abs(s.mean[0])  # relative positions sit near 0, absolute ones do not

    stats_main(["--data", str(env.root), "--out", str(tmp_path), "--horizon", str(H)])
    saved = read_norm_stats_file(tmp_path / "assets" / ROBOT / "norm_stats.json")
    np.testing.assert_allclose(saved["actions"].q99, a.q99, rtol=1e-6)


def test_sample_layout(env):
    data, pre, cfg = env.data, env.pre, env.cfg
    ep = env.ds.episode(0)
    frames = list(ep.frames())
    length = ep.length
    t = 20
    s = data[t]
    assert s["images"].shape == (3, 3, 56, 56) and s["image_masks"].tolist() == [True, True, False]
    np.testing.assert_array_equal(s["images"][0], pre.camera(frames[t]["cameras"]["base_0_rgb"]))
    tokens, mask = pre.tokens(ep.task, ep.state[t], ROBOT)
    np.testing.assert_array_equal(s["tokens"], tokens)
    np.testing.assert_array_equal(s["token_mask"], mask)
    rel = to_relative(ep.actions[t:t + H], ep.state[t], "world_delta")
    np.testing.assert_allclose(s["actions"], env.stats["actions"].normalize(rel), atol=1e-5)
    assert np.all(s["actions"][:, 10:] == 0)  # the unused container dims stay zero targets
    assert not s["action_is_pad"].any()

    view = cfg.tactile_views.index("left_wrist_right")
    tac = lambda i: pre.tactile(frames[i]["tactile"]["left_wrist_right"])  # noqa: E731
    assert s["tactile_mask"].tolist() == [True, True, False, False]
    np.testing.assert_allclose(s["tactile"][view], tac(t) - tac(0), atol=1e-6)
    np.testing.assert_allclose(s["tactile_future"][view], tac(t + FUTURE) - tac(t), atol=1e-6)
    assert s["future_valid"] and np.abs(s["tactile"][view]).max() > 0.05
    # the field: channel-mean |Δ|, averaged over present views, 7x7 blocks (56 px -> 8x8)
    per_view = np.abs(s["tactile_future"][s["tactile_mask"]]).mean(axis=1).mean(axis=0)
    expected = per_view.reshape(8, 7, 8, 7).mean(axis=(1, 3))
    np.testing.assert_allclose(s["recon_target"], expected, atol=1e-6)
    np.testing.assert_allclose(contact_change_field(s["tactile_future"], s["tactile_mask"], 8, "signed"),
                               s["tactile_future"][:2].mean(axis=(0, 1)).reshape(8, 7, 8, 7).mean((1, 3)),
                               atol=1e-6)
    assert np.all(data[0]["tactile"] == 0)  # the baseline frame against itself

    last = data[length - 1]  # episode end: the chunk repeats the last action, the rest is padding
    assert last["action_is_pad"].tolist() == [False] + [True] * (H - 1)
    assert np.all(last["actions"] == last["actions"][0])
    assert not last["future_valid"] and data[length - 1 - FUTURE]["future_valid"]
    np.testing.assert_allclose(last["tactile_future"], 0, atol=0)  # clamped: tac_T-1 − tac_T-1


def test_disk_cache_matches_memory(env, tmp_path):
    disk = TrainingData(env.ds, env.pre, ROBOT, episodes=[1], future=True, future_offset=FUTURE,
                        cache_dir=tmp_path)
    assert len(list(tmp_path.rglob("*.npy"))) == 4  # 2 cameras + 2 tactile views
    mem = TrainingData(env.ds, env.pre, ROBOT, episodes=[1], future=True, future_offset=FUTURE)
    for key, value in disk[5].items():
        np.testing.assert_array_equal(value, mem[5][key])


def test_cache_key_ignores_the_advantage_labels_but_not_the_data(env, tmp_path):
    """Labels change no frame: a dataset labelled afterwards (or a hard-linked copy labelled by
    another progress model) keeps its decoded frames; a changed data file does not."""
    root = Path(shutil.copytree(env.ds.root, tmp_path / "ds"))
    before = dataset_fingerprint(root)
    n = sum(env.ds.episode(e).length for e in env.ds.episodes)
    write_labels(root, {"episode_index": np.zeros(n, np.int64), "frame_index": np.arange(n),
                        "advantage": np.ones(n, bool), "progress": np.zeros(n, np.float32),
                        "local_change": np.zeros(n, np.float32), "stage": np.zeros(n, np.int64)},
                 {"rho": 0.3})
    assert (root / LABELS_PARQUET).is_file() and dataset_fingerprint(root) == before
    linked = tmp_path / "copy" / "ds"
    shutil.copytree(root, linked, copy_function=os.link)
    (linked / LABELS_PARQUET).unlink()
    assert dataset_fingerprint(linked) == before
    data = next(p for p in (root / "data").rglob("*.parquet"))
    os.utime(data, ns=(data.stat().st_atime_ns, data.stat().st_mtime_ns + 10**9))
    assert dataset_fingerprint(root) != before


# ------------------------------------------------------------------------------ losses
def test_cache_decodes_only_the_missing_streams(env, tmp_path):
    cameras_only = TrainingData(env.ds, env.pre, ROBOT, episodes=[0], tactile=False, cache_dir=tmp_path)
    files = {p.name: p.stat().st_mtime_ns for p in tmp_path.rglob("*.npy")}
    assert len(files) == 2 and all("rgb" in name for name in files)
    with_touch = TrainingData(env.ds, env.pre, ROBOT, episodes=[0], cache_dir=tmp_path)
    after = {p.name: p.stat().st_mtime_ns for p in tmp_path.rglob("*.npy")}
    assert len(after) == 4 and all(after[name] == mtime for name, mtime in files.items())  # not rewritten
    np.testing.assert_array_equal(with_touch[3]["images"], cameras_only[3]["images"])
    np.testing.assert_array_equal(with_touch[3]["tactile"], env.data[3]["tactile"])


def test_chunk_weight_repeats_the_frames_that_carry_a_recorded_chunk(env):
    weighted = TrainingData(env.ds, env.pre, ROBOT, chunk_weight=5)
    lengths = [env.ds.episode(e).length for e in env.ds.episodes]
    planned = [(k, t) for k, e in enumerate(env.ds.episodes)
               for t in np.flatnonzero(env.ds.episode(e).column("action.chunk_valid"))]
    assert planned and len(planned) < sum(lengths)  # chunks every 10th frame, not on every frame
    assert len(weighted) == sum(lengths) + 4 * len(planned)
    counts = {}
    for k_t in weighted.index:
        counts[k_t] = counts.get(k_t, 0) + 1
    assert all(counts[p] == 5 for p in planned)
    assert sum(counts.values()) - 5 * len(planned) == sum(lengths) - len(planned)  # the rest once
    k, t = planned[1]
    repeat = weighted[len(weighted) - len(planned) + 1]  # a repeat of the same frame: the same sample
    for key, value in env.data[sum(lengths[:k]) + t].items():
        if key in repeat:
            np.testing.assert_array_equal(repeat[key], value)
    with pytest.raises(ValueError, match="chunk_weight"):
        TrainingData(env.ds, env.pre, ROBOT, chunk_weight=0)


def test_a_target_per_dataset_takes_each_datasets_own(env, tmp_path):
    """--target recorded,executed: the statistics of the union are each dataset's own targets
    together (a demonstration set's labels, a deployment's executed actions)."""
    from training.cli import targets_for

    labelled = open_dataset(write_synthetic_dataset(tmp_path / "labelled", episodes=2, length=24,
                                                    baseline_s=0.2, chunk_horizon=H, chunk_every=3))
    plain = open_dataset(write_synthetic_dataset(tmp_path / "plain", episodes=2, length=24, baseline_s=0.2))
    recorded = compute_norm_stats(labelled, H, target="recorded")["actions"]
    executed = compute_norm_stats(plain, H, target="executed")["actions"]
    both = compute_norm_stats([labelled, plain], H, target="recorded,executed")["actions"]
    n_rec, n_exe = 2 * 8 * H, 2 * sum(min(H, 24 - t) for t in range(24))  # actions each contributes
    expected = (recorded.mean * n_rec + executed.mean * n_exe) / (n_rec + n_exe)
    np.testing.assert_allclose(both.mean, expected, atol=1e-5)
    all_executed = compute_norm_stats([labelled, plain], H, target="executed")["actions"]
    assert not np.allclose(both.mean, all_executed.mean)
    assert targets_for("recorded", 3) == ["recorded"] * 3
    with pytest.raises(ValueError, match=r"2 targets given .* for 3 --data"):
        targets_for("recorded,executed", 3)
    with pytest.raises(ValueError, match="target: expected one of"):
        compute_norm_stats([labelled, plain], H, target="recorded,labels")


def test_chunk_weight_refuses_episodes_recorded_without_their_chunks(env, tmp_path):
    from episodes.dataset import DatasetError

    # A v2.1 dataset as LeRobot writes it: executed actions only, no action.chunk columns.
    root = write_v21_dataset(tmp_path / "v21", episodes=1, config=SyntheticConfig(length=24),
                             camera_codec="h264")
    ds = open_dataset(root)
    assert "action.chunk_valid" not in ds.episode(ds.episodes[0]).columns
    assert len(TrainingData(ds, env.pre, ROBOT)) == 24  # unweighted, it trains as any dataset
    with pytest.raises(DatasetError, match=r"action\.chunk_valid.*chunk_weight > 1"):
        TrainingData(ds, env.pre, ROBOT, chunk_weight=3)


def test_recorded_target_trains_on_the_recorded_chunks(env, tmp_path):
    from episodes.dataset import DatasetError
    from kinematics.relative import to_absolute

    root = write_synthetic_dataset(tmp_path / "labelled", episodes=2, length=24, baseline_s=0.2,
                                   chunk_horizon=H, chunk_every=3)
    ds = open_dataset(root)
    recorded = [(e, t, ds.episode(e).column("action.chunk")[t], ds.episode(e).state[t])
                for e in ds.episodes for t in np.flatnonzero(ds.episode(e).column("action.chunk_valid"))]
    assert len(recorded) == 2 * 8  # frames 0, 3, ... 21 of each episode
    for convention in ("world_delta", "body", "elementwise:9,-1"):
        stats = compute_norm_stats(ds, H, convention, target="recorded")
        targets = np.stack([c if convention == "world_delta" else
                            to_relative(to_absolute(c, s, "world_delta"), s, convention)
                            for _, _, c, s in recorded])
        np.testing.assert_allclose(stats["actions"].mean, targets.reshape(-1, 32)[:, :10].mean(0), atol=1e-6)
        pre = Preprocessor(env.cfg, env.pre.deploy, env.pre.tokenizer, {ROBOT: stats})
        data = TrainingData(ds, pre, ROBOT, convention=convention, target="recorded")
        assert len(data) == len(recorded)  # only the frames that carry a chunk
        for i in (0, 5, len(data) - 1):
            sample = data[i]
            e, t, _, _ = recorded[i]
            assert (int(sample["episode"]), int(sample["frame"])) == (e, t)
            assert not sample["action_is_pad"].any()  # a recorded chunk is whole, even near the end
            np.testing.assert_allclose(stats["actions"].unnormalize(sample["actions"])[:, :10],
                                       targets[i][:, :10], atol=1e-5)
    # The executed target differs there: it is the motion after the frame, not the recorded plan.
    executed = TrainingData(ds, pre, ROBOT, convention="body")
    e, t, _, _ = recorded[5]
    assert not np.allclose(executed[24 * e + t]["actions"], data[5]["actions"])
    with pytest.raises(ValueError, match="chunk_weight > 1"):
        TrainingData(ds, pre, ROBOT, target="recorded", chunk_weight=2)
    with pytest.raises(ValueError, match="target"):
        TrainingData(ds, pre, ROBOT, target="planned")
    # Chunks of another horizon, or of no stated convention, are not a target.
    with pytest.raises(DatasetError, match=r"shape \(32, 10, 32\).*horizon 8"):
        TrainingData(env.ds, env.pre, ROBOT, target="recorded")
    v21 = open_dataset(write_v21_dataset(tmp_path / "v21", episodes=1, config=SyntheticConfig(length=24),
                                         camera_codec="h264"))
    with pytest.raises(DatasetError, match="chunk_convention"):
        compute_norm_stats(v21, H, target="recorded")


def test_info_nce_matches_hand_computation():
    g = torch.Generator().manual_seed(0)
    z, zs = torch.randn(4, 3, 6, generator=g), torch.randn(4, 10, 6, generator=g)

    def hand(rows, temperature):
        hz = [z[i].mean(0) / z[i].mean(0).norm() for i in rows]
        ht = [zs[j].mean(0) / zs[j].mean(0).norm() for j in rows]
        s = [[float(hz[i] @ ht[j]) / temperature for j in range(len(rows))] for i in range(len(rows))]
        total = 0.0
        for i in range(len(rows)):
            total += s[i][i] - math.log(sum(math.exp(s[i][j]) for j in range(len(rows))))
            total += s[i][i] - math.log(sum(math.exp(s[j][i]) for j in range(len(rows))))
        return -total / (2 * len(rows))

    assert float(info_nce(z, zs, temperature=1.0)) == pytest.approx(hand(range(4), 1.0), rel=1e-5)
    assert float(info_nce(z, zs, temperature=0.07)) == pytest.approx(hand(range(4), 0.07), rel=1e-5)
    valid = torch.tensor([True, False, True, True])  # a dropped row is not a negative either
    assert float(info_nce(z, zs, 0.07, valid)) == pytest.approx(hand([0, 2, 3], 0.07), rel=1e-5)
    assert float(info_nce(z, zs, 0.07, torch.tensor([True, False, False, False]))) == 0.0
    # perfect alignment beats the chance level log(B)
    assert float(info_nce(zs, zs, 0.07)) < 0.1 < math.log(4)


def test_flow_matching_and_recon_losses_mask_padding():
    v, noise, actions = torch.randn(2, 3, 4), torch.randn(2, 3, 4), torch.randn(2, 3, 4)
    pad = torch.tensor([[False, False, True], [False, True, True]])
    err = (v - (noise - actions)).square()
    expected = (err[0, :2].sum() + err[1, :1].sum()) / (3 * 4)
    torch.testing.assert_close(flow_matching_loss(v, noise, actions, pad), expected)
    torch.testing.assert_close(flow_matching_loss(v, noise, actions), err.mean())
    pred, target = torch.zeros(3, 8, 8), torch.stack([torch.full((8, 8), x) for x in (1.0, 2.0, 5.0)])
    assert float(recon_l1(pred, target, torch.tensor([True, True, False]))) == pytest.approx(1.5)


# ------------------------------------------------------------------------------ stages
EXPECTED_GROUPS = {
    "1": ("tactile_predictor.", "tactile_encoder.tactile_proj.", "tactile_recon_head."),
    "2": ("z_proj.", "expert.", "action_in_proj.", "action_out_proj.", "time_mlp_in.", "time_mlp_out."),
    "3": ("vision.", "projector.", "llm.", "expert.", "tactile_predictor.", "tactile_encoder.tactile_proj.",
          "z_proj.", "action_in_proj."),
}
EXPECTED_GROUPS["free"] = EXPECTED_GROUPS["3"]


@pytest.mark.parametrize("stage", ["1", "2", "3", "free"])
def test_stage_updates_exactly_its_parameters(env, stage):
    model = build_for_stage(env.cfg, stage, seed=1)
    trainable = {n for n, p in model.named_parameters() if p.requires_grad}
    assert trainable == {n for n, _ in model.named_parameters() if is_trainable(n, stage)}
    assert not any(n.startswith("tactile_encoder.backbone.") for n in trainable)
    assert (model.tactile_recon_head is not None) == (stage == "1")
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-2, weight_decay=0.0)
    step = TrainStep(model, stage, LossSettings())
    batch = batch_of(env.data, [3, 10, 17, 24, 40, 50])
    for _ in range(2):
        loss, _ = step(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    assert changed <= trainable, f"frozen parameters moved: {sorted(changed - trainable)}"
    # null_g only gets a gradient in rows without any tactile view (none here)
    assert trainable - changed <= {"tactile_predictor.null_g"}, sorted(trainable - changed)
    for prefix in EXPECTED_GROUPS[stage]:
        assert any(n.startswith(prefix) for n in changed), prefix


def test_stage2_hides_the_prefix_from_the_suffix(env):
    model = build_for_stage(env.cfg, "2", seed=2).eval()
    batch = batch_of(env.data, [12, 30])
    other = dict(batch)
    other["images"] = torch.rand_like(batch["images"]) * 2 - 1
    other["tokens"] = torch.roll(batch["tokens"], 1, dims=0)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, H, 32, generator=g)
    t = torch.tensor([0.3, 0.8])
    with torch.no_grad():
        prefix, prefix_other = prefix_of(model, batch), prefix_of(model, other)
        z = latent_of(model, prefix, batch)
        hidden = model.action_velocity(prefix, z, x, t, hide_prefix=True)
        hidden_other = model.action_velocity(prefix_other, z, x, t, hide_prefix=True)
        seen = model.action_velocity(prefix, z, x, t)
        seen_other = model.action_velocity(prefix_other, z, x, t)
        served = model.denoise_step(prefix, model.latent_tokens(z), x, t)  # the inference path
    torch.testing.assert_close(hidden, hidden_other, atol=0, rtol=0)
    assert (seen - seen_other).abs().max() > 1e-4
    torch.testing.assert_close(seen, served, atol=1e-6, rtol=1e-6)


def _fixed_eval(model, batch, stage):
    g = torch.Generator().manual_seed(123)
    noise = torch.randn(batch["actions"].shape, generator=g)
    t = torch.rand(batch["actions"].shape[0], generator=g) * 0.999 + 0.001
    with torch.no_grad():
        if stage == "1":
            return float(stage1_loss(model, batch, LossSettings())[0])
        return float(action_loss(model, batch, stage, noise=noise, t=t)[0])


@pytest.mark.parametrize("stage,steps,lr,bs", [("free", 20, 3e-3, 4), ("1", 15, 1e-3, 8)])
def test_loss_decreases(env, stage, steps, lr, bs):
    torch.manual_seed(0)
    model = build_for_stage(env.cfg, stage, seed=3)
    data = env.data
    order = torch.randperm(len(data), generator=torch.Generator().manual_seed(0)).tolist()
    if stage == "1":  # contrastive pools of valid futures
        order = [i for i in order if data[i]["future_valid"]]
    probe = batch_of(data, order[:8])
    start = _fixed_eval(model, probe, stage)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=lr, weight_decay=0.0)
    step = TrainStep(model, stage, LossSettings())
    for i in range(steps):
        batch = batch_of(data, [order[(i * bs + k) % len(order)] for k in range(bs)])
        loss, _ = step(batch)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    end = _fixed_eval(model, probe, stage)
    assert end < 0.7 * start, (start, end)


# ------------------------------------------------------------------------------ loop, CLI, checkpoints
@pytest.mark.slow
def test_cli_stages_chain_and_checkpoint_serves(env, tmp_path):
    init = tmp_path / "init"
    n0.save(build_model(env.cfg, seed=4), init)
    common = ["--data", str(env.root), "--batch-size", "4", "--warmup", "1", "--lr", "1e-3",
              "--future-offset", str(FUTURE), "--log-every", "1"]
    free, s1, s2 = tmp_path / "free", tmp_path / "s1", tmp_path / "s2"
    main([*common, "--out", str(free), "--stage", "free", "--init", str(init), "--steps", "3",
          "--save-every", "2"])
    main([*common, "--out", str(s1), "--stage", "1", "--init", str(free), "--steps", "2", "--holdout", "0.5",
          "--eval-retrieval", "--pool-size", "4"])
    main([*common, "--out", str(s2), "--stage", "2", "--init", str(s1), "--steps", "1"])

    log = [json.loads(line) for line in (free / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3] and all(math.isfinite(r["loss"]) for r in log)
    assert (free / "checkpoints" / "step_000002" / "model.safetensors").is_file()
    retrieval = json.loads((s1 / "retrieval.json").read_text())
    assert retrieval["chance"] == 0.25 and retrieval["held_out"]
    assert json.loads((s1 / "config.json").read_text())["model"]["tactile"]["recon_head"]

    for ckpt in (free, s2):
        config = json.loads((ckpt / "config.json").read_text())
        assert config["action_convention"] == "world_delta" and config["default_robot"] == ROBOT
        assert not config["model"]["tactile"]["recon_head"]
        m = n0.load(ckpt)
        pre = Preprocessor.from_checkpoint(ckpt, m.config, m.deploy)
        assert pre.stats(ROBOT)["actions"].dim == 10
        s = env.data[15]
        tokens, mask = pre.tokens(env.ds.episode(0).task, s["state"], None)
        out = m.sample_actions([torch.from_numpy(s["images"][c])[None] for c in range(3)],
                               [torch.tensor([bool(s["image_masks"][c])]) for c in range(3)],
                               torch.from_numpy(tokens)[None], torch.from_numpy(mask)[None],
                               tactile=torch.from_numpy(s["tactile"])[None],
                               tactile_masks=torch.from_numpy(s["tactile_mask"])[None])
        assert out.shape == (1, H, 32) and torch.isfinite(out).all()
        raw = pre.unnormalize_actions(out[0].numpy(), None)
        assert np.isfinite(raw).all()
    # stage 2 moved only z_proj and the expert relative to stage 1
    a, b = n0.load(s1).state_dict(), n0.load(s2).state_dict()
    moved = {k for k in b if not torch.equal(a[k], b[k])}
    assert moved and all(is_trainable(k, "2") for k in moved)


@pytest.mark.slow
def test_cli_trains_on_several_datasets_together(env, tmp_path, capsys):
    from episodes.dataset import DatasetError

    roots = [write_synthetic_dataset(tmp_path / name, episodes=2, length=24, baseline_s=0.2, seed=seed,
                                     chunk_horizon=H, chunk_every=3) for name, seed in (("a", 0), ("b", 5))]
    init = tmp_path / "init"
    n0.save(build_model(env.cfg, seed=4), init)
    out = tmp_path / "both"
    main(["--data", str(roots[0]), "--data", str(roots[1]), "--out", str(out), "--init", str(init),
          "--steps", "2", "--batch-size", "4", "--warmup", "1", "--target", "recorded", "--log-every", "1"])
    config = json.loads((out / "config.json").read_text())
    assert config["robots"][ROBOT]["dataset"] == "a+b"
    saved = read_norm_stats_file(out / "assets" / ROBOT / "norm_stats.json")
    union = compute_norm_stats(roots, H, target="recorded")
    single = compute_norm_stats(roots[0], H, target="recorded")
    np.testing.assert_allclose(saved["actions"].q99, union["actions"].q99, rtol=1e-6)
    assert not np.allclose(union["actions"].mean, single["actions"].mean)  # both datasets counted
    log = [json.loads(line) for line in (out / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2] and all(math.isfinite(r["loss"]) for r in log)
    with pytest.raises(ValueError, match="one list per dataset"):
        compute_norm_stats(roots, H, episodes=[[0]])
    other = write_synthetic_dataset(tmp_path / "fast", episodes=1, length=24, baseline_s=0.2, fps=15)
    with pytest.raises(DatasetError, match=r"fps 15(\.0)? differs"):
        train(TrainConfig(data=[str(roots[0]), str(other)], out=str(tmp_path / "bad"), init=str(init),
                          steps=1))
    with pytest.raises(SystemExit) as stop:  # the CLI: the same refusal on one line, exit status 2
        main(["--data", str(roots[0]), "--data", str(other), "--out", str(tmp_path / "bad"),
              "--init", str(init), "--steps", "1"])
    assert stop.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("n0-train: error:") and "fps 15" in last


def test_retrieval_top1_logic(env):
    q = torch.eye(6)
    assert retrieval_top1(q, q, pool_size=3) == 1.0
    swapped = q[[1, 0, 2, 3, 4, 5]]
    assert retrieval_top1(q, swapped, pool_size=6) == pytest.approx(4 / 6)
    with pytest.raises(ValueError):
        retrieval_top1(q, q, pool_size=7)
    model = build_for_stage(env.cfg, "1", seed=5)
    result = stage1_retrieval(model, env.data, pool_size=4, batch_size=16)
    n_valid = sum(bool(env.data[i]["future_valid"]) for i in range(len(env.data)))
    assert result["samples"] == n_valid and result["chance"] == 0.25
    for key in ("top1_predictor", "top1_current_encoding"):
        assert 0.0 <= result[key] <= 1.0


def test_a_grafted_pathway_with_a_gate_starts_muted(tmp_path):
    """The reference's z_gate_zero_init: a tactile pathway grafted onto a base checkpoint starts
    with z_gate = 0, so z reaches the expert only as the gate learns to open."""
    cfg = small_config()
    cfg.tactile.enabled = False
    cfg.tactile.z_gate = True
    n0.save(build_model(cfg, seed=2), tmp_path / "base")
    model = build_for_stage(tmp_path / "base", "1", seed=3)
    assert model.tactile_enabled and model.z_gate.item() == 0.0 and model.z_gate.requires_grad is False
    z = torch.randn(2, cfg.tactile.n_latent, cfg.llm.width)
    assert torch.count_nonzero(model.latent_tokens(z)) == 0
    trained = build_for_stage(tmp_path / "base", "3", seed=3)  # Stage 3 trains the gate
    assert trained.z_gate.item() == 0.0 and trained.z_gate.requires_grad


# ------------------------------------------------------------------------------ ALTER
def _label_every_frame(root, positive_every=3):
    """A label sidecar: every third frame positive (progress and stages of no consequence here)."""
    from episodes.labels import write_labels

    ds = open_dataset(root)
    rows = {k: [] for k in ("episode_index", "frame_index", "advantage", "progress", "local_change", "stage")}
    for e in ds.episodes:
        n = ds.episode(e).length
        rows["episode_index"].append(np.full(n, e, np.int64))
        rows["frame_index"].append(np.arange(n, dtype=np.int64))
        rows["advantage"].append(np.arange(n) % positive_every == 0)
        rows["progress"].append(np.linspace(0, 1, n, dtype=np.float32))
        rows["local_change"].append(np.zeros(n, np.float32))
        rows["stage"].append(np.zeros(n, np.int16))
    write_labels(root, {k: np.concatenate(v) for k, v in rows.items()}, {"stages": ["all"], "rho": 0.3})


def test_advantage_tags_follow_the_labels_and_are_left_off_at_the_dropout_rate(env, tmp_path):
    import shutil

    root = tmp_path / "labelled"
    shutil.copytree(env.root, root)
    _label_every_frame(root)
    data = TrainingData(open_dataset(root), env.pre, ROBOT, advantage=True, advantage_dropout=0.3)
    torch.manual_seed(0)
    seen = {"positive": 0, "negative": 0, None: 0}
    for i in range(len(data)):
        for _ in range(10):
            text = env.pre.tokenizer.decode(*_tokens(data[i]))
            tag = next((t for t in ("positive", "negative") if f"Advantage: {t}" in text), None)
            seen[tag] += 1
            _, t = data.index[i]
            if tag is not None:
                assert (tag == "positive") == (t % 3 == 0), (i, text)
    total = sum(seen.values())
    assert seen[None] / total == pytest.approx(0.3, abs=0.03)
    share = np.mean([t % 3 == 0 for _, t in data.index])
    assert seen["positive"] / total == pytest.approx(0.7 * share, abs=0.03)
    with pytest.raises(ValueError, match="advantage_dropout"):
        TrainingData(open_dataset(root), env.pre, ROBOT, advantage=True, advantage_dropout=1.0, decode=False)
    from episodes.dataset import DatasetError

    with pytest.raises(DatasetError, match=r"n0_advantage\.parquet; label the dataset first"):
        TrainingData(env.ds, env.pre, ROBOT, advantage=True, decode=False)


def _tokens(sample):
    return sample["tokens"], sample["token_mask"]


@pytest.mark.slow
def test_an_advantage_trained_checkpoint_is_served_with_the_positive_tag_unless_told_otherwise(env, tmp_path):
    """Real `n0-serve` processes: the tag the checkpoint asks for (positive) by default, or the one
    `--advantage-tag` names, ends every prompt; `info` says which, and the chunks follow it."""
    from episodes.replay import replay
    from server.policy import Policy
    from tests.conftest import call, start_server

    root = tmp_path / "labelled"
    shutil.copytree(env.root, root)
    _label_every_frame(root)
    init, out = tmp_path / "init", tmp_path / "alter"
    n0.save(build_model(env.cfg, seed=4), init)
    main(["--data", str(root), "--out", str(out), "--stage", "3", "--init", str(init), "--steps", "2",
          "--batch-size", "4", "--warmup", "1", "--advantage"])
    assert json.loads((out / "config.json").read_text())["advantage_tag"] is True
    for tag, text in (("checkpoint", ", Advantage: positive, State: "), ("none", "pick up the cup, State: "),
                      ("negative", ", Advantage: negative, State: ")):
        policy = Policy.load(str(out), device="cpu", advantage_tag=tag)
        _, tokens, mask = policy.tokens("pick up the cup", np.zeros(10, np.float32), None)
        assert text in policy.pre.tokenizer.decode(tokens, mask), tag
    errors = {}
    for tag in ("checkpoint", "positive", "none", "negative"):
        with start_server("--checkpoint", str(out), "--advantage-tag", tag) as server:
            info = call(server.address, {"cmd": "info"})
            report = replay(root, server.address, episodes=[0], seed=0, progress=False)
        assert info["advantage_tag"] == {"checkpoint": "positive", "none": None}.get(tag, tag)
        assert report["errors"] == []
        errors[tag] = report["overall"]["pos_err_mm"]["median"]
    assert errors["checkpoint"] == errors["positive"]  # the same prompts, the same noise: the same chunks
    assert len({errors["positive"], errors["none"], errors["negative"]}) == 3, errors
    with pytest.raises(ValueError, match="advantage_tag: expected one of"):
        Policy.load(str(out), device="cpu", advantage_tag="neutral")
