"""Demonstration storage (rl_veteranad.data) and recording (envs.recording): bit-exact shards, resumable collection, corruption detection,
the future-plan target, config refusal and batched reading.

Collections are tiny: two scenarios, three 6 s episodes each (12 plan steps, so 5 frames an episode),
two episodes per shard, in-process unless a test says otherwise.
"""

from __future__ import annotations

import json
import os
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch
from helpers import all_frames, held_by_another_process
from highway_env.road.road import Road

import envs  # noqa: F401  (registers the scenarios)
from envs import recording
from envs.recording import kept_frames
from envs.scenarios import SCENARIOS, env_id
from policies import make_policy
from rl_veteranad.common.config import ConfigError
from rl_veteranad.data.collection import collect
from rl_veteranad.data.dataset import load_dataset
from rl_veteranad.data.identity import config_differences, env_config_hash, resolved_env_config, resolved_rig_config
from rl_veteranad.data.layout import FORMAT_VERSION, DatasetError
from rl_veteranad.data.shards import load_shard, write_shard

ENV = {"duration": 6}
RUN = {"env_overrides": ENV, "scenarios": ["highway", "merge"], "seeds_per_scenario": 3, "split": "train",
       "workers": 1, "shard_size": 2, "progress": False}
FRAMES_PER_EPISODE = 12 - 7  # 6 s = 12 plan steps; the last 4 s (8 steps) have no full future: 12 - 8 + 1


def assert_same_frames(a, b):
    assert len(a) == len(b)
    fa, fb = all_frames(a), all_frames(b)
    assert sorted(fa.keys()) == sorted(fb.keys())
    for key in fa.keys():  # noqa: SIM118 (iterating a TensorDict walks its batch, not its keys)
        assert torch.equal(fa[key], fb[key]), key


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """An uninterrupted collection: the reference the other runs must reproduce."""
    root = tmp_path_factory.mktemp("clean")
    summary = collect(root, **RUN)
    return root, summary


def copy_dataset(root, tmp_path):
    target = tmp_path / "copy"
    shutil.copytree(root, target)
    return target


# --------------------------------------------------------------------- shards
def test_shard_round_trips_bit_exactly(tmp_path):
    g = torch.Generator().manual_seed(0)
    frames = {
        "images": torch.randint(0, 256, (7, 3, 3, 9, 16), dtype=torch.uint8, generator=g),
        "future_plan": torch.randn(7, 8, 3, generator=g),
        "ego_pose": torch.randn(7, 3, generator=g, dtype=torch.float64) * 1e3,
        "seed": torch.arange(7, dtype=torch.int64) + 10**6,
        "bev_semantics": torch.randint(0, 4, (7, 128, 64), dtype=torch.uint8, generator=g),
    }
    marker = write_shard(tmp_path / "s", frames, {"name": "s", "split": "train", "scenario": "merge", "seeds": [1]})
    assert marker["frames"] == 7 and not (tmp_path / "s.tmp").exists()
    loaded = load_shard(tmp_path / "s", checksums=True)
    assert loaded.batch_size == torch.Size([7]) and sorted(loaded.keys()) == sorted(frames)
    for key, value in frames.items():
        assert loaded[key].dtype == value.dtype and torch.equal(loaded[key].as_subclass(torch.Tensor), value), key


def test_collection_stores_every_field_and_keeps_frames_with_a_full_future(clean):
    root, summary = clean
    assert (summary.shards_collected, summary.episodes_collected) == (4, 6)
    assert summary.frames_total == summary.frames_collected == 6 * FRAMES_PER_EPISODE
    dataset = load_dataset(root, "train")
    assert len(dataset) == 30 and dataset.scenarios == ["highway", "merge"]
    frame = dataset[0]
    shapes = {k: tuple(frame[k].shape) for k in frame.keys()}  # noqa: SIM118
    assert shapes == {
        "images": (3, 3, 72, 128), "camera_intrinsics": (3, 3, 3), "camera_to_ego": (3, 4, 4), "ego_status": (6,),
        "agents": (16, 8), "bev_semantics": (128, 64), "agent_boxes": (16, 8), "depth": (3, 72, 128),
        "future_plan": (8, 3),
        "expert_plan": (8, 3), "ego_pose": (3,), "scenario": (), "seed": (), "step": (),
        "ego_state": (4,), "agent_futures": (50, 24, 4), "agent_valid": (50, 24), "agent_size": (24, 2),
        "agent_static": (24,), "route_xy": (111, 2), "route_speed_limit": (111,),
    }
    assert {k for k in shapes if frame[k].dtype == torch.float64} == {
        "ego_pose", "ego_state", "agent_futures", "agent_size", "route_xy", "route_speed_limit"}
    assert frame["agent_valid"].dtype == torch.bool and frame["agent_static"].dtype == torch.bool
    assert frame["images"].dtype == torch.uint8 and frame["bev_semantics"].dtype == torch.uint8
    # the depth label of the cameras, stored with the frame: as many pixels as the images, in metres or inf (sky)
    assert frame["depth"].dtype == torch.float16 and frame["depth"].shape == frame["images"].shape[:1] + frame[
        "images"].shape[2:]
    finite = frame["depth"][torch.isfinite(frame["depth"])].float()
    assert len(finite) and finite.min() > 0.1
    everything = all_frames(dataset)
    # ordered by scenario, seed, step; steps 0..4 of each episode (12 steps, the last 8 have no 4 s future)
    expected = [(SCENARIOS.index(s), seed, step) for s in ("highway", "merge") for seed in range(3)
                for step in range(FRAMES_PER_EPISODE)]
    got = list(zip(everything["scenario"].tolist(), everything["seed"].tolist(), everything["step"].tolist()))
    assert got == expected
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["format_version"] == FORMAT_VERSION == 3 and manifest["expert"] == "pdm-closed"
    assert manifest["future_agents"] == 24 and manifest["future_horizon"] == pytest.approx(4.9)
    assert sorted(manifest["shards"]) == ["train-highway-0000000-0000001", "train-highway-0000002-0000002",
                                          "train-merge-0000000-0000001", "train-merge-0000002-0000002"]
    record = manifest["shards"]["train-merge-0000000-0000001"]
    assert (record["scenario"], record["split"], record["seeds"], record["frames"], record["expert"]) == (
        "merge", "train", [0, 1], 10, "pdm-closed")


def test_a_step_cut_short_by_a_crash_drops_its_frames():
    assert kept_frames([0.5] * 12) == [0, 1, 2, 3, 4]
    assert kept_frames([0.5] * 7) == []
    # a collision 0.3 s into step 12: the frame whose future ends with it has no pose at +4 s
    assert kept_frames([0.5] * 11 + [0.3]) == [0, 1, 2, 3]


def test_future_plan_is_what_the_expert_drove_in_the_frames_ego_frame(clean):
    """Re-drive highway seed 1 here, log the world poses, and rotate them by hand (no envs.frames)."""
    root, _ = clean
    env = gym.make(env_id("highway"), config=ENV)
    observation, info = env.reset(seed=1)
    base, expert = env.unwrapped, make_policy("pdm-closed")
    expert.reset(base)
    poses, observations, infos, plans = [], [observation], [info], []
    done = False
    while not done:
        poses.append((*base.vehicle.position, base.vehicle.heading))
        plans.append(expert.act(observation, base))
        observation, _, terminated, truncated, info = env.step(plans[-1])
        observations.append(observation)
        infos.append(info)
        done = terminated or truncated
    poses.append((*base.vehicle.position, base.vehicle.heading))
    poses = np.array(poses)
    env.close()

    dataset = load_dataset(root, "train", scenarios=["highway"])
    frames = all_frames(dataset)
    rows = torch.nonzero(frames["seed"] == 1).reshape(-1)
    assert frames["step"][rows].tolist() == list(range(FRAMES_PER_EPISODE))
    for row in rows.tolist():
        t = int(frames["step"][row])
        x0, y0, h0 = poses[t]
        future = poses[t + 1: t + 9]
        dx, dy = future[:, 0] - x0, future[:, 1] - y0
        # highway-env's world y points to the right of travel: ego left = -(world lateral)
        forward = np.cos(h0) * dx + np.sin(h0) * dy
        left = np.sin(h0) * dx - np.cos(h0) * dy
        heading = np.angle(np.exp(-1j * (future[:, 2] - h0)))  # counter-clockwise, wrapped
        expected = np.stack([forward, left, heading], axis=1)
        np.testing.assert_allclose(frames["future_plan"][row].numpy(), expected, atol=2e-5, rtol=1e-6)
        np.testing.assert_array_equal(frames["expert_plan"][row].numpy(), plans[t])
        np.testing.assert_array_equal(frames["ego_pose"][row].numpy(), poses[t])
        for key in ("images", "ego_status", "agents", "camera_intrinsics", "camera_to_ego"):
            np.testing.assert_array_equal(frames[key][row].numpy(), observations[t][key], err_msg=key)
        for key in ("bev_semantics", "agent_boxes"):
            np.testing.assert_array_equal(frames[key][row].numpy(), infos[t][key], err_msg=key)
    # the ego starts at 25 m/s on a straight highway: 4 s ahead lies far forward, nearly straight
    final = frames["future_plan"][rows[0], -1]
    assert 50 < float(final[0]) < 120 and abs(float(final[1])) < 5


def test_agent_futures_and_route_are_the_logged_simulator_states(clean, monkeypatch):
    """Re-drive highway seed 1 logging every object after every simulation step (a class-level hook on
    highway-env's Road.step, checked against direct reads at plan steps), pick each frame's 24 nearest objects
    in perception range by hand, and compare with the stored open-loop fields."""
    root, _ = clean
    log = []  # per simulation step: {id: (object, x, y, heading, speed)} of every object but the ego

    def snapshot(road, ego):
        return {id(o): (o, *o.position, o.heading, o.speed) for o in road.vehicles + road.objects if o is not ego}

    env = gym.make(env_id("highway"), config=ENV)
    observation, _ = env.reset(seed=1)
    base, expert = env.unwrapped, make_policy("pdm-closed")
    original = Road.step

    def logged(road, dt):
        original(road, dt)
        log.append(snapshot(road, base.vehicle))

    monkeypatch.setattr(Road, "step", logged)
    expert.reset(base)
    log.append(snapshot(base.road, base.vehicle))
    egos, routes, done = [base.vehicle.state], [(base.route, base.route_s)], False
    while not done:
        observation, _, terminated, truncated, _ = env.step(expert.act(observation, base))
        done = terminated or truncated
        assert len(log) - 1 == base.steps == 5 * (len(egos))
        direct = snapshot(base.road, base.vehicle)  # no hook: the objects as they are after the plan step
        assert {k: v[1:] for k, v in direct.items()} == {k: v[1:] for k, v in log[-1].items()}
        egos.append(base.vehicle.state)
        routes.append((base.route, base.route_s))
    monkeypatch.undo()
    env.close()

    frames = all_frames(load_dataset(root, "train", scenarios=["highway"]))
    rows = torch.nonzero(frames["seed"] == 1).reshape(-1).tolist()
    for row in rows:
        t = int(frames["step"][row])
        ego = egos[t]
        np.testing.assert_array_equal(frames["ego_state"][row].numpy(), ego)
        np.testing.assert_array_equal(frames["ego_state"][row, :3].numpy(), frames["ego_pose"][row].numpy())
        start = 5 * t
        distance = {k: np.hypot(v[1] - ego[0], v[2] - ego[1]) for k, v in log[start].items()}
        chosen = sorted((k for k in distance if distance[k] < 80.0), key=distance.get)[:24]
        assert 0 < len(chosen)
        expected = np.zeros((50, 24, 4))
        valid = np.zeros((50, 24), dtype=bool)
        for k in range(50):
            if start + k < len(log):
                for a, key in enumerate(chosen):
                    if key in log[start + k]:
                        expected[k, a] = log[start + k][key][1:]
                        valid[k, a] = True
        np.testing.assert_array_equal(frames["agent_valid"][row].numpy(), valid)
        np.testing.assert_array_equal(frames["agent_futures"][row].numpy(), expected)
        sizes = np.zeros((24, 2))
        sizes[: len(chosen)] = [(log[start][key][0].LENGTH, log[start][key][0].WIDTH) for key in chosen]
        np.testing.assert_array_equal(frames["agent_size"][row].numpy(), sizes)
        assert not frames["agent_static"][row].any()  # highway-env's highway has no obstacles
        # the episode (12 plan steps = 60 simulation steps) ends 4 s after the last frame: its 4.0-4.9 s tail is
        # invalid; earlier frames see every chosen car throughout (nothing leaves a highway)
        tail = start + 49 > 60
        assert frames["agent_valid"][row, :, : len(chosen)].all().item() is not tail
        assert frames["agent_valid"][row, : 61 - start, : len(chosen)].all()
        route, route_s = routes[t]
        first = max(route_s - 20.0, 0.0)
        np.testing.assert_allclose(frames["route_xy"][row].numpy(),
                                   np.stack([route.pose_at(first + 2.0 * k)[0] for k in range(111)]), atol=1e-9)
        np.testing.assert_allclose(np.diff(frames["route_xy"][row, :, 0].numpy()), 2.0, atol=1e-9)  # straight road
        np.testing.assert_array_equal(frames["route_speed_limit"][row].numpy(), np.full(111, 30.0))


def test_the_traffic_log_sees_every_simulation_step_through_the_env_hook_and_patches_nothing(monkeypatch):
    env = gym.make(env_id("merge"), config={**ENV, "cameras": None, "compute_labels": False})
    observation, _ = env.reset(seed=0)
    base = env.unwrapped
    attributes = set(vars(base.road))
    direct = []  # every object's state as each road step ends, read by a class-level wrapper of Road.step
    original = Road.step

    def wrapped(road, dt):
        original(road, dt)
        direct.append({id(o): (*o.position, o.heading, o.speed) for o in base.nearby_objects(np.inf)})

    monkeypatch.setattr(Road, "step", wrapped)
    log = recording.TrafficLog(base)
    base.add_substep_callback(log.record)
    expert = make_policy("idm")
    expert.reset(base)
    try:
        for _ in range(3):
            observation, *_ = env.step(expert.act(observation, base))
            assert len(log.states) - 1 == base.steps
            assert set(vars(base.road)) == attributes  # nothing shadows a method of the road
    finally:
        base.remove_substep_callback(log.record)
    assert base.steps == 3 * base.substeps == len(direct)
    assert [{k: tuple(v) for k, v in states.items()} for states in log.states[1:]] == direct
    env.close()


def test_an_object_that_leaves_stays_invalid_and_the_episode_end_is_invalid():
    log = object.__new__(recording.TrafficLog)  # only the states: no env needed
    present = (1.0, 2.0, 0.1, 5.0)
    log.states = [{7: present, 8: present}, {7: present}, {7: present, 8: present}]
    states, valid = log.futures(0, [8, 7], 5)
    assert valid.tolist() == [[True, True], [False, True], [False, True], [False, False], [False, False]]
    assert (states[~valid] == 0).all() and (states[valid] == present).all()


def test_an_older_format_or_other_future_agents_is_refused(clean, tmp_path):
    root = copy_dataset(clean[0], tmp_path)
    manifest = json.loads((root / "manifest.json").read_text())
    with pytest.raises(DatasetError, match=r"keeps the logged futures of 24 agents a frame, this run asks for 8"):
        collect(root, **RUN, future_agents=8)
    (root / "manifest.json").write_text(json.dumps({**manifest, "format_version": 1}))
    message = (r"has format version 1, this code reads version 3 \(version 2 added the fields open-loop PDMS "
               r"scoring needs .*agent_futures.*; version 3 added the cameras' depth label .*\): collect it again "
               r"into a new --data dir")
    with pytest.raises(DatasetError, match=message):
        load_dataset(root, "train")
    with pytest.raises(DatasetError, match=message):
        collect(root, **RUN)
    (root / "manifest.json").write_text(json.dumps({**manifest, "format_version": 2}))  # before the depth label
    with pytest.raises(DatasetError, match=r"format version 2, this code reads version 3 \(version 3 added the "
                                           r"cameras' depth label"):
        load_dataset(root, "train")


# --------------------------------------------------------------- resumption
def test_interrupted_collection_resumes_to_the_same_frames(clean, tmp_path):
    clean_root, _ = clean
    root = tmp_path / "resumed"

    def interrupt(record):
        raise KeyboardInterrupt  # as Ctrl-C right after the first shard was recorded

    with pytest.raises(KeyboardInterrupt):
        collect(root, **RUN, on_shard=interrupt)
    manifest = json.loads((root / "manifest.json").read_text())
    assert len(manifest["shards"]) == 1
    first = next(iter(manifest["shards"]))
    # what a kill leaves behind: a half-written shard, and a complete shard that the manifest does not list
    # (killed between the rename and the manifest update)
    unrecorded = "train-merge-0000000-0000001" if first != "train-merge-0000000-0000001" else \
        "train-highway-0000000-0000001"
    shutil.copytree(clean_root / "shards" / unrecorded, root / "shards" / unrecorded)
    half = root / "shards" / "train-merge-0000002-0000002.tmp"
    shutil.copytree(clean_root / "shards" / "train-merge-0000002-0000002", half)
    (half / "shard.json").unlink()
    os.truncate(half / "images.memmap", 1000)

    summary = collect(root, **RUN)
    assert summary.shards_skipped == 2 and summary.shards_collected == 2  # the recorded one and the adopted one
    assert any("adopting" in note for note in summary.notes)
    assert any("half-written" in note for note in summary.notes)
    assert not list((root / "shards").glob("*.tmp"))
    assert summary.frames_total == 30
    assert_same_frames(load_dataset(root, "train"), load_dataset(clean_root, "train"))
    again = collect(root, **RUN)  # complete: nothing to do
    assert (again.shards_collected, again.shards_skipped, again.frames_total) == (0, 4, 30)


def _truncate(shard):
    os.truncate(shard / "images.memmap", (shard / "images.memmap").stat().st_size // 2)


def _delete(shard):
    (shard / "future_plan.memmap").unlink()


def _unmark(shard):
    (shard / "shard.json").unlink()


def _miscount(shard):
    manifest_path = shard.parents[1] / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["shards"][shard.name]["frames"] += 1
    manifest_path.write_text(json.dumps(manifest))


@pytest.mark.parametrize("damage, message", [
    (_truncate, r"truncated: file images\.memmap has \d+ bytes, \d+ were written"),
    (_delete, r"truncated: file future_plan\.memmap is missing"),
    (_unmark, r"incomplete: its completion marker shard\.json is missing"),
    (_miscount, r"the manifest says frames=11, the shard's marker says 10"),
])
def test_a_damaged_shard_is_refused_on_load_and_redone_on_resume(clean, tmp_path, damage, message):
    clean_root, _ = clean
    root = copy_dataset(clean_root, tmp_path)
    damage(root / "shards" / "train-highway-0000000-0000001")
    with pytest.raises(DatasetError, match="shard train-highway-0000000-0000001.*" + message):
        load_dataset(root, "train")
    summary = collect(root, **RUN)
    assert summary.shards_collected == 1 and any("redoing train-highway-0000000-0000001" in n for n in summary.notes)
    assert_same_frames(load_dataset(root, "train"), load_dataset(clean_root, "train"))


def test_changed_content_is_caught_by_checksums(clean, tmp_path):
    root = copy_dataset(clean[0], tmp_path)
    path = root / "shards" / "train-merge-0000002-0000002" / "future_plan.memmap"
    content = bytearray(path.read_bytes())
    content[0] ^= 0xFF
    path.write_bytes(bytes(content))
    load_dataset(root, "train")  # sizes are intact: the fast check passes
    with pytest.raises(DatasetError, match="corrupt: the content of future_plan.memmap changed"):
        load_dataset(root, "train", checksums=True)


def test_missing_or_corrupt_manifest_and_missing_split_are_clear_errors(clean, tmp_path):
    with pytest.raises(DatasetError, match="no demonstrations at .*manifest.json is missing"):
        load_dataset(tmp_path / "nothing")
    with pytest.raises(DatasetError, match="no complete 'val' shards"):
        load_dataset(clean[0], "val")
    root = copy_dataset(clean[0], tmp_path)
    (root / "manifest.json").write_text('{"format_version": 1, "shards": {')
    with pytest.raises(DatasetError, match="manifest .* is corrupt"):
        load_dataset(root)
    with pytest.raises(DatasetError, match="manifest .* is corrupt"):
        collect(root, **RUN)


# ------------------------------------------------------------- config identity
@pytest.mark.parametrize("override, difference", [
    ({"cameras": None}, r"cameras: rig tiny -> None"),
    ({"bev": {"resolution": 0.5}}, r"bev\.resolution: 1\.0 -> 0\.5"),
])
def test_a_dataset_from_another_env_or_rig_config_is_refused_by_name(clean, override, difference):
    root, _ = clean
    before = (root / "manifest.json").read_bytes()
    manifest = json.loads(before)
    run = {**RUN, "env_overrides": {**ENV, **override}}
    with pytest.raises(DatasetError) as error:
        collect(root, **run)
    text = str(error.value)
    assert f"dataset at {root} was collected with env config hash {manifest['env_config_hashes']['highway']}" in text
    assert "this run uses" in text and "use a new --data dir" in text
    assert len(__import__("re").findall(difference, text)) == 1
    assert (root / "manifest.json").read_bytes() == before  # refused before anything was written


def test_other_scenarios_experts_and_reader_configs_are_refused(clean):
    root, _ = clean
    with pytest.raises(DatasetError, match=r"collected for scenarios \['highway', 'merge'\], this run also asks "
                                           r"for \['roundabout'\]"):
        collect(root, **{**RUN, "scenarios": ["merge", "roundabout"]})
    with pytest.raises(DatasetError, match="collected with expert 'pdm-closed', this run uses 'idm'"):
        collect(root, **RUN, expert="idm")
    other = gym.make(env_id("merge"), config={**ENV, "cameras": None}).unwrapped.config
    with pytest.raises(DatasetError, match="cameras=tiny.*cameras=None"):
        load_dataset(root, "train", env_configs={"merge": other})
    same = gym.make(env_id("merge"), config=ENV).unwrapped.config
    assert len(load_dataset(root, "train", env_configs={"merge": same})) == 30


def test_env_config_hash_covers_the_rig_content_and_ignores_display_keys():
    config = gym.make(env_id("merge")).unwrapped.config
    base = env_config_hash(config)
    assert env_config_hash({**config, "screen_width": 1234, "offscreen_rendering": False}) == base
    assert env_config_hash({**config, "duration": 7}) != base
    rig = resolved_rig_config("tiny")["config"]
    inline = json.loads(json.dumps(rig))
    assert env_config_hash({**config, "cameras": inline}) != base  # the rig's name is part of its identity too
    wider = json.loads(json.dumps(rig))
    wider["cameras"][0]["width"] = 256
    assert env_config_hash({**config, "cameras": wider}) != env_config_hash({**config, "cameras": inline})
    diffs = config_differences(resolved_env_config({**config, "cameras": inline}),
                               resolved_env_config({**config, "cameras": wider}))
    assert diffs == ["cameras.config.cameras[0].width: 128 -> 256"]
    named = resolved_env_config(config)
    renamed = {**named, "cameras": {**named["cameras"], "name": "paper"}, "extra": 1}
    assert config_differences(named, renamed) == ["cameras: rig tiny -> rig paper", "extra: <absent> -> 1"]


# ---------------------------------------------------------------- reading
def test_batched_access_matches_single_frames_across_shards(clean):
    dataset = load_dataset(clean[0], "train")
    index = torch.tensor([29, 0, 9, 10, 10, -1, 17])
    batch = dataset.get_batch(index)
    assert batch.batch_size == torch.Size([7])
    for i, j in enumerate(index.tolist()):
        single = dataset[j]
        for key in batch.keys():  # noqa: SIM118
            assert torch.equal(batch[key][i], single[key].as_subclass(torch.Tensor)), (key, j)
    assert dataset[-1]["seed"] == 2 and dataset[-1]["scenario"] == SCENARIOS.index("merge")
    with pytest.raises(IndexError):
        dataset.get_batch([30])
    loader = torch.utils.data.DataLoader(dataset, batch_size=8, shuffle=False, collate_fn=lambda b: b)
    batches = list(loader)
    assert [len(b) for b in batches] == [8, 8, 8, 6]
    assert torch.equal(torch.cat([b["step"] for b in batches]), all_frames(dataset)["step"])
    plans = dataset.column("future_plan")
    assert plans.shape == (30, 8, 3) and torch.equal(plans, all_frames(dataset)["future_plan"])


@pytest.mark.slow
def test_parallel_workers_write_the_same_dataset(clean, tmp_path):
    summary = collect(tmp_path / "parallel", **{**RUN, "workers": 2})
    assert summary.shards_collected == 4
    assert_same_frames(load_dataset(tmp_path / "parallel", "train"), load_dataset(clean[0], "train"))


def test_frames_with_nobody_in_range_are_kept_with_empty_agent_futures():
    env = gym.make("veteranad/roundabout-v0", config={"vehicles_count": 0, "duration": 6})
    frames, summary = recording.run_expert_episode(env, make_policy("pdm-closed"), "roundabout", 0)
    assert summary["max_agents_in_range"] == 0 and summary["frames"] == len(frames["ego_state"]) > 0
    assert not frames["agent_valid"].any() and not frames["agent_futures"].any()
    assert np.isfinite(frames["route_xy"]).all() and (frames["route_speed_limit"] > 0).all()


def test_more_episodes_of_one_scenario_extend_a_dataset_by_that_scenario_only(clean, tmp_path):
    root = copy_dataset(clean[0], tmp_path)
    summary = collect(root, **{**RUN, "seeds_per_scenario": {"highway": 3, "merge": 4}})
    assert (summary.episodes_collected, summary.frames_collected) == (1, FRAMES_PER_EPISODE)  # merge seed 3 alone
    for scenario, seeds in (("highway", [0, 1, 2]), ("merge", [0, 1, 2, 3])):
        frames = all_frames(load_dataset(root, "train", scenarios=[scenario]))
        assert sorted(set(frames["seed"].tolist())) == seeds
    with pytest.raises(ConfigError, match=r"seeds_per_scenario names \['highway'\], the scenarios are "
                                          r"\['highway', 'merge'\]"):
        collect(root, **{**RUN, "seeds_per_scenario": {"highway": 3}})


def test_plan_noise_perturbs_what_the_expert_drives_but_not_what_it_planned(clean, tmp_path):
    noisy_root = tmp_path / "noisy"
    collect(noisy_root, **{**RUN, "scenarios": ["highway"], "seeds_per_scenario": 1, "plan_noise": 0.05})
    noisy = all_frames(load_dataset(noisy_root, "train"))
    plain = all_frames(load_dataset(clean[0], "train", scenarios=["highway"]))
    plain = plain[plain["seed"] == 0]
    # the same reset: the first frame and the expert's first plan are the clean episode's
    assert torch.equal(noisy["images"][0], plain["images"][0])
    assert torch.allclose(noisy["expert_plan"][0], plain["expert_plan"][0])
    # the first plan was executed rotated: the driven future leaves the plan, and the later frames differ
    assert not torch.allclose(noisy["future_plan"][0], plain["future_plan"][0], atol=0.05)
    assert not torch.equal(noisy["images"][2], plain["images"][2])
    # what the expert planned from the perturbed states stays a plausible forward plan
    assert (noisy["expert_plan"][:, -1, 0] > 10.0).all()
    with pytest.raises(DatasetError, match="collected with plan_noise 0.05, this run asks for 0.0"):
        collect(noisy_root, **{**RUN, "scenarios": ["highway"], "seeds_per_scenario": 2})


def test_a_rotated_plan_turns_every_pose_about_the_ego():
    plan = np.array([[10.0, 0.0, 0.0], [20.0, 1.0, 0.1]], dtype=np.float32)
    assert np.array_equal(recording.perturbed(plan, 0.0), plan)
    turned = recording.perturbed(plan, np.pi / 2)
    np.testing.assert_allclose(turned, [[0.0, 10.0, np.pi / 2], [-1.0, 20.0, 0.1 + np.pi / 2]], atol=1e-5)
    assert turned.dtype == np.float32


def test_a_second_collection_into_a_dataset_being_collected_is_refused(tmp_path):
    with held_by_another_process(tmp_path):
        with pytest.raises(DatasetError, match=f"another collection is writing to {tmp_path}; wait for it or use "
                                               "another --data dir"):
            collect(tmp_path, scenarios=["merge"], seeds_per_scenario=1, progress=False)
        assert list(tmp_path.iterdir()) == []  # no manifest, no shard
    summary = collect(tmp_path, {"duration": 2}, scenarios=["merge"], seeds_per_scenario=1, progress=False)
    assert summary.episodes_collected == 1
