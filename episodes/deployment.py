"""Recording deployment episodes: a `client.runtime` subscriber that writes every tick a
`PlatformClient` plays into a LeRobot v3.0 dataset (`episodes.recorder.EpisodeRecorder`).

    recording = DeploymentRecording("corpus/ur5e", policy)
    runtime = Runtime(robot, policy, [recording])
    runtime.run_episode(max_ticks=900)
    recording.close()

Per frame: the measured state (the container of the measured end-effector poses, or of the joints
for a joint-space checkpoint), the commanded absolute action, every camera and tactile frame as
observed (tactile at the sensor's native resolution, lossless), and on the first frame of each
chunk the chunk as the server returned it (chunk-relative, under the server's convention, which
the dataset's metadata records). The dataset is created on the first episode, with the frame sizes
of its first observation; reopening the same root appends.

An episode ends as ``outcome_of(result)`` says ("success" by default; the operator's or a success
detector's verdict belongs here); an episode stopped by an error (a safety stop, the server gone)
is kept with outcome "aborted" and the error in its notes: failures are data too.

Recording never stops the robot: when the recorder fails (a full disk, a broken encoder, a frame it
refuses), that episode is not recorded (nothing of it is left in the dataset, earlier episodes stay
intact), the failure is logged and listed in ``not_recorded``, and the control loop goes on; the next
episode is recorded afresh.
"""

from __future__ import annotations

import contextlib
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from client.runtime import EpisodeResult, Subscriber, Tick
from episodes.layout import EPISODE_CATEGORIES

log = logging.getLogger(__name__)


class DeploymentRecording(Subscriber):
    """Records the episodes a `PlatformClient` plays under a `client.runtime.Runtime`.

    root: the dataset root (created on the first episode, appended to when it exists).
    policy: the `PlatformClient` the runtime drives (its platform, prompt and the served model's
        description lay out the dataset).
    outcome_of: the outcome of an episode that ended normally ("success", "failure" or "aborted").
    category: the corpus category written in every episode's notes (ALTER: "autonomous" rollouts,
        "hil" where a person corrects, "demonstration" for teleoperation).

    ``episodes`` lists the indices recorded; ``not_recorded`` the reason for each episode the robot
    ran that the dataset did not get (no method raises into the runtime).
    """

    def __init__(self, root: Path | str, policy: Any,
                 outcome_of: Callable[[EpisodeResult], str] = lambda result: "success",
                 category: str = "autonomous") -> None:
        if not policy.prompt:
            raise ValueError("policy.prompt: the PlatformClient needs a prompt; it is each episode's task "
                             "in the dataset")
        if category not in EPISODE_CATEGORIES:
            raise ValueError(f"category: expected one of {EPISODE_CATEGORIES}, got {category!r}")
        self.root = Path(root)
        self.policy = policy
        self.outcome_of = outcome_of
        self.category = category
        self.recorder: Any = None
        self.episodes: list[int] = []  # indices of the episodes recorded through this object
        self.not_recorded: list[str] = []  # why, for each episode the robot ran that was not recorded
        self._recording = False  # the runtime's current episode is being recorded

    def _open(self, observation: Any) -> None:
        from episodes.recorder import EpisodeRecorder

        platform, spec = self.policy.platform, self.policy.spec
        self.recorder = EpisodeRecorder(
            self.root, fps=round(platform.control_hz),
            cameras={c: tuple(np.asarray(observation.images[c]).shape[:2]) for c in platform.cameras},
            tactile={v: tuple(np.asarray(observation.tactile[v]).shape[:2])
                     for v in platform.tactile_views if v in observation.tactile},
            state_dim=32, action_dim=32, robot=platform.robot_schema or platform.name,
            chunk_horizon=spec.action_horizon, chunk_convention=self.policy.action_convention)

    def _not_recorded(self, when: str, error: Exception) -> None:
        """Stop recording the current episode; the robot's episode goes on."""
        self._recording = False
        reason = f"{when}: {type(error).__name__}: {error}"
        self.not_recorded.append(reason)
        log.error("%s: episode not recorded (%s); the control loop goes on", self.root, reason)
        if self.recorder is not None and self.recorder.recording:
            with contextlib.suppress(Exception):  # frees its files; the dataset never saw them
                self.recorder.discard_episode()

    def on_episode_start(self, observation: Any) -> None:
        self._recording = False
        try:
            if self.recorder is None:
                self._open(observation)
            self.recorder.start_episode(self.policy.prompt)
        except Exception as exc:  # a recorder that cannot open now may next episode (space freed)
            self._not_recorded("starting the recording", exc)
            return
        self._recording = True

    def on_tick(self, tick: Tick) -> None:
        if not self._recording:
            return
        obs, command = tick.observation, tick.action
        chunk = tick.chunk.result.actions if tick.new_chunk and tick.chunk.result is not None else None
        try:
            self.recorder.add_frame(state=self.policy.measured_state(obs), action=command.container,
                                    cameras=obs.images, tactile=obs.tactile, chunk=chunk)
        except Exception as exc:
            self._not_recorded(f"recording tick {tick.index}", exc)

    def on_episode_end(self, result: EpisodeResult) -> None:
        if not self._recording:
            return
        notes: dict[str, Any] = {"category": self.category, "ticks": result.ticks}
        try:
            outcome = self.outcome_of(result)
        except Exception as exc:  # the verdict is unknown; the episode is still data
            log.error("%s: outcome_of failed (%s: %s); keeping the episode as aborted", self.root,
                      type(exc).__name__, exc)
            outcome, notes["error"] = "aborted", f"outcome_of: {type(exc).__name__}: {exc}"
        self._end(outcome, json.dumps(notes))

    def on_episode_error(self, error: BaseException) -> None:
        if not self._recording:
            return
        if self.recorder.episode_length == 0:  # stopped before its first frame: nothing to keep
            self._recording = False
            with contextlib.suppress(Exception):
                self.recorder.discard_episode()
            return
        notes = json.dumps({"category": self.category, "error": f"{type(error).__name__}: {error}"})
        self._end("aborted", notes)  # never raises: the runtime re-raises `error` itself

    def _end(self, outcome: str, notes: str) -> None:
        if not self._recording:
            return
        self._recording = False
        try:
            # An EpisodeKeptWarning (a failure after the commit) is logged by the recorder; the episode
            # is in the dataset and counted here.
            self.episodes.append(self.recorder.end_episode(outcome, notes=notes))
        except Exception as exc:
            self._not_recorded("saving the episode", exc)

    def close(self) -> None:
        if self.recorder is not None:
            try:
                self.recorder.close()
            except Exception as exc:
                log.error("%s: closing the recorder failed: %s", self.root, exc)
