"""The numbers a behaviour-preserving change must leave identical: run the fixed commands, write one JSON.

    python benchmarks/behaviour_fingerprint.py OUT_DIR [--repo PATH] [--no-run]

Runs, in the repository at --repo (default: this one), with fixed seeds:
1. ``rl_veteranad.eval.evaluate`` of the three built-in policies on 5 test seeds per scenario (closed loop);
2. ``veteranad evaluate --mode open-loop`` of PDM-Closed and constant velocity on 2 expert episodes per scenario;
3. a tiny ``rl_veteranad.train.pretrain`` (2 + 1 expert episodes per scenario, 1 epoch);
4. a 2-iteration ``rl_veteranad.train.ppo`` from that checkpoint (one critic-only iteration, one full update).

``OUT_DIR/fingerprint.json`` holds every metric, loss and logged scalar of those runs, and a SHA-256 of every
checkpoint tensor; wall-clock fields (latency, fps, times, *_s) are left out and OUT_DIR is written as <OUT>
(``--no-run`` rebuilds the JSON from the runs already in OUT_DIR). Two trees behave the same when their
fingerprints are equal: ``diff <(jq -S . a/fingerprint.json) <(jq -S . b/fingerprint.json)``.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import torch

WALL_CLOCK = ("latency", "fps", "time", "seconds", "wall", "revision", "command", "started", "duration_s")


def without_wall_clock(value):
    if isinstance(value, dict):
        return {k: without_wall_clock(v) for k, v in value.items()
                if not any(word in str(k).lower() for word in WALL_CLOCK) and not str(k).endswith("_s")}
    if isinstance(value, list):
        return [without_wall_clock(v) for v in value]
    return value


def tensor_digests(value, prefix=""):
    """name -> sha256 of every tensor in a checkpoint (nested dicts and lists walked)."""
    if isinstance(value, torch.Tensor):
        return {prefix: hashlib.sha256(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
                .hexdigest()[:16]}
    if isinstance(value, dict):
        items = value.items()
    elif isinstance(value, (list, tuple)):
        items = enumerate(value)
    else:
        return {}
    digests = {}
    for key, item in items:
        digests.update(tensor_digests(item, f"{prefix}/{key}"))
    return digests


def scalar_logs(run_dir: Path) -> dict:
    logs = {}
    for path in sorted((run_dir / "logs").rglob("*.csv")):
        name = str(path.relative_to(run_dir / "logs"))
        if any(word in name.lower() for word in WALL_CLOCK) or name.endswith("_s.csv"):
            continue
        with path.open() as f:
            rows = list(csv.reader(f))
        logs[name] = [[c for i, c in enumerate(row) if rows[0][i].lower() not in ("wall_time", "time")]
                      for row in rows] if rows else rows
    return logs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--no-run", action="store_true", help="only rebuild fingerprint.json from OUT_DIR's runs")
    args = parser.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def run(*command: str) -> None:
        print("$ python", " ".join(command), flush=True)
        if not args.no_run:
            subprocess.run([sys.executable, *command], cwd=args.repo, env=env, check=True)

    builtins = ["--policy", "pdm-closed", "--policy", "idm", "--policy", "constant-velocity"]
    run("-m", "rl_veteranad.eval.evaluate", *builtins, "--episodes", "5", "--out", str(out), "--name", "closed_loop")
    run("-m", "rl_veteranad.eval.evaluate", "--mode", "open-loop", "--policy", "pdm-closed", "--policy",
        "constant-velocity", "--open-loop-episodes", "2", "--open-loop-data", str(out / "open_loop_data"), "--out", str(out),
        "--name", "open_loop")
    pretrain = out / "pretrain"
    run("-m", "rl_veteranad.train.pretrain", f"run_dir={pretrain}", f"data.root={out / 'demos'}", "data.train_seeds=2",
        "data.val_seeds=1", "training.epochs=1")
    ppo = out / "ppo"
    run("-m", "rl_veteranad.train.ppo", "--init", str(pretrain / "best.pt"), f"run_dir={ppo}", "iterations=2",
        "collector.frames_per_batch=128", "optim.minibatch_size=64", "optim.critic_warmup_iterations=1",
        "eval.every=2", "eval.episodes=1")

    fingerprint = {
        "closed_loop": without_wall_clock(json.loads((out / "closed_loop" / "metrics.json").read_text())),
        "open_loop": without_wall_clock(json.loads((out / "open_loop" / "metrics.json").read_text())),
    }
    for name, run_dir in (("pretrain", pretrain), ("ppo", ppo)):
        fingerprint[name] = {
            "metrics": without_wall_clock(json.loads((run_dir / "metrics.json").read_text())),
            "logs": scalar_logs(run_dir),
            **{checkpoint: tensor_digests(torch.load(run_dir / checkpoint, weights_only=True))
               for checkpoint in ("last.pt", "best.pt")},
        }
        if (run_dir / "history.json").exists():
            fingerprint[name]["history"] = without_wall_clock(json.loads((run_dir / "history.json").read_text()))
    text = json.dumps(fingerprint, indent=1, sort_keys=True, default=str).replace(str(out), "<OUT>")
    (out / "fingerprint.json").write_text(text)
    print(f"wrote {out / 'fingerprint.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
