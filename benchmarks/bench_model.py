"""Model benchmarks (not a test): predict latency breakdown, sampler ratios, peak RSS at load.

    python benchmarks/bench_model.py                     # tiny and mid presets on this machine
    python benchmarks/bench_model.py --presets tiny --repeats 50
    python benchmarks/bench_model.py --load-rss          # full-size n0-vtla bf16 checkpoint: RSS / size
    python benchmarks/bench_model.py --compile           # eager vs torch.compile'd predict, same run
    python benchmarks/bench_model.py --compile max-autotune --batches 1 4

Latency parts of one predict (batch 1, 3 cameras, 4 tactile views with contact, 10 steps):
preprocess (frames -> tensors, prompt -> tokens), prefix (SigLIP + llm, K/V cached), z (tactile
encoder + predictor), denoise (10 expert steps). Figures are medians and p99 over the repeats.
With --compile: only predict, eager `sample_actions` against `model.compiled.CompiledSampler` at
each batch size (one bucket each, compiled first: its warm-up time is printed), and their max |Δ|.
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import model as n0
from model.checkpoint import WEIGHTS_FILE, checkpoint_specs, write_safetensors
from model.compiled import CompiledSampler
from model.config import DeployConfig, apply_overrides, dump_config_json, preset
from model.preprocess import Preprocessor


def stats(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"median {np.median(a):8.2f} ms   p99 {np.percentile(a, 99):8.2f} ms   (n={len(a)})"


def timed(fn, repeats: int, warmup: int = 2) -> tuple[list[float], object]:
    out = None
    for _ in range(warmup):
        out = fn()
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        ms.append((time.perf_counter() - t0) * 1e3)
    return ms, out


def raw_request(cfg, rng: np.random.Generator):
    cams = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) for _ in cfg.cameras]
    tactile = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in cfg.tactile_views]
    baseline = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8) for _ in cfg.tactile_views]
    state = rng.uniform(-1, 1, 20).astype(np.float32)
    return cams, tactile, baseline, state


def preprocess(pre: Preprocessor, cfg, request):
    cams, tactile, baseline, state = request
    images = [torch.from_numpy(pre.camera(c))[None] for c in cams]
    pairs = zip(tactile, baseline, strict=True)
    diffs = [torch.from_numpy(pre.tactile(t) - pre.tactile(b)) for t, b in pairs]
    tokens, mask = pre.tokens("pick up the sponge and place it in the bowl", state, None)
    return dict(images=images, image_masks=[torch.ones(1, dtype=torch.bool) for _ in cams],
                lang_tokens=torch.from_numpy(tokens)[None], lang_masks=torch.from_numpy(mask)[None],
                tactile=torch.stack(diffs)[None])


def bench_preset(name: str, repeats: int) -> None:
    cfg = preset(name)
    m = n0.load(name)
    pre = Preprocessor.from_checkpoint(None, cfg, DeployConfig())
    rng = np.random.default_rng(0)
    request = raw_request(cfg, rng)
    noise = torch.randn(1, cfg.action_horizon, cfg.action_dim, generator=torch.Generator().manual_seed(0))
    print(f"\n== preset {name}: {sum(p.numel() for p in m.parameters()) / 1e6:.1f} M parameters, "
          f"{len(cfg.cameras)} cameras, {len(cfg.tactile_views)} tactile views, "
          f"prefix {len(cfg.cameras) * m.vision.num_tokens} image + {cfg.max_token_len} text tokens, "
          f"H={cfg.action_horizon}, {cfg.num_steps} steps")
    pre_ms, obs = timed(lambda: preprocess(pre, cfg, request), repeats)
    prefix_in = (obs["images"], obs["image_masks"], obs["lang_tokens"], obs["lang_masks"])
    with torch.inference_mode():
        prefix_ms, prefix = timed(lambda: m.encode_prefix(*prefix_in), repeats)
        z_ms, z = timed(lambda: m.predict_latent(prefix, obs["tactile"]), repeats)
        denoise_ms, _ = timed(lambda: m.denoise(prefix, z, noise, cfg.num_steps), repeats)
    total_ms, _ = timed(lambda: m.sample_actions(**obs, noise=noise), repeats)
    print(f"  preprocess  {stats(pre_ms)}")
    print(f"  prefix      {stats(prefix_ms)}")
    print(f"  z           {stats(z_ms)}")
    print(f"  denoise     {stats(denoise_ms)}")
    print(f"  predict     {stats(total_ms)}   (sample_actions: prefix + z + denoise)")

    uncached_ms, _ = timed(lambda: m.sample_actions(**obs, noise=noise, cached=False), max(3, repeats // 4),
                           warmup=1)
    print(f"  uncached    {stats(uncached_ms)}")
    print(f"  uncached / cached sampling: {np.median(uncached_ms) / np.median(total_ms):.2f}x")

    off = n0.N0VTLA(apply_overrides(cfg, {"tactile": {"enabled": False}})).eval()
    off.load_state_dict({k: v for k, v in m.state_dict().items() if k in off.state_dict()})
    off_obs = {k: v for k, v in obs.items() if k != "tactile"}
    off_ms, _ = timed(lambda: off.sample_actions(**off_obs, noise=noise), repeats)
    print(f"  tactile off {stats(off_ms)}")
    print(f"  tactile on / off predict: {np.median(total_ms) / np.median(off_ms):.2f}x")


def batched(obs: dict, noise: torch.Tensor, batch: int) -> dict:
    """One observation repeated `batch` times, each row with its own noise."""
    out = {k: [x.expand(batch, *x.shape[1:]).contiguous() for x in v] if isinstance(v, list)
           else v.expand(batch, *v.shape[1:]).contiguous() for k, v in obs.items()}
    gen = torch.Generator().manual_seed(batch)
    out["noise"] = torch.randn(batch, *noise.shape[1:], generator=gen)
    return out


def bench_compiled(name: str, mode: str, batches: list[int], repeats: int) -> None:
    """Eager against compiled predict, in this process, at each batch size."""
    cfg = preset(name)
    m = n0.load(name)
    pre = Preprocessor.from_checkpoint(None, cfg, DeployConfig())
    obs = preprocess(pre, cfg, raw_request(cfg, np.random.default_rng(0)))
    noise = torch.zeros(1, cfg.action_horizon, cfg.action_dim)
    sampler = CompiledSampler(m, mode, buckets=batches)
    print(f"\n== preset {name}: eager vs --compile {mode} (torch.compile mode {sampler.torch_mode}), "
          f"{sum(p.numel() for p in m.parameters()) / 1e6:.1f} M parameters, 3 cameras, 4 tactile views, "
          f"{cfg.num_steps} steps")
    t0 = time.perf_counter()
    warm = sampler.warm_up()
    print(f"  warm-up (compile) {time.perf_counter() - t0:.1f} s: "
          + ", ".join(f"batch {b} {s:.1f} s" for b, s in warm.items()))
    for b in batches:
        inputs = batched(obs, noise, b)
        eager_ms, ref = timed(lambda inputs=inputs: m.sample_actions(**inputs), repeats)
        compiled_ms, out = timed(lambda inputs=inputs: sampler.sample_actions(**inputs), repeats)
        print(f"  batch {b} eager     {stats(eager_ms)}")
        print(f"  batch {b} compiled  {stats(compiled_ms)}   eager / compiled "
              f"{np.median(eager_ms) / np.median(compiled_ms):.2f}x, max |delta| "
              f"{(ref - out).abs().max().item():.2e}")


# ------------------------------------------------------------------ peak RSS at load
# Each child prints ru_maxrss (KiB) and VmHWM (KiB, its own address space's high-water mark).
PEAKS = """
def peaks():
    import re, resource
    hwm = re.search(r"VmHWM:\\s+(\\d+)", open("/proc/self/status").read()).group(1)
    return f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss} {hwm}"
"""
LOAD_CHILD = PEAKS + """
import sys, time, torch
import model
t0 = time.perf_counter()
m = model.load(sys.argv[1], dtype=torch.bfloat16)
elapsed = time.perf_counter() - t0
print(peaks(), f"{elapsed:.1f}", sum(p.numel() for p in m.parameters()))
"""
BASELINE_CHILD = PEAKS + "import torch, model; print(peaks())"


def write_random_checkpoint(directory: Path, name: str) -> None:
    """A full-size checkpoint of random weights in the serving dtypes, written tensor by tensor."""
    cfg = preset(name)
    specs = checkpoint_specs(cfg, torch.bfloat16)
    gen = torch.Generator().manual_seed(0)

    def tensor(key: str) -> torch.Tensor:
        shape, dtype = specs[key]
        return (torch.randn(shape, generator=gen, dtype=dtype) * 0.02).to(dtype)

    write_safetensors(directory / WEIGHTS_FILE, specs, tensor, metadata={"format": "pt"})
    dump_config_json(directory / "config.json", cfg, DeployConfig())


def bench_load_rss(name: str, keep: Path | None) -> None:
    directory = keep or Path(tempfile.mkdtemp(prefix="n0vtla_rss_"))
    directory.mkdir(parents=True, exist_ok=True)
    weights = directory / WEIGHTS_FILE
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    if not weights.is_file():
        # In a child of its own: a child's ru_maxrss starts at its parent's, so the parent stays small.
        t0 = time.perf_counter()
        subprocess.run([sys.executable, __file__, "--write-checkpoint", str(directory), "--rss-preset", name],
                       env=env, check=True)
        print(f"wrote {weights} in {time.perf_counter() - t0:.0f} s")
    size = weights.stat().st_size
    base = subprocess.run([sys.executable, "-c", BASELINE_CHILD], env=env, check=True,
                          capture_output=True, text=True).stdout.split()
    out = subprocess.run([sys.executable, "-c", LOAD_CHILD, str(directory)], env=env, check=True,
                         capture_output=True, text=True).stdout.split()
    peak, hwm, elapsed, params = int(out[0]) * 1024, int(out[1]) * 1024, float(out[2]), int(out[3])
    base_hwm = int(base[1]) * 1024
    print(f"\n== peak RSS loading preset {name} ({params / 1e9:.2f} B parameters, bf16 backbone)")
    print(f"  file size            {size / 2**30:6.2f} GiB")
    print(f"  peak RSS (ru_maxrss) {peak / 2**30:6.2f} GiB   = {peak / size:.2f}x file size")
    print(f"  peak RSS (VmHWM)     {hwm / 2**30:6.2f} GiB   = {hwm / size:.2f}x file size")
    print(f"  after import alone   {base_hwm / 2**30:6.2f} GiB   "
          f"(VmHWM; peak - that = {(hwm - base_hwm) / size:.2f}x)")
    print(f"  load time            {elapsed:6.1f} s")
    if keep is None:
        weights.unlink()
        (directory / "config.json").unlink()
        directory.rmdir()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--presets", nargs="+", default=["tiny", "mid"])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--compile", nargs="?", const="default", choices=("default", "max-autotune"),
                        help="only eager vs compiled predict (default mode when given without a value)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1], help="batch sizes with --compile")
    parser.add_argument("--load-rss", action="store_true", help="only the peak-RSS-at-load measurement")
    parser.add_argument("--rss-preset", default="n0-vtla")
    parser.add_argument("--keep", type=Path, default=None,
                        help="write/reuse the RSS checkpoint in this folder")
    parser.add_argument("--write-checkpoint", type=Path, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.write_checkpoint is not None:
        write_random_checkpoint(args.write_checkpoint, args.rss_preset)
        print(f"writer peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB")
        return
    cpu = platform.processor() or platform.machine()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {cpu}, {os.cpu_count()} CPUs, "
          f"{time.strftime('%Y-%m-%d')}")
    if args.load_rss:
        bench_load_rss(args.rss_preset, args.keep)
        return
    if min(args.batches) < 1:
        parser.error(f"--batches: expected positive integers, got {args.batches}")
    for name in args.presets:
        if args.compile:
            bench_compiled(name, args.compile, args.batches, args.repeats)
        else:
            bench_preset(name, args.repeats)


if __name__ == "__main__":
    main()
