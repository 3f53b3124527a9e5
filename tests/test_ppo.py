"""python -m rl_veteranad.train.ppo end to end on the real envs, from a tiny random "pretrain" checkpoint (never
runs/pretrain/best.pt): train, interrupt, resume, refuse mismatched checkpoints and an absent ray."""

from __future__ import annotations

import dataclasses
import errno
import importlib.util
import json
import multiprocessing
import os
import re
import signal
import sys

import pytest
import torch
from helpers import assert_picture, make_model, plausible_anchors, save_tiny_checkpoint, torch_threads

from policies.checkpoint_policy import CheckpointPolicy
from policies.veteranad_actor.actor import actor_params, make_actor
from policies.veteranad_actor.checkpoint_state import heads_state
from policies.veteranad_actor.config import ActorConfig
from policies.veteranad_actor.keys import EGO_WINDOW_KEY, HEAD_AGENTS_KEY, PLAN_KEY
from rl_veteranad.common.checkpoint import load_checkpoint
from rl_veteranad.common.config import ConfigError, load_config
from rl_veteranad.train import ppo, ppo_collectors, ppo_faults, ppo_val
from rl_veteranad.train.config import PPOConfig
from rl_veteranad.train.ppo_collectors import make_collector
from rl_veteranad.train.ppo_faults import Collection
from rl_veteranad.train.ppo_policy import make_actors, make_policy_from_init, reference_state
from rl_veteranad.train.ppo_val import VAL_PERCEPTION_KEYS, evaluate_closed_loop, val_rank

# 2 scenarios side by side, 8 steps each per iteration, 3 s episodes (6 plans); 5 s val episodes (the val frames
# the perception is measured on need a logged 4 s future).  One collector in this process: starting the worker
# processes costs more than such a run (measured: 11.5 s against 20.6 s), so only the tests of the workers
# themselves (TWO_WORKERS: one scenario each, the configs/ppo.yaml default) start them
TINY = ["iterations=2", "collector.frames_per_batch=16", "collector.workers=1", "optim.minibatch_size=8",
        "optim.epochs=2", "optim.critic_warmup_iterations=1", "optim.critic_warmup_epochs=3",
        "scenarios=[merge,highway]", "eval.every=1", "eval.episodes=1", "eval.workers=1", "env={duration: 3}",
        "eval.env={duration: 5}", "threads=1", "regularization.kind=kl", "regularization.coef=0.1"]
TWO_WORKERS = [*TINY, "collector.workers=2"]


@pytest.fixture(scope="module")
def straight(tiny_checkpoint, tmp_path_factory):
    """The uninterrupted TINY run."""
    run_dir = tmp_path_factory.mktemp("straight")
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={run_dir}", *TINY]) == 0
    return run_dir


@pytest.fixture(scope="module")
def straight_in_two_workers(tiny_checkpoint, tmp_path_factory):
    """The uninterrupted TWO_WORKERS run: what a run whose worker process faulted must equal."""
    run_dir = tmp_path_factory.mktemp("straight_in_two_workers")
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={run_dir}", *TWO_WORKERS]) == 0
    return run_dir


def assert_same_policy(resumed: dict, reference: dict) -> None:
    """A resumed run's policy equals the uninterrupted run's: the weights, the refinement head, the critic."""
    for key in ("model_state", "actor_state", "critic_state"):
        for name, value in reference[key].items():
            torch.testing.assert_close(resumed[key][name], value, rtol=1e-4, atol=1e-5, msg=f"{key} {name}")


@pytest.mark.slow
def test_short_run_writes_checkpoints_logs_curve_and_val_numbers(straight, tiny_checkpoint):
    last, best = load_checkpoint(straight / "last.pt", kind="ppo"), load_checkpoint(straight / "best.pt", kind="ppo")
    assert last["iteration"] == 2 and last["frames"] == 32
    assert {"actor_state", "critic_state", "optimizer_state", "scheduler_state", "reference"} <= set(last)
    assert "log_std" in last["actor_state"] and any(k.startswith("net.") for k in last["critic_state"])
    # the PPO iteration moved the actor: the zero-initialized refinement output layer is no longer zero
    assert last["actor_state"]["refinement.out.weight"].abs().sum() > 0
    assert last["reference"]["actor_state"]["refinement.out.weight"].abs().sum() == 0  # the frozen policy kept
    # 1 critic-only iteration of 3 epochs, then 1 full one of 2, 2 minibatches each: 10 steps on the value head
    value_head_steps = {int(s["step"]) for s in last["optimizer_state"]["state"].values()}
    assert max(value_head_steps) == 10 and min(value_head_steps) == 4  # the actor moved only in iteration 2
    actor_group, critic_group = last["optimizer_state"]["param_groups"]
    assert (actor_group["initial_lr"], critic_group["initial_lr"]) == (1.0e-4, 1.0e-3)  # configs/ppo.yaml
    # the critic is configs/ppo.yaml's privileged one: it pooled the true agents table
    assert any(k.startswith("agent_encoder.") for k in last["critic_state"])
    # configs/ppo.yaml's optim.frozen: the RL gradient moved the planning, none of the perception
    start = load_checkpoint(tiny_checkpoint)["model_state"]
    moved = {k.split(".")[0] for k, v in last["model_state"].items() if not torch.equal(v, start[k])}
    assert moved == {"planning"}
    evals = json.loads((straight / "history.json").read_text())["val"]
    # the initial policy is validated before the first update, then every iteration (eval.every=1)
    assert [(v["iteration"], v["frames"]) for v in evals] == [(0, 0), (1, 16), (2, 32)]
    assert evals[1]["pdms"] == evals[0]["pdms"]  # iteration 1 updates the critic only: the same deterministic driving
    # the perception on stored expert drives of val seeds: frozen (configs/ppo.yaml), so the same at every evaluation
    assert set(evals[0]["perception"]) == set(VAL_PERCEPTION_KEYS)
    assert 0.0 <= evals[0]["perception"]["iou_drivable"] <= 1.0 and evals[0]["perception"]["depth_abs_rel"] > 0
    assert evals[0]["perception"] == evals[1]["perception"] == evals[2]["perception"]
    # configs/ppo.yaml's eval.best_by: the fewest at-fault collisions, then the highest PDMS (the first of equals)
    ranked = max(evals, key=lambda v: (-v["at_fault_collision_rate"], v["pdms"]))
    assert best["best_val"] == {"pdms": ranked["pdms"], "at_fault_collision_rate": ranked["at_fault_collision_rate"]}
    assert best["frames"] == ranked["frames"]
    val = best["val_metrics"]
    assert set(val) == {"merge", "highway", "overall"}
    for scenario in ("merge", "highway"):
        assert val[scenario]["episodes"] == 1
        assert 0.0 <= val[scenario]["pdms"] <= 1.0 and 0.0 <= val[scenario]["ds"] <= 1.0
        assert val[scenario]["at_fault_collision_rate"] in (0.0, 1.0)
    assert_picture(straight / "learning_curve.png", size=(1530, 315))  # 17 x 3.5 in at 90 dpi, its curves drawn
    scalars = straight / "logs" / "scalars"
    for name in ("train/pdms", "train/nc", "train/kl_approx", "train/clip_fraction", "train/explained_variance",
                 "train/fps", "train/reg_kl", "train/actor_grad_norm", "val/overall/pdms",
                 "val/merge/at_fault_collision_rate", "val/perception/iou_vehicle"):
        rows = (scalars / f"{name}.csv").read_text().strip().splitlines()
        assert len(rows) == (3 if name.startswith("val/") else 2), name  # one per iteration, val also at 0
    assert list((straight / "tensorboard").rglob("events*"))
    history = json.loads((straight / "history.json").read_text())["train"]
    assert [h["critic_only"] for h in history] == [1.0, 0.0]
    assert all(0.0 <= h["pdms"] <= 1.0 for h in history)
    # critic warm-up: the actor is still, so nothing is clipped and nothing drifts from the frozen policy
    assert history[0]["clip_fraction"] == history[0]["kl_approx"] == history[0]["reg_kl"] == 0.0
    run_info = json.loads((straight / "run.json").read_text())
    assert run_info["command"][:3] == ["python", "-m", "rl_veteranad.train.ppo"] and run_info["git_revision"]
    assert run_info["machine"]["cpus"] >= 1 and run_info["machine"]["torch"] == torch.__version__


@pytest.mark.slow
def test_a_heads_only_run_moves_the_heads_and_leaves_the_planner_as_it_was(tiny_checkpoint, tmp_path, monkeypatch,
                                                                           capsys):
    perceived = []  # the learner side must never run the planner: the collectors stored what the heads read
    real_add_scenes = ppo.add_scenes
    monkeypatch.setattr(ppo, "add_scenes", lambda *a, **k: perceived.append(1) or real_add_scenes(*a, **k))
    heads = [*TINY, "eval.perception_episodes=0", "optim.train=heads"]
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *heads]) == 0
    last = load_checkpoint(tmp_path / "last.pt", kind="ppo")
    start = load_checkpoint(tiny_checkpoint)["model_state"]
    assert all(torch.equal(v, start[k]) for k, v in last["model_state"].items())  # the planner as imitation left it
    for head in ("refinement.out.weight", "mode_residual.out.weight"):
        assert last["actor_state"][head].abs().sum() > 0, head  # zero at the start, moved by the update
    actor_group, critic_group = last["optimizer_state"]["param_groups"]
    assert len(actor_group["params"]) == 9  # log_std and the two heads' 4 tensors each: no planner parameter
    assert not perceived
    history = json.loads((tmp_path / "history.json").read_text())["train"]
    assert history[1]["kl_approx"] != 0.0  # the actor moved in its full iteration
    capsys.readouterr()
    with pytest.raises(SystemExit) as refused:  # the config is refused before any work
        ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path / 'aux'}", *heads,
                  "aux.coef=1", "optim.frozen=[image_encoder]"])
    assert refused.value.code == 2 and not (tmp_path / "aux").exists()
    assert "optim.train=heads freezes the whole planner, its perception included, so the aux losses would train " \
           "nothing: set aux.coef=0, or optim.train=planning" in capsys.readouterr().err


@pytest.mark.slow
def test_aux_losses_train_the_perception_on_the_labels_the_rollouts_carry(tiny_checkpoint, tmp_path, monkeypatch):
    batches, aux_calls = [], []
    statistics, aux_losses = ppo.batch_statistics, ppo.perception_aux_losses

    def keep_batch(batch):
        batches.append(batch.clone())
        return statistics(batch)

    def counted_aux_losses(model, minibatch):
        aux_calls.append(minibatch.numel())
        return aux_losses(model, minibatch)

    monkeypatch.setattr(ppo, "batch_statistics", keep_batch)
    monkeypatch.setattr(ppo, "perception_aux_losses", counted_aux_losses)
    extra = ["iterations=1", "optim.critic_warmup_iterations=0", "aux.coef=1.0", "aux.frames=6",
             "optim.frozen=[image_encoder]", "optim.perception_lr=1.0e-2"]
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path / 'aux'}", *TINY, *extra]) == 0
    # the labels travel with each frame: at the root for the frame observed, under "next" for the one after
    batch = batches[0]
    assert batch["bev_semantics"].shape == (2, 8, 128, 64) and batch["agent_boxes"].shape == (2, 8, 16, 8)
    assert batch["depth"].shape == (2, 8, 3, 72, 128)  # the tiny model weighs depth (loss.lambda_depth 1)
    assert set(batch["bev_semantics"].unique().tolist()) >= {0, 1}  # off-road and road cells, not blank labels
    going_on = ~batch["next", "done"][:, :-1].squeeze(-1)
    for key in ("bev_semantics", "agent_boxes", "depth"):
        assert torch.equal(batch[key][:, 1:][going_on], batch["next", key][:, :-1][going_on]), key
    assert aux_calls == [6, 6, 6, 6]  # aux.frames of every minibatch of the 2 epochs
    last, start = load_checkpoint(tmp_path / "aux" / "last.pt"), load_checkpoint(tiny_checkpoint)
    moved = {k.split(".")[0] for k, v in last["model_state"].items() if not torch.equal(v, start["model_state"][k])}
    assert moved == {"image_to_bev", "agent_decoder", "bev_head", "planning"}  # image_encoder stayed frozen
    groups = last["optimizer_state"]["param_groups"]
    assert [g["initial_lr"] for g in groups] == [1.0e-4, 1.0e-2, 1.0e-3]  # actor, perception, critic
    history = json.loads((tmp_path / "aux" / "history.json").read_text())
    for key in ("aux_bev", "aux_agent", "aux_heatmap", "aux_depth", "aux_total", "perception_grad_norm"):
        assert history["train"][0][key] > 0, key
    assert [sorted(v["perception"]) == sorted(VAL_PERCEPTION_KEYS) for v in history["val"]] == [True, True]

    # with cache_perception the RL gradient stops at the stored scenes: without the aux losses nothing moves them
    monkeypatch.setattr(ppo, "perception_aux_losses",
                        lambda model, minibatch: {"total": 0.0 * aux_losses(model, minibatch)["total"]})
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path / 'zero'}", *TINY, *extra]) == 0
    last = load_checkpoint(tmp_path / "zero" / "last.pt")
    moved = {k.split(".")[0] for k, v in last["model_state"].items() if not torch.equal(v, start["model_state"][k])}
    assert moved == {"planning"}


def test_aux_losses_need_a_planner_that_perceives(tmp_path, capsys):
    anchors = tmp_path / "anchors.pt"
    torch.save({"anchors": plausible_anchors()}, anchors)
    assert ppo.main(["--init", "scratch", "model=agents_mlp", f"anchors={anchors}", "regularization.kind=none",
                     "aux.coef=1.0", "optim.frozen=[]", f"run_dir={tmp_path / 'run'}", *TINY[:-2],
                     "env.cameras=null"]) == 2
    assert "aux.coef=1.0 trains a perception on the rollouts' labels, but the agents_mlp planner perceives nothing" \
        in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_interrupt_then_resume_matches_an_uninterrupted_run(tiny_checkpoint, straight, tmp_path, monkeypatch):
    statistics = ppo.batch_statistics
    handler_before = signal.getsignal(signal.SIGINT)  # SIG_IGN when pytest runs as a background job

    def interrupting_statistics(*args, **kwargs):
        signal.raise_signal(signal.SIGTERM)  # a scheduler's stop during the first iteration, before its update
        return statistics(*args, **kwargs)

    monkeypatch.setattr(ppo, "batch_statistics", interrupting_statistics)
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TINY]) == 143  # 128 + SIGTERM
    cut = load_checkpoint(tmp_path / "last.pt", kind="ppo")
    assert (cut["iteration"], cut["frames"]) == (1, 16)
    monkeypatch.setattr(ppo, "batch_statistics", statistics)
    assert signal.getsignal(signal.SIGINT) is handler_before  # the run put Ctrl-C back as it was

    assert ppo.main(["--resume", f"run_dir={tmp_path}", *TINY]) == 0
    resumed, reference = load_checkpoint(tmp_path / "last.pt"), load_checkpoint(straight / "last.pt")
    assert (resumed["iteration"], resumed["frames"]) == (reference["iteration"], reference["frames"]) == (2, 32)
    steps = lambda c: [int(s["step"]) for s in c["optimizer_state"]["state"].values()]
    assert steps(resumed) == steps(reference)
    assert resumed["scheduler_state"]["last_epoch"] == reference["scheduler_state"]["last_epoch"]
    assert_same_policy(resumed, reference)


def faulting_statistics(monkeypatch, signum: int) -> list[int]:
    """ppo.batch_statistics that first sends ``signum`` to one collector worker process, between its first and
    second batch; returns the list that gets the worker's pid."""
    statistics, faulted = ppo.batch_statistics, []

    def fault_then_statistics(*args, **kwargs):
        if not faulted:
            victim = multiprocessing.active_children()[0]
            os.kill(victim.pid, signum)
            if signum == signal.SIGKILL:
                victim.join(10)
            faulted.append(victim.pid)
        return statistics(*args, **kwargs)

    monkeypatch.setattr(ppo, "batch_statistics", fault_then_statistics)
    return faulted


@pytest.mark.slow
def test_a_killed_collector_worker_gets_a_new_collector_and_the_run_is_the_uninterrupted_one(
        tiny_checkpoint, straight_in_two_workers, tmp_path, monkeypatch, capsys):
    killed = faulting_statistics(monkeypatch, signal.SIGKILL)
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TWO_WORKERS]) == 0
    err = capsys.readouterr().err
    assert re.search(rf"the collector lost worker \d \(pid {killed[0]}\) ended by SIGKILL in iteration 2; a new "
                     rf"collector collects it again from its seeds \(restart 1 of 2\)", err), err
    history = json.loads((tmp_path / "history.json").read_text())["train"]
    assert [h["collector_restarts"] for h in history] == [0, 1]
    assert_same_policy(load_checkpoint(tmp_path / "last.pt"), load_checkpoint(straight_in_two_workers / "last.pt"))


@pytest.mark.slow
def test_a_killed_worker_past_the_restarts_ends_the_run_naming_it_and_resume_finishes_it(
        tiny_checkpoint, straight_in_two_workers, tmp_path, monkeypatch, capsys):
    killed = faulting_statistics(monkeypatch, signal.SIGKILL)
    no_restart = [*TWO_WORKERS, "collector.restarts=0"]
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *no_restart]) == ppo.WORKER_LOST
    err = capsys.readouterr().err
    assert re.search(rf"error: the collector lost worker \d \(pid {killed[0]}\) ended by SIGKILL in iteration 2, "
                     rf"after 0 new collectors \(collector.restarts=0\); {tmp_path / 'last.pt'} holds iteration 1; "
                     rf"continue with: python -m rl_veteranad.train.ppo --resume", err), err
    monkeypatch.undo()
    assert ppo.main(["--resume", f"run_dir={tmp_path}", *no_restart]) == 0
    resumed = load_checkpoint(tmp_path / "last.pt")
    assert (resumed["iteration"], resumed["frames"]) == (2, 32)  # nothing lost beyond the iteration it was in
    assert_same_policy(resumed, load_checkpoint(straight_in_two_workers / "last.pt"))


@pytest.mark.slow
def test_a_hung_collector_worker_is_noticed_within_the_timeout_and_the_run_is_the_uninterrupted_one(
        tiny_checkpoint, straight_in_two_workers, tmp_path, monkeypatch, capsys):
    stopped = faulting_statistics(monkeypatch, signal.SIGSTOP)  # alive, never answering
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TWO_WORKERS,
                     "collector.timeout_s=15"]) == 0
    err = capsys.readouterr().err
    assert re.search(rf"the collector gathered no batch within collector.timeout_s=15 s, so a worker stopped "
                     rf"answering \((worker \d \(pid \d+\) \w+, )*worker \d \(pid {stopped[0]}\) stopped"
                     rf"(, worker \d \(pid \d+\) \w+)*; all killed\) in iteration 2; a new collector collects it "
                     rf"again from its seeds \(restart 1 of 2\)", err), err
    assert stopped[0] not in [p.pid for p in multiprocessing.active_children()]  # killed, not left behind
    assert_same_policy(load_checkpoint(tmp_path / "last.pt"), load_checkpoint(straight_in_two_workers / "last.pt"))


@pytest.mark.slow
def test_a_full_disk_at_a_checkpoint_stops_the_run_and_resume_finishes_it(tiny_checkpoint, straight, tmp_path,
                                                                         monkeypatch, capsys):
    save = torch.save

    def disk_full_at_iteration_2(obj, f, *args, **kwargs):
        if isinstance(obj, dict) and obj.get("kind") == "ppo" and obj.get("iteration") == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return save(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", disk_full_at_iteration_2)
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TINY]) == 74
    err = capsys.readouterr().err
    # the first write of iteration 2 refused: best.pt where its val beat iteration 1's, else last.pt
    assert re.search(rf"error: cannot write {tmp_path}/(best|last).pt: No space left on device \(ENOSPC\); the "
                     rf"previous (best|last).pt, if any, is intact", err), err
    assert load_checkpoint(tmp_path / "last.pt")["iteration"] == 1
    assert not [p.name for p in tmp_path.iterdir() if ".tmp" in p.name]
    monkeypatch.setattr(torch, "save", save)
    assert ppo.main(["--resume", f"run_dir={tmp_path}", *TINY]) == 0
    assert_same_policy(load_checkpoint(tmp_path / "last.pt"), load_checkpoint(straight / "last.pt"))


@pytest.mark.slow
def test_a_non_finite_loss_skips_its_step_and_too_many_in_a_row_stop_the_run(tiny_checkpoint, tmp_path, monkeypatch,
                                                                              capsys):
    original, calls = ppo.regularization, []

    def nan_once(kind, loss, minibatch):  # the regularization of the first full update's first minibatch is NaN
        calls.append(1)
        reg = original(kind, loss, minibatch)
        return reg * float("nan") if len(calls) == 1 else reg

    monkeypatch.setattr(ppo, "regularization", nan_once)
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path / 'once'}", *TINY]) == 0
    history = json.loads((tmp_path / "once" / "history.json").read_text())["train"]
    assert [h["skipped_steps"] for h in history] == [0, 1]
    weights = load_checkpoint(tmp_path / "once" / "last.pt")["model_state"].values()
    assert all(torch.isfinite(w).all() for w in weights if w.is_floating_point())  # the NaN step never landed

    monkeypatch.setattr(ppo, "regularization", lambda *args: original(*args) * float("nan"))  # every step
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path / 'always'}", *TINY]) == ppo.NON_FINITE
    err = capsys.readouterr().err
    assert (f"error: 3 optimizer steps in a row had non-finite reg_kl, actor_grad_norm (iteration 2); the run "
            f"stops, {tmp_path / 'always' / 'last.pt'} keeps the last good state (iteration 1)") in err
    assert load_checkpoint(tmp_path / "always" / "last.pt")["iteration"] == 1


def test_mismatched_or_missing_init_is_refused_naming_the_difference(tiny_checkpoint, tmp_path, capsys):
    other_model = save_tiny_checkpoint(tmp_path / "other_model.pt", encoder={"base_channels": 8})
    assert ppo.main(["--init", str(other_model), f"run_dir={tmp_path / 'a'}", *TINY]) == 2
    assert "encoder.base_channels: checkpoint 8, run 16" in capsys.readouterr().err
    # anchors the run names (anchors=<file>) that differ from the checkpoint's
    torch.save({"anchors": plausible_anchors(seed=1)}, tmp_path / "anchors.pt")  # the checkpoint's are seed 0's
    assert ppo.main(["--init", str(tiny_checkpoint), f"anchors={tmp_path / 'anchors.pt'}", f"run_dir={tmp_path / 'b'}",
                     *TINY]) == 2
    assert "other anchors" in capsys.readouterr().err
    assert ppo.main(["--init", str(tmp_path / "absent.pt"), f"run_dir={tmp_path / 'c'}", *TINY]) == 2
    assert "does not exist" in capsys.readouterr().err
    (tmp_path / "corrupt.pt").write_bytes(b"not a checkpoint")
    assert ppo.main(["--init", str(tmp_path / "corrupt.pt"), f"run_dir={tmp_path / 'd'}", *TINY]) == 2
    assert "cannot be read" in capsys.readouterr().err
    assert not (tmp_path / "a").exists()  # refused before anything was written


@pytest.mark.slow
def test_resuming_a_last_pt_from_before_eval_best_by_is_refused(straight, tmp_path, capsys):
    run_dir = tmp_path / "old"
    run_dir.mkdir()
    old = load_checkpoint(straight / "last.pt", kind="ppo")
    old["best_val_pdms"] = old.pop("best_val")["pdms"]  # what a checkpoint held before eval.best_by
    torch.save(old, run_dir / "last.pt")
    assert ppo.main(["--resume", f"run_dir={run_dir}", *TINY]) == 2
    assert f"{run_dir / 'last.pt'} predates eval.best_by" in capsys.readouterr().err
    assert sorted(p.name for p in run_dir.iterdir()) == ["last.pt"]  # refused before anything was written


@pytest.mark.slow
@pytest.mark.parametrize("train, window, cells", [
    (["optim.train=planning"], [4.0, 16.0, 8.0], (10, 8)),  # on the stored scenes, the default window
    (["optim.train=heads", "guidance.aggregate_frames=64", "guidance.fit_steps=4"], [2.0, 24.0, 12.0], (13, 12))])
def test_a_refinement_that_reads_f_bev_trains_on_what_is_stored_and_drives_from_its_checkpoint(tiny_checkpoint,
                                                                                                tmp_path, train,
                                                                                                window, cells):
    extra = ["iterations=1", "optim.critic_warmup_iterations=0", "actor.refinement_bev=8", "guidance.coef=1",
             f"actor.refinement_window={window}"]
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TINY, *extra, *train]) == 0
    last = load_checkpoint(tmp_path / "last.pt")
    assert last["config"]["actor"]["refinement_bev"] == 8 and last["config"]["actor"]["refinement_window"] == window
    ego_bev = {k: v for k, v in last["actor_state"].items() if k.startswith("ego_bev.")}
    fresh_config = ActorConfig(refinement_bev=8, refinement_window=window)
    fresh = {k: v for k, v in heads_state(actor_params(make_actor(make_model(), fresh_config))).items()
             if k.startswith("ego_bev.")}
    assert ego_bev.keys() == fresh.keys() and ego_bev["ego_bev.embed.1.weight"].shape == (8, 64 * cells[0] * cells[1])
    # the expert's guidance reaches the window's embedding through the refinement it feeds
    assert not torch.equal(ego_bev["ego_bev.embed.1.weight"], fresh["ego_bev.embed.1.weight"])
    assert last["actor_state"]["refinement.out.weight"].abs().sum() > 0
    policy = CheckpointPolicy(tmp_path / "last.pt")
    assert policy.actor_config.refinement_bev == 8 and policy.actor_config.refinement_window == window
    if "optim.train=heads" in train:  # DAgger's aggregate keeps the window the refinement read with each frame
        stored = torch.load(tmp_path / "dagger" / "iteration_00000.pt", weights_only=True)
        assert stored[PLAN_KEY][EGO_WINDOW_KEY].shape == (16, 64, *cells)


@pytest.mark.slow
@pytest.mark.parametrize("agents_from", ["detected", "privileged"])
def test_an_agents_refinement_trains_on_dagger_s_stored_boxes_and_drives_from_its_checkpoint(tiny_checkpoint,
                                                                                              tmp_path, agents_from):
    extra = ["iterations=1", "optim.critic_warmup_iterations=0", "optim.train=heads", "guidance.coef=1",
             "guidance.aggregate_frames=64", "guidance.fit_steps=4", "actor.refinement_agents=8",
             f"actor.refinement_agents_from={agents_from}"]
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TINY, *extra]) == 0
    last = load_checkpoint(tmp_path / "last.pt")
    assert last["config"]["actor"]["refinement_agents_from"] == agents_from
    fresh = heads_state(actor_params(make_actor(make_model(), ActorConfig(refinement_agents=8,
                                                                          refinement_agents_from=agents_from))))
    embedding = "agent_set.embed.0.weight"
    assert last["actor_state"][embedding].shape == fresh[embedding].shape == (8, 8)
    assert not torch.equal(last["actor_state"][embedding], fresh[embedding])  # the guidance reached the agent set
    stored = torch.load(tmp_path / "dagger" / "iteration_00000.pt", weights_only=True)
    rows = make_model().cfg.agents.queries if agents_from == "detected" else 16  # the env config's agents_max
    assert stored[PLAN_KEY][HEAD_AGENTS_KEY].shape == (16, rows, 8)
    policy = CheckpointPolicy(tmp_path / "last.pt")
    assert policy.actor_config.refinement_agents == 8 and policy.keys[-1] == (
        "agents" if agents_from == "privileged" else "ego_status")


def test_an_agents_refinement_on_cached_scenes_is_refused_before_the_run_starts(tiny_checkpoint, tmp_path, capsys):
    run_dir = tmp_path / "run"
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={run_dir}", *TINY, "optim.train=planning",
                     "optim.cache_perception=true", "actor.refinement_agents=8"]) == 2
    assert ("error: actor.refinement_agents reads agent boxes that the stored scenes (optim.cache_perception) do not "
            "keep: set optim.train=heads") in capsys.readouterr().err
    assert not (run_dir / "run.json").exists()


def test_bc_regularization_and_frozen_encoder(tiny_checkpoint, tmp_path, monkeypatch):
    updates = []  # per update: the regularization the update added, and the same L1 worked out here

    def regularization(kind, loss, minibatch):
        reg = original(kind, loss, minibatch)
        dist, rows = loss.last_dist, torch.arange(minibatch.numel())
        mode = dist.mode_logits.argmax(-1)  # the deterministic plan: the argmax mode, the mean refinement
        plan = dist.mode_plans[rows, mode] + dist.delta_max * torch.tanh(dist.delta_loc[rows, mode])
        updates.append((reg.item(), (plan - minibatch["frozen_plan"]).abs().mean().item()))
        return reg

    original = ppo.regularization
    monkeypatch.setattr(ppo, "regularization", regularization)
    extra = ["iterations=1", "optim.critic_warmup_iterations=0", "regularization.kind=bc",
             "optim.frozen=[image_encoder,image_to_bev]", "optim.cache_perception=false"]
    assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TINY, *extra]) == 0
    last, start = load_checkpoint(tmp_path / "last.pt"), load_checkpoint(tiny_checkpoint)
    moved = lambda name: not torch.equal(last["model_state"][name], start["model_state"][name])
    # the encoder's state is weights only (GroupNorm keeps no running statistics), and none of them moved
    encoder = [k for k in start["model_state"] if k.startswith(("image_encoder.", "image_to_bev."))]
    assert encoder and set(encoder) <= {name for name, _ in make_model().named_parameters()}
    assert not any(moved(k) for k in encoder)
    assert any(moved(k) for k in start["model_state"] if k.startswith("planning."))
    # 2 epochs x 2 minibatches of 8: 4 updates.  The first starts from the frozen policy itself (its L1 is zero
    # up to the rounding of a batch of 8 against the batch of 16 the frozen plans came from); later ones moved
    assert len(updates) == 4
    for reg, by_hand in updates:
        assert reg == pytest.approx(by_hand, rel=1e-4, abs=1e-7)
    assert updates[0][1] < 1e-5 < updates[-1][1], updates
    history = json.loads((tmp_path / "history.json").read_text())["train"]
    assert history[0]["reg_bc"] == pytest.approx(sum(reg for reg, _ in updates) / 4) and "reg_kl" not in history[0]


def test_ray_backend_without_ray_is_one_clear_error(tiny_checkpoint, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # as if not installed: `import ray` raises ImportError
    with pytest.raises(SystemExit):
        ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", "collector.backend=ray", *TINY])
    assert "pip install ray / collector.backend=local" in capsys.readouterr().err


def test_unknown_key_and_help(tiny_checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit):
        ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", "optim.learning_rate=1"])
    assert "unknown config key 'optim.learning_rate'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        ppo.main(["--help"])
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    assert "--init" in out and "--resume" in out and "key.sub=value" in out


def run_on_a_local_two_cpu_ray(tiny_checkpoint, run_dir) -> None:
    """The TWO_WORKERS run with its two workers as remote collectors on a local Ray instance, shut down after it."""
    import ray

    ray_run = ["collector.backend=ray", "collector.ray.num_cpus=2", "collector.ray.memory_gb=0.5"]
    try:
        assert ppo.main(["--init", str(tiny_checkpoint), f"run_dir={run_dir}", *TWO_WORKERS, *ray_run]) == 0
    finally:
        ray.shutdown()


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install .[ray])")
def test_ray_backend_collects_on_a_local_two_cpu_instance_and_a_killed_collector_is_replaced(
        tiny_checkpoint, tmp_path, monkeypatch):
    import ray

    collectors, pids = [], []
    make, statistics = ppo_faults.make_collector, ppo.batch_statistics
    monkeypatch.setattr(ppo_faults, "make_collector", lambda *args: collectors.append(make(*args)) or collectors[-1])

    def pid_of_the_first_remote_collector() -> int:
        return ray.get(collectors[-1].remote_collectors[0].__ray_call__.remote(lambda self: os.getpid()))

    def killing_statistics(*args, **kwargs):  # kill -9 of a remote collector's process after its first batch
        pids.append(pid_of_the_first_remote_collector())
        if len(pids) == 1:
            os.kill(pids[0], signal.SIGKILL)
        return statistics(*args, **kwargs)

    monkeypatch.setattr(ppo, "batch_statistics", killing_statistics)
    run_on_a_local_two_cpu_ray(tiny_checkpoint, tmp_path)
    assert len(collectors) == 2 and len(pids) == 2 and pids[0] != pids[1]  # a new one gave the second batch
    last = load_checkpoint(tmp_path / "last.pt", kind="ppo")
    assert (last["iteration"], last["frames"]) == (2, 32)
    history = json.loads((tmp_path / "history.json").read_text())["train"]
    # the two remote collectors' batches (one scenario each) were both used: every ended-or-not step was scored
    assert all(0.0 <= h["pdms"] <= 1.0 for h in history) and history[1]["kl_approx"] != 0.0
    # the loss surfaced in iteration 1's weight sync, which a new collector then took over
    assert [h["collector_restarts"] for h in history] == [1, 1]
    assert last["actor_state"]["refinement.out.weight"].abs().sum() > 0


def collected_log_probs_match_the_learner(batch, actor) -> bool:
    """Whether the log-probs the collector stored equal the learner's actor's log-probs of the same actions."""
    flat = batch.reshape(-1)
    with torch.no_grad():
        recomputed = actor.get_dist(flat.clone()).log_prob(flat["packed_action"])
    return torch.allclose(flat["sample_log_prob"], recomputed, atol=1e-4, rtol=1e-4)


def check_weight_sync(tiny_checkpoint, *backend, device: str = "cpu"):
    """Collect, move the trained actor's weights as an update does, publish them as the loop does after each
    update (ppo.publish_weights), collect again: the second batch must have been sampled with the moved weights
    (its stored log-probs are the trained actor's), the first must not match them.  The collection is the loop's
    own (ppo_faults.Collection over the policy in the roles ppo_policy.make_actors gives it for ``device``).

    What carries the new weights, and so what the check fails without (each measured by leaving it out):
    ``device="cuda"``, a learner off the CPU, collects with a CPU copy of the trained actor (made on the CPU here,
    so no GPU is needed): only the publication's copy into it (Actors.sync_collection) takes them to the workers.
    On Ray, only the collector's update_policy_weights_ (Collection.sync) takes them to the remote collectors.
    With the learner on the CPU the local worker processes read the trained actor's own parameters from shared
    memory: they sample with the update even without the publication (and, locally, without the collector's
    update_policy_weights_), so that case checks the sharing, not the sync."""
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=[*TWO_WORKERS, *backend])
    model, trained, critic = make_policy_from_init(cfg, tiny_checkpoint)
    actors = make_actors(cfg, trained, reference_state("init", model, trained, critic), torch.device(device))
    assert actors.collection_is_copy == (device != "cpu")
    collection = Collection(cfg, actors.collector_policy)
    try:
        before = collection.next_batch(0)
        assert collected_log_probs_match_the_learner(before, trained)
        with torch.no_grad():  # what an optimizer step does to the refinement and its std
            actor_params(trained).refinement.out.weight.add_(0.05)
            actor_params(trained).log_std.sub_(0.5)
        assert not collected_log_probs_match_the_learner(before, trained)
        ppo.publish_weights(actors, collection, 0)
        after = collection.next_batch(1)
        assert collected_log_probs_match_the_learner(after, trained)
    finally:
        collection.shutdown()


def without_latency(val: dict) -> dict:
    return {scenario: {k: v for k, v in metrics.items() if k != "planning_latency_ms"}
            for scenario, metrics in val.items()}


def test_val_episodes_in_worker_processes_score_as_in_this_process_with_the_weights_of_now(tiny_checkpoint):
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=TINY)  # threads=1, as each worker has
    in_workers = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, workers=2))
    _, actor, _ = make_policy_from_init(cfg, tiny_checkpoint)
    with torch_threads(1):  # the learner's in-process episodes must round as the one-thread workers do
        here = without_latency(evaluate_closed_loop(cfg, actor))
        assert without_latency(evaluate_closed_loop(in_workers, actor)) == here
        assert [here[s]["episodes"] for s in ("merge", "highway", "overall")] == [1, 1, 2]
        with torch.no_grad():  # what an update does to the refinement: the workers must drive the new plans
            actor_params(actor).refinement.out.bias.add_(0.5)
        moved = without_latency(evaluate_closed_loop(in_workers, actor))
        assert moved["overall"]["pdms"] != here["overall"]["pdms"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal of a CUDA device that is not there")
def test_device_auto_is_cpu_here_and_cuda_without_one_is_refused(tiny_checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TINY, "device=cuda"])
    assert exit_info.value.code == 2
    assert "device=cuda but no CUDA device is visible; use device=cpu or auto" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        ppo.main(["--init", str(tiny_checkpoint), f"run_dir={tmp_path}", *TINY, "device=tpu"])
    assert "device must be auto, cpu or cuda[:N], got 'tpu'" in capsys.readouterr().err
    assert not (tmp_path / "last.pt").exists()


def test_a_learner_off_the_cpu_collects_with_a_cpu_copy_synced_after_each_update(tiny_checkpoint):
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=TINY)
    model, actor, critic = make_policy_from_init(cfg, tiny_checkpoint)
    weights = reference_state("init", model, actor, critic)
    on_cpu = make_actors(cfg, actor, weights, torch.device("cpu"))
    assert on_cpu.collection is actor and not on_cpu.collection_is_copy  # the workers share the trained weights
    off_cpu = make_actors(cfg, actor, weights, torch.device("cuda"))  # a copy, whatever the learner's device
    copy = off_cpu.collection
    assert off_cpu.collection_is_copy and copy is not actor and all(p.device.type == "cpu" for p in copy.parameters())
    # the collectors of a learner on stored scenes (TINY: the default optim.cache_perception, collector.scenes)
    # run the copy writing its scenes
    assert actor_params(off_cpu.collector_policy) is actor_params(copy)
    published = []

    class Collection:  # what the publication calls after copying: the collector's own sync to its workers
        def sync(self, iteration):
            published.append(torch.equal(actor_params(copy).log_std, actor_params(actor).log_std))

    with torch.no_grad():
        actor_params(actor).log_std.sub_(0.5)
    assert not torch.equal(actor_params(copy).log_std, actor_params(actor).log_std)
    ppo.publish_weights(off_cpu, Collection(), 0)
    assert published == [True]  # the collector synced once, the copy already holding the new weights
    assert all(torch.equal(a, b) for a, b in zip(copy.state_dict().values(), actor.state_dict().values()))


def test_the_worker_processes_leave_the_learner_its_threads(tiny_checkpoint):
    """threads=2 is the learner's: torchrl's MultiSyncCollector sets its caller's torch threads to (threads minus
    its envs), 1 here, unless told (make_collector's num_threads); the learner's update runs between batches, so
    it must still have them once a batch is in."""
    cfg = load_config(PPOConfig, "ppo.yaml", overrides=[*TWO_WORKERS, "threads=2"])
    _, actor, _ = make_policy_from_init(cfg, tiny_checkpoint)
    with torch_threads(2):
        collector = make_collector(cfg, actor)
        try:
            assert torch.get_num_threads() == 2  # torchrl's own default left the learner 1 thread (2 minus 2 envs)
            assert next(iter(collector)).numel() == 16
            assert torch.get_num_threads() == 2  # where the update runs
        finally:
            collector.shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("device", ["cpu", "cuda"], ids=["learner_on_the_cpu", "learner_off_the_cpu"])
def test_after_an_update_the_local_worker_processes_sample_with_the_learners_weights(tiny_checkpoint, device):
    check_weight_sync(tiny_checkpoint, device=device)


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed (pip install .[ray])")
def test_after_an_update_every_remote_ray_collector_samples_with_the_learners_weights(tiny_checkpoint):
    import ray

    try:
        check_weight_sync(tiny_checkpoint, "collector.backend=ray", "collector.ray.num_cpus=2",
                          "collector.ray.memory_gb=0.5")
    finally:
        ray.shutdown()


def test_best_pt_ranks_fewer_at_fault_collisions_first_then_pdms():
    safe, reckless = {"pdms": 0.69, "at_fault_collision_rate": 0.0}, {"pdms": 0.72, "at_fault_collision_rate": 0.1}
    assert val_rank(safe, "at_fault_then_pdms") > val_rank(reckless, "at_fault_then_pdms")
    assert val_rank(reckless, "pdms") > val_rank(safe, "pdms")
    better = {"pdms": 0.70, "at_fault_collision_rate": 0.0}
    assert val_rank(better, "at_fault_then_pdms") > val_rank(safe, "at_fault_then_pdms")
    for best_by in ("pdms", "at_fault_then_pdms"):  # nothing validated, or no step scored, ranks below any val
        assert val_rank(None, best_by) < val_rank(safe, best_by)
        assert val_rank({"pdms": None, "at_fault_collision_rate": 0.0}, best_by) == val_rank(None, best_by)


def test_each_worker_runs_its_scenarios_in_envs_per_scenario_envs_side_by_side():
    assert ppo_collectors.worker_scenarios(["highway", "merge", "roundabout", "intersection"], 2) == [
        ["highway", "roundabout"], ["merge", "intersection"]]
    assert ppo_collectors.worker_scenarios(["highway", "merge", "roundabout", "intersection"], 2, 2) == [
        ["highway", "highway", "roundabout", "roundabout"], ["merge", "merge", "intersection", "intersection"]]
    assert ppo_collectors.worker_scenarios(["merge"], 2, 3) == [["merge"] * 3, ["merge"] * 3]
    with pytest.raises(ConfigError, match="collector.envs_per_scenario must be at least 1, got 0"):
        load_config(PPOConfig, "ppo.yaml", overrides=["collector.envs_per_scenario=0"])


def test_the_val_episodes_plan_eagerly_and_leave_the_collection_actor_compiled():
    """A fresh val worker would compile the planning again (minutes cold) inside the pool's timeout."""
    collecting = make_actor(make_model(), ActorConfig(compile=True))
    policy = ppo_val._val_policy(collecting, "ppo")
    assert actor_params(policy.actor).compiled is False and actor_params(collecting).compiled is True
    for val, kept in zip(policy.actor.parameters(), collecting.parameters(), strict=True):
        assert torch.equal(val, kept) and val is not kept  # the same weights, in a copy
