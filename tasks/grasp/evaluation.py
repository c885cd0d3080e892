"""A policy behind ``n0-serve`` on the grasp task: ``ServedPolicy``, the closed-loop evaluation
(``client.runtime`` loop, full-chunk execution) and the squeeze-at-the-probe evaluation."""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import asdict
from math import comb
from typing import Any

import numpy as np

from client.runtime import Chunk, ChunkAgent, Runtime, Subscriber, Tick
from kinematics.relative import to_absolute
from tasks.grasp.expert import ScriptedExpert
from tasks.grasp.physics import GraspTask
from tasks.grasp.scene import CAMERAS, DEFAULT_PROMPT, TACTILE_VIEWS, GraspConfig


class ServedPolicy:
    """A policy behind ``n0-serve``, as the grasp task drives it through an ``N0Client``: a
    ``client.runtime`` chunk policy.

    From the server's description (``N0Client.describe``): its action convention and horizon, and
    which of the task's cameras and tactile views it takes. ``plan(obs)`` sends one observation and
    returns a ``Chunk`` whose steps are the task's ABSOLUTE commands (H, 32) (mapped through the
    state sent; slot 1 and padding zeroed), with the raw ``PredictResult``. ``probe``: every request
    also asks for the touch-removed counterfactual (when the model has touch).
    """

    def __init__(self, client: Any, prompt: str = DEFAULT_PROMPT, probe: bool = False):
        self.client = client
        self.prompt = prompt
        self.spec = client.describe()
        self.convention = self.spec.action_convention
        self.cameras = [c for c in CAMERAS if c in self.spec.cameras]
        if not self.cameras:
            raise ValueError(f"server cameras {list(self.spec.cameras)}: none of the task's cameras "
                             f"{list(CAMERAS)}")
        self.views = [v for v in TACTILE_VIEWS if v in self.spec.tactile_views]
        self.horizon = self.spec.action_horizon
        self.probe = probe and self.has_touch

    @property
    def has_touch(self) -> bool:
        return bool(self.views)

    def reset(self) -> None:
        """A new episode: the session's next predict takes its tactile baseline."""
        self.client.reset(prompt=self.prompt, tactile_views=self.views or None)

    def plan(self, obs: Mapping[str, Any], **predict: Any) -> Chunk:
        """One request; the chunk's steps are the task's absolute commands (H, 32)."""
        if self.probe:
            predict.setdefault("probe", True)
        result = self.client.predict({c: obs["images"][c] for c in self.cameras},
                                     {v: obs["tactile"][v] for v in self.views}, obs["state"], **predict)
        steps = to_absolute(result.actions, obs["state"], self.convention, num_arms=1).astype(np.float32)
        steps[:, 10:] = 0.0  # single arm: slot 1 and padding carry nothing
        return Chunk(steps, result)


class _ProbeStatistics(Subscriber):
    """Latent and action divergences of each chunk, split by whether the pads held the ball when
    its observation was taken."""

    def __init__(self) -> None:
        self.env: GraspTask | None = None  # the episode's environment
        self.by_contact: dict[str, dict[str, list[float]]] = {
            where: {"latent": [], "action": []} for where in ("contact", "free")}

    def on_tick(self, tick: Tick) -> None:
        probe = tick.chunk.result.probe if tick.new_chunk else None
        if probe is not None and self.env is not None:
            where = self.by_contact["contact" if self.env.holding else "free"]
            where["latent"].append(float(probe["latent_divergence"]))
            where["action"].append(float(np.mean(probe["action_divergence"])))

    def report(self) -> dict[str, Any]:
        return {where: {"predicts": len(d["latent"]),
                        "latent_divergence_mean": float(np.mean(d["latent"])) if d["latent"] else None,
                        "action_divergence_mean": float(np.mean(d["action"])) if d["action"] else None}
                for where, d in self.by_contact.items()}


class _CallTimes(Subscriber):
    def __init__(self) -> None:
        self.call_ms: list[float] = []

    def on_tick(self, tick: Tick) -> None:
        if tick.new_chunk:
            self.call_ms.append(float(tick.chunk.result.timing.get("call_ms", 0.0)))


def closed_loop_eval(server_address: str, episodes: int, seed: int, *, config: GraspConfig | None = None,
                     prompt: str = DEFAULT_PROMPT, robot: str | None = None,
                     timeout_s: float = 30.0, probe: bool = True,
                     progress: bool | None = None) -> dict[str, Any]:
    """Drive ``episodes`` episodes (seeds ``seed ..``) through the policy served at ``server_address``.

    Per episode: reset the env and the server session; at every chunk boundary send the observation,
    map the returned chunk to absolute poses with the server's ``action_convention`` (from ``info``)
    relative to the state sent, and execute every one of its ``action_horizon`` steps before asking
    again (full-chunk execution: a ``client.runtime`` loop with a ``ChunkAgent``). ``robot`` names the
    norm-stat schema sent with reset and predict (None: the server's default).

    ``probe`` (for a model with a tactile pathway): every predict also asks for the touch-removed
    counterfactual, and the report splits its latent and action divergences by whether the pads
    were in contact when the observation was taken (``probe`` in the result).

    ``progress``: a bar on stderr (None: on a terminal only).
    """
    from client.cli import progress as bar
    from client.n0_client import N0Client

    if episodes < 1:
        raise ValueError(f"episodes: expected at least 1, got {episodes}")
    cfg = config or GraspConfig()
    outcomes = []
    started = time.perf_counter()
    with N0Client(server_address, timeout_s=timeout_s, robot=robot) as client:
        policy = ServedPolicy(client, prompt, probe=probe)
        probing = policy.probe
        agent: ChunkAgent[dict, np.ndarray] = ChunkAgent(policy, policy.horizon)
        probes, timings = _ProbeStatistics(), _CallTimes()
        for episode in bar(range(episodes), f"closed loop ({policy.spec.model})", progress, unit="ep"):
            env = probes.env = GraspTask(seed + episode, cfg)
            result = Runtime(env, agent, [probes, timings]).run_episode()
            outcome = env.outcome()
            outcome.update(predicts=result.chunks_loaded, chunks_completed=result.chunks_completed)
            outcomes.append(outcome)
    successes = sum(o["success"] for o in outcomes)
    return {
        "server": server_address,
        "model": policy.spec.model,
        "action_convention": policy.convention,
        "action_horizon": policy.horizon,
        "cameras": policy.cameras,
        "tactile_views": policy.views,
        "episodes": outcomes,
        "successes": successes,
        "success_rate": successes / episodes,
        "predicts": sum(o["predicts"] for o in outcomes),
        "mean_call_ms": float(np.mean(timings.call_ms)) if timings.call_ms else 0.0,
        "probe": probes.report() if probing else None,
        "wall_s": time.perf_counter() - started,
        "config": {k: v for k, v in asdict(cfg).items() if k in ("fps", "episode_ticks", "chunk_horizon")},
    }


def squeeze_eval(server_address: str, episodes: int, seed: int, *, config: GraspConfig | None = None,
                 prompt: str = DEFAULT_PROMPT, timeout_s: float = 30.0,
                 progress: bool | None = None) -> dict[str, Any]:
    """The squeeze a served policy picks where the expert's probe leaves the gripper, without the
    errors of its own approach: the scripted expert drives each scene (seeds ``seed ..``), whole
    chunks at a time, to the first chunk boundary with the pads holding the ball; the policy, whose
    session saw the episode's first frame (its tactile baseline), then plans one chunk from there
    (fixed noise per seed). Per scene: the force the chunk's firmest gripper command would give on
    this ball (``GraspTask.squeeze_force``), the same for the expert's own next plan, and whether the
    policy's lies in the slip..crush window. ``progress``: a bar on stderr (None: on a terminal only)."""
    from client.cli import progress as bar
    from client.n0_client import N0Client

    if episodes < 1:
        raise ValueError(f"episodes: expected at least 1, got {episodes}")
    cfg = config or GraspConfig()
    window = (cfg.hold_force, cfg.crush_force)
    scenes = []
    with N0Client(server_address, timeout_s=timeout_s) as client:
        policy = ServedPolicy(client, prompt)
        shape = (policy.horizon, policy.spec.action_dim)
        for episode in bar(range(episodes), "squeeze at the probe", progress, unit="ep"):
            env, expert = GraspTask(seed + episode, cfg), ScriptedExpert(seed + episode, cfg)
            obs = env.reset()
            policy.reset()
            noise = np.random.default_rng(seed + episode).standard_normal(shape).astype(np.float32)
            policy.plan(obs, noise=noise)  # the first frame: the session's tactile baseline, taken untouched
            while not env.holding and not env.done:  # whole chunks: it asks where it would be asked
                for action in expert.plan(env):
                    if env.done:
                        break
                    obs = env.step(action)
            if not env.holding:
                raise RuntimeError(f"seed {seed + episode}: the scripted expert never held the ball")
            policy_g = float(np.max(policy.plan(obs, noise=noise).steps[:, 9]))
            expert_g = float(np.max(expert.plan(env)[:, 9]))
            force = env.squeeze_force(policy_g)
            scenes.append({"seed": seed + episode, "stiffness_n_per_m": env.params.stiffness,
                           "width_m": 2 * env.radius, "probe_force_n": env.force,
                           "gripper": policy_g, "expert_gripper": expert_g,
                           "force_n": force, "expert_force_n": env.squeeze_force(expert_g),
                           "in_window": window[0] <= force <= window[1]})
    return {"server": server_address, "model": policy.spec.model, "window_n": list(window),
            "episodes": scenes, "in_window": sum(s["in_window"] for s in scenes),
            "expert_in_window": sum(window[0] <= s["expert_force_n"] <= window[1] for s in scenes),
            "median_gripper_error": float(np.median([abs(s["gripper"] - s["expert_gripper"])
                                                     for s in scenes]))}


# ------------------------------------------------------------------------------ comparing success rates
def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval of a success rate (95 % by default); (0, 1) with no trials."""
    if not 0 <= successes <= trials:
        raise ValueError(f"successes: expected 0..{trials}, got {successes}")
    if trials == 0:
        return 0.0, 1.0
    p, z2 = successes / trials, z * z
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = z * np.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    return float(max(0.0, centre - half)), float(min(1.0, centre + half))


def fisher_greater(a_successes: int, a_trials: int, b_successes: int, b_trials: int) -> float:
    """One-sided Fisher exact test that A's success rate is greater than B's: the probability, with
    both margins fixed, of A getting at least ``a_successes`` of all successes (hypergeometric tail;
    exact integer arithmetic)."""
    for name, k, n in (("a_successes", a_successes, a_trials), ("b_successes", b_successes, b_trials)):
        if not 0 <= k <= n:
            raise ValueError(f"{name}: expected 0..{n}, got {k}")
    total = a_successes + b_successes
    tail = sum(comb(a_trials, x) * comb(b_trials, total - x)
               for x in range(a_successes, min(total, a_trials) + 1))
    return tail / comb(a_trials + b_trials, total)
