"""python -m rl_veteranad.demo (``make demo``, ``make demo QUICK=1``): pretrain -> PPO -> evaluate, end to end.

    python -m rl_veteranad.demo            # the tiny recipe at a small budget: ~20 min on two CPU cores
    python -m rl_veteranad.demo --quick    # a few-minute first look (tiny data, 1 epoch, 2 PPO iterations)

The three mission commands in turn, each a subprocess with its own progress bar, all under ``runs/demo``
(``runs/demo_quick`` with --quick):

1. ``python -m rl_veteranad.pretrain run_dir=<root>/pretrain ...``   demonstrations, anchors, imitation
2. ``python -m rl_veteranad.ppo --init <root>/pretrain/best.pt run_dir=<root>/ppo ...``   closed-loop PPO
3. ``python -m envs.evaluate --policy pdm-closed --policy idm --policy constant-velocity
   --checkpoint <root>/pretrain/best.pt --checkpoint <root>/ppo/best.pt --plots ...``   -> <root>/report.md

A stage whose outputs exist is reused: a finished run (its ``metrics.json``) is skipped, an interrupted one
(``last.pt`` only) is resumed with ``--resume``, and the report is rebuilt only when a checkpoint is newer.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class Recipe:
    """What each stage is told; the estimate is the measured wall time on this two-core machine."""

    root: str
    pretrain: list[str]
    ppo: list[str]
    evaluate: list[str]
    minutes: int
    builtin_policies: list[str] = field(default_factory=lambda: ["pdm-closed", "idm", "constant-velocity"])


RECIPES = {
    "full": Recipe(
        root="runs/demo",
        pretrain=["data.train_seeds=24", "training.epochs=4"],  # 24 + 4 expert episodes per scenario
        ppo=["iterations=8", "eval.every=4"],  # 8 x 1024 env steps
        evaluate=["--episodes", "5"],
        minutes=20,
    ),
    "quick": Recipe(
        root="runs/demo_quick",
        pretrain=["data.root=data/demos_quick", "data.train_seeds=2", "data.val_seeds=1", "training.epochs=1"],
        ppo=["iterations=2", "collector.frames_per_batch=256", "optim.critic_warmup_iterations=1",
             "eval.every=2", "eval.episodes=1"],
        evaluate=["--episodes", "2"],
        minutes=6,
    ),
}


def run(stage: str, command: list[str]) -> None:
    print(f"\n=== {stage}: {' '.join(command)}", flush=True)
    start = time.perf_counter()
    done = subprocess.run([sys.executable, *command])
    if done.returncode != 0:
        sys.exit(f"demo: the {stage} stage failed (exit {done.returncode}); fix the error above and run the demo "
                 "again: finished stages are reused, an interrupted one is resumed")
    print(f"=== {stage} took {(time.perf_counter() - start) / 60:.1f} min", flush=True)


def training_stage(stage: str, module: str, run_dir: Path, arguments: list[str]) -> None:
    """A training command, skipped when its run finished, resumed when it was interrupted."""
    if (run_dir / "metrics.json").exists():
        print(f"\n=== {stage}: reusing {run_dir} (finished; delete it to redo)")
        return
    resume = ["--resume"] if (run_dir / "last.pt").exists() else []
    run(stage, ["-m", module, *resume, *arguments, f"run_dir={run_dir}"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rl_veteranad.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="the few-minute version")
    args = parser.parse_args(argv)
    recipe = RECIPES["quick" if args.quick else "full"]
    root = Path(recipe.root)
    print(f"rl-veteranad demo{' (quick)' if args.quick else ''}: pretrain -> PPO -> evaluate under {root}; "
          f"about {recipe.minutes} min on two CPU cores (finished stages are reused)", flush=True)
    start = time.perf_counter()
    pretrained, fine_tuned = root / "pretrain" / "best.pt", root / "ppo" / "best.pt"
    training_stage("pretrain", "rl_veteranad.pretrain", root / "pretrain", recipe.pretrain)
    training_stage("ppo", "rl_veteranad.ppo", root / "ppo", ["--init", str(pretrained), *recipe.ppo])
    report = root / "report.md"
    newest = max(pretrained.stat().st_mtime, fine_tuned.stat().st_mtime)
    if report.exists() and report.stat().st_mtime > newest:
        print(f"\n=== evaluate: reusing {report} (newer than both checkpoints)")
    else:
        policies = [arg for name in recipe.builtin_policies for arg in ("--policy", name)]
        run("evaluate", ["-m", "envs.evaluate", *policies, "--checkpoint", str(pretrained), "--checkpoint",
                         str(fine_tuned), *recipe.evaluate, "--plots", "--out", str(root.parent), "--name",
                         root.name])
    print(f"\n{report.read_text()}\nreport: {report} (plots beside it); demo wall time "
          f"{(time.perf_counter() - start) / 60:.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
