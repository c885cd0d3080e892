"""ALTER's offline targets: signal-grounded stage annotation of clean demonstrations, the
duration-calibrated progress φ_t, and event pairs from imperfect episodes (numpy only).

    template = TaskTemplate.load("tasks/grasp_stages.json")   # ordered stages, reviewed once
    signals = EpisodeSignals.from_episode(dataset.episode(i))  # EE kinematics, gripper, contact
    stages = annotate(signals, template)                        # [(stage, start, end)] in frames
    weights = stage_weights([stages, ...], template)            # w_k = mean duration share
    phi = progress(stages, weights, length)                     # φ_t per frame
    pairs = event_pairs(signals)                                # drops and HIL corrections

Annotation (the report's pipeline, minus its VLM): transition candidates come from tactile
contact changes (onset, loss), the gripper command (closing, opening) and end-effector kinematics
(motion onset and stop, descent onset, lift onset); candidates of one kind closer than `merge_frames` are
merged, and each template stage ends at the first candidate of the kind it names after the
previous boundary. The report has a VLM name pre-segmented intervals; here the reviewed template's
order names them, which a fixed scripted task allows.

Progress: w_k = d̄_k / Σ_j d̄_j (d̄_k: stage k's mean duration over clean demonstrations) and
φ_t = Σ_{j<k} w_j + w_k u_t, u_t the completed fraction of the current stage.

Events: a drop is contact lost while the gripper is still commanded closed and no release was
planned within `release_window` frames; a HIL correction is a run of `intervention` frames. The
observation just before a drop ranks above the one just after it; the observation near the end
of a correction ranks above the one near its start (y = +1: x_a has the higher progress).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from episodes.check_video import TactileReference

SIGNAL_KINDS = ("motion_onset", "motion_stop", "descent_onset", "gripper_closing", "contact_onset",
                "lift_onset", "contact_loss", "gripper_opening")


@dataclass(frozen=True)
class Stage:
    name: str
    description: str
    ends_at: str | None  # the signal kind that ends it (None: the last stage, to the episode's end)
    # The last stage only: the task is complete this long after the stage starts; progress ends there
    # (φ = 1 on every later frame), so a still hold does not stretch the progress range into a clock.
    complete_after_s: float | None = None


@dataclass(frozen=True)
class TaskTemplate:
    """A task's ordered stages, written once per task and reviewed by a person."""

    task: str
    objective: str
    stages: tuple[Stage, ...]

    @classmethod
    def load(cls, path: str | Path) -> TaskTemplate:
        data = json.loads(Path(path).read_text())
        return cls.from_dict(data, str(path))

    @classmethod
    def from_dict(cls, data: Any, where: str = "template") -> TaskTemplate:
        if not isinstance(data, dict) or not isinstance(data.get("stages"), list) or not data["stages"]:
            raise ValueError(f"{where}: expected {{'task', 'objective', 'stages': [...]}} with at least one "
                             "stage")
        stages = []
        for i, s in enumerate(data["stages"]):
            if not isinstance(s, dict) or not isinstance(s.get("name"), str):
                raise ValueError(f"{where}: stages[{i}]: expected {{'name', 'description', 'ends_at'}}")
            ends_at = s.get("ends_at")
            last = i == len(data["stages"]) - 1
            if last and ends_at is not None:
                raise ValueError(f"{where}: stages[{i}] ({s['name']}): the last stage runs to the end "
                                 "(ends_at: null)")
            if not last and ends_at not in SIGNAL_KINDS:
                raise ValueError(f"{where}: stages[{i}] ({s['name']}): ends_at {ends_at!r}, expected one of "
                                 f"{list(SIGNAL_KINDS)}")
            complete = s.get("complete_after_s")
            if complete is not None and (not last or isinstance(complete, bool)
                                         or not isinstance(complete, (int, float)) or complete <= 0):
                raise ValueError(f"{where}: stages[{i}] ({s['name']}): complete_after_s {complete!r}, "
                                 "expected a positive number of seconds, on the last stage only")
            stages.append(Stage(s["name"], str(s.get("description", "")), ends_at,
                                None if complete is None else float(complete)))
        names = [s.name for s in stages]
        if len(set(names)) != len(names):
            raise ValueError(f"{where}: stage names repeat: {names}")
        return cls(str(data.get("task", "")), str(data.get("objective", "")), tuple(stages))

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]


# ---------------------------------------------------------------------------------------------
# Signals


@dataclass
class EpisodeSignals:
    """Per-frame signals of one episode (T frames)."""

    position: np.ndarray  # (T, 3) end-effector position of slot 0 (metres)
    gripper: np.ndarray  # (T,) commanded gripper (action dim 9; 0 open .. 1 closed)
    contact: np.ndarray  # (T,) bool: the tactile image differs from the episode's first frame
    intervention: np.ndarray  # (T,) bool: a corrector's command
    fps: float
    # Frames where the pads' force reading (touch) passed the object's crush force: events only,
    # never an input of the progress model.
    crushes: tuple[int, ...] = ()

    @property
    def length(self) -> int:
        return int(self.position.shape[0])

    @classmethod
    def from_episode(cls, episode: Any, view: str | None = None) -> EpisodeSignals:
        """Read them from an `episodes.dataset.Episode`: state/action columns and one tactile view
        (default the first), decoded frame by frame; contact = the frame differs from frame 0 by
        n0-check's baseline test (`episodes.check_video.TactileReference`)."""

        for name, column in (("state", episode.state), ("action", episode.actions)):
            if column is None:
                raise ValueError(f"episode {episode.index}: the dataset has no {name} column (the feature "
                                 f"map names none); ALTER's signals need the end-effector {name}")
        state = np.asarray(episode.state, np.float64)
        action = np.asarray(episode.actions, np.float64)
        views = list(episode.dataset.feature_map.tactile)
        view = view or (views[0] if views else None)
        contact = np.zeros(episode.length, bool)
        if view is not None:
            reference = None
            for frame in episode.frames(streams=[view]):
                image = frame["tactile"][view]
                if reference is None:
                    reference = TactileReference(image)
                contact[frame["index"]] = reference.differs(image)
        intervention = np.zeros(episode.length, bool)
        if "intervention" in episode.columns:
            intervention = np.asarray(episode.column("intervention"), bool).reshape(episode.length)
        return cls(state[:, 0:3], action[:, 9], contact, intervention, float(episode.dataset.fps),
                   crush_frames(episode))


def crush_frames(episode: Any) -> tuple[int, ...]:
    """The frame of the episode's crush, from its notes (``crush_tick``: where the pads' force
    reading first passed the crush force, recorded by the task), if it has one in range."""
    meta = episode.dataset.episode_meta(episode.index)
    try:
        notes = json.loads(meta.get("notes") or "{}")
    except json.JSONDecodeError:
        return ()
    tick = notes.get("crush_tick") if isinstance(notes, dict) else None
    if isinstance(tick, int) and not isinstance(tick, bool) and 0 <= tick < episode.length:
        return (tick,)
    return ()


def _smoothed_velocity(position: np.ndarray, fps: float, window: int = 3) -> np.ndarray:
    velocity = np.vstack([np.zeros((1, 3)), np.diff(position, axis=0) * fps])
    kernel = np.ones(window) / window
    return np.stack([np.convolve(velocity[:, i], kernel, mode="same") for i in range(3)], axis=1)


def _onsets(flag: np.ndarray) -> np.ndarray:
    """Frames where `flag` turns on (False -> True)."""
    flag = np.asarray(flag, bool)
    return np.flatnonzero(flag & ~np.concatenate([[False], flag[:-1]]))


def _merge(times: np.ndarray, within: int) -> list[int]:
    """Candidates of one kind closer than `within` frames are one (the first is kept)."""
    out: list[int] = []
    for t in sorted(int(t) for t in times):
        if not out or t - out[-1] >= within:
            out.append(t)
    return out


def transition_candidates(signals: EpisodeSignals, speed: float = 0.02, gripper_rate: float = 0.008,
                          merge_frames: int = 5) -> dict[str, list[int]]:
    """Candidate transition times (frames) per signal kind, merged and deduplicated."""
    v = _smoothed_velocity(signals.position, signals.fps)
    moving = np.linalg.norm(v, axis=1) > speed
    descending = (v[:, 2] < -speed) & (np.abs(v[:, 2]) > np.linalg.norm(v[:, :2], axis=1))
    lifting = (v[:, 2] > speed) & signals.contact
    rate = np.concatenate([[0.0], np.diff(signals.gripper)])
    closing = rate > gripper_rate  # command noise moves it by a few thousandths a frame
    opening = rate < -gripper_rate
    raw = {
        "motion_onset": _onsets(moving),
        "motion_stop": _onsets(~moving & np.concatenate([[False], moving[:-1]])),
        "descent_onset": _onsets(descending),
        "gripper_closing": _onsets(closing),
        "contact_onset": _onsets(signals.contact),
        "lift_onset": _onsets(lifting),
        "contact_loss": _onsets(~signals.contact & np.concatenate([[False], signals.contact[:-1]])),
        "gripper_opening": _onsets(opening),
    }
    return {kind: _merge(times, merge_frames) for kind, times in raw.items()}


# ---------------------------------------------------------------------------------------------
# Stages and progress


@dataclass(frozen=True)
class StageInterval:
    stage: int  # index into the template
    start: int  # first frame
    end: int  # one past the last frame


class AnnotationError(ValueError):
    """A demonstration whose signals do not show the template's transitions in order."""


def annotate(signals: EpisodeSignals, template: TaskTemplate, **candidates: Any) -> list[StageInterval]:
    """The episode as the template's stages, in order, covering every frame up to the task's
    completion (the last stage's ``complete_after_s``; without it, to the episode's end)."""
    found = transition_candidates(signals, **candidates)
    intervals: list[StageInterval] = []
    start = 0
    for k, stage in enumerate(template.stages):
        if stage.ends_at is None:
            end = signals.length
            if stage.complete_after_s is not None:
                end = min(end, start + max(1, round(stage.complete_after_s * signals.fps)))
        else:
            later = [t for t in found[stage.ends_at] if t > start]
            if not later:
                raise AnnotationError(f"stage {k} ({stage.name}): no {stage.ends_at} after frame {start}")
            end = later[0]
        intervals.append(StageInterval(k, start, end))
        start = end
    return intervals


def stage_weights(annotations: Sequence[Sequence[StageInterval]], num_stages: int) -> np.ndarray:
    """w_k = d̄_k / Σ_j d̄_j over the clean demonstrations' annotations."""
    if not annotations:
        raise ValueError("stage_weights: no annotated demonstrations")
    durations = np.zeros((len(annotations), num_stages))
    for i, intervals in enumerate(annotations):
        if [iv.stage for iv in intervals] != list(range(num_stages)):
            raise ValueError(f"annotation {i}: expected stages 0..{num_stages - 1} in order")
        durations[i] = [iv.end - iv.start for iv in intervals]
    mean = durations.mean(axis=0)
    if np.any(mean <= 0):
        raise ValueError(f"stage_weights: a stage has zero mean duration ({mean.tolist()})")
    return mean / mean.sum()


def progress(intervals: Sequence[StageInterval], weights: np.ndarray, length: int) -> np.ndarray:
    """φ_t for every frame: completed stages' weights plus the current stage's completed fraction."""
    phi = np.zeros(length)
    cumulative = np.concatenate([[0.0], np.cumsum(weights)])
    for iv in intervals:
        span = max(1, iv.end - iv.start)
        t = np.arange(iv.start, iv.end)
        phi[iv.start:iv.end] = cumulative[iv.stage] + weights[iv.stage] * (t - iv.start) / span
    if intervals:
        phi[intervals[-1].end:] = cumulative[intervals[-1].stage + 1]  # complete: the task is done
    return phi


def stage_of(phi: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """The stage whose progress span holds each φ (last stage for φ >= 1)."""
    edges = np.cumsum(weights)[:-1]
    return np.searchsorted(edges, np.asarray(phi), side="right")


# ---------------------------------------------------------------------------------------------
# Events


@dataclass(frozen=True)
class EventPair:
    a: int  # frame of x_a
    b: int  # frame of x_b
    y: int  # +1: x_a has the higher progress
    kind: str  # "drop" | "correction" | "crush"


def drops(signals: EpisodeSignals, release_window: int = 5, closed: float = 0.1) -> list[int]:
    """Frames where contact was lost while the gripper was still commanded closed and no release
    (gripper opening) was planned within `release_window` frames."""
    found = transition_candidates(signals)
    opening = np.asarray(found["gripper_opening"], int)
    out = []
    for t in found["contact_loss"]:
        planned = opening.size and np.any(np.abs(opening - t) <= release_window)
        if not planned and signals.gripper[max(0, t - 1)] > closed:
            out.append(int(t))
    return out


def corrections(signals: EpisodeSignals) -> list[tuple[int, int]]:
    """(start, end) frame ranges of the runs of intervention frames (end: one past the last)."""
    flag = signals.intervention
    starts = _onsets(flag)
    ends = _onsets(~flag & np.concatenate([[False], flag[:-1]]))
    if flag.size and flag[-1]:
        ends = np.append(ends, flag.size)
    return [(int(s), int(e)) for s, e in zip(starts, ends, strict=True)]


def event_pairs(signals: EpisodeSignals, offset: int = 3) -> list[EventPair]:
    """Before/after preferences: just before a drop over just after it (and over the episode's end
    when contact never comes back); just before a crush over just after it and over the end; near a
    correction's end over near its start (`offset` frames in from each side)."""
    last = signals.length - 1
    pairs = []
    for t in drops(signals):
        pairs.append(EventPair(max(0, t - offset), min(last, t + offset), +1, "drop"))
        if t + offset < last and not signals.contact[t + offset:].any():  # the ball is lost for good
            pairs.append(EventPair(max(0, t - offset), last, +1, "drop"))
    # A crush does not recover: just before it ranks above just after it and above the episode's end.
    for t in signals.crushes:
        if t - offset >= 0:
            pairs += [EventPair(t - offset, min(last, t + offset), +1, "crush"),
                      EventPair(t - offset, last, +1, "crush")]
    for start, end in corrections(signals):
        if end - start >= 2:
            a = max(start + 1, end - 1 - offset)
            b = min(end - 2, start + offset)
            pairs.append(EventPair(max(a, b + 1), b, +1, "correction"))
    return pairs
