"""Compliant grasp-and-lift: a procedural visuo-tactile task in which touch carries what vision lacks.

A single arm (canonical container slot 0, arm base frame, metres) approaches a ball lying on a table,
closes a parallel-jaw gripper with gel tactile pads on both fingers, and lifts. Balls differ in
diameter (seen by the cameras) and in stiffness (never seen: every ball has the same colour, shading
and size-for-size look, and a squeezed ball is drawn from the finger gap alone). A grasp succeeds only
inside a force window: below it the ball slips out at lift, above it the ball is crushed. The stiffness
range is wider than the window, so no closure chosen from vision works for every ball, while the
tactile images (a contact blob whose size and brightness depend on force and stiffness) tell the
squeeze that does.

Physics (deterministic given the seed; one step per 30 Hz tick)
    gap d = D_open * (1 - gripper); compression delta = w - d when the ball sits between the pads;
    normal force per finger F = k_eff * delta, k_eff = 1 / (1/k_ball + 1/k_gel) (ball and gel in series);
    contact radius on each pad a = sqrt(R * F / k_ball) (a sphere pressed by F/(2 k_ball) per side);
    Hertz pressure p(r) = p0 sqrt(1 - r^2/a^2), p0 = 3F / (2 pi a^2);
    at lift the ball sticks while the friction capacity 2 mu_s F covers m (g + a_lift), else it
    slides down under kinetic friction 2 mu_k F, leaves the pads and falls;
    F above the crush force damages the ball (latched).
Success at the end of an episode: the ball held (not slipping), its bottom >= ``lift_success_m`` above
the table, and never crushed.

Rendering (OpenCV/numpy): a third-person base camera and a wrist camera (224x224x3 uint8) and two
tactile views ``left_wrist_left``/``left_wrist_right`` at the sensor's native 240x320x3: a static gel
texture with marker dots and +/-1 sensor noise, identical (up to that noise) whenever nothing touches;
under contact a pressure-shaded blob, and marker dots displaced by shear when the ball pulls on the gel.

Controllers act in chunks of ``H`` = 50 ticks, as the served policy does under full-chunk execution:
``ScriptedExpert`` re-plans every ``H`` ticks from what it can observe (the ball's position and size,
with perception noise, and the gel's contact reading: force and contact radius, the quantities the
tactile image renders). ``ScriptedExpert(use_touch=False)`` is the vision-only baseline: the same
approach, then a fixed compression from the seen diameter. ``closed_loop_eval`` drives the task
through a running ``n0-serve``.

Modules: ``scene`` (constants, ``GraspConfig``, ``SceneParams``, ``ContactReading``), ``physics``
(``GraspTask``), ``rendering`` (cameras and gel pads), ``expert`` (scripted controllers),
``evaluation`` (a served policy in closed loop). The names below are the task's public surface.
"""

from __future__ import annotations

from tasks.grasp.evaluation import ServedPolicy, closed_loop_eval, squeeze_eval
from tasks.grasp.expert import (
    SCRIPTED_NAMES,
    ScriptedExpert,
    evaluate_scripted,
    run_scripted_episode,
    task_description,
)
from tasks.grasp.physics import GraspTask
from tasks.grasp.rendering import MARKER_REACH_PX
from tasks.grasp.scene import (
    CAMERAS,
    DEFAULT_PROMPT,
    GRIPPER_DOWN,
    ROBOT_NAME,
    TACTILE_VIEWS,
    ContactReading,
    GraspConfig,
    SceneParams,
    container,
)

__all__ = ["CAMERAS", "DEFAULT_PROMPT", "GRIPPER_DOWN", "MARKER_REACH_PX", "ROBOT_NAME", "SCRIPTED_NAMES",
           "TACTILE_VIEWS", "ContactReading", "GraspConfig", "GraspTask", "SceneParams", "ScriptedExpert",
           "ServedPolicy", "closed_loop_eval", "container", "evaluate_scripted", "run_scripted_episode",
           "squeeze_eval", "task_description"]
