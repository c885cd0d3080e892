"""The GPU benchmark (not a test): predict latency of the full-size model, eager and compiled.

    python benchmarks/bench_gpu.py                  # on a CUDA machine: everything below
    python benchmarks/bench_gpu.py --dtypes bfloat16 --batches 1 --serve default   # a part of it
    python benchmarks/bench_gpu.py --device cpu --preset tiny --batches 1 2 --dtypes float32  # a dry run

For each dtype (fp32, then bf16: the same seeded weights, the backbone cast as serving casts it)
and each batch size (1, 4, 8): `sample_actions` eager, then `model.compiled.CompiledSampler`
(--compile default: torch.compile mode reduce-overhead, CUDA graphs) with one bucket per batch
size, compiled first (the warm-up time is printed). Every row: predict p50 / p99 over --repeats
(the device synchronized after each predict), peak GPU memory during the row (the weights, every
compiled bucket's CUDA graph memory pool, and the row's predicts), and the
max |Δ| of the compiled actions against eager ones on the same inputs and noise. Then bf16 against
fp32 eager on the same inputs, and the `n0-serve` round trip (a real server process on this
machine, one client, 3 cameras and 4 tactile views at 224x224, sequential predicts) for each
--serve mode. Inputs: random images, a 20-token prompt padded to the configured length, all four
tactile views with contact, 10 steps.
"""

from __future__ import annotations

import argparse
import gc
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import model as n0
from benchmarks.common import standard_predict, start_server
from model.compiled import CompiledSampler
from model.config import preset
from model.n0vtla import parameter_dtypes

ROOT = Path(__file__).resolve().parent.parent
DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16}


def figures(ms: list[float]) -> str:
    a = np.asarray(ms)
    return f"p50 {np.median(a):8.2f} ms  p99 {np.percentile(a, 99):8.2f} ms"


def inputs(cfg, batch: int, device: torch.device) -> dict:
    g = torch.Generator().manual_seed(batch)
    size, tsize = cfg.vision.image_size, cfg.tactile.encoder.image_size
    tokens = torch.zeros(batch, cfg.max_token_len, dtype=torch.int64)
    tokens[:, :20] = torch.randint(1, cfg.vocab_size, (batch, 20), generator=g)
    mask = torch.zeros(batch, cfg.max_token_len, dtype=torch.bool)
    mask[:, :20] = True
    out = {
        "images": [(torch.rand(batch, 3, size, size, generator=g) * 2 - 1).to(device) for _ in cfg.cameras],
        "image_masks": [torch.ones(batch, dtype=torch.bool, device=device) for _ in cfg.cameras],
        "lang_tokens": tokens, "lang_masks": mask,  # the model range-checks tokens on the CPU
        "noise": torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g).to(device),
    }
    if cfg.tactile.enabled:
        views = len(cfg.tactile_views)
        out["tactile"] = ((torch.rand(batch, views, 3, tsize, tsize, generator=g) - 0.5) * 2).to(device)
    return out


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, device: torch.device, repeats: int, warmup: int = 3) -> tuple[list[float], torch.Tensor]:
    if device.type == "cuda":  # each row's peak: the weights, what is held (graph pools) and this batch
        torch.cuda.reset_peak_memory_stats(device)
    out = None
    for _ in range(warmup):
        out = fn()
    sync(device)
    ms = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        sync(device)
        ms.append((time.perf_counter() - t0) * 1e3)
    return ms, out


def peak_gib(device: torch.device) -> str:
    if device.type != "cuda":
        return "peak n/a (CPU)"
    return f"peak {torch.cuda.max_memory_allocated(device) / 2**30:6.2f} GiB"


def cast_to(m: n0.N0VTLA, dtype: torch.dtype) -> None:
    """The serving cast of an fp32 model: the backbone to `dtype`, norms and the rest kept fp32."""
    for name, target in parameter_dtypes(m, dtype).items():
        param = m.get_parameter(name)
        param.data = param.data.to(target)
    if m.tactile_enabled:
        m.tactile_encoder.clear_cache()


def bench_dtype(m: n0.N0VTLA, dtype_name: str, args, device: torch.device,
                eager_out: dict[tuple[str, int], torch.Tensor]) -> None:
    cfg = m.config
    for b in args.batches:
        x = inputs(cfg, b, device)
        ms, out = timed(lambda x=x: m.sample_actions(**x), device, args.repeats)
        eager_out[(dtype_name, b)] = out.float().cpu()
        print(f"  {dtype_name:8s} eager    batch {b}  {figures(ms)}  {peak_gib(device)}", flush=True)
    for mode in args.modes:
        sampler = CompiledSampler(m, mode, buckets=args.batches)
        t0 = time.perf_counter()
        warm = sampler.warm_up()
        per_bucket = ", ".join(f"batch {k} {s:.1f} s" for k, s in warm.items())
        print(f"  {dtype_name:8s} --compile {mode} ({sampler.torch_mode}): warm-up "
              f"{time.perf_counter() - t0:.1f} s ({per_bucket})", flush=True)
        for b in args.batches:
            x = inputs(cfg, b, device)
            ms, out = timed(lambda x=x, s=sampler: s.sample_actions(**x), device, args.repeats)
            delta = (out.float().cpu() - eager_out[(dtype_name, b)]).abs().max().item()
            print(f"  {dtype_name:8s} {mode:8s} batch {b}  {figures(ms)}  {peak_gib(device)}  "
                  f"max |delta| vs eager {delta:.2e}", flush=True)
        del sampler
        torch._dynamo.reset()  # drop the graphs (and their CUDA graph memory pools) before the next mode
        gc.collect()


def bench_serve(args, mode: str) -> None:
    """The round trip of a real n0-serve on this machine (bf16 on CUDA, as it serves by default)."""
    import zmq

    from client.codec import packb, unpackb

    server = start_server("--preset", args.preset, "--device", args.device, "--compile", mode,
                          "--tokenizer", str(args.tokenizer),
                          "--max-batch", "1", "--batch-wait-ms", "0", "--log-level", "WARNING",
                          timeout_s=args.serve_timeout)
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.setsockopt(zmq.LINGER, 0)
    sock.connect(server.address)

    def ask(message: dict) -> dict:
        sock.send(packb(message))
        if not sock.poll(600_000):
            raise TimeoutError(f"n0-serve did not answer {message['cmd']} within 600 s")
        return unpackb(sock.recv())

    try:
        info = ask({"cmd": "info"})
        round_trip, infer = [], []
        for i in range(5 + args.repeats):
            started = time.perf_counter()
            reply = ask(standard_predict("bench", seed=i))
            if reply.get("code") is not None:
                raise RuntimeError(f"predict failed: {reply}")
            if i >= 5:
                round_trip.append((time.perf_counter() - started) * 1e3)
                infer.append(reply["timing"]["infer_ms"])
        print(f"  n0-serve --compile {mode} ({info['device']}, {info['dtype']}, "
              f"compiled {info['compiled']}): round trip {figures(round_trip)}; infer {figures(infer)}",
              flush=True)
    finally:
        sock.close()
        server.stop()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--preset", default="n0-vtla", help="model preset (seeded random weights)")
    parser.add_argument("--device", default="cuda", help="cuda, cuda:N, or cpu for a dry run")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4, 8])
    parser.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"], choices=sorted(DTYPES))
    parser.add_argument("--modes", nargs="*", default=["default"], choices=("default", "max-autotune"),
                        help="compile modes benchmarked beside eager (none: eager only)")
    parser.add_argument("--serve", nargs="*", default=["off", "default"],
                        choices=("off", "default", "max-autotune"),
                        help="n0-serve --compile values whose round trip is measured (none: skip)")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--tokenizer", type=Path, default=ROOT / "model" / "assets" / "tiny_tokenizer.model",
                        help="n0-serve's tokenizer (default: the bundled tiny one; the prompt is padded to "
                             "the configured length whichever tokenizer cuts it, so the compute is the same)")
    parser.add_argument("--serve-timeout", type=float, default=1800.0,
                        help="seconds n0-serve may take to load and compile before answering")
    args = parser.parse_args()
    if min(args.batches) < 1 or args.repeats < 1:
        parser.error("--batches and --repeats: expected positive integers")
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: CUDA is not available on this machine (use --device cpu for a dry run)")
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "CPU"
    print(f"{name}; torch {torch.__version__}, CUDA {torch.version.cuda}; preset {args.preset}; "
          f"{time.strftime('%Y-%m-%d %H:%M')}", flush=True)

    cfg = preset(args.preset)
    eager_out: dict[tuple[str, int], torch.Tensor] = {}
    order = [d for d in ("float32", "bfloat16") if d in args.dtypes]
    m = None
    for dtype_name in order:
        t0 = time.perf_counter()
        if m is None:
            m = n0.load(args.preset, device=str(device), dtype=DTYPES[dtype_name], seed=0).eval()
        else:  # the fp32 weights, cast: the same model in bf16
            cast_to(m, DTYPES[dtype_name])
        if device.type == "cuda":  # peaks from here on: the weights plus what predicting needs
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(device)
        print(f"\n== {dtype_name}: {sum(p.numel() for p in m.parameters()) / 1e9:.2f} B parameters, "
              f"{len(cfg.cameras)} cameras, {len(cfg.tactile_views) if cfg.tactile.enabled else 0} tactile "
              f"views, {cfg.num_steps} steps (model ready in {time.perf_counter() - t0:.1f} s)", flush=True)
        bench_dtype(m, dtype_name, args, device, eager_out)
    if "float32" in order and "bfloat16" in order:
        print("\n== bf16 against fp32 (eager, same inputs and noise): max |delta| / fp32 RMS")
        for b in args.batches:
            ref, low = eager_out[("float32", b)], eager_out[("bfloat16", b)]
            rms = ref.pow(2).mean().sqrt().item()
            print(f"  batch {b}: {(low - ref).abs().max().item():.3e} / {rms:.3e}")
    del m
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
    if args.serve:
        print("\n== n0-serve round trip (one client, sequential predicts, --max-batch 1)")
        for mode in args.serve:
            bench_serve(args, mode)


if __name__ == "__main__":
    main()
