"""The compliant grasp-and-lift task: determinism, tactile conventions, touch-only information, the
scripted controllers, dataset writing (through the recorder, checked by n0-check) and closed-loop
evaluation against a real `n0-serve --preset tiny`."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from episodes.check import check_dataset
from episodes.dataset import open_dataset
from episodes.layout import CHUNK_KEY, CHUNK_VALID_KEY
from tasks.grasp import (
    CAMERAS,
    MARKER_REACH_PX,
    TACTILE_VIEWS,
    GraspConfig,
    GraspTask,
    SceneParams,
    ScriptedExpert,
    closed_loop_eval,
    container,
    evaluate_scripted,
    run_scripted_episode,
    squeeze_eval,
)
from tasks.make_dataset import main as make_task_data
from tasks.make_dataset import served_policy, write_dataset
from tests.conftest import REPO, start_server

pytestmark = pytest.mark.slow  # real server processes or long episodes: not in the quick subset

CONFIG = GraspConfig()


def run_expert(seed: int, config: GraspConfig = CONFIG, render: bool = True, ticks: int | None = None):
    """Observations (obs at tick t, before acting), actions, whether the pads touched the ball at each
    of those observations, and the env after the episode (or after ``ticks``)."""
    env = GraspTask(seed, config, render=render)
    expert = ScriptedExpert(seed, env.config)
    obs, observations, actions, holding = env.reset(), [], [], []
    limit = ticks or config.episode_ticks
    while len(actions) < limit and not env.done:
        for action in expert.plan(env):
            if len(actions) >= limit or env.done:
                break
            observations.append(obs)
            actions.append(action)
            holding.append(env.holding)
            obs = env.step(action)
    return observations, np.stack(actions), holding, env


def tactile_diff(frame: np.ndarray, reference: np.ndarray) -> np.ndarray:
    return np.abs(frame.astype(np.int16) - reference.astype(np.int16))


def test_same_seed_same_episode_and_seeds_differ():
    obs_a, act_a, _, env_a = run_expert(7, ticks=120)
    obs_b, act_b, _, env_b = run_expert(7, ticks=120)
    np.testing.assert_array_equal(act_a, act_b)
    for a, b in zip(obs_a[::10], obs_b[::10], strict=True):
        np.testing.assert_array_equal(a["state"], b["state"])
        for kind in ("images", "tactile"):
            assert a[kind].keys() == b[kind].keys()
            for name in a[kind]:
                np.testing.assert_array_equal(a[kind][name], b[kind][name], err_msg=f"{kind} {name}")
    assert env_a.outcome() == env_b.outcome()
    assert run_scripted_episode(7) == run_scripted_episode(7)
    assert SceneParams.sample(7, CONFIG) != SceneParams.sample(8, CONFIG)


def test_observation_layout():
    obs = GraspTask(0).reset()
    assert set(obs) == {"images", "tactile", "state"}
    assert tuple(obs["images"]) == CAMERAS and tuple(obs["tactile"]) == TACTILE_VIEWS
    for image in obs["images"].values():
        assert image.shape == (224, 224, 3) and image.dtype == np.uint8
    for frame in obs["tactile"].values():
        assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
    state = obs["state"]
    assert state.shape == (32,) and state.dtype == np.float32
    assert np.all(state[10:] == 0) and state[9] == 0.0  # single arm, gripper open
    np.testing.assert_allclose(state[3:9], [1, 0, 0, 0, -1, 0])  # top-down rot6d


def test_tactile_static_without_contact_and_clear_at_contact():
    observations, _, holding, _ = run_expert(3, ticks=170)  # a soft ball: faint contact
    first_contact = holding.index(True)
    assert first_contact >= 30  # the still baseline period and the approach come first
    for view in TACTILE_VIEWS:
        reference = observations[0]["tactile"][view]
        for t in range(first_contact):
            diff = tactile_diff(observations[t]["tactile"][view], reference)
            assert diff.max() <= 2, f"{view} tick {t}: no contact, yet |diff| reaches {diff.max()}"
            assert diff.mean() < 0.05
        contact = [t for t in range(first_contact, len(observations)) if holding[t]]
        assert contact
        for t in contact:
            diff = tactile_diff(observations[t]["tactile"][view], reference)
            assert diff.max() > 20 and np.mean(diff.max(axis=-1) > 8) > 0.005, f"{view} tick {t}"
    # Away from the contact patch the gel stays as it was.
    _, _, _, env = run_expert(2, ticks=170)  # a hard ball: a small, bright patch
    reading = env.contact_readings()[TACTILE_VIEWS[0]]
    assert reading.in_contact
    frame = env.observation()["tactile"][TACTILE_VIEWS[0]]
    reference = GraspTask(2).reset()["tactile"][TACTILE_VIEWS[0]]
    k = CONFIG.tactile_size[0] / CONFIG.pad_length
    rows, cols = np.mgrid[0:240, 0:320]
    centre = (239 - reading.center_z * k, 160 + reading.center_x * k)
    far = np.hypot(rows - centre[0], cols - centre[1]) > reading.radius * k + MARKER_REACH_PX + 8
    assert far.mean() > 0.3
    assert tactile_diff(frame, reference).max(axis=-1)[far].max() <= 2


def test_stiffness_changes_touch_but_not_vision():
    """Two balls of equal geometry, one soft and one hard, under identical commands: every camera
    frame is identical while the geometry is (the squeeze included); the tactile frames differ."""
    params = SceneParams.sample(21, CONFIG)
    soft = GraspTask(21, params=replace(params, stiffness=150.0))
    hard = GraspTask(21, params=replace(params, stiffness=4000.0))
    # Its commands do not depend on what it feels; without action noise the arm is still while it squeezes.
    controller = ScriptedExpert(21, use_touch=False, action_noise=False)
    controller.vision_compression_m = 0.006  # enough to crush the hard ball, too little for the soft
    rest = GraspTask(21, params=params).reset()["tactile"]
    compared = touching = 0
    diverged = False
    while not soft.done and not (diverged and soft.ever_slipped and hard.crushed):
        for action in controller.plan(soft):
            if soft.done:
                break
            obs_soft, obs_hard = soft.step(action), hard.step(action)
            diverged = diverged or not (np.array_equal(soft.ball_bottom, hard.ball_bottom)
                                        and np.array_equal(soft.ee, hard.ee) and soft.gap == hard.gap)
            if diverged:
                continue
            compared += 1
            np.testing.assert_array_equal(obs_soft["state"], obs_hard["state"])
            # A crushed ball is drawn dented (test_a_crushed_ball_looks_crushed...): the cameras differ
            # from the crush on, by the dent alone.
            for camera in CAMERAS if not hard.crushed else ():
                np.testing.assert_array_equal(obs_soft["images"][camera], obs_hard["images"][camera],
                                              err_msg=f"{camera} at tick {soft.tick}")
            if soft.holding:
                touching += 1
                for view in TACTILE_VIEWS:
                    d_soft = tactile_diff(obs_soft["tactile"][view], rest[view]).max(axis=-1)
                    d_hard = tactile_diff(obs_hard["tactile"][view], rest[view]).max(axis=-1)
                    assert d_hard.max() > d_soft.max() + 20  # hard: concentrated pressure, bright
                    assert np.sum(d_soft > 4) > 1.5 * np.sum(d_hard > 4)  # soft: wide, faint patch
    assert touching >= 20 and compared > touching
    # Then the geometry parts: the soft ball slips out at lift, the hard one is crushed.
    assert soft.ever_slipped and not soft.success
    assert hard.crushed and not hard.success


def test_a_crushed_ball_looks_crushed_and_its_tick_is_recorded():
    """The cameras show a crush (the ball dented from then on, whatever the gripper does next), so a
    touch-less progress model can see it; the tick the pads' force passed the crush force is in the
    outcome."""
    params = SceneParams.sample(21, CONFIG)
    hard = GraspTask(21, params=replace(params, stiffness=4000.0))
    twin = GraspTask(21, params=replace(params, stiffness=4000.0))
    controller = ScriptedExpert(21, use_touch=False, action_noise=False)
    controller.vision_compression_m = 0.006
    while not hard.crushed:
        for action in controller.plan(hard):
            hard.step(action)
            if hard.crushed:
                break
    tick = hard.outcome()["crush_tick"]
    assert tick == hard.tick - 1 and hard.force > CONFIG.crush_force
    # The same geometry drawn intact and crushed: the ball's pixels differ, the rest is the same.
    intact = twin._renderer.base_image(replace(hard._scene(), crushed=False))
    crushed = twin._renderer.base_image(hard._scene())
    changed = np.abs(intact.astype(int) - crushed.astype(int)).max(axis=-1) > 30
    assert 50 < changed.sum() < 0.1 * changed.size
    wrist = [twin._renderer.wrist_image(replace(hard._scene(), crushed=c)) for c in (False, True)]
    assert (np.abs(wrist[0].astype(int) - wrist[1].astype(int)).max(axis=-1) > 30).sum() > 200
    assert GraspTask(21, params=params).outcome()["crush_tick"] is None


def test_expert_succeeds_and_vision_only_fails_a_clear_fraction(monkeypatch):
    expert = evaluate_scripted(20, seed=1000)
    vision = evaluate_scripted(20, seed=1000, use_touch=False)
    assert expert["success_rate"] >= 0.9, expert
    assert vision["success_rate"] <= 0.75, vision
    assert vision["slipped"] > 0
    # A firmer fixed squeeze trades slips for crushes: both sides of the force window.
    monkeypatch.setattr(ScriptedExpert, "vision_compression_m", 0.006)
    vision = evaluate_scripted(20, seed=1000, use_touch=False)
    assert vision["crushed"] > 0 and vision["slipped"] > 0
    failed = [o for o in vision["episodes"] if not o["success"]]
    soft_fail = [o["stiffness_n_per_m"] for o in failed if o["ever_slipped"]]
    hard_fail = [o["stiffness_n_per_m"] for o in failed if o["crushed"]]
    assert max(soft_fail) < min(hard_fail)  # slips are the soft balls, crushes the hard ones


def test_expert_probes_spread_and_a_firm_probe_is_eased_back_to_the_target(monkeypatch):
    probes = [ScriptedExpert(seed).probe_m for seed in range(100)]
    lo, hi = ScriptedExpert.probe_range_m
    assert lo <= min(probes) and max(probes) <= hi and max(probes) - min(probes) > 0.8 * (hi - lo)
    # A hard ball under a firm probe feels more than the target force; the expert eases the squeeze
    # back (its gripper then more open than the probe) and must still count itself closed, and lift.
    # At a lower target force than the default the easing is wide enough to leave "at the probe".
    monkeypatch.setattr(ScriptedExpert, "target_force", 2.0)
    def eased_back_m(seed: int) -> float:  # how far the gripper opens from the probe to the target
        k_eff = CONFIG.effective_stiffness(SceneParams.sample(seed, CONFIG).stiffness)
        return ScriptedExpert(seed).probe_m - ScriptedExpert.target_force / k_eff

    seed = max(range(300), key=eased_back_m)
    assert eased_back_m(seed) > 0.0014  # about the tolerance of "at the probe or tighter" (0.02)
    outcome = run_scripted_episode(seed)
    assert outcome["peak_force_n"] > ScriptedExpert.target_force + 0.5, outcome
    assert outcome["success"] and outcome["lift_height_m"] > CONFIG.lift_success_m, outcome


def test_tasks_do_not_import_torch():
    code = ("import sys, tasks, tasks.grasp, tasks.make_dataset, client.n0_client, client.executor, "
            "episodes.recorder; assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], cwd=REPO, check=True)


def test_step_validates_and_limits_actions():
    env = GraspTask(0, render=False)
    with pytest.raises(ValueError, match=r"action: expected the \(32,\) canonical container"):
        env.step(np.zeros(10))
    bad = container(np.array([0.4, 0.0, 0.2]), 0.0)
    bad[3:9] = 0.0
    with pytest.raises(ValueError, match="dims 3-8 must be a rot6d"):
        env.step(bad)
    start = env.ee.copy()
    env.step(container(np.array([5.0, -5.0, -1.0]), 7.0))  # far outside: clamped, speed-limited
    moved = np.linalg.norm(env.ee - start)
    assert moved == pytest.approx(CONFIG.ee_speed / CONFIG.fps)
    assert np.all(env.ee >= CONFIG.workspace_min) and np.all(env.ee <= CONFIG.workspace_max)
    assert env.gripper_command == 1.0


def test_dataset_passes_n0_check_and_reads_back(tmp_path):
    config = replace(CONFIG, episode_ticks=70)
    summary = write_dataset(tmp_path / "train", [3], config)
    assert summary["episodes"] == 1 and summary["frames"] == 70
    violations = check_dataset(tmp_path / "train")
    assert violations == [], [str(v) for v in violations]
    ds = open_dataset(tmp_path / "train")
    episode = ds.episode(0)
    assert episode.length == 70 and episode.task == "pick up the object"
    observations, actions, _, env = run_expert(3, config, render=False)
    np.testing.assert_array_equal(episode.actions, actions.astype(np.float32))
    np.testing.assert_array_equal(episode.state, np.stack([o["state"] for o in observations]))
    assert episode.column(CHUNK_VALID_KEY).all()  # a chunk on every frame (the default labels)
    assert ds.info["n0"]["chunk_convention"] == "world_delta"
    chunks = episode.column(CHUNK_KEY)
    # Where the expert planned: the plan it executed, relative to that frame's state (world_delta).
    np.testing.assert_allclose(chunks[0][:, :3] + episode.state[0, :3], actions[0:50, :3], atol=1e-6)
    np.testing.assert_allclose(chunks[50][:20, :3] + episode.state[50, :3], actions[50:70, :3], atol=1e-6)
    # Between plans: what the expert would plan from that frame (no command noise), not what ran next.
    replay = GraspTask(3, config, render=False)
    for action in actions[:30]:
        replay.step(action)
    label = ScriptedExpert(3, config, action_noise=False).plan(replay)
    np.testing.assert_allclose(chunks[30][:, :3] + episode.state[30, :3], label[:, :3], atol=1e-6)
    np.testing.assert_allclose(chunks[30][:, 9], label[:, 9], atol=1e-6)
    assert np.abs(chunks[30][:20, :3] + episode.state[30, :3] - actions[30:50, :3]).max() > 1e-3
    meta = ds.episode_meta(0)
    assert meta["outcome"] == ("success" if env.success else "failure")
    assert json.loads(meta["notes"])["stiffness_n_per_m"] == round(env.params.stiffness, 1)
    first = next(iter(episode.frames()))
    rendered = GraspTask(3, config).reset()
    for view in TACTILE_VIEWS:  # tactile is stored losslessly at native resolution
        np.testing.assert_array_equal(first["tactile"][view], rendered["tactile"][view])
    with pytest.raises(FileExistsError, match="already there"):
        write_dataset(tmp_path / "train", [4], config)
    plans = open_dataset(write_dataset(tmp_path / "plans", [3], config, chunks="plans")["root"]).episode(0)
    assert np.flatnonzero(plans.column(CHUNK_VALID_KEY)).tolist() == [0, 50]
    np.testing.assert_array_equal(plans.column(CHUNK_KEY)[[0, 50]], chunks[[0, 50]])
    np.testing.assert_array_equal(plans.actions, episode.actions)  # labelling never changes the episode


def test_an_episode_can_end_where_the_task_is_complete(tmp_path):
    from training.stages import EpisodeSignals, TaskTemplate, annotate, stage_weights
    from training.stages import progress as stage_progress

    full = run_scripted_episode(3)
    assert full["ticks"] == CONFIG.episode_ticks and full["success"]
    # Complete once the held ball has been still for completion_s; by default the episode goes on.
    assert full["completed_tick"] is not None and full["completed_tick"] < CONFIG.episode_ticks - 60
    ending = replace(CONFIG, end_at_completion=True)
    outcome = run_scripted_episode(3, ending)
    assert outcome["success"] and outcome["ticks"] == outcome["completed_tick"] == full["completed_tick"]
    summary = write_dataset(tmp_path / "demo", [3], ending)
    assert summary["successes"] == 1 and summary["frames"] == outcome["ticks"]
    assert check_dataset(tmp_path / "demo") == []
    episode = open_dataset(tmp_path / "demo").episode(0)
    assert episode.length == outcome["ticks"]
    # The stage template's hold fits inside: progress reaches 1 a few frames before the end.
    template = TaskTemplate.load("tasks/grasp/stages.json")
    intervals = annotate(EpisodeSignals.from_episode(episode), template)
    phi = stage_progress(intervals, stage_weights([intervals], len(template.names)), episode.length)
    assert phi[-1] == 1.0 and 0 < int(np.sum(phi == 1.0)) <= round(CONFIG.fps * CONFIG.completion_s)
    # A failing scene runs to the last tick, complete or not.
    vision = [run_scripted_episode(seed, ending, use_touch=False) for seed in range(1000, 1012)]
    failed = [o for o in vision if not o["success"]]
    assert failed and all(o["ticks"] == CONFIG.episode_ticks and o["completed_tick"] is None for o in failed)


def test_the_evaluation_can_end_scenes_at_completion():
    from tasks.evaluate import evaluate

    report = evaluate([], episodes=3, seed=0, config=replace(CONFIG, end_at_completion=True), progress=False)
    assert report["end_at_completion"] is True
    expert = report["policies"]["scripted expert"]["episodes"]
    assert all(o["success"] and o["ticks"] == o["completed_tick"] < CONFIG.episode_ticks for o in expert)
    assert evaluate([], episodes=1, seed=0, progress=False)["end_at_completion"] is False


def test_make_task_data_cli(tmp_path, capsys):
    out = tmp_path / "data"
    assert make_task_data([str(out), "--episodes", "1", "--holdout", "1", "--seed", "40",
                           "--episode-ticks", "40"]) == 0
    printed = capsys.readouterr().out
    assert "train: 1 episodes, 40 frames" in printed and "holdout: 1 episodes, 40 frames" in printed
    task = json.loads((out / "task.json").read_text())
    assert task["splits"]["train"]["seeds"] == [40] and task["splits"]["holdout"]["seeds"] == [41]
    assert task["config"]["episode_ticks"] == 40 and task["tactile_views"] == list(TACTILE_VIEWS)
    for split in ("train", "holdout"):
        assert open_dataset(out / split).episodes == [0]
    with pytest.raises(SystemExit):
        make_task_data([str(out), "--episodes", "1", "--episode-ticks", "40"])


@pytest.fixture(scope="module")
def tiny_server():
    server = start_server("--preset", "tiny")
    yield server
    server.stop()


def test_closed_loop_eval_through_tiny_server(tiny_server):
    config = replace(CONFIG, episode_ticks=100)
    report = closed_loop_eval(tiny_server.address, episodes=1, seed=5, config=config)
    assert report["action_horizon"] == 50 and report["action_convention"] in ("world_delta", "body")
    assert report["cameras"] == list(CAMERAS) and report["tactile_views"] == list(TACTILE_VIEWS)
    assert report["predicts"] == 2  # 100 ticks, full 50-step chunks
    (episode,) = report["episodes"]
    assert episode["seed"] == 5 and episode["ticks"] == 100
    assert episode["predicts"] == 2 and episode["chunks_completed"] == 2
    assert isinstance(episode["success"], bool)
    assert report["success_rate"] == float(episode["success"]) and report["successes"] in (0, 1)
    assert report["mean_call_ms"] > 0
    # Every predict ran the touch-removed probe, filed under contact or free space.
    probe = report["probe"]
    assert probe["contact"]["predicts"] + probe["free"]["predicts"] == 2
    for d in probe.values():
        if d["predicts"]:
            assert d["latent_divergence_mean"] >= 0.0 and d["action_divergence_mean"] >= 0.0


def test_squeeze_eval_asks_at_the_experts_probe(tiny_server):
    first = squeeze_eval(tiny_server.address, episodes=1, seed=5)
    (scene,) = first["episodes"]
    low, high = first["window_n"]
    assert low == pytest.approx(CONFIG.mass * 9.81 / (2 * CONFIG.friction_static))
    assert high == CONFIG.crush_force
    assert scene["seed"] == 5 and scene["probe_force_n"] > 0.0  # the pads held the ball when it asked
    params = SceneParams.sample(5, CONFIG)
    k_eff = CONFIG.effective_stiffness(params.stiffness)
    expected = k_eff * max(0.0, scene["width_m"] - CONFIG.gap_of(scene["gripper"]))
    assert scene["force_n"] == pytest.approx(expected)
    assert scene["in_window"] == (low <= scene["force_n"] <= high)
    assert first["expert_in_window"] == 1  # the expert's own squeeze is a good one
    assert first["median_gripper_error"] == pytest.approx(abs(scene["gripper"] - scene["expert_gripper"]))
    # Fixed noise per seed: the same scene asks the same question and gets the same answer.
    assert squeeze_eval(tiny_server.address, episodes=1, seed=5)["episodes"] == first["episodes"]
    with pytest.raises(ValueError, match="episodes"):
        squeeze_eval(tiny_server.address, episodes=0, seed=5)


def test_relabelled_episodes_run_the_policy_and_carry_the_experts_labels(tiny_server, tmp_path):
    config = replace(CONFIG, episode_ticks=100)
    with served_policy(tiny_server.address) as policy:
        summary = write_dataset(tmp_path / "dagger", [7], config, policy=policy)
        expert_run = write_dataset(tmp_path / "mixed", [7], config, policy=policy, expert_chunks=1.0)
        with pytest.raises(ValueError, match="every frame"):
            write_dataset(tmp_path / "plans", [7], config, chunks="plans", policy=policy)
        with pytest.raises(ValueError, match="expert_chunks"):
            write_dataset(tmp_path / "bad", [7], config, policy=policy, expert_chunks=1.5)
    assert summary["driver"] == "policy" and summary["policy"] == "tiny" and summary["frames"] == 100
    ds = open_dataset(tmp_path / "dagger")
    episode = ds.episode(0)
    notes = json.loads(ds.episode_meta(0)["notes"])
    assert notes["driver"] == "policy" and notes["policy_chunks"] == 2
    assert episode.column(CHUNK_VALID_KEY).all()
    _, expert_actions, _, _ = run_expert(7, config, render=False)
    assert np.abs(episode.actions[:, :3] - expert_actions[:, :3]).max() > 0.01  # the policy ran
    # Replaying the recorded actions reproduces the recorded states, and each frame's label is the
    # expert's plan from that state (checked while nothing has touched the ball: the expert's
    # reading noise is drawn only at contact).
    replay, labeller = GraspTask(7, config, render=False), ScriptedExpert(7, config, action_noise=False)
    checked, chunks = 0, episode.column(CHUNK_KEY)
    for t, action in enumerate(episode.actions):
        np.testing.assert_allclose(replay.state, episode.state[t], atol=1e-6)
        if replay.peak_force == 0.0 and t % 7 == 0:
            label = labeller.plan(replay)
            np.testing.assert_allclose(chunks[t][:, :3] + episode.state[t, :3], label[:, :3], atol=1e-5)
            np.testing.assert_allclose(chunks[t][:, 9], label[:, 9], atol=1e-6)
            checked += 1
        replay.step(action)
    assert checked >= 2
    # With every chunk given to the expert the episode is the expert's own, whatever the policy says.
    assert expert_run["driver"] == "policy"
    np.testing.assert_array_equal(open_dataset(tmp_path / "mixed").episode(0).actions,
                                  expert_actions.astype(np.float32))
    with (pytest.raises(FileNotFoundError, match="neither a server address nor a checkpoint"),
          served_policy(str(tmp_path / "no_such_checkpoint"))):
        pass
    with pytest.raises(SystemExit):
        make_task_data([str(tmp_path / "cli"), "--episodes", "1", "--expert-chunks", "0.5"])


def test_hil_rollouts_mark_the_correctors_frames(tiny_server, tmp_path, monkeypatch):
    import tasks.make_dataset as make

    config = replace(CONFIG, episode_ticks=200)
    # The random-weight policy needs help whenever; here, deterministically, at the second boundary.
    monkeypatch.setattr(make, "needs_help", lambda env: "the test says so" if env.tick == 50 else None)
    with served_policy(tiny_server.address) as policy:
        summary = write_dataset(tmp_path / "hil", [3], config, policy=policy, hil=True)
        with pytest.raises(ValueError, match="needs a policy"):
            write_dataset(tmp_path / "bad", [3], config, hil=True)
    assert summary["categories"] == ["hil"]
    ds = open_dataset(tmp_path / "hil")
    notes = json.loads(ds.episode_meta(0)["notes"])
    assert notes["category"] == "hil" and notes["corrections"] == [{"tick": 50, "why": "the test says so"}]
    intervention = np.asarray(ds.episode(0).column("intervention"), bool).reshape(-1)
    np.testing.assert_array_equal(np.flatnonzero(intervention), np.arange(50, 50 + make.TAKEOVER_CHUNKS * 50))
    assert notes["policy_chunks"] == 4 - make.TAKEOVER_CHUNKS


def test_recovery_episodes_start_at_an_error_state_and_are_corrections_throughout(tmp_path):
    from episodes.check import check_dataset
    from episodes.layout import category_from_notes
    from training.stages import EpisodeSignals, event_pairs

    summary = write_dataset(tmp_path / "recovery", [0, 1], recovery="mixed", progress=False)
    assert summary["categories"] == ["recovery"] and summary["episodes"] == 2
    ds = open_dataset(tmp_path / "recovery")
    kinds = []
    for i in ds.episodes:
        meta = ds.episode_meta(i)
        notes = json.loads(meta["notes"])
        kinds.append(notes["error"])
        assert category_from_notes(meta["notes"]) == "recovery"
        assert notes["error_tick"] > 0 and meta["length"] == CONFIG.episode_ticks - notes["error_tick"]
        signals = EpisodeSignals.from_episode(ds.episode(i))
        assert signals.intervention.all()
        (pair,) = [p for p in event_pairs(signals) if p.kind == "correction"]
        assert pair.a > pair.b and pair.y == 1
    assert kinds == ["missed", "dropped"]
    assert check_dataset(tmp_path / "recovery") == []  # the recording starts contact-free and still
    with pytest.raises(ValueError, match="error: expected one of"):
        write_dataset(tmp_path / "bad", [0], recovery="sideways")
