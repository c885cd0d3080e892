"""`n0-convert SRC OUT`: write any checkpoint `n0-serve` reads (this project's, an openpi
conversion, a LeRobot pi05) in this project's own layout, which loads back identically.

The output holds model.safetensors (the same tensors under openpi's names, in the source's
precision unless `--dtype` says otherwise), config.json (the network and what the source said
or was told about its actions), assets/<robot>/norm_stats.json (openpi's format, also for a
LeRobot source's normalizer statistics) and tokenizer.model (the tokenizer the source is served
with).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from client.cli import HelpFormatter, fail, require_server_extra

PROG = "n0-convert"


def source_dtype(directory: Path) -> str:
    """'bfloat16' when the source's weights are stored in bf16, else 'float32'."""
    from safetensors import safe_open

    with safe_open(str(directory / "model.safetensors"), framework="numpy") as f:
        names = list(f.keys())
        return "bfloat16" if names and f.get_slice(names[0]).get_dtype() == "BF16" else "float32"


def convert(source: str | Path, out: str | Path, *, dtype: str | None = None, tokenizer: str | None = None,
            action_convention: str | None = None, action_space: str | None = None) -> Path:
    """Convert `source` into `out` (which must not hold a checkpoint yet); returns `out`."""
    import torch

    import model as n0
    from kinematics.relative import check_convention
    from model.formats import find_tokenizer
    from model.preprocess import BUNDLED_TINY_TOKENIZER, TINY_VOCAB_SIZE, load_norm_stats

    source, out = Path(source), Path(out)
    if action_convention is not None:
        action_convention = check_convention(action_convention)
    if (out / "model.safetensors").exists():
        raise FileExistsError(f"{out}: a checkpoint is already there; choose a new OUT")
    dtype = dtype or source_dtype(source)
    torch_dtype = {"float32": torch.float32, "bfloat16": torch.bfloat16}[dtype]
    module = n0.load(source, device="cpu", dtype=torch_dtype, action_convention=action_convention,
                     action_space=action_space)
    info = module.checkpoint_info
    stats = info.norm_stats if info.norm_stats is not None else load_norm_stats(source)
    found = find_tokenizer(source, tokenizer)
    if found is None and module.config.vocab_size == TINY_VOCAB_SIZE:
        found = BUNDLED_TINY_TOKENIZER
    if found is None:
        raise FileNotFoundError(f"tokenizer: none found for {source}; pass --tokenizer PATH (the PaliGemma "
                                f"SentencePiece model)")
    n0.save(module, out, tokenizer_path=found, norm_stats=stats)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                     formatter_class=HelpFormatter)
    parser.add_argument("source", help="checkpoint directory (this project's, openpi's or LeRobot's pi05)")
    parser.add_argument("out", help="output directory (this project's layout)")
    parser.add_argument("--dtype", choices=("float32", "bfloat16"), default=None,
                        help="precision of the written weights (default: the source's)")
    parser.add_argument("--tokenizer", metavar="FILE", help="tokenizer to ship with it (default: as n0-serve "
                        "finds it for the source)")
    parser.add_argument("--action-convention", metavar="SPEC",
                        help="what the source does not record: world_delta, body, absolute or "
                             "elementwise:MASK")
    parser.add_argument("--action-space", choices=("ee_pose", "joint"),
                        help="what the source's actions are, where it does not say")
    args = parser.parse_args(argv)
    require_server_extra(PROG)
    if not Path(args.source).is_dir():
        fail(PROG, f"{args.source}: no such directory")
    try:
        out = convert(args.source, args.out, dtype=args.dtype, tokenizer=args.tokenizer,
                      action_convention=args.action_convention, action_space=args.action_space)
    except (ValueError, OSError) as exc:  # CheckpointError is a ValueError
        fail(PROG, str(exc))
    print(f"{args.source} -> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
