"""Full-chunk execution: one chunk step per control tick, the next request only after the last step.

The N0-VTLA deployment contract: the controller executes every one of the H steps of a returned
chunk before it requests the next one. Re-planning after a prefix of the chunk discards its tail,
which is where the gripper-closing commands sit, and leaves the arm at the target with the
gripper open. `ChunkExecutor` enforces the contract: it refuses a new chunk while steps of the
current one are still pending, and it refuses to hand out a step when there is none.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Generic, TypeVar

StepT = TypeVar("StepT")


class ChunkContractError(RuntimeError):
    """The full-chunk execution contract was broken (early re-query, or no step to execute)."""


class EarlyRequeryError(ChunkContractError):
    """A new chunk was requested or loaded before every step of the current chunk was executed."""


class ChunkExhaustedError(ChunkContractError):
    """A step was asked for while no chunk is loaded or every step has been handed out."""


class ChunkExecutor(Generic[StepT]):
    """Hands out the steps of one chunk at a time, one step per control tick.

    `load(steps)` accepts a chunk only when the previous one has been fully executed;
    `next_step()` hands out the next step and counts a tick. `abort()` drops the current chunk
    on purpose (emergency stop, end of episode, safety stop): it is the only way to discard
    steps, and it is counted.
    """

    def __init__(self, horizon: int | None = None) -> None:
        if horizon is not None and (not isinstance(horizon, int) or horizon <= 0):
            raise ValueError(f"horizon: expected a positive int or None, got {horizon!r}")
        self._horizon = horizon
        self._steps: Sequence[StepT] = ()
        self._cursor = 0
        self._tick = 0
        self._chunks_loaded = 0
        self._chunks_completed = 0
        self._chunks_aborted = 0

    @property
    def horizon(self) -> int | None:
        """Steps every chunk must have (None: any positive length)."""
        return self._horizon

    @property
    def tick(self) -> int:
        """Control ticks executed so far (steps handed out over all chunks)."""
        return self._tick

    @property
    def step_index(self) -> int:
        """Index in the current chunk of the next step to hand out."""
        return self._cursor

    @property
    def remaining(self) -> int:
        """Steps of the current chunk not yet handed out (0 when none is loaded)."""
        return len(self._steps) - self._cursor

    @property
    def chunk_index(self) -> int:
        """Index of the current (or last) chunk; -1 before the first load."""
        return self._chunks_loaded - 1

    @property
    def chunks_loaded(self) -> int:
        return self._chunks_loaded

    @property
    def chunks_completed(self) -> int:
        return self._chunks_completed

    @property
    def chunks_aborted(self) -> int:
        return self._chunks_aborted

    @property
    def needs_chunk(self) -> bool:
        """True when every step of the current chunk has been executed (or none was loaded)."""
        return self.remaining == 0

    def check_request_allowed(self) -> None:
        """Raise `EarlyRequeryError` unless a new chunk may be requested now."""
        if self.remaining:
            raise EarlyRequeryError(
                f"chunk {self.chunk_index} has {self.remaining} of {len(self._steps)} steps left "
                f"(next step {self._cursor}): the full-chunk contract requires executing every step "
                "before requesting the next chunk (call abort() to drop it on purpose)"
            )

    def load(self, steps: Sequence[StepT]) -> None:
        """Start executing a new chunk; refused while the current one has pending steps."""
        self.check_request_allowed()
        n = len(steps)
        if n == 0:
            raise ValueError("steps: expected a non-empty chunk, got 0 steps")
        if self._horizon is not None and n != self._horizon:
            raise ValueError(f"steps: expected a chunk of {self._horizon} steps, got {n}")
        self._steps = steps
        self._cursor = 0
        self._chunks_loaded += 1

    def next_step(self) -> StepT:
        """Hand out the next step of the current chunk (one control tick)."""
        if not self.remaining:
            what = "no chunk has been loaded" if self._chunks_loaded == 0 else (
                f"all {len(self._steps)} steps of chunk {self.chunk_index} were executed")
            raise ChunkExhaustedError(f"no step to execute: {what}; load the next chunk first")
        step = self._steps[self._cursor]
        self._cursor += 1
        self._tick += 1
        if self._cursor == len(self._steps):
            self._chunks_completed += 1
        return step

    def abort(self) -> int:
        """Drop the current chunk's pending steps on purpose; returns how many were dropped."""
        dropped = self.remaining
        if dropped:
            self._chunks_aborted += 1
        self._steps = ()
        self._cursor = 0
        return dropped
