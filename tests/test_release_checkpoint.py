"""benchmarks/release_checkpoint.py: shipped checkpoints without training state, each with its manifest; and every
checkpoint shipped under results/ matches its manifest."""

import json
from pathlib import Path

import pytest
import torch
from helpers import load_benchmark, make_model

from rl_veteranad.common.checkpoint import CheckpointError, load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
release_checkpoint = load_benchmark("release_checkpoint")

MANIFEST_KEYS = {"checkpoint", "kind", "planner", "command", "git_revision", "env_steps", "wall_s", "machine",
                 "bytes", "sha256"}


def ppo_run(run_dir: Path, init: str = "x.pt", planner_seed: int = 0) -> Path:
    """A PPO run directory as rl_veteranad.train.ppo leaves it: best.pt at 2048 frames, run.json, history.json;
    its planner make_model(planner_seed)."""
    run_dir.mkdir()
    model = make_model(planner_seed)
    save_checkpoint(run_dir / "best.pt", {
        "kind": "ppo", "planner": "veteranad", "model_config": model.config, "model_state": model.state_dict(),
        "anchors": model.anchors, "actor_state": {"log_std": torch.zeros(3)}, "frames": 2048, "iteration": 2,
        "optimizer_state": {"state": {}, "param_groups": []}, "scheduler_state": {"last_epoch": 4},
        "reference": {"init": "x.pt"}})
    (run_dir / "run.json").write_text(json.dumps({
        "command": ["python", "-m", "rl_veteranad.train.ppo", "--init", init], "git_revision": "abc123",
        "machine": {"cpus": 2, "torch": torch.__version__}, "init": init}))
    # 1024 frames at 10 fps, 1024 at 20 fps: 153.6 s up to the checkpoint; the third iteration comes after it
    history = [{"frames": 1024, "fps": 10.0}, {"frames": 2048, "fps": 20.0}, {"frames": 3072, "fps": 1.0}]
    (run_dir / "history.json").write_text(json.dumps({"train": history, "val": []}))
    return run_dir / "best.pt"


def test_a_released_ppo_checkpoint_drops_the_training_state_and_says_where_it_came_from(tmp_path):
    source = ppo_run(tmp_path / "run")
    out = tmp_path / "shipped" / "best.pt"
    assert release_checkpoint.main([str(source), "--out", str(out)]) == 0
    released = load_checkpoint(out, kind="ppo")
    assert not {"optimizer_state", "scheduler_state", "reference"} & set(released)
    original = load_checkpoint(source)
    for name, value in original["model_state"].items():
        assert torch.equal(released["model_state"][name], value), name
    assert released["frames"] == 2048 and torch.equal(released["actor_state"]["log_std"], torch.zeros(3))
    manifest = json.loads((tmp_path / "shipped" / "best.manifest.json").read_text())
    assert MANIFEST_KEYS <= set(manifest)
    assert manifest["command"][:3] == ["python", "-m", "rl_veteranad.train.ppo"]
    assert manifest["git_revision"] == "abc123"
    assert (manifest["env_steps"], manifest["wall_s"], manifest["run_env_steps"]) == (2048, 153.6, 3072)
    assert manifest["machine"] == {"cpus": 2, "torch": torch.__version__} and manifest["init"] == "x.pt"
    assert manifest["bytes"] == out.stat().st_size
    assert manifest["sha256"] == release_checkpoint.file_digest(out)


def test_a_run_without_its_files_is_refused_and_nothing_is_written(tmp_path, capsys):
    source = ppo_run(tmp_path / "run")
    (tmp_path / "run" / "history.json").unlink()
    out = tmp_path / "shipped" / "best.pt"
    assert release_checkpoint.main([str(source), "--out", str(out)]) == 2
    assert f"error: {tmp_path / 'run' / 'history.json'} does not exist: the release reads" in capsys.readouterr().err
    assert not out.exists() and load_checkpoint(source)["optimizer_state"] is not None


def imitation_checkpoint(path: Path, planner_seed: int = 0) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    model = make_model(planner_seed)
    save_checkpoint(path, {"kind": "pretrain", "model_config": model.config, "model_state": model.state_dict(),
                           "anchors": model.anchors})
    return path


def test_a_ppo_checkpoint_with_its_init_planner_ships_its_heads_only_and_loads_whole(tmp_path):
    init = imitation_checkpoint(tmp_path / "results" / "imitation" / "imitation.pt")
    source = ppo_run(tmp_path / "run", init=str(init))
    out = tmp_path / "results" / "heads" / "best.pt"
    assert release_checkpoint.main([str(source), "--out", str(out)]) == 0
    stored = torch.load(out, weights_only=True)
    assert "model_state" not in stored
    assert stored["planner_from"] == {"path": "../imitation/imitation.pt",
                                      "sha256": release_checkpoint.file_digest(init)}
    manifest = json.loads(out.with_name("best.manifest.json").read_text())
    assert manifest["planner_from"] == "../imitation/imitation.pt" and manifest["bytes"] < init.stat().st_size / 10
    released, original = load_checkpoint(out, kind="ppo"), load_checkpoint(source)
    assert "planner_from" not in released and released["model_state"].keys() == original["model_state"].keys()
    for name, value in original["model_state"].items():
        assert torch.equal(released["model_state"][name], value), name
    assert torch.equal(released["actor_state"]["log_std"], torch.zeros(3)) and released["frames"] == 2048

    imitation_checkpoint(init, planner_seed=1)  # the planner file changed after the release
    with pytest.raises(CheckpointError, match="is not the file it was released against"):
        load_checkpoint(out)
    init.unlink()
    with pytest.raises(CheckpointError, match=r"keeps its heads only: its frozen planner is read from .*imitation\.pt "
                                              r"\(planner_from\), which does not exist"):
        load_checkpoint(out)


def test_a_released_planner_is_not_released_over_and_a_malformed_planner_from_is_refused(tmp_path):
    init = imitation_checkpoint(tmp_path / "results" / "imitation" / "imitation.pt")
    out = tmp_path / "results" / "heads" / "best.pt"
    assert release_checkpoint.main([str(ppo_run(tmp_path / "run", init=str(init))), "--out", str(out)]) == 0
    other_run = ppo_run(tmp_path / "other", init=str(init))
    before = release_checkpoint.file_digest(init)
    with pytest.raises(CheckpointError, match=r"imitation\.pt is the frozen planner of 1 shipped checkpoints \(their "
                                              r"planner_from, e\.g\. .*best\.manifest\.json\): releasing over it"):
        release_checkpoint.release(other_run, init, tmp_path / "other" / "run.json", tmp_path / "none.json",
                                   tmp_path / "other" / "history.json")
    assert release_checkpoint.file_digest(init) == before
    stored = torch.load(out, weights_only=True)
    save_checkpoint(out, {**stored, "planner_from": "../imitation/imitation.pt"})
    with pytest.raises(CheckpointError, match=r"its planner_from \(\.\./imitation/imitation\.pt\) is not "
                                              r"\{'path': \.\.\., 'sha256': \.\.\.\}"):
        load_checkpoint(out)


def test_a_ppo_checkpoint_whose_planner_trained_ships_its_planner(tmp_path):
    init = imitation_checkpoint(tmp_path / "results" / "imitation.pt")
    source = ppo_run(tmp_path / "run", init=str(init), planner_seed=1)
    out = tmp_path / "results" / "shipped" / "best.pt"
    assert release_checkpoint.main([str(source), "--out", str(out)]) == 0
    stored = torch.load(out, weights_only=True)
    assert "planner_from" not in stored and "planner_from" not in json.loads(
        out.with_name("best.manifest.json").read_text())
    for name, value in load_checkpoint(source)["model_state"].items():
        assert torch.equal(stored["model_state"][name], value), name


SHIPPED = sorted(ROOT.glob("results/**/*.pt"))


@pytest.mark.parametrize("checkpoint", SHIPPED, ids=[str(p.relative_to(ROOT)) for p in SHIPPED])
def test_every_shipped_checkpoint_matches_its_manifest(checkpoint):
    manifest = json.loads(release_checkpoint.manifest_path(checkpoint).read_text())
    assert MANIFEST_KEYS <= set(manifest) and manifest["checkpoint"] == checkpoint.name
    assert manifest["bytes"] == checkpoint.stat().st_size
    assert manifest["sha256"] == release_checkpoint.file_digest(checkpoint)
    loaded = load_checkpoint(checkpoint, kind=manifest["kind"])  # weights only, as rl_veteranad.eval.evaluate reads it
    if "planner_from" in manifest:  # its planner is read from another shipped checkpoint
        assert (checkpoint.parent / manifest["planner_from"]).resolve() in SHIPPED
    assert not {"optimizer_state", "scheduler_state", "reference"} & set(loaded)
    assert manifest["env_steps"] > 0 and manifest["wall_s"] > 0


def window_bytes(checkpoint: Path) -> int:
    """The float32 bytes of a checkpoint's F_BEV window embeddings (actor.refinement_bev, actor.mode_residual_bev;
    1.3 MB at width 64)."""
    state = load_checkpoint(checkpoint).get("actor_state", {})
    return 4 * sum(value.numel() for name, value in state.items() if name.startswith(("ego_bev.", "mode_bev.")))


def test_the_shipped_checkpoints_are_small():
    # the tiny model ships at about 2.1 MB a checkpoint, more the window embedding of a refinement that reads F_BEV
    # (3.5 MB in all), a heads-only one (planner_from) at 0.1 MB plus that window; one with its training state (the
    # optimizer's moments, the reference policy) is twice that or more, and a paper-config model hundreds of MB.
    # The total keeps a clone small: the issue 31 rows at three training seeds took it to 95 MiB before their
    # frozen planners were shared (63 MiB)
    sizes = {str(p.relative_to(ROOT)): p.stat().st_size for p in SHIPPED}
    allowed = {str(p.relative_to(ROOT)): 2.5 * 2**20 + window_bytes(p) for p in SHIPPED}
    assert len(sizes) >= 7 and {name: size for name, size in sizes.items() if size > allowed[name]} == {}
    assert sum(sizes.values()) < 96 * 2**20
