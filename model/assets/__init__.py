"""Files shipped with the model package: the tiny SentencePiece tokenizer and the trained default.

`GRASP_CHECKPOINT` is a small N0-VTLA checkpoint trained with the project's own recipe on the
synthetic compliant-grasp task (docs/tasks.md, docs/training.md); `n0-serve` serves it when no
`--checkpoint` or `--preset` is given.
"""

from __future__ import annotations

from pathlib import Path

GRASP_CHECKPOINT = Path(__file__).resolve().parent / "grasp-tiny"
