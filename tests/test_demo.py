"""python -m rl_veteranad.demo: which stage commands run, which are reused, which resume, and the report it writes
(subprocesses replaced by a recorder that writes what each stage would)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import sys
import textwrap
import threading
import time

import pytest

from rl_veteranad import demo
from rl_veteranad.common.checkpoint import load_checkpoint
from rl_veteranad.common.files import REPO_ROOT

SCENES = ("highway", "merge", "roundabout", "intersection")


def aggregates(pdms: float, at_fault: float) -> dict:
    scores = {"pdms": pdms, "ds": 0.5, "sr": 0.25, "at_fault_collision_rate": at_fault, "off_road_rate": 0.1,
              "episodes": 20}
    return {"overall": scores, **{s: {**scores, "episodes": 5} for s in SCENES}}


def episode(policy: str, scene: str, seed: int, completed: bool) -> dict:
    """A metrics.json episode that succeeded (route completed, no infraction) or stopped at a third of its route."""
    return {"policy": policy, "scenario": scene, "seed": seed, "steps": 40, "duration": 20.0,
            "route_completion": 1.0 if completed else 1 / 3, "completed": completed, "distance": 300.0,
            "at_fault_vehicle_collisions": 0, "static_collisions": 0, "collisions_not_at_fault": 0, "off_road": False,
            "timed_out": not completed, "mean_speed": 15.0, "comfort_violations": 0, "pdms": 0.7, "nc": 1.0,
            "dac": 1.0, "ep": 0.5, "ttc": 1.0, "comfort": 1.0, "planning_latency_ms": 10.0}


def val_entry(iteration: int, pdms: float, at_fault: float) -> dict:
    return {"iteration": iteration, "frames": 1024 * iteration, "pdms": pdms, "at_fault_collision_rate": at_fault}


@pytest.fixture
def recorded(tmp_path, monkeypatch):
    root = tmp_path / "runs" / "demo"
    monkeypatch.setattr(demo, "DEMO", dataclasses.replace(demo.DEMO, root=str(root)))
    calls = []
    val = [val_entry(0, 0.70, 0.05), val_entry(4, 0.72, 0.05), val_entry(8, 0.71, 0.0)]
    # the test seeds each checkpoint completes (5 per scenario), by its policy label's end: the demo's run completes
    # every episode, imitation and the shipped fine-tuning the first of each scenario only
    completes = {"best.pt": range(5), "imitation.pt": range(1)}

    def fake_run(stage, command):
        calls.append((stage, command))
        if command[1] == "rl_veteranad.eval.evaluate":
            out = root / command[command.index("--name") + 1]
            (out / "videos").mkdir(parents=True)
            policies = {"pdm-closed": aggregates(0.82, 0.0)} if "--policy" in command else {}
            episodes = []
            for i, arg in enumerate(command):
                if arg == "--checkpoint":
                    policies[command[i + 1]] = aggregates(0.69 + 0.01 * len(policies), 0.05)
                    done = next((seeds for end, seeds in completes.items() if command[i + 1].endswith(end)), range(1))
                    episodes += [episode(command[i + 1], scene, 2000000 + k, k in done) for scene in SCENES
                                 for k in range(5)]
                    for scene in SCENES:  # rl_veteranad.eval.video's names: the policy label, the scenario, the seed
                        label = command[i + 1].replace("/", "_")
                        (out / "videos" / f"{label}_{scene}_2000000.gif").write_bytes(b"GIF89a")
            (out / "metrics.json").write_text(json.dumps({"aggregates": policies, "episodes": episodes}))
        else:
            run_dir = root / "ppo"
            run_dir.mkdir(parents=True, exist_ok=True)
            for name in ("last.pt", "best.pt", "metrics.json"):
                (run_dir / name).write_text("x")
            (run_dir / "history.json").write_text(json.dumps({"train": [{"frames": 12288}], "val": val}))
            (run_dir / "config.yaml").write_text("eval: {best_by: at_fault_then_pdms}\n")
        return 1.0

    monkeypatch.setattr(demo, "run", fake_run)
    return root, calls, val, completes


def test_the_demo_evaluates_the_shipped_checkpoints_fine_tunes_and_reports(recorded, capsys):
    root, calls, *_ = recorded
    assert demo.main([]) == 0
    assert [stage for stage, _ in calls] == ["evaluate the shipped checkpoints", "fine-tune the imitation model",
                                             "evaluate the demo's run"]
    shipped, ppo, own = (command for _, command in calls)
    checkpoints = [shipped[i + 1] for i, arg in enumerate(shipped) if arg == "--checkpoint"]
    assert checkpoints == [str(demo.IMITATION), str(demo.FINE_TUNED)] and "--video" in shipped
    # the report shows the two checkpoints' films side by side: the expert is not filmed
    assert [shipped[i + 1] for i, arg in enumerate(shipped) if arg == "--film"] == checkpoints
    assert ppo[:4] == ["-m", "rl_veteranad.train.ppo", "--init", str(demo.IMITATION)]
    assert "iterations=8" in ppo and "guidance.ppo=false" in ppo  # Demo.ppo: the chosen recipe at its budget
    assert ppo[-1] == f"run_dir={root / 'ppo'}"
    assert own[own.index("--checkpoint") + 1] == str(root / "ppo" / "best.pt")
    report = (root / "report.md").read_text().splitlines()
    # every test episode a success against one in five: both intervals lie above imitation's, and every episode
    # of the demo's run does at least as well (P = 1 - 0.5 x the 4 of 20 tied)
    assert report[0] == ("On 20 test episodes, imitation + DAgger at the demo's budget (12,288 env steps) beat the "
                         "imitation model: SR 1.00 [1.00, 1.00] against 0.20 [0.05, 0.40], DS 1.000 [1.000, 1.000] "
                         "against 0.467 [0.367, 0.600] (95 % intervals over the test episodes), P(SR improvement) "
                         "0.90 [0.80, 0.97].")
    # then val: iteration 8 ranks first (fewest at-fault collisions, then PDMS) and beats the initial policy on
    # both; iteration 4's higher PDMS came with the initial policy's collisions
    assert report[1] == ("imitation + DAgger at the demo's budget (12,288 env steps) beat the imitation model on "
                         "val: val closed-loop PDMS 0.700 -> 0.710 (iteration 8), at-fault 5% -> 0%.")
    assert any(line.startswith("| PDM-Closed-style expert (privileged) | 0.820 |") for line in report)
    assert any(line.startswith("| imitation + DAgger, this demo (12,288 steps") for line in report)
    gif_row = next(line for line in report if line.startswith("| roundabout | ![]("))
    shipped_film = f"{demo.FINE_TUNED.parent.name}_{demo.FINE_TUNED.name}_roundabout_2000000.gif"
    assert "imitation.pt_roundabout_2000000.gif" in gif_row and shipped_film in gif_row
    out = capsys.readouterr().out
    assert "about 10 min" in out.splitlines()[0]  # Demo.minutes, announced first


def test_a_demo_whose_ppo_did_not_beat_imitation_says_so_first(recorded):
    root, calls, val, completes = recorded
    completes["best.pt"] = range(1)  # the demo's run completes the same test episodes as imitation
    val[1:] = [val_entry(4, 0.69, 0.0), val_entry(8, 0.72, 0.10)]  # fewer collisions at a lower PDMS, and the reverse
    demo.main([])
    test, first = (root / "report.md").read_text().splitlines()[:2]
    assert test == ("On 20 test episodes, imitation + DAgger at the demo's budget (12,288 env steps) is within the "
                    "spread of the imitation model: SR 0.20 [0.05, 0.40] against 0.20 [0.05, 0.40], DS 0.467 [0.367, "
                    "0.600] against 0.467 [0.367, 0.600] (95 % intervals over the test episodes), P(SR improvement) "
                    "0.50 [0.50, 0.50].")
    assert first == ("imitation + DAgger at the demo's budget (12,288 env steps) did NOT beat the imitation model on "
                     "val (val closed-loop PDMS 0.700 -> 0.690 (iteration 4), at-fault 5% -> 0%), so its best.pt is "
                     "a fine-tuned policy.")
    val[1:] = [val_entry(4, 0.69, 0.10), val_entry(8, 0.72, 0.10)]  # every later val collided more
    (root / "ppo" / "history.json").write_text(json.dumps({"train": [{"frames": 12288}], "val": val}))
    demo.main([])  # the stages reused, the report written again
    first = (root / "report.md").read_text().splitlines()[1]
    assert first.endswith("(val closed-loop PDMS 0.700 -> 0.720 (iteration 8), at-fault 5% -> 10%), so its best.pt "
                          "is the imitation policy.")


def test_finished_stages_are_reused_and_an_interrupted_one_resumes(recorded):
    root, calls, *_ = recorded
    demo.main([])
    calls.clear()
    demo.main([])  # everything exists
    assert calls == []
    (root / "ppo" / "metrics.json").unlink()  # the fine-tuning interrupted: last.pt without metrics.json
    demo.main([])
    assert [stage for stage, _ in calls] == ["fine-tune the imitation model"]
    assert calls[0][1][:3] == ["-m", "rl_veteranad.train.ppo", "--resume"]
    assert "reused" in (root / "report.md").read_text()


def test_reproduce_chains_the_three_commands_from_nothing(tmp_path, monkeypatch):
    root = tmp_path / "runs" / "reproduce"
    monkeypatch.setitem(demo.RECIPES, "reproduce", dataclasses.replace(demo.RECIPES["reproduce"], root=str(root)))
    calls = []

    def fake_run(stage, command):
        calls.append((stage, command))
        if stage == "evaluate":
            (root / "evaluate").mkdir(parents=True)
            (root / "evaluate" / "report.md").write_text("| policy | PDMS |\n")
        return 1.0

    monkeypatch.setattr(demo, "run", fake_run)
    assert demo.main(["--reproduce"]) == 0
    pretrain, ppo, evaluate = (command for _, command in calls)
    assert pretrain == ["-m", "rl_veteranad.train.pretrain", f"run_dir={root / 'pretrain'}"]
    assert ppo == ["-m", "rl_veteranad.train.ppo", "--init", str(root / "pretrain" / "best.pt"),
                   f"run_dir={root / 'ppo'}"]
    checkpoints = [evaluate[i + 1] for i, arg in enumerate(evaluate) if arg == "--checkpoint"]
    assert checkpoints == [str(root / "pretrain" / "best.pt"), str(root / "ppo" / "best.pt")]


def test_a_failing_stage_stops_the_demo_with_the_way_on(monkeypatch):
    started = []

    class Exits3:
        def __init__(self, command):
            started.append(command)

        def wait(self):
            return 3

    monkeypatch.setattr(demo.subprocess, "Popen", Exits3)
    with pytest.raises(SystemExit, match="pretrain stage failed \\(exit 3\\).*finished stages are reused"):
        demo.run("pretrain", ["-m", "rl_veteranad.train.pretrain"])
    assert started == [[sys.executable, "-m", "rl_veteranad.train.pretrain"]]  # this interpreter: the venv's


def test_a_sigterm_to_the_demo_goes_on_to_its_stage_which_stops_at_its_safe_point(tmp_path, capsys):
    ready, saved = tmp_path / "ready", tmp_path / "saved"
    stage = textwrap.dedent(f"""
        import pathlib, sys, time
        from rl_veteranad.common.cli import StopRequest
        with StopRequest() as stop:
            pathlib.Path({str(ready)!r}).touch()
            while not stop.requested:
                time.sleep(0.05)
        pathlib.Path({str(saved)!r}).touch()  # the stage's safe-point save
        sys.exit(stop.exit_code)
    """)

    def stop_the_demo():
        while not ready.exists():
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)  # to the demo alone, as `kill <pid>` or Kubernetes would

    threading.Thread(target=stop_the_demo, daemon=True).start()
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit) as exit_:
        demo.run("pretrain", ["-c", stage])
    assert exit_.value.code == 143 and saved.exists()
    assert ("demo: the pretrain stage stopped on SIGTERM; run the demo again to go on: finished stages are reused, "
            "an interrupted one is resumed") in capsys.readouterr().err
    assert signal.getsignal(signal.SIGTERM) is before


def test_a_partial_evaluation_is_not_reused(tmp_path, monkeypatch):
    out = tmp_path / "shipped"
    out.mkdir()
    (out / "metrics.json").write_text(json.dumps({"partial": {"episodes": 3, "of": 20, "stopped_by": "SIGTERM"}}))
    calls = []
    monkeypatch.setattr(demo, "run", lambda stage, command: calls.append(command) or 1.0)
    assert demo.evaluation_stage("evaluate", out, ["--episodes", "5"]) == 1.0 and len(calls) == 1
    (out / "metrics.json").write_text(json.dumps({"partial": None}))
    assert demo.evaluation_stage("evaluate", out, ["--episodes", "5"]) is None and len(calls) == 1


def test_the_shipped_checkpoints_the_demo_starts_from_are_there_and_of_their_kind():
    """The demo fine-tunes the imitation checkpoint and evaluates both: each must read as a checkpoint of its kind
    (a missing, truncated or Git LFS pointer file is refused; tests/test_release_checkpoint.py checks their
    SHA-256)."""
    assert load_checkpoint(REPO_ROOT / demo.IMITATION, kind="pretrain")["model_state"]
    assert load_checkpoint(REPO_ROOT / demo.FINE_TUNED, kind="ppo")["actor_state"]
