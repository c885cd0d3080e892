"""Procedural tasks for training data and closed-loop evaluation (robot side: no torch).

``tasks.grasp``: compliant grasp-and-lift, a visuo-tactile task in which the ball's stiffness, which
decides the right squeeze, is felt but never seen. ``tasks.make_dataset``: the ``n0-make-task-data``
command that records scripted-expert episodes as LeRobot v3.0 datasets.
"""

from tasks.grasp import (
    CAMERAS,
    DEFAULT_PROMPT,
    TACTILE_VIEWS,
    GraspConfig,
    GraspTask,
    SceneParams,
    ScriptedExpert,
    closed_loop_eval,
    evaluate_scripted,
)

__all__ = [
    "CAMERAS",
    "DEFAULT_PROMPT",
    "TACTILE_VIEWS",
    "GraspConfig",
    "GraspTask",
    "SceneParams",
    "ScriptedExpert",
    "closed_loop_eval",
    "evaluate_scripted",
]
