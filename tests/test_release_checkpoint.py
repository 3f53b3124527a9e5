"""benchmarks/release_checkpoint.py: shipped checkpoints without training state, each with its manifest; and every
checkpoint shipped under results/ matches its manifest."""

import json
from pathlib import Path

import pytest
import torch
from helpers import load_benchmark, make_model

from rl_veteranad.common.checkpoint import load_checkpoint, save_checkpoint

ROOT = Path(__file__).resolve().parents[1]
release_checkpoint = load_benchmark("release_checkpoint")

MANIFEST_KEYS = {"checkpoint", "kind", "planner", "command", "git_revision", "env_steps", "wall_s", "machine",
                 "bytes", "sha256"}


def ppo_run(run_dir: Path) -> Path:
    """A PPO run directory as rl_veteranad.train.ppo leaves it: best.pt at 2048 frames, run.json, history.json."""
    run_dir.mkdir()
    model = make_model()
    save_checkpoint(run_dir / "best.pt", {
        "kind": "ppo", "planner": "veteranad", "model_config": model.config, "model_state": model.state_dict(),
        "anchors": model.anchors, "actor_state": {"log_std": torch.zeros(3)}, "frames": 2048, "iteration": 2,
        "optimizer_state": {"state": {}, "param_groups": []}, "scheduler_state": {"last_epoch": 4},
        "reference": {"init": "x.pt"}})
    (run_dir / "run.json").write_text(json.dumps({
        "command": ["python", "-m", "rl_veteranad.train.ppo", "--init", "x.pt"], "git_revision": "abc123",
        "machine": {"cpus": 2, "torch": torch.__version__}, "init": "x.pt"}))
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


SHIPPED = sorted(ROOT.glob("results/**/*.pt"))


@pytest.mark.parametrize("checkpoint", SHIPPED, ids=[str(p.relative_to(ROOT)) for p in SHIPPED])
def test_every_shipped_checkpoint_matches_its_manifest(checkpoint):
    manifest = json.loads(release_checkpoint.manifest_path(checkpoint).read_text())
    assert MANIFEST_KEYS <= set(manifest) and manifest["checkpoint"] == checkpoint.name
    assert manifest["bytes"] == checkpoint.stat().st_size
    assert manifest["sha256"] == release_checkpoint.file_digest(checkpoint)
    loaded = load_checkpoint(checkpoint, kind=manifest["kind"])  # weights only, as rl_veteranad.eval.evaluate reads it
    assert not {"optimizer_state", "scheduler_state", "reference"} & set(loaded)
    assert manifest["env_steps"] > 0 and manifest["wall_s"] > 0


def window_bytes(checkpoint: Path) -> int:
    """The float32 bytes of a checkpoint's F_BEV window embeddings (actor.refinement_bev, actor.mode_residual_bev;
    1.3 MB at width 64)."""
    state = load_checkpoint(checkpoint).get("actor_state", {})
    return 4 * sum(value.numel() for name, value in state.items() if name.startswith(("ego_bev.", "mode_bev.")))


def test_the_shipped_checkpoints_are_small():
    # the tiny model ships at about 2.1 MB a checkpoint, more the window embedding of a refinement that reads F_BEV
    # (3.5 MB in all); one with its training state (the optimizer's moments, the reference policy) is twice that or
    # more, and a paper-config model hundreds of MB.  The total keeps a clone small: the issue 31 rows at three
    # training seeds took it past 64 MiB
    sizes = {str(p.relative_to(ROOT)): p.stat().st_size for p in SHIPPED}
    allowed = {str(p.relative_to(ROOT)): 2.5 * 2**20 + window_bytes(p) for p in SHIPPED}
    assert len(sizes) >= 7 and {name: size for name, size in sizes.items() if size > allowed[name]} == {}
    assert sum(sizes.values()) < 96 * 2**20
