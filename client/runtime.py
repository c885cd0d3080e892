"""One control loop, composed: an environment, an agent that plays whole chunks, subscribers.

    runtime = Runtime(environment, agent, subscribers=[...])
    result = runtime.run_episode()

- An **environment** is what is controlled: `reset()` gives the first observation, `step(action)`
  applies one tick's action and gives the next observation, `done` says the episode is over
  (a real robot, `client.sim.SimRobot`, the grasp task).
- An **agent** turns observations into actions, one per tick, playing every step of a chunk before
  it asks for the next one (the full-chunk contract, enforced by its `executor`):
  `client.robot_client.PlatformClient` for a platform, `ChunkAgent` over any chunk policy.
- **Subscribers** are told about every tick before its action is applied (a recorder, a Rerun
  logger, statistics); they observe and never change what is executed.

The loop ends when the environment is done, after `max_ticks`, or when `until()` says so; a chunk
cut short by that end is dropped on purpose (`ChunkExecutor.abort`, counted in the result).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, Protocol, TypeVar

import numpy as np

from client.executor import ChunkExecutor
from client.inspection import InspectionRecord, Inspector

ObsT = TypeVar("ObsT")
ActT = TypeVar("ActT")


class Environment(Protocol[ObsT, ActT]):
    def reset(self) -> ObsT: ...

    def step(self, action: ActT) -> ObsT: ...

    @property
    def done(self) -> bool: ...


class Agent(Protocol[ObsT, ActT]):
    executor: ChunkExecutor[ActT]

    def reset(self) -> None: ...

    def act(self, observation: ObsT) -> ActT: ...

    @property
    def chunk(self) -> Any: ...  # the chunk being played (what the agent planned it from)


@dataclass(frozen=True)
class Chunk:
    """A chunk a policy planned: the steps to play, one per tick, and what it came from."""

    steps: Sequence[Any]
    result: Any = None  # e.g. the server's `PredictResult`
    source: str = "policy"  # who planned it (e.g. "policy", "expert")


class ChunkPolicy(Protocol[ObsT]):
    def reset(self) -> None: ...

    def plan(self, observation: ObsT) -> Chunk: ...


class ChunkAgent(Generic[ObsT, ActT]):
    """An agent over a chunk policy: asks it for a chunk only when the last one was played to its
    last step, then hands out one step per tick.

    A policy with an `interrupt(observation) -> Chunk | None` method is asked on every other tick
    too: a chunk it returns replaces the rest of the current one, which is dropped on purpose
    (`ChunkExecutor.abort`, counted), as when a person takes over mid-chunk."""

    def __init__(self, policy: ChunkPolicy[ObsT], horizon: int | None = None) -> None:
        self.policy = policy
        self.executor: ChunkExecutor[ActT] = ChunkExecutor(horizon)
        self._chunk: Chunk | None = None

    @property
    def chunk(self) -> Chunk | None:
        return self._chunk

    def reset(self) -> None:
        self.executor.abort()
        self._chunk = None
        self.policy.reset()

    def act(self, observation: ObsT) -> ActT:
        chunk = None
        if self.executor.needs_chunk:
            chunk = self.policy.plan(observation)
        elif hasattr(self.policy, "interrupt"):
            chunk = self.policy.interrupt(observation)
            if chunk is not None:
                self.executor.abort()
        if chunk is not None:
            self.executor.load(chunk.steps)
            self._chunk = chunk
        return self.executor.next_step()


@dataclass(frozen=True)
class Tick(Generic[ObsT, ActT]):
    """One control tick, as subscribers see it (before the action is applied)."""

    index: int  # ticks before this one in the episode
    observation: ObsT  # what the action was chosen from
    action: ActT
    chunk_index: int
    step_index: int  # of this action in its chunk
    chunk: Any  # the agent's chunk (a `Chunk`, a `PlannedChunk`, ...)

    @property
    def new_chunk(self) -> bool:
        return self.step_index == 0


@dataclass(frozen=True)
class EpisodeResult:
    ticks: int
    chunks_loaded: int
    chunks_completed: int
    dropped_steps: int  # steps of the last chunk the end of the episode cut off
    wall_s: float


class Subscriber:
    """Told about an episode as it runs; every method is optional (override what you need)."""

    def on_episode_start(self, observation: Any) -> None:
        pass

    def on_tick(self, tick: Tick) -> None:
        pass

    def on_episode_end(self, result: EpisodeResult) -> None:
        pass

    def on_episode_error(self, error: BaseException) -> None:
        """The episode stopped with `error` (a safety stop, the server gone, Ctrl-C); it propagates."""


class Runtime(Generic[ObsT, ActT]):
    """Steps `environment` with `agent`'s actions and tells `subscribers`.

    period_s: pace the loop at this control period (None: as fast as it goes, e.g. in simulation).
    """

    def __init__(self, environment: Environment[ObsT, ActT], agent: Agent[ObsT, ActT],
                 subscribers: Sequence[Subscriber] = (), *, period_s: float | None = None,
                 clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.environment = environment
        self.agent = agent
        self.subscribers = list(subscribers)
        self.period_s = period_s
        self._clock, self._sleep = clock, sleep

    def run_episode(self, max_ticks: int | None = None,
                    until: Callable[[], bool] | None = None) -> EpisodeResult:
        started = time.perf_counter()
        executor = self.agent.executor
        ticks0, loaded0, completed0 = executor.tick, executor.chunks_loaded, executor.chunks_completed
        try:
            observation = self.environment.reset()
            self.agent.reset()
            for s in self.subscribers:
                s.on_episode_start(observation)
            next_tick = self._clock()
            ticks = 0
            while not self.environment.done and (max_ticks is None or ticks < max_ticks) \
                    and not (until is not None and until()):
                action = self.agent.act(observation)
                tick = Tick(ticks, observation, action, executor.chunk_index, executor.step_index - 1,
                            self.agent.chunk)
                for s in self.subscribers:
                    s.on_tick(tick)
                observation = self.environment.step(action)
                ticks += 1
                if self.period_s is not None:
                    next_tick += self.period_s
                    self._sleep(max(0.0, next_tick - self._clock()))
        except BaseException as exc:
            for s in self.subscribers:
                s.on_episode_error(exc)
            raise
        dropped = executor.abort()  # the episode ended inside a chunk: its tail is dropped on purpose
        result = EpisodeResult(ticks=executor.tick - ticks0, chunks_loaded=executor.chunks_loaded - loaded0,
                               chunks_completed=executor.chunks_completed - completed0, dropped_steps=dropped,
                               wall_s=time.perf_counter() - started)
        for s in self.subscribers:
            s.on_episode_end(result)
        return result


class ChunkLog(Subscriber):
    """Logs to Rerun (through a `client.inspection.Inspector`), robot side, every chunk as it starts
    to play: the cameras sent, the state sent, the chunk returned (drawn absolute under the
    server's convention), the timing and the probe; one Rerun recording per episode (``SESSION``,
    ``SESSION.1``, ...). Tactile differences are the server's to compute and log (`n0-serve
    --rerun`); this logs none.

    Works with a `PlatformClient` agent (chunks are `PlannedChunk`s) and with a `ChunkAgent` over
    a served policy (the chunk's `result` is the server's `PredictResult`; the state is the
    observation's ``"state"``)."""

    def __init__(self, inspector: Inspector, session: str, spec: Any, prompt: str = "") -> None:
        self.inspector, self.session, self.spec = inspector, session, spec  # spec: a client ModelSpec
        self.prompt = prompt

    def on_episode_start(self, observation: Any) -> None:
        self.inspector.close_session(self.session)  # each episode its own recording

    def on_tick(self, tick: Any) -> None:
        if not tick.new_chunk or getattr(tick.chunk, "result", None) is None:
            return
        result, obs = tick.chunk.result, tick.observation
        images = obs.images if hasattr(obs, "images") else obs["images"]
        state = tick.chunk.state if hasattr(tick.chunk, "state") else obs["state"]
        self.inspector.submit(InspectionRecord(
            session=self.session, step=result.step, wall_time=time.time(), cameras=dict(images),
            tactile_diff={}, state=np.asarray(state, dtype=np.float32), actions=result.actions,
            action_convention=self.spec.action_convention, timing=dict(result.timing), prompt=self.prompt,
            probe=result.probe, action_space=self.spec.action_space))

    def on_episode_end(self, result: Any) -> None:
        self.inspector.close_session(self.session)
