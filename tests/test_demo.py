"""python -m rl_veteranad.demo: which stage commands run, which are reused, which resume (subprocesses replaced
by a recorder that writes what each stage would)."""

from __future__ import annotations

import dataclasses
import sys

import pytest

from rl_veteranad import demo


@pytest.fixture
def recorded(tmp_path, monkeypatch):
    root = tmp_path / "runs" / "demo"
    monkeypatch.setitem(demo.RECIPES, "full", dataclasses.replace(demo.RECIPES["full"], root=str(root)))
    calls = []

    def fake_run(stage, command):
        calls.append((stage, command))
        if stage == "evaluate":
            (root / "report.md").write_text("| policy | PDMS |\n")
        else:
            run_dir = root / stage
            run_dir.mkdir(parents=True, exist_ok=True)
            for name in ("last.pt", "best.pt", "metrics.json"):
                (run_dir / name).write_text("x")

    monkeypatch.setattr(demo, "run", fake_run)
    return root, calls


def test_fresh_demo_runs_the_three_stages_in_order_with_their_arguments(recorded, capsys):
    root, calls = recorded
    assert demo.main([]) == 0
    assert [stage for stage, _ in calls] == ["pretrain", "ppo", "evaluate"]
    pretrain, ppo, evaluate = (command for _, command in calls)
    assert pretrain[:2] == ["-m", "rl_veteranad.pretrain"] and pretrain[-1] == f"run_dir={root / 'pretrain'}"
    assert "--resume" not in pretrain
    assert ppo[:4] == ["-m", "rl_veteranad.ppo", "--init", str(root / "pretrain" / "best.pt")]
    assert "iterations=8" in ppo and ppo[-1] == f"run_dir={root / 'ppo'}"
    assert evaluate[:2] == ["-m", "envs.evaluate"] and "--plots" in evaluate
    checkpoints = [evaluate[i + 1] for i, arg in enumerate(evaluate) if arg == "--checkpoint"]
    assert checkpoints == [str(root / "pretrain" / "best.pt"), str(root / "ppo" / "best.pt")]
    assert evaluate[evaluate.index("--out") + 1] == str(root.parent)
    assert evaluate[evaluate.index("--name") + 1] == "demo"
    out = capsys.readouterr().out
    assert "about 20 min" in out.splitlines()[0] and "| policy | PDMS |" in out


def test_finished_stages_are_reused_and_an_interrupted_one_resumes(recorded):
    root, calls = recorded
    demo.main([])
    calls.clear()
    demo.main([])  # everything exists and the report is newer than both checkpoints
    assert calls == []
    (root / "ppo" / "metrics.json").unlink()  # PPO interrupted: last.pt without metrics.json
    (root / "report.md").unlink()
    demo.main([])
    assert [stage for stage, _ in calls] == ["ppo", "evaluate"]
    assert calls[0][1][:3] == ["-m", "rl_veteranad.ppo", "--resume"]


def test_a_failing_stage_stops_the_demo_with_the_way_on(monkeypatch):
    started = []
    monkeypatch.setattr(demo.subprocess, "run",
                        lambda command: started.append(command) or demo.subprocess.CompletedProcess(command, 3))
    with pytest.raises(SystemExit, match="pretrain stage failed \\(exit 3\\).*finished stages are reused"):
        demo.run("pretrain", ["-m", "rl_veteranad.pretrain"])
    assert started == [[sys.executable, "-m", "rl_veteranad.pretrain"]]  # this interpreter: the venv's
