"""The compiled sampler: `N0VTLA.sample_actions` with static shapes, under `torch.compile`.

    batch of B observations, n rows ── pad to buckets (b_obs >= B, b_rows >= n) ──┐
    prefix graph (b_obs):  SigLIP over every camera row, llm over the prefix ─ pad, hidden, K/V
    [probe twins: rows gather their observation's prefix, outside the graphs]
    latent graph (b_rows): every tactile view encoded, predictor ─ z, z_proj(z)
    step graph (b_rows) x num_steps: expert against the K/V, x += dt * v ── first n rows back

Shapes depend only on the bucket, never on which cameras or views are present (masks select, no
branch reads a tensor), so each bucket compiles once, at warm-up, with `fullgraph=True` (a graph
break is an error, not a silent fallback) and `dynamic=False`. Padded rows repeat row 0: a real
observation, so no row is ever fully masked, and rows never attend to each other.

The noise is the caller's (or drawn before any graph runs) and the flow times are accumulated
in fp32 exactly as `N0VTLA.denoise` does, so compiled and eager runs see the same inputs.

On CUDA, `--compile default` is torch's `reduce-overhead` (inductor kernels replayed as CUDA
graphs) and `max-autotune` adds GEMM autotuning; on a CPU both are inductor C++ kernels.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable, Sequence
from typing import Any

import torch
from torch import Tensor

from model.config import COMPILE_MODES
from model.gemma import KVCache
from model.n0vtla import N0VTLA, Prefix

log = logging.getLogger(__name__)

# --compile -> torch.compile mode, per device type
TORCH_MODES = {
    "cuda": {"default": "reduce-overhead", "max-autotune": "max-autotune"},
    "cpu": {"default": "default", "max-autotune": "max-autotune-no-cudagraphs"},
}


def buckets_for(max_rows: int) -> tuple[int, ...]:
    """Batch buckets up to `max_rows`: the powers of two below it, then `max_rows` (8: 1, 2, 4, 8)."""
    if not isinstance(max_rows, int) or isinstance(max_rows, bool) or max_rows < 1:
        raise ValueError(f"max_rows: expected a positive integer, got {max_rows!r}")
    out = []
    size = 1
    while size < max_rows:
        out.append(size)
        size *= 2
    return (*out, max_rows)


def torch_mode(mode: str, device: torch.device | str) -> str:
    """The `torch.compile` mode of a `--compile` value on `device`."""
    if mode not in COMPILE_MODES or mode == "off":
        raise ValueError(f"compile: expected one of {list(COMPILE_MODES[1:])}, got {mode!r}")
    kind = torch.device(device).type
    return TORCH_MODES.get(kind, TORCH_MODES["cpu"])[mode]


def flow_times(num_steps: int) -> list[Tensor]:
    """The t of every Euler step, accumulated in fp32 as `N0VTLA.denoise` does (CPU scalars)."""
    if not isinstance(num_steps, int) or isinstance(num_steps, bool) or num_steps < 1:
        raise ValueError(f"num_steps: expected a positive integer, got {num_steps!r}")
    dt = torch.tensor(-1.0 / num_steps, dtype=torch.float32)
    t = torch.tensor(1.0, dtype=torch.float32)
    times = []
    while t >= -dt / 2:
        times.append(t)
        t = t + dt
    return times


# ---------------------------------------------------------------- the three graphs
def prefix_graph(model: N0VTLA, images: list[Tensor], image_masks: list[Tensor], lang_tokens: Tensor,
                 lang_masks: Tensor) -> tuple[Tensor, Tensor, KVCache]:
    """-> prefix pad (B, P), final-norm hidden (B, P, D), per-layer K/V."""
    embeds, pad = model.embed_prefix_static(images, image_masks, lang_tokens, lang_masks)
    allowed, positions = model.attention_layout(pad)
    hidden, kv = model.llm(embeds, allowed, positions)
    return pad, hidden, kv


def latent_graph(model: N0VTLA, pad: Tensor, hidden: Tensor, tactile: Tensor, present: Tensor,
                 zero: Tensor) -> tuple[Tensor, Tensor]:
    """-> z (B, n_latent, D_llm) and the expert-width z tokens."""
    g, g_mask = model.encode_tactile_static(tactile, present, zero)
    z = model.tactile_predictor(g, g_mask, hidden, pad)
    return z, model.latent_tokens(z)


def step_graph(model: N0VTLA, pad: Tensor, kv: KVCache, z_tokens: Tensor | None, x_t: Tensor, t: Tensor,
               dt: Tensor) -> Tensor:
    """One Euler step: x_t + dt * v(x_t, t). t and dt are 0-d fp32 tensors (inputs, not constants)."""
    prefix = Prefix(embeds=pad, pad=pad, hidden=pad, kv=kv)  # the cached step reads pad and kv only
    v = model.denoise_step(prefix, z_tokens, x_t, t.expand(x_t.shape[0]), cached=True)
    return x_t + dt * v


class CompiledSampler:
    """`sample_actions` of one model over fixed batch buckets.

    mode: "default" or "max-autotune" (compiled, see TORCH_MODES), or None: the same static-shape
    graphs run eagerly (what the compiled path computes, without compiling: tests, debugging).
    Call `warm_up()` before serving: it compiles every bucket, and after it a call that would
    compile again raises instead of stalling a predict for minutes.
    """

    def __init__(self, model: N0VTLA, mode: str | None = "default", buckets: Sequence[int] = (1, 2, 4, 8)):
        buckets = tuple(sorted(set(buckets)))
        if not buckets or not all(isinstance(b, int) and not isinstance(b, bool) and b >= 1 for b in buckets):
            raise ValueError(f"buckets: expected positive integers, got {buckets!r}")
        self.model = model
        self.mode = mode
        self.buckets = buckets
        self.device = model.device
        self.torch_mode = None if mode is None else torch_mode(mode, self.device)
        self.cuda_graphs = self.torch_mode in ("reduce-overhead", "max-autotune")
        self.warmup_s: dict[int, float] = {}
        # num_steps -> (t of each step, dt) on the device, made once: a host-to-device copy inside
        # the loop would make the host wait between CUDA graph replays
        self._schedules: dict[int, tuple[list[Tensor], Tensor]] = {}
        self._eager_batches = 0  # batches wider than the largest bucket (run by the eager sampler)

        def prefix(*args: Any) -> Any:
            return prefix_graph(model, *args)

        def latent(*args: Any) -> Any:
            return latent_graph(model, *args)

        def step(*args: Any) -> Any:
            return step_graph(model, *args)

        self._prefix: Callable[..., Any] = prefix
        self._latent: Callable[..., Any] = latent
        self._step: Callable[..., Any] = step
        if mode is not None:
            def compiled(fn: Callable[..., Any]) -> Callable[..., Any]:
                return torch.compile(fn, mode=self.torch_mode, fullgraph=True, dynamic=False)

            self._prefix, self._latent, self._step = compiled(prefix), compiled(latent), compiled(step)

    def bucket(self, rows: int) -> int | None:
        """The smallest bucket holding `rows`, or None when none does."""
        return next((b for b in self.buckets if b >= rows), None)

    def describe(self) -> dict[str, Any]:
        return {"mode": self.mode or "static", "torch_mode": self.torch_mode, "buckets": list(self.buckets),
                "cuda_graphs": self.cuda_graphs,
                "warmup_s": {str(b): round(s, 2) for b, s in self.warmup_s.items()},
                "eager_batches": self._eager_batches}

    # ---------------------------------------------------------------- warm-up
    def warm_up(self, log_fn: Callable[[str], None] | None = None) -> dict[int, float]:
        """Compile and run every bucket (CUDA graphs: three runs, to record them); -> seconds per bucket."""
        cfg = self.model.config
        size = cfg.vision.image_size
        cams = len(cfg.cameras)
        patch = torch.Generator().manual_seed(0)
        # Compiling every bucket of several models exceeds dynamo's default of 8 graphs per function;
        # hitting the limit must fail, not fall back to eager without a word.
        limit = max(64, 4 * len(self.buckets))
        with _dynamo_patch(recompile_limit=limit, fail_on_recompile_limit_hit=True):
            for b in self.buckets:
                images = [torch.rand(b, 3, size, size, generator=patch) * 2 - 1 for _ in range(cams)]
                masks = [torch.ones(b, dtype=torch.bool) for _ in range(cams)]
                tokens = torch.zeros(b, cfg.max_token_len, dtype=torch.int64)
                token_mask = torch.zeros(b, cfg.max_token_len, dtype=torch.bool)
                token_mask[:, :8] = True
                kwargs: dict[str, Any] = {}
                if self.model.tactile_enabled:
                    views, s = len(cfg.tactile_views), cfg.tactile.encoder.image_size
                    kwargs = {"tactile": torch.rand(b, views, 3, s, s, generator=patch) - 0.5,
                              "tactile_masks": torch.ones(b, views, dtype=torch.bool)}
                started = time.perf_counter()
                for _ in range(3 if self.cuda_graphs else 1):
                    self._run(images, masks, tokens, token_mask, noise=None, num_steps=cfg.num_steps,
                              return_latent=False, prefix_rows=None, warm=True, **kwargs)
                if self.device.type == "cuda":
                    torch.cuda.synchronize(self.device)
                self.warmup_s[b] = time.perf_counter() - started
                if log_fn is not None:
                    log_fn(f"compiled bucket {b} ({self.torch_mode or 'static, not compiled'}) in "
                           f"{self.warmup_s[b]:.1f} s")
        return dict(self.warmup_s)

    # ---------------------------------------------------------------- sampling
    def sample_actions(self, images: list[Tensor], image_masks: list[Tensor], lang_tokens: Tensor,
                       lang_masks: Tensor, tactile: Tensor | None = None, tactile_masks: Tensor | None = None,
                       noise: Tensor | None = None, num_steps: int | None = None,
                       tactile_zero: Tensor | None = None, return_latent: bool = False,
                       prefix_rows: Tensor | None = None) -> Tensor | tuple[Tensor, Tensor | None]:
        """As `N0VTLA.sample_actions` (same inputs, same checks, same result up to float rounding)."""
        steps = self.model.config.num_steps if num_steps is None else num_steps
        return self._run(images, image_masks, lang_tokens, lang_masks, tactile=tactile,
                         tactile_masks=tactile_masks, tactile_zero=tactile_zero, noise=noise, num_steps=steps,
                         return_latent=return_latent, prefix_rows=prefix_rows, warm=False)

    @torch.inference_mode()
    def _run(self, images: list[Tensor], image_masks: list[Tensor], lang_tokens: Tensor, lang_masks: Tensor,
             *, noise: Tensor | None, num_steps: int, return_latent: bool, prefix_rows: Tensor | None,
             warm: bool, tactile: Tensor | None = None, tactile_masks: Tensor | None = None,
             tactile_zero: Tensor | None = None) -> Tensor | tuple[Tensor, Tensor | None]:
        m = self.model
        times, dt = self._schedule(num_steps)
        # The checks (and their host syncs) all happen here, before any graph runs.
        images, image_masks, lang_tokens, lang_masks = m._check_prefix_inputs(
            images, image_masks, lang_tokens, lang_masks)
        n_obs = lang_tokens.shape[0]
        if prefix_rows is not None:
            prefix_rows = prefix_rows.to(torch.int64)
            if prefix_rows.ndim != 1 or prefix_rows.numel() < 1 or int(prefix_rows.min()) < 0 \
                    or int(prefix_rows.max()) >= n_obs:
                raise ValueError(f"prefix_rows: expected (B,) int64 indices in [0, {n_obs}), got "
                                 f"{tuple(prefix_rows.shape)} {prefix_rows.tolist()}")
        rows = n_obs if prefix_rows is None else prefix_rows.shape[0]
        if m.tactile_enabled:
            present, zero = m._check_tactile_inputs(rows, tactile, tactile_masks, tactile_zero)
        elif tactile is not None and (tactile_masks is None or bool(tactile_masks.any())):
            raise ValueError("tactile: this model has no tactile pathway (config.tactile.enabled is "
                             "false); send no tactile views")
        noise = m._check_noise(noise, rows)
        b_obs, b_rows = self.bucket(n_obs), self.bucket(rows)
        if b_obs is None or b_rows is None:  # wider than any bucket: the eager sampler, shapes as given
            self._eager_batches += 1
            if self._eager_batches == 1:
                log.warning("a batch of %d rows is wider than the largest compiled bucket %d; running it "
                            "eagerly (raise the buckets to cover it)", rows, self.buckets[-1])
            return m.sample_actions(images, image_masks, lang_tokens, lang_masks, tactile=tactile,
                                    tactile_masks=tactile_masks, noise=noise, num_steps=num_steps,
                                    tactile_zero=tactile_zero, return_latent=return_latent,
                                    prefix_rows=prefix_rows)
        device = self.device
        obs_index = _pad_index(n_obs, b_obs, device)
        row_index = _pad_index(rows, b_rows, device)
        with self._no_recompile(warm):
            if self.cuda_graphs:
                torch.compiler.cudagraph_mark_step_begin()  # one predict = one pass over the recorded graphs
            pad, hidden, kv = self._prefix([x[obs_index] for x in images],
                                           [x[obs_index] for x in image_masks],
                                           lang_tokens[obs_index], lang_masks[obs_index])
            if prefix_rows is not None:  # probe twins: each row takes its observation's prefix
                select = _pad(prefix_rows.to(device), b_rows)
                pad, hidden, kv = pad[select], hidden[select], [(k[select], v[select]) for k, v in kv]
            z = z_tokens = None
            if m.tactile_enabled:
                views, s = len(m.config.tactile_views), m.config.tactile.encoder.image_size
                if tactile is None:  # static shapes: no view carries an image, all-zero stands in
                    tactile = torch.zeros(rows, views, 3, s, s, device=device)
                z, z_tokens = self._latent(pad, hidden, tactile.to(device)[row_index], present[row_index],
                                           zero[row_index])
            x_t = noise[row_index]
            for t in times:
                x_t = self._step(pad, kv, z_tokens, x_t, t, dt)
        # Out of the CUDA graphs' memory pool before the next predict overwrites it.
        actions = x_t[:rows].clone()
        if return_latent:
            return actions, None if z is None else z[:rows].clone()
        return actions

    def _schedule(self, num_steps: int) -> tuple[list[Tensor], Tensor]:
        if num_steps not in self._schedules:
            times = [t.to(self.device) for t in flow_times(num_steps)]  # each its own (aligned) tensor
            dt = torch.tensor(-1.0 / num_steps, dtype=torch.float32, device=self.device)
            self._schedules[num_steps] = (times, dt)
        return self._schedules[num_steps]

    def _no_recompile(self, warm: bool) -> contextlib.AbstractContextManager[Any]:
        """After warm-up a compiled call must find its graph: compiling again would stall a predict."""
        if warm or self.mode is None:
            return contextlib.nullcontext()
        return torch.compiler.set_stance("fail_on_recompile")


def _dynamo_patch(**changes: Any) -> contextlib.AbstractContextManager[Any]:
    import torch._dynamo.config as dynamo_config

    return dynamo_config.patch(**changes)


def _pad_index(n: int, bucket: int, device: torch.device) -> Tensor:
    """Rows 0..n-1, then row 0 repeated up to `bucket`."""
    index = torch.zeros(bucket, dtype=torch.int64, device=device)
    index[:n] = torch.arange(n, device=device)
    return index


def _pad(index: Tensor, bucket: int) -> Tensor:
    out = torch.zeros(bucket, dtype=torch.int64, device=index.device)
    out[:index.shape[0]] = index
    return out
