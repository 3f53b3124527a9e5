"""K-means anchors (rl_veteranad.data.anchors): reproducible, the right shape and headings, exact save/load,
clear errors for missing or bad files, a plot, and the end-to-end fit on collected demonstrations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import assert_picture

from rl_veteranad.data.anchors import (
    AnchorsError,
    anchors_path,
    build_anchors,
    fit_anchors,
    load_anchors,
    plot_anchors,
    read_anchors,
    save_anchors,
)
from rl_veteranad.model.veteranad import ModelInputError, check_anchors

TIMES = np.arange(1, 9) * 0.5


def arc(speed: float, yaw_rate: float) -> np.ndarray:
    """(8, 3) ego-frame poses of constant speed and yaw rate (x forward, y left, heading ccw)."""
    heading = yaw_rate * TIMES
    if abs(yaw_rate) < 1e-9:
        x, y = speed * TIMES, np.zeros_like(TIMES)
    else:
        radius = speed / yaw_rate
        x, y = radius * np.sin(heading), radius * (1 - np.cos(heading))
    return np.stack([x, y, heading], axis=1)


FAMILIES = [(25.0, 0.0), (8.0, 0.4), (8.0, -0.4), (3.0, 0.0)]  # straight fast, left, right, creeping


def family_plans(per_family: int = 60, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    plans, labels = [], []
    for k, (speed, yaw_rate) in enumerate(FAMILIES):
        for _ in range(per_family):
            plans.append(arc(speed * (1 + 0.03 * rng.normal()), yaw_rate + 0.01 * rng.normal()))
            labels.append(k)
    return np.array(plans), np.array(labels)


def test_anchors_are_reproducible_with_a_seed_and_shaped_m_8_3():
    plans = torch.from_numpy(family_plans()[0]).float()
    a, inertia = fit_anchors(plans, num_anchors=6, seed=3, n_init=4)
    b, _ = fit_anchors(plans, num_anchors=6, seed=3, n_init=4)
    c, _ = fit_anchors(plans, num_anchors=6, seed=4, n_init=1)  # another seed: allowed to differ
    assert a.shape == (6, 8, 3) and a.dtype == torch.float32 and c.shape == (6, 8, 3)
    assert torch.equal(a, b)
    # the inertia is the k-means objective: squared distances [m^2] of the plans' (x, y) to their nearest anchor
    xy, centres = plans[:, :, :2].reshape(len(plans), 1, -1), a[:, :, :2].reshape(1, 6, -1)
    assert inertia == pytest.approx(((xy - centres) ** 2).sum(-1).min(1).values.sum().item(), rel=1e-4)
    # sorted by final lateral offset, then forward distance
    final = a[:, -1].numpy()
    assert all((final[i, 1], final[i, 0]) <= (final[i + 1, 1], final[i + 1, 0]) for i in range(5))


def test_anchors_recover_the_modes_and_take_the_mean_heading():
    plans, labels = family_plans()
    anchors, _ = fit_anchors(plans, num_anchors=4, seed=0, n_init=4)
    for k in range(4):
        members = plans[labels == k]
        mean = members.mean(axis=0)
        nearest = int(np.argmin(np.abs(anchors[:, :, :2].numpy() - mean[None, :, :2]).sum(axis=(1, 2))))
        np.testing.assert_allclose(anchors[nearest, :, :2].numpy(), mean[:, :2], atol=1e-4)
        circular = np.arctan2(np.sin(members[:, :, 2]).mean(0), np.cos(members[:, :, 2]).mean(0))
        np.testing.assert_allclose(anchors[nearest, :, 2].numpy(), circular, atol=1e-5)
    left = anchors[int(np.argmax(anchors[:, -1, 1]))]
    assert left[-1, 2] > 1.0  # turning left: y > 0 and heading counter-clockwise


def test_circular_mean_heading_does_not_average_across_pi():
    plans = np.zeros((40, 8, 3))
    plans[:, :, 0] = TIMES * 10 + np.linspace(0, 0.1, 40)[:, None]
    plans[:, :, 2] = np.where(np.arange(40) % 2 == 0, np.pi - 0.05, -np.pi + 0.05)[:, None]
    anchors, _ = fit_anchors(plans, num_anchors=1, seed=0, n_init=1)
    assert np.allclose(np.abs(anchors[0, :, 2].numpy()), np.pi, atol=1e-6)  # arithmetic mean would give 0


def test_too_few_distinct_plans_or_bad_shapes_are_refused():
    with pytest.raises(ValueError, match="20 anchors need at least 20 distinct plans, got 1"):
        fit_anchors(np.zeros((50, 8, 3)), num_anchors=20)
    with pytest.raises(ValueError, match=r"shape \(N, 8, 3\)"):
        fit_anchors(np.zeros((50, 8, 2)), num_anchors=2)
    bad = family_plans()[0]
    bad[3, 2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        fit_anchors(bad, num_anchors=2)


def test_save_load_round_trip_is_exact(tmp_path):
    anchors, inertia = fit_anchors(family_plans()[0], num_anchors=5, seed=1, n_init=2)
    path = tmp_path / "data" / "anchors.pt"
    saved = save_anchors(path, anchors, seed=1, n_init=2, num_plans=240, env_config_hash="abc123", inertia=inertia)
    assert not path.with_name("anchors.pt.tmp").exists()
    loaded = load_anchors(path, num_anchors=5, env_config_hash="abc123")
    assert torch.equal(loaded["anchors"], anchors) and loaded["anchors"].dtype == torch.float32
    assert {k: v for k, v in loaded.items() if k != "anchors"} == {k: v for k, v in saved.items() if k != "anchors"}
    assert (loaded["num_anchors"], loaded["seed"], loaded["num_plans"], loaded["env_config_hash"]) == (
        5, 1, 240, "abc123")
    assert torch.equal(load_anchors(tmp_path / "data")["anchors"], anchors)  # the dataset dir names the file too
    assert torch.equal(torch.load(path, weights_only=True)["anchors"], anchors)  # plain types only


def test_missing_corrupt_or_mismatched_anchor_files_are_clear_errors(tmp_path):
    with pytest.raises(AnchorsError, match="no anchors at .*anchors.pt: fit them"):
        load_anchors(tmp_path / "anchors.pt")
    anchors, _ = fit_anchors(family_plans()[0], num_anchors=4, seed=0, n_init=1)
    path = save_anchors(tmp_path / "anchors.pt", anchors, seed=0, n_init=1, num_plans=240, env_config_hash="h1")
    path = tmp_path / "anchors.pt"
    with pytest.raises(AnchorsError, match="holds 4 anchors, 20 were asked for"):
        load_anchors(path, num_anchors=20)
    with pytest.raises(AnchorsError, match="env config hash h1, this dataset has h2"):
        load_anchors(path, env_config_hash="h2")
    content = path.read_bytes()
    path.write_bytes(content[: len(content) // 2])
    with pytest.raises(AnchorsError, match="is corrupt or not an anchors file"):
        load_anchors(path)
    path.write_bytes(b"not a torch file at all")
    with pytest.raises(AnchorsError, match="is corrupt or not an anchors file"):
        load_anchors(path)
    torch.save({"format_version": 1, "anchors": torch.zeros(4, 8, 2), "num_anchors": 4}, path)
    with pytest.raises(AnchorsError, match=r"anchors have shape \(4, 8, 2\), expected .* = \(M, 8, 3\)"):
        load_anchors(path)
    torch.save({"weights": torch.zeros(3)}, path)
    with pytest.raises(AnchorsError, match="no 'anchors' entry"):
        load_anchors(path)


def test_read_anchors_takes_a_record_a_checkpoint_or_a_bare_tensor_as_float32(tmp_path):
    anchors, _ = fit_anchors(family_plans()[0], num_anchors=4, seed=0, n_init=1)
    save_anchors(tmp_path / "anchors.pt", anchors, seed=0, n_init=1, num_plans=240, env_config_hash="h")
    torch.save({"kind": "pretrain", "anchors": anchors}, tmp_path / "checkpoint.pt")
    torch.save(anchors.double(), tmp_path / "bare.pt")
    for name in ("anchors.pt", "checkpoint.pt", "bare.pt"):
        read = read_anchors(tmp_path / name)
        assert read.dtype == torch.float32 and torch.equal(read, anchors), name
    assert torch.equal(read_anchors(tmp_path), anchors)  # a dataset directory names its anchors.pt
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    with pytest.raises(AnchorsError, match="has no 'anchors' entry"):
        read_anchors(tmp_path / "other.pt")
    torch.save(torch.zeros(4, 6, 3), tmp_path / "short.pt")
    with pytest.raises(AnchorsError, match=r"short.pt: anchors have shape \(4, 6, 3\)"):
        read_anchors(tmp_path / "short.pt")
    with pytest.raises(AnchorsError, match="no anchors at"):
        read_anchors(tmp_path / "absent.pt")


def test_check_anchors_gives_a_float32_copy_of_a_finite_tensor_of_the_expected_shape():
    anchors = torch.arange(48, dtype=torch.float64).reshape(2, 8, 3)
    checked = check_anchors(anchors, 2, 8, "")
    assert checked.dtype == torch.float32 and torch.equal(checked, anchors.float())
    checked[0, 0, 0] = -1.0
    assert anchors[0, 0, 0] == 0.0  # a copy, not a view
    assert check_anchors(anchors, None, 8, "").shape == (2, 8, 3)  # modes None: any number of them
    with pytest.raises(ModelInputError, match=r"shape \(2, 8, 3\), expected \(modes, steps, 3\) = \(3, 8, 3\); fix"):
        check_anchors(anchors, 3, 8, "; fix")
    for bad in (torch.zeros(0, 8, 3), torch.zeros(8, 3), [[0.0] * 3] * 8):
        with pytest.raises(ModelInputError, match="anchors have shape"):
            check_anchors(bad, None, 8, "")
    anchors[1, 2, 0] = float("nan")
    with pytest.raises(ModelInputError, match="NaN or infinite"):
        check_anchors(anchors, 2, 8, "")


def test_plot_is_written_to_the_run_dir(tmp_path):
    plans = family_plans()[0]
    anchors, _ = fit_anchors(plans, num_anchors=4, seed=0, n_init=1)
    out = plot_anchors(anchors, tmp_path / "run", plans=plans)
    assert out == tmp_path / "run" / "anchors.png"
    assert_picture(out)  # a PNG with the anchors drawn in colour over the grey plans


def test_build_anchors_from_collected_demonstrations(tmp_path):
    from rl_veteranad.data import collect, load_dataset

    data_dir = tmp_path / "demos"
    collect(data_dir, {"duration": 6}, scenarios=["merge"], seeds_per_scenario=2, shard_size=2, progress=False)
    config = {"num_anchors": 3, "seed": 0, "n_init": 2}
    record = build_anchors(data_dir, config, run_dir=tmp_path / "run")
    dataset = load_dataset(data_dir, "train")
    assert record["num_plans"] == len(dataset) == 10 and record["env_config_hash"] == dataset.env_config_hash
    expected, _ = fit_anchors(dataset.column("future_plan"), 3, 0, 2)
    assert torch.equal(record["anchors"], expected)
    assert torch.equal(load_anchors(anchors_path(data_dir), 3, dataset.env_config_hash)["anchors"], expected)
    assert_picture(tmp_path / "run" / "anchors.png")
    mtime = anchors_path(data_dir).stat().st_mtime_ns
    assert torch.equal(build_anchors(data_dir, config)["anchors"], expected)  # same settings: reused, not refitted
    assert anchors_path(data_dir).stat().st_mtime_ns == mtime
