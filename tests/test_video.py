"""Pictures of a closed-loop evaluation: episode GIFs (rl_veteranad/eval/video.py) and bar charts
(rl_veteranad/eval/plots.py).

Real episodes are merge with ``duration=3`` (6 plans, 7 frames), as in tests/test_evaluate.py.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from helpers import SHORT, NanPlan, RaisesAtStepTwo, assert_picture, merge_tasks, record
from PIL import Image

from rl_veteranad.eval.evaluate import main
from envs.labels import BEV_CLASSES
from envs.rollout import run_episodes
from envs.scenarios import resolve_env_configs
from policies import make_policy
from envs.metrics import summarize
from rl_veteranad.eval.video import (
    BEV_VEHICLE_RGBA,
    CHOSEN_COLOUR,
    DETECTION_COLOUR,
    EXPERT_COLOUR,
    OFF_ROAD_RGB,
    VEHICLE_COLOUR,
    FrameRenderer,
    FrameScene,
    View,
    write_videos,
)
from policies import registry
from policies.checkpoint_policy import ActorPolicy, Perception
from policies.veteranad_actor.actor import make_actor
from rl_veteranad.model.config import BEVConfig

CAMERAS = (3, 72, 128)  # the default rig, configs/env/cameras/tiny.yaml
VEHICLE = BEV_CLASSES.index("vehicle")


def rgb(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[k:k + 2], 16) for k in (1, 3, 5)])


def top_view(frame: np.ndarray, renderer: FrameRenderer) -> np.ndarray:
    """The top view's pixels (int), inside its frame line."""
    (left, bottom), (right, top) = renderer.top.get_window_extent().get_points()
    height = renderer.figure.bbox.height
    return frame[int(height - top) + 1:int(height - bottom) - 1, int(left) + 1:int(right) - 1].astype(int)


def blue_pixels(frame: np.ndarray, renderer: FrameRenderer) -> int:
    """Pixels of the top view where blue clearly dominates: only mode lines are drawn blue there."""
    pixels = top_view(frame, renderer)
    r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    return int(np.sum((b > r + 60) & (b > g + 20)))


def magenta_pixels(frame: np.ndarray, renderer: FrameRenderer) -> int:
    """Pixels of the top view where red and blue both clearly exceed green: only detected boxes are drawn so."""
    pixels = top_view(frame, renderer)
    r, g, b = pixels[..., 0], pixels[..., 1], pixels[..., 2]
    return int(np.sum((r > g + 60) & (b > g + 60)))


def gif_frames(path) -> list[np.ndarray]:
    with Image.open(path) as gif:
        assert gif.info["duration"] == 500  # one frame per 0.5 s plan: real time
        frames = []
        for k in range(gif.n_frames):
            gif.seek(k)
            frames.append(np.asarray(gif.convert("RGB")))
    return frames


def film_merge(policy: str, tmp_path, overrides=SHORT):
    configs = resolve_env_configs(["merge"], overrides)
    return write_videos(merge_tasks(policy, 1, overrides), overrides, configs, tmp_path)


# ------------------------------------------------------------------ frames
def constructed_scene(modes: bool) -> FrameScene:
    """An empty off-road square: the plan straight ahead, the expert 10 m to the left, the modes 10 m right."""
    view = View(-32.0, 96.0, -32.0, 32.0)
    ahead = np.stack([np.arange(1, 9) * 5.0, np.zeros(8), np.zeros(8)], axis=1)
    shifted = lambda y: ahead + np.array([0.0, y, 0.0])
    return FrameScene(
        view=view, ground=np.broadcast_to(OFF_ROAD_RGB, view.cell_centres().shape[:2] + (3,)).copy(),
        vehicles=np.zeros((0, 4, 2)), ego=np.array([[2.5, 1.0], [2.5, -1.0], [-2.5, -1.0], [-2.5, 1.0]]),
        images=np.zeros((3, 3, 72, 128), np.uint8), camera_names=["a", "b", "c"], caption="constructed",
        plan=ahead, expert=shifted(10.0) if modes else None,
        modes=np.stack([shifted(-10.0), shifted(-12.0)]) if modes else None,
    )


def test_frame_draws_the_chosen_plan_orange_the_expert_green_and_the_modes_blue():
    renderer = FrameRenderer(View(-32.0, 96.0, -32.0, 32.0), CAMERAS)
    frame = renderer.render(constructed_scene(modes=True))
    assert frame.shape == (int(renderer.figure.bbox.height), int(renderer.figure.bbox.width), 3)
    colour_at = lambda x, y: frame[renderer.pixel((x, y))].astype(int)
    np.testing.assert_allclose(colour_at(20.0, 0.0), rgb(CHOSEN_COLOUR), atol=8)
    np.testing.assert_allclose(colour_at(20.0, 10.0), rgb(EXPERT_COLOUR), atol=8)
    np.testing.assert_allclose(colour_at(20.0, 20.0), OFF_ROAD_RGB, atol=2)  # nothing drawn there
    assert colour_at(20.0, -10.0)[2] > colour_at(20.0, -10.0)[0] + 60  # a mode line
    assert blue_pixels(frame, renderer) > 200  # two 40 m mode lines

    bare = renderer.render(constructed_scene(modes=False))  # the same figure, redrawn without modes and expert
    assert blue_pixels(bare, renderer) == 0
    np.testing.assert_allclose(bare[renderer.pixel((20.0, 10.0))], OFF_ROAD_RGB, atol=2)
    np.testing.assert_allclose(bare[renderer.pixel((20.0, 0.0))], rgb(CHOSEN_COLOUR), atol=8)


def test_frame_draws_the_perception_over_the_truth_and_nothing_without_it():
    """A true vehicle 8 x 4 m at (30, -15), detected 1 m to its left; one BEV cell classed vehicle, centred at
    (20.5, 10.5) on the tiny model's 1 m grid."""
    truth = np.array([[30.0, -15.0, 0.0, 8.0, 4.0, 0.0, 0.0, 1.0]])
    detected = truth + np.array([0.0, 1.0, 0, 0, 0, 0, 0, -0.1])
    grid = BEVConfig(x_min=-32.0, x_max=96.0, y_min=-32.0, y_max=32.0, resolution=2.0, label_resolution=1.0,
                     classes=4)
    cells = np.zeros((128, 64), dtype=bool)
    cells[52, 42] = True  # x = -32 + 52.5, y = -32 + 42.5
    plain = dataclasses.replace(constructed_scene(modes=False), plan=None,
                                vehicles=np.array([[[34.0, -13.0], [34.0, -17.0], [26.0, -17.0], [26.0, -13.0]]]))
    perceived = dataclasses.replace(plain, perception=Perception(detected.astype(np.float32), cells, grid))
    renderer = FrameRenderer(View(-32.0, 96.0, -32.0, 32.0), CAMERAS)
    frame = renderer.render(perceived)
    colour_at = lambda x, y: frame[renderer.pixel((x, y))].astype(int)
    # the detection's outline: its left side on the ground, its right side over the true vehicle; not filled
    np.testing.assert_allclose(colour_at(30.0, -12.0), rgb(DETECTION_COLOUR), atol=40)
    np.testing.assert_allclose(colour_at(30.0, -16.0), rgb(DETECTION_COLOUR), atol=40)
    np.testing.assert_allclose(colour_at(30.0, -14.5), rgb(VEHICLE_COLOUR), atol=2)
    # the vehicle cell, blended half and half over the ground; not mirrored (y) nor transposed, nor one cell off
    overlay, alpha = 255 * np.array(BEV_VEHICLE_RGBA[:3]), BEV_VEHICLE_RGBA[3]
    np.testing.assert_allclose(colour_at(20.5, 10.5), alpha * overlay + (1 - alpha) * OFF_ROAD_RGB, atol=3)
    for x, y in ((20.5, -10.5), (10.5, 20.5), (21.5, 10.5), (20.5, 11.5)):
        np.testing.assert_allclose(colour_at(x, y), OFF_ROAD_RGB, atol=2)
    assert magenta_pixels(frame, renderer) > 50  # the outline: 24 m at 5 px per m

    # the same figure redrawn without perception (a built-in policy) is the frame of a figure that never had any
    bare = renderer.render(plain)
    np.testing.assert_array_equal(bare, FrameRenderer(View(-32.0, 96.0, -32.0, 32.0), CAMERAS).render(plain))
    assert magenta_pixels(bare, renderer) == 0
    np.testing.assert_allclose(bare[renderer.pixel((20.5, 10.5))], OFF_ROAD_RGB, atol=2)
    np.testing.assert_allclose(bare[renderer.pixel((30.0, -16.0))], rgb(VEHICLE_COLOUR), atol=2)


def test_renderer_refuses_a_scene_of_another_layout():
    renderer = FrameRenderer(View(-32.0, 96.0, -32.0, 32.0), (3, 36, 64))
    with pytest.raises(ValueError, match=r"drawn by a renderer for"):
        renderer.render(constructed_scene(modes=False))


# ------------------------------------------------------------------ videos
def test_video_has_a_frame_per_plan_and_one_of_the_end_and_shows_the_benchmarked_episode(tmp_path):
    (video,) = film_merge("constant-velocity", tmp_path)
    assert video.path == tmp_path / "constant-velocity_merge_2000000.gif"
    frames = gif_frames(video.path)
    assert len(frames) == video.frames == video.record.steps + 1 == 7
    # the filmed episode is the benchmark's: same seed, same simulation (the expert label and drawing change nothing)
    (benchmarked,) = run_episodes(merge_tasks("constant-velocity", 1), SHORT, make_policy, workers=1)
    timing_free = lambda r: dataclasses.replace(r, planning_latency_ms=None)
    assert timing_free(video.record) == timing_free(benchmarked)
    renderer = FrameRenderer(View.of_env_config(resolve_env_configs(["merge"], SHORT)["merge"]), CAMERAS)
    assert blue_pixels(frames[0], renderer) == 0  # a built-in policy has no modes
    assert magenta_pixels(frames[0], renderer) == 0  # nor perception
    # constant velocity at 20 m/s: its plan reaches 80 m straight ahead, the ego's lane is road (grey) beside it
    np.testing.assert_allclose(frames[0][renderer.pixel((40.0, 0.0))], rgb(CHOSEN_COLOUR), atol=30)


def test_a_benchmark_without_cameras_is_filmed_with_the_default_rig(tmp_path):
    no_cameras = SHORT | {"cameras": None}
    (video,) = film_merge("constant-velocity", tmp_path, no_cameras)
    frames = gif_frames(video.path)
    assert len(frames) == 7 and frames[0].shape == (730, 729, 3)  # the same layout as with the tiny rig
    (benchmarked,) = run_episodes(merge_tasks("constant-velocity", 1, no_cameras), no_cameras, make_policy, workers=1)
    assert dataclasses.replace(video.record, planning_latency_ms=None) == dataclasses.replace(
        benchmarked, planning_latency_ms=None)  # cameras only look: the simulation is the same


@pytest.mark.slow
def test_videos_filmed_in_two_workers_are_the_in_process_ones_in_task_order(tmp_path):
    configs = resolve_env_configs(["merge"], SHORT)
    tasks = [*merge_tasks("constant-velocity", 2), *merge_tasks("idm", 1)]
    alone = write_videos(tasks, SHORT, configs, tmp_path / "alone")
    pooled = write_videos(tasks, SHORT, configs, tmp_path / "pooled", workers=2)
    assert [v.path.name for v in pooled] == [v.path.name for v in alone] == [
        "constant-velocity_merge_2000000.gif", "constant-velocity_merge_2000001.gif", "idm_merge_2000000.gif"]
    assert all(v.path.parent == tmp_path / "pooled" for v in pooled)
    timing_free = lambda r: dataclasses.replace(r, planning_latency_ms=None)  # noqa: E731
    for a, p in zip(alone, pooled):
        assert (p.frames, timing_free(p.record)) == (a.frames, timing_free(a.record))
        assert p.path.read_bytes() == a.path.read_bytes()  # the same pictures, byte for byte


@pytest.mark.parametrize("policy, steps, failure", [(RaisesAtStepTwo, 2, "RuntimeError: planner blew up"),
                                                     (NanPlan, 0, "the plan has non-finite values")])
def test_video_of_a_failing_policy_ends_with_the_state_it_failed_in(policy, steps, failure, tmp_path, monkeypatch):
    monkeypatch.setitem(registry.BUILTIN_POLICIES, "failing", policy)
    (video,) = film_merge("failing", tmp_path)
    assert video.record.failure.startswith(f"step {steps}:") and failure in video.record.failure
    assert video.record.steps == steps
    assert len(gif_frames(video.path)) == video.frames == steps + 1  # the plans it made, then where it stopped


def test_checkpoint_policy_exposes_the_modes_and_the_perception_its_plan_came_from(tiny_checkpoint, merge_env):
    policy = make_policy(f"checkpoint:{tiny_checkpoint}")
    env, observation = merge_env
    batch = {k: torch.as_tensor(np.asarray(observation[k]))[None] for k in policy.keys}
    with torch.no_grad():  # the random model classes no cell vehicle: shift its vehicle logit so that half are
        logits = policy.model(batch)["bev_logits"][0]
        others = logits[[c for c in range(len(BEV_CLASSES)) if c != VEHICLE]].amax(0)
        policy.model.bev_head.mlp[-1].bias[VEHICLE] += (others - logits[VEHICLE]).median()
        # likewise the validity logit, so that some boxes are detected and some not
        validity = policy.model(batch)["agent_logits"][0]
        policy.model.agent_decoder.box_head.mlp[-1].bias[-1] -= validity.median()
        expected = policy.model(batch)
    forwards = []
    hook = policy.model.register_forward_hook(lambda *_: forwards.append(1))
    policy.reset(env.unwrapped)
    assert policy.last_modes is None and policy.last_perception is None
    plan = policy.act(observation, env.unwrapped)
    hook.remove()
    assert len(forwards) == 1  # modes and perception come from the forward pass the plan came from
    modes = policy.last_modes
    assert modes.plans.shape == (20, 8, 3) and modes.plans.dtype == np.float32
    np.testing.assert_allclose(plan, modes.plans[modes.chosen], atol=1e-6)  # pretrain: no refinement
    perception = policy.last_perception
    boxes = expected["agent_boxes"][0].numpy()
    detected = boxes[:, 7] > 0.5
    assert 0 < detected.sum() < len(boxes)
    np.testing.assert_allclose(perception.boxes, boxes[detected], atol=1e-5)
    np.testing.assert_array_equal(perception.vehicle_cells, expected["bev_logits"][0].argmax(0).numpy() == VEHICLE)
    assert perception.vehicle_cells.shape == (128, 64) and 0.3 < perception.vehicle_cells.mean() < 0.7
    assert perception.grid == policy.model.cfg.bev
    policy.reset(env.unwrapped)
    assert policy.last_modes is None and policy.last_perception is None  # a new episode has planned nothing yet
    # PPO's actor does not keep the perception (it would fill every collected frame): its policy has none
    ppo_policy = ActorPolicy(make_actor(policy.model))
    ppo_policy.act(observation, env.unwrapped)
    assert ppo_policy.last_modes is not None and ppo_policy.last_perception is None


def test_checkpoint_video_draws_its_modes(tiny_checkpoint, tmp_path):
    overrides = SHORT | {"duration": 1}
    (video,) = film_merge(f"checkpoint:{tiny_checkpoint}", tmp_path, overrides)
    assert video.path.name.endswith("_tiny.pt_merge_2000000.gif") and video.path.parent == tmp_path
    frames = gif_frames(video.path)
    assert len(frames) == video.record.steps + 1
    renderer = FrameRenderer(View.of_env_config(resolve_env_configs(["merge"], overrides)["merge"]), CAMERAS)
    assert blue_pixels(frames[0], renderer) > 100  # 20 modes of 4 s each
    assert magenta_pixels(frames[0], renderer) > 0  # the random model's detections: small boxes near the ego
    assert blue_pixels(frames[-1], renderer) == 0  # the end state has no plan
    assert magenta_pixels(frames[-1], renderer) == 0  # nor perception


# ------------------------------------------------------------------ plots
@pytest.mark.slow
def test_plots_write_readable_charts_with_undefined_metrics_marked(tmp_path):
    from rl_veteranad.eval.plots import write_plots

    summary = summarize([record(policy="a", scenario="merge"), record(policy="a", scenario="highway", pdms=None),
                         record(policy="b", scenario="merge", route_completion=0.9, ep=0.5),
                         record(policy="b", scenario="highway", at_fault_vehicle_collisions=1)])
    paths = write_plots(summary, tmp_path)
    assert paths == [tmp_path / "plots" / "comparison.png", tmp_path / "plots" / "subscores.png"]
    for path in paths:
        with Image.open(path) as image:
            assert image.format == "PNG" and image.size == (1008, 792)  # 2 x 2 panels of 4.2 x 3.0 in at 120 dpi
            pixels = np.asarray(image.convert("RGB"))
        assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 10  # bars, labels and text, not a blank page
    with pytest.raises(ValueError, match="no policy"):
        write_plots({}, tmp_path)


def test_plots_cli_redraws_a_run_and_refuses_a_foreign_file(tmp_path, capsys):
    from rl_veteranad.eval.plots import main as plots_main

    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps({"aggregates": summarize([record()])}))
    plots_main([str(run / "metrics.json")])
    assert_picture(run / "plots" / "comparison.png", size=(1008, 792))  # its bars drawn
    (tmp_path / "other.json").write_text("[1, 2]")
    with pytest.raises(SystemExit) as exit_info:
        plots_main([str(tmp_path / "other.json")])
    assert exit_info.value.code == 2
    assert "is not the metrics.json of a veteranad evaluate run" in capsys.readouterr().err


# ------------------------------------------------------------------- CLI
@pytest.mark.slow
def test_metrics_are_identical_with_and_without_video_and_plots(tmp_path, capsys):
    common = ["--policy", "constant-velocity", "--scenarios", "merge", "--episodes", "1", "--workers", "1",
              "--out", str(tmp_path), "duration=3"]
    main(common + ["--name", "plain"])
    main(common + ["--name", "pictures", "--video", "1", "--plots"])
    plain, pictures = (json.loads((tmp_path / name / "metrics.json").read_text()) for name in ("plain", "pictures"))

    def timing_free(results):
        for rows in results["aggregates"].values():
            for metrics in rows.values():
                metrics.pop("planning_latency_ms")
        for episode in results["episodes"]:
            episode.pop("planning_latency_ms")
        return results["aggregates"], results["episodes"]

    assert timing_free(plain) == timing_free(pictures)
    assert pictures["config"]["eval"]["video"] == 1 and pictures["config"]["eval"]["plots"] is True
    assert [p.name for p in (tmp_path / "pictures" / "videos").iterdir()] == ["constant-velocity_merge_2000000.gif"]
    assert sorted(p.name for p in (tmp_path / "pictures" / "plots").iterdir()) == ["comparison.png", "subscores.png"]
    assert not (tmp_path / "plain" / "videos").exists() and not (tmp_path / "plain" / "plots").exists()
    assert "wrote 1 videos to" in capsys.readouterr().out


@pytest.mark.parametrize("video", ["2", "-1"])
def test_video_count_outside_the_benchmarked_episodes_is_one_clear_error(video, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--policy", "constant-velocity", "--episodes", "1", "--video", video, "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert f"--video {video}: films some of the benchmarked episodes, so it must lie in [0, --episodes=1]" in \
        capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


def test_film_names_the_policies_video_films_and_a_wrong_one_is_one_clear_error(tmp_path, capsys):
    common = ["--policy", "constant-velocity", "--policy", "idm", "--scenarios", "merge", "--episodes", "1",
              "--workers", "1", "--out", str(tmp_path), "duration=2"]
    main(common + ["--name", "one", "--video", "1", "--film", "idm"])
    assert [p.name for p in (tmp_path / "one" / "videos").iterdir()] == ["idm_merge_2000000.gif"]
    metrics = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert sorted(metrics["aggregates"]) == ["constant-velocity", "idm"]  # both benchmarked, one filmed
    for extra, message in ((["--video", "1", "--film", "pdm-closed"],
                            "--film pdm-closed is not an evaluated policy; name one of ['constant-velocity', 'idm']"),
                           (["--film", "idm"], "--film chooses which policies --video films; give --video N too")):
        with pytest.raises(SystemExit) as exit_info:
            main(common + ["--name", "refused", *extra])
        assert exit_info.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()
