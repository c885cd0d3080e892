"""`client.runtime`: one loop over an environment, an agent playing whole chunks, and subscribers."""

from __future__ import annotations

import pytest

from client.executor import ChunkExecutor
from client.runtime import Chunk, ChunkAgent, Runtime, Subscriber, Tick


class Counter:
    """An environment whose observation is the list of actions applied so far; done after `length`."""

    def __init__(self, length: int) -> None:
        self.length, self.applied, self.resets = length, [], 0

    def reset(self) -> list:
        self.applied, self.resets = [], self.resets + 1
        return []

    def step(self, action) -> list:
        self.applied.append(action)
        return list(self.applied)

    @property
    def done(self) -> bool:
        return len(self.applied) >= self.length


class Numbered:
    """A chunk policy: chunk k is (k, 0), (k, 1), ... and records the observation it was planned from."""

    def __init__(self, horizon: int) -> None:
        self.horizon, self.planned_from, self.resets = horizon, [], 0

    def reset(self) -> None:
        self.resets += 1
        self.planned_from = []

    def plan(self, observation) -> Chunk:
        k = len(self.planned_from)
        self.planned_from.append(list(observation))
        return Chunk([(k, i) for i in range(self.horizon)], result=f"reply {k}")


class Log(Subscriber):
    def __init__(self) -> None:
        self.events = []

    def on_episode_start(self, observation) -> None:
        self.events.append(("start", list(observation)))

    def on_tick(self, tick: Tick) -> None:
        self.events.append(("tick", tick.index, tick.action, tick.chunk_index, tick.step_index,
                            tick.new_chunk,
                            tick.chunk.result, len(tick.observation)))

    def on_episode_end(self, result) -> None:
        self.events.append(("end", result))

    def on_episode_error(self, error) -> None:
        self.events.append(("error", type(error).__name__))


def test_whole_chunks_are_played_and_the_cut_tail_is_counted():
    env, policy, log = Counter(length=7), Numbered(horizon=3), Log()
    agent = ChunkAgent(policy, horizon=3)
    result = Runtime(env, agent, [log]).run_episode()
    # Each chunk planned from the observation at its boundary, never before its last step ran.
    assert env.applied == [(0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2), (2, 0)]
    assert [len(o) for o in policy.planned_from] == [0, 3, 6]
    assert (result.ticks, result.chunks_loaded, result.chunks_completed, result.dropped_steps) == (7, 3, 2, 2)
    assert agent.executor.chunks_aborted == 1 and agent.executor.needs_chunk
    # Subscribers see each tick before its action is applied, with the chunk it came from.
    ticks = [e for e in log.events if e[0] == "tick"]
    assert ticks[3] == ("tick", 3, (1, 0), 1, 0, True, "reply 1", 3)
    assert ticks[4] == ("tick", 4, (1, 1), 1, 1, False, "reply 1", 4)
    assert log.events[0] == ("start", []) and log.events[-1] == ("end", result)


def test_a_second_episode_resets_environment_agent_and_policy():
    env, policy = Counter(length=4), Numbered(horizon=2)
    runtime = Runtime(env, ChunkAgent(policy, horizon=2))
    first, second = runtime.run_episode(), runtime.run_episode(max_ticks=3)
    assert (first.ticks, second.ticks) == (4, 3) and second.dropped_steps == 1
    assert env.resets == 2 and policy.resets == 2 and env.applied == [(0, 0), (0, 1), (1, 0)]


def test_until_stops_at_a_chunk_boundary():
    env, policy = Counter(length=100), Numbered(horizon=5)
    agent = ChunkAgent(policy, horizon=5)
    result = Runtime(env, agent).run_episode(until=lambda: agent.executor.chunks_completed >= 2)
    assert result.ticks == 10 and result.dropped_steps == 0


def test_a_chunk_of_the_wrong_length_is_refused_before_any_step():
    class Short(Numbered):
        def plan(self, observation) -> Chunk:
            return Chunk([(0, 0)])

    env = Counter(length=5)
    with pytest.raises(ValueError, match="expected a chunk of 3 steps, got 1"):
        Runtime(env, ChunkAgent(Short(3), horizon=3)).run_episode()
    assert env.applied == []


def test_an_error_reaches_subscribers_and_propagates():
    class Failing(Numbered):
        def plan(self, observation) -> Chunk:
            if observation:
                raise RuntimeError("server gone")
            return super().plan(observation)

    env, log = Counter(length=10), Log()
    with pytest.raises(RuntimeError, match="server gone"):
        Runtime(env, ChunkAgent(Failing(2), horizon=2), [log]).run_episode()
    assert log.events[-1] == ("error", "RuntimeError") and env.applied == [(0, 0), (0, 1)]


def test_pacing_sleeps_to_the_control_period():
    now = [0.0]
    slept = []

    def sleep(seconds: float) -> None:
        slept.append(round(seconds, 6))
        now[0] += seconds

    Runtime(Counter(length=3), ChunkAgent(Numbered(3), 3), period_s=0.1, clock=lambda: now[0],
            sleep=sleep).run_episode()
    assert slept == [0.1, 0.1, 0.1]


def test_the_agent_protocol_is_what_the_executor_enforces():
    agent = ChunkAgent(Numbered(2), horizon=2)
    assert isinstance(agent.executor, ChunkExecutor) and agent.chunk is None


def test_a_policy_can_interrupt_its_chunk_and_the_cut_steps_are_counted():
    class Interrupting(Numbered):
        def interrupt(self, observation):
            if len(observation) == 2 and len(self.planned_from) == 1:  # two steps into the first chunk
                return Chunk([("takeover", i) for i in range(3)], result="corrector")
            return None

    env, log = Counter(length=6), Log()
    agent = ChunkAgent(Interrupting(3), horizon=3)
    result = Runtime(env, agent, [log]).run_episode()
    assert env.applied == [(0, 0), (0, 1), ("takeover", 0), ("takeover", 1), ("takeover", 2), (1, 0)]
    assert agent.executor.chunks_aborted == 2 and result.dropped_steps == 2  # the cut chunk, the last
    ticks = [e for e in log.events if e[0] == "tick"]
    assert ticks[2][5:7] == (True, "corrector")  # a new chunk, from the corrector
