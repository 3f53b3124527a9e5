"""python -m rl_veteranad.train.pretrain end to end on a tiny dataset: train, interrupt, resume, refuse bad checkpoints,
skip non-finite steps, stop cleanly on a refused write."""

from __future__ import annotations

import errno
import json
import re
import signal
from pathlib import Path

import pytest
import torch

from rl_veteranad.train import pretrain
from rl_veteranad.data import collection
from rl_veteranad.common.cli import NON_FINITE
from rl_veteranad.common.checkpoint import CheckpointError, check_matches, load_checkpoint, save_checkpoint
from rl_veteranad.common.files import WriteError

# two short expert episodes per split and scenario: about 150 train frames, collected once per module
DATA_OVERRIDES = ["data.train_seeds=2", "data.val_seeds=1", "data.workers=1", "data.shard_size=2",
                  "data.env={duration: 20}", "data.scenarios=[merge,highway]", "anchors.n_init=2",
                  "training.threads=1", "training.batch_size=8", "training.log_every=2"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return tmp_path_factory.mktemp("demos")


def run(data_root, run_dir, *extra, resume=False) -> int:
    argv = (["--resume"] if resume else []) + [f"data.root={data_root}", f"run_dir={run_dir}", *DATA_OVERRIDES, *extra]
    return pretrain.main(argv)


@pytest.fixture(scope="module")
def two_epochs_run(data_root, tmp_path_factory) -> Path:
    """The run directory of an uninterrupted 2-epoch run; read it, never write it."""
    run_dir = tmp_path_factory.mktemp("two_epochs")
    assert run(data_root, run_dir, "training.epochs=2") == 0
    return run_dir


@pytest.fixture(scope="module")
def two_epochs(two_epochs_run):
    """The last.pt of the uninterrupted 2-epoch run, which a stopped and resumed one must equal."""
    return load_checkpoint(two_epochs_run / "last.pt")


def assert_same_training_state(resumed: dict, straight: dict) -> None:
    """The same batches in the same order from the same state: the same weights and optimizer moments."""
    assert resumed["global_step"] == straight["global_step"]
    assert resumed["scheduler_state"]["last_epoch"] == straight["scheduler_state"]["last_epoch"]
    for key, value in straight["model_state"].items():
        torch.testing.assert_close(resumed["model_state"][key], value, rtol=1e-4, atol=1e-5)
    exp_avg = [s["exp_avg"] for s in straight["optimizer_state"]["state"].values()]
    resumed_avg = [s["exp_avg"] for s in resumed["optimizer_state"]["state"].values()]
    assert len(resumed_avg) == len(exp_avg) > 0
    for a, b in zip(exp_avg, resumed_avg):
        torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_tiny_pretrain_writes_checkpoints_logs_and_metrics(two_epochs_run):
    summary = json.loads((two_epochs_run / "metrics.json").read_text())
    assert summary["train_frames"] > 100 and summary["val_frames"] > 0
    for name in ("l2_1s", "l2_4s", "min_ade", "iou_drivable", "detection_recall", "open_loop_nc"):
        assert name in summary["final_val"]
    assert 0.0 <= summary["final_val"]["open_loop_pdms"] <= 1.0
    baselines = summary["val_baselines"]
    assert baselines["pdm-closed"]["PDMS"] > baselines["constant-velocity"]["PDMS"]
    assert summary["final_val"]["l2_1s"] < summary["final_val"]["l2_4s"]  # errors grow with the horizon
    best = load_checkpoint(two_epochs_run / "best.pt", kind="pretrain")
    last = load_checkpoint(two_epochs_run / "last.pt", kind="pretrain")
    assert last["epoch"] == 2 and last["batch_in_epoch"] == 0
    assert best["val_metrics"]["l2_avg"] == pytest.approx(summary["best_val_l2_avg"])
    assert (two_epochs_run / "anchors.png").stat().st_size > 0
    assert list((two_epochs_run / "logs").rglob("*.csv")) and list((two_epochs_run / "tensorboard").rglob("*"))
    run_info = json.loads((two_epochs_run / "run.json").read_text())
    assert run_info["command"][:3] == ["python", "-m", "rl_veteranad.train.pretrain"] and run_info["git_revision"]


@pytest.mark.slow
def test_interrupt_then_resume_continues_the_same_schedule(data_root, two_epochs, tmp_path, monkeypatch):
    calls = {"n": 0}
    loss = pretrain.veteranad_loss
    handler_before = signal.getsignal(signal.SIGINT)  # SIG_IGN when pytest runs as a background job

    def interrupting_loss(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 5:  # Ctrl-C during the 5th training batch of epoch 1
            signal.raise_signal(signal.SIGINT)
        return loss(*args, **kwargs)

    monkeypatch.setattr(pretrain, "veteranad_loss", interrupting_loss)
    assert run(data_root, tmp_path / "cut", "training.epochs=2") == 130
    cut = load_checkpoint(tmp_path / "cut" / "last.pt")
    assert (cut["epoch"], cut["batch_in_epoch"], cut["global_step"]) == (0, 5, 5)
    monkeypatch.setattr(pretrain, "veteranad_loss", loss)
    assert signal.getsignal(signal.SIGINT) is handler_before  # the run put Ctrl-C back as it was

    assert run(data_root, tmp_path / "cut", "training.epochs=2", resume=True) == 0
    assert_same_training_state(load_checkpoint(tmp_path / "cut" / "last.pt"), two_epochs)


@pytest.mark.slow
def test_a_full_disk_at_a_checkpoint_stops_the_run_and_resume_finishes_it(data_root, two_epochs, tmp_path,
                                                                         monkeypatch, capsys):
    save = torch.save

    def disk_full_in_epoch_2(obj, f, *args, **kwargs):  # the disk fills up before epoch 2's last.pt
        if isinstance(obj, dict) and obj.get("epoch") == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", disk_full_in_epoch_2)
    assert run(data_root, tmp_path, "training.epochs=2") == 74
    last = tmp_path / "last.pt"
    assert (f"error: cannot write {last}: No space left on device (ENOSPC); the previous last.pt, if any, is "
            f"intact. Free disk space or make {tmp_path} writable, then run the command again (--resume continues "
            "a training run from its last.pt)") in capsys.readouterr().err
    assert load_checkpoint(last)["epoch"] == 1  # epoch 1's, loadable
    assert not [p.name for p in tmp_path.iterdir() if ".tmp" in p.name]  # no half-written file left
    monkeypatch.setattr(torch, "save", save)
    assert run(data_root, tmp_path, "training.epochs=2", resume=True) == 0
    assert_same_training_state(load_checkpoint(last), two_epochs)


@pytest.mark.slow
def test_a_non_finite_loss_skips_its_step_and_too_many_in_a_row_stop_the_run(data_root, tmp_path, monkeypatch,
                                                                              capsys):
    loss, validate, calls, validated = pretrain.veteranad_loss, pretrain.validate, [], []

    def nan_at_the_third_step(*args, **kwargs):
        calls.append(1)
        losses = loss(*args, **kwargs)
        return losses | {"total": losses["total"] * float("nan")} if len(calls) == 3 else losses

    monkeypatch.setattr(pretrain, "veteranad_loss", nan_at_the_third_step)
    assert run(data_root, tmp_path / "once", "training.epochs=1") == 0
    assert json.loads((tmp_path / "once" / "metrics.json").read_text())["skipped_steps"] == 1
    weights = load_checkpoint(tmp_path / "once" / "last.pt")["model_state"].values()
    assert all(torch.isfinite(w).all() for w in weights if w.is_floating_point())  # the NaN step never landed

    def nan_after_the_first_epoch(*args, **kwargs):
        losses = loss(*args, **kwargs)
        return losses | {"total": losses["total"] * float("nan")} if validated else losses

    monkeypatch.setattr(pretrain, "veteranad_loss", nan_after_the_first_epoch)
    monkeypatch.setattr(pretrain, "validate", lambda *args: validated.append(1) or validate(*args))
    assert run(data_root, tmp_path / "always", "training.epochs=2") == NON_FINITE == 65
    last = tmp_path / "always" / "last.pt"
    err = capsys.readouterr().err
    assert re.search(rf"error: 3 optimizer steps in a row had non-finite loss_total, grad_norm \(epoch 2, step "
                     rf"\d+\); the run stops, {re.escape(str(last))} keeps the last good state. Lower training.lr",
                     err), err
    assert load_checkpoint(last)["epoch"] == 1

@pytest.mark.slow
def test_a_sigterm_during_the_collection_keeps_the_finished_shards_and_a_rerun_goes_on(tmp_path, monkeypatch,
                                                                                      capsys):
    shard = collection.collect_shard

    def sigterm_after_the_first_shard(*args, **kwargs):
        marker = shard(*args, **kwargs)
        signal.raise_signal(signal.SIGTERM)
        return marker

    monkeypatch.setattr(collection, "collect_shard", sigterm_after_the_first_shard)
    data = tmp_path / "demos"
    assert run(data, tmp_path / "run", "training.epochs=1") == 143
    assert (f"stopped during the collection; the finished shards in {data} are kept: run the command again to go "
            "on") in capsys.readouterr().err
    assert len(json.loads((data / "manifest.json").read_text())["shards"]) == 1
    assert not (tmp_path / "run" / "last.pt").exists()
    monkeypatch.undo()
    assert run(data, tmp_path / "run", "training.epochs=1") == 0
    summary = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert summary["train_frames"] > 100  # all of the train split, the first shard reused


@pytest.mark.slow
def test_a_second_run_into_the_same_directory_is_refused(data_root, tmp_path, capsys):
    assert run(data_root, tmp_path / "run", "training.epochs=1") == 0
    before = (tmp_path / "run" / "last.pt").read_bytes()
    with pytest.raises(SystemExit) as exit_:
        run(data_root, tmp_path / "run", "training.epochs=1")
    assert exit_.value.code == 2
    assert "already holds a run (last.pt); pass --resume to continue it" in capsys.readouterr().err
    assert (tmp_path / "run" / "last.pt").read_bytes() == before  # refused before any work touched the run


@pytest.mark.slow
def test_corrupt_missing_and_mismatched_checkpoints_are_refused(data_root, tmp_path):
    assert run(data_root, tmp_path / "run", "training.epochs=1") == 0
    good = load_checkpoint(tmp_path / "run" / "last.pt")

    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((tmp_path / "run" / "last.pt").read_bytes()[:1000])
    with pytest.raises(CheckpointError, match="cannot be read.*truncated, corrupt"):
        load_checkpoint(truncated)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(3)}, foreign)
    with pytest.raises(CheckpointError, match="not a rl-veteranad checkpoint"):
        load_checkpoint(foreign)
    with pytest.raises(CheckpointError, match="is a 'pretrain' checkpoint, expected 'ppo'"):
        load_checkpoint(tmp_path / "run" / "last.pt", kind="ppo")

    other_config = json.loads(json.dumps(good["model_config"]))
    other_config["channels"] = 32
    with pytest.raises(CheckpointError, match="channels: checkpoint 64, run 32"):
        check_matches(good, other_config, good["anchors"], "last.pt")
    with pytest.raises(CheckpointError, match="other anchors"):
        check_matches(good, good["model_config"], good["anchors"] + 0.5, "last.pt")


def test_an_interrupted_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    first = {"kind": "pretrain", "model_config": {}, "model_state": {"w": torch.ones(2)}, "anchors": torch.zeros(1)}
    save_checkpoint(path, first)

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(WriteError, match=rf"cannot write {path}: disk full; the previous last.pt, if any, is intact"):
        save_checkpoint(path, {**first, "model_state": {"w": torch.zeros(2)}})
    monkeypatch.undo()
    assert torch.equal(load_checkpoint(path)["model_state"]["w"], torch.ones(2))
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]  # no temporary left behind


@pytest.mark.parametrize(("override", "message"), [
    ("training.epoch=3", "unknown config key 'training.epoch'"),
    ("training.sampling=uniform", "training.sampling must be one of ['shuffle', 'balanced'], got 'uniform'"),
    ("data.train_seeds_by_scenario={roundabot: 5}",
     "data.train_seeds_by_scenario names 'roundabot', which is not in data.scenarios"),
    ("data.train_plan_noise=0.05", "its driven future is not a target: set training.imitation_target=planned"),
])
def test_a_bad_override_is_one_clear_error(override, message, tmp_path, capsys):
    with pytest.raises(SystemExit):
        pretrain.main([f"run_dir={tmp_path}", override])
    assert message in capsys.readouterr().err
    assert not tmp_path.joinpath("config.yaml").exists()  # refused before the run directory is written


def test_the_learning_rate_warms_up_linearly_then_follows_a_cosine_to_zero():
    factor = pretrain.warmup_cosine(warmup_steps=4, total_steps=14)
    assert [factor(s) for s in range(4)] == [0.25, 0.5, 0.75, 1.0]
    assert factor(9) == pytest.approx(0.5) and factor(14) == pytest.approx(0.0) and factor(20) == pytest.approx(0.0)
    # without a warmup it is torch's cosine annealing over the run
    plain = pretrain.warmup_cosine(0, 10)
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    cosine = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=10)
    for step in range(1, 11):
        optimizer.step()
        cosine.step()
        assert plain(step) == pytest.approx(cosine.get_last_lr()[0], abs=1e-9)


class ScenarioColumn:
    """The two things epoch_order reads of a dataset: its length and its frames' scenario column."""

    def __init__(self, scenarios: list[int]):
        self.scenario = torch.tensor(scenarios)

    def __len__(self) -> int:
        return len(self.scenario)

    def column(self, key: str) -> torch.Tensor:
        assert key == "scenario"
        return self.scenario.clone()


def test_balanced_epochs_draw_every_scenario_equally_often_and_shuffled_ones_each_frame_once():
    dataset = ScenarioColumn([0] * 900 + [3] * 100)  # highway-heavy, as the intersection's short episodes make it
    shuffled = pretrain.epoch_order(dataset, "shuffle", torch.Generator().manual_seed(0))
    assert sorted(shuffled.tolist()) == list(range(1000))
    balanced = pretrain.epoch_order(dataset, "balanced", torch.Generator().manual_seed(0))
    assert balanced.shape == (1000,) and 0 <= int(balanced.min()) and int(balanced.max()) < 1000
    share_of_rare = (dataset.scenario[balanced] == 3).float().mean().item()
    assert share_of_rare == pytest.approx(0.5, abs=0.05)  # 0.1 of the frames, half of the draws
    assert len(set(balanced[dataset.scenario[balanced] == 3].tolist())) > 90  # spread over the rare frames
    again = pretrain.epoch_order(dataset, "balanced", torch.Generator().manual_seed(0))
    assert torch.equal(balanced, again)  # a resumed epoch draws the same order
