"""The full-chunk execution contract of `ChunkExecutor`."""

from __future__ import annotations

import pytest

from client.executor import ChunkExecutor, ChunkExhaustedError, EarlyRequeryError

H = 50


def test_hands_out_every_step_in_order_then_permits_the_next_chunk():
    ex: ChunkExecutor[int] = ChunkExecutor(horizon=H)
    assert ex.needs_chunk and ex.chunk_index == -1
    ex.check_request_allowed()  # nothing loaded yet: a request is allowed
    ex.load(list(range(H)))
    handed = []
    for i in range(H):
        assert not ex.needs_chunk
        assert ex.step_index == i and ex.remaining == H - i
        handed.append(ex.next_step())
    assert handed == list(range(H))
    assert ex.needs_chunk and ex.tick == H and ex.chunks_completed == 1
    ex.check_request_allowed()
    ex.load([100 + i for i in range(H)])
    assert ex.next_step() == 100 and ex.tick == H + 1 and ex.chunk_index == 1


@pytest.mark.parametrize("executed", [0, 1, 25, H - 1])
def test_early_requery_is_refused_with_a_clear_message(executed):
    ex: ChunkExecutor[int] = ChunkExecutor(horizon=H)
    ex.load(list(range(H)))
    for _ in range(executed):
        ex.next_step()
    left = H - executed
    with pytest.raises(EarlyRequeryError, match=rf"chunk 0 has {left} of {H} steps left.*full-chunk"):
        ex.check_request_allowed()
    with pytest.raises(EarlyRequeryError):
        ex.load(list(range(H)))
    # The refused load changed nothing: the same chunk continues where it was.
    assert ex.step_index == executed and ex.remaining == left and ex.chunks_loaded == 1
    assert ex.next_step() == executed


def test_no_step_without_a_chunk_and_none_past_the_end():
    ex: ChunkExecutor[str] = ChunkExecutor(horizon=2)
    with pytest.raises(ChunkExhaustedError, match="no chunk has been loaded"):
        ex.next_step()
    ex.load(["a", "b"])
    assert [ex.next_step(), ex.next_step()] == ["a", "b"]
    with pytest.raises(ChunkExhaustedError, match="all 2 steps of chunk 0 were executed"):
        ex.next_step()
    assert ex.tick == 2


def test_wrong_length_and_empty_chunks_are_rejected():
    ex: ChunkExecutor[int] = ChunkExecutor(horizon=H)
    with pytest.raises(ValueError, match=f"expected a chunk of {H} steps, got 10"):
        ex.load(list(range(10)))
    with pytest.raises(ValueError, match="non-empty"):
        ChunkExecutor().load([])
    with pytest.raises(ValueError, match="horizon"):
        ChunkExecutor(horizon=0)
    assert ex.chunks_loaded == 0


def test_abort_is_the_explicit_way_to_drop_a_chunk():
    ex: ChunkExecutor[int] = ChunkExecutor(horizon=H)
    ex.load(list(range(H)))
    for _ in range(10):
        ex.next_step()
    assert ex.abort() == H - 10
    assert ex.needs_chunk and ex.chunks_aborted == 1 and ex.chunks_completed == 0
    ex.load(list(range(H)))  # allowed after the abort
    assert ex.tick == 10 and ex.chunk_index == 1
    assert ChunkExecutor().abort() == 0
