"""Ship a checkpoint in the repository: without its training state, with a manifest of where it came from.

    .venv/bin/python benchmarks/release_checkpoint.py runs/ppo/best.pt --out results/NAME/best.pt
    .venv/bin/python benchmarks/release_checkpoint.py results/issue15_ppo/penalty0/best.pt    # in place

The released checkpoint is what ``veteranad evaluate --checkpoint`` reads: it loses its optimizer and scheduler state
and, a ppo one, the frozen reference policy (``--resume`` needs them, evaluation does not).  Beside it,
``<name>.manifest.json``: the command that trained it and its git revision (the run's
run.json), its env steps and wall time (a ppo checkpoint's ``frames`` and the run's collect + update seconds up
to it from history.json; a pretrain run's expert env steps and collection + training seconds from its
metrics.json), the machine the run recorded (or ``--machine``), and the file's size and SHA-256
(tests/test_release_checkpoint.py checks every shipped checkpoint against its manifest).  ``--run-json`` /
``--metrics`` / ``--history`` name the run's files where they do not sit beside the checkpoint under their usual
names.

A ppo checkpoint whose planner is its ``--init`` checkpoint's bit for bit (``optim.train=heads``) ships its heads
only where that init is shipped in the same ``results`` tree: ``planner_from`` names it (relative to the release's
folder, with its SHA-256) and ``rl_veteranad.common.checkpoint.load_checkpoint`` reads the planner from it, 1.5 MB
instead of 3.5 MB.  The init is the run.json's ``init``, relative to the repository root.  A release over a
checkpoint that shipped ones name in their ``planner_from`` is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from results_table import MissingRun, imitation_cost, ppo_cost  # noqa: E402

import torch  # noqa: E402

from rl_veteranad.common.checkpoint import PLANNER_FROM, CheckpointError, load_checkpoint, save_checkpoint  # noqa: E402
from rl_veteranad.common.files import REPO_ROOT, file_digest  # noqa: E402
from rl_veteranad.model.planners import check_planner_matches, planner_from_checkpoint  # noqa: E402

TRAINING_STATE = ("optimizer_state", "scheduler_state", "reference")  # what only --resume reads


def manifest_path(checkpoint: Path) -> Path:
    return checkpoint.with_name(f"{checkpoint.stem}.manifest.json")


def training_record(kind: str, source: Path, metrics: Path, history: Path) -> dict:
    """Env steps and wall seconds of the training behind the checkpoint (rl_veteranad.train.pretrain or .ppo)."""
    if kind == "ppo":
        frames, seconds, run_frames, run_seconds = ppo_cost(source, history)
        return {"env_steps": frames, "wall_s": round(seconds, 1), "run_env_steps": run_frames,
                "run_wall_s": round(run_seconds, 1), "wall_counts": "collect + update of the iterations up to it"}
    frames, seconds = imitation_cost(metrics)
    return {"env_steps": frames, "wall_s": round(seconds, 1), "env_steps_are": "the expert's, in the train split",
            "wall_counts": "demonstration collection + training"}


def shipped_tree(path: Path) -> Path | None:
    """The ``results`` folder a release lies in (its nearest ancestor of that name), or None."""
    return next((folder for folder in path.resolve().parents if folder.name == "results"), None)


def frozen_planner_source(checkpoint: dict, init: str | None, out: Path) -> dict | None:
    """``planner_from`` for a ppo checkpoint whose planner (its model_state bit for bit, its planner, model config
    and anchors: ``check_planner_matches``) is its init checkpoint's, the init shipped in the same results tree
    as ``out``; None (ship the planner) for any other."""
    if checkpoint["kind"] != "ppo" or not init:
        return None
    init_path = (Path(init) if Path(init).is_absolute() else REPO_ROOT / init).resolve()
    tree = shipped_tree(out)
    if not init_path.is_file() or tree is None or tree not in init_path.parents:
        return None
    planner = load_checkpoint(init_path)
    ours, theirs = checkpoint["model_state"], planner["model_state"]
    if ours.keys() != theirs.keys() or not all(torch.equal(ours[k], theirs[k]) for k in ours):
        return None
    try:
        check_planner_matches(planner, planner_from_checkpoint(checkpoint), str(init_path))
    except CheckpointError:
        return None
    return {"path": Path(os.path.relpath(init_path, out.resolve().parent)).as_posix(),
            "sha256": file_digest(init_path)}


def planner_dependants(out: Path) -> list[Path]:
    """The shipped manifests in ``out``'s results tree whose ``planner_from`` is ``out``: releasing over it
    would change the file they were checked against."""
    tree = shipped_tree(out)
    if tree is None or not out.exists():
        return []
    target = out.resolve()
    return [manifest for manifest in sorted(tree.glob("**/*.manifest.json"))
            if (planner := json.loads(manifest.read_text()).get(PLANNER_FROM))
            and (manifest.parent / planner).resolve() == target]


def release(source: Path, out: Path, run_json: Path, metrics: Path, history: Path, machine: str | None = None
            ) -> dict:
    """Write the released checkpoint to ``out`` and its manifest beside it; returns the manifest.  ``machine``:
    where the run trained, for a run.json that does not record it."""
    dependants = planner_dependants(out)
    if dependants:
        raise CheckpointError(f"{out} is the frozen planner of {len(dependants)} shipped checkpoints (their "
                              f"planner_from, e.g. {dependants[0]}): releasing over it would break them; release "
                              "to another path")
    checkpoint = load_checkpoint(source)
    if checkpoint["kind"] not in ("pretrain", "ppo"):
        raise CheckpointError(f"{source} is a '{checkpoint['kind']}' checkpoint; release pretrain or ppo ones")
    if not run_json.is_file():
        raise MissingRun(str(run_json))
    run = json.loads(run_json.read_text())
    record = training_record(checkpoint["kind"], source, metrics, history)
    for key in (*TRAINING_STATE, "format_version"):
        checkpoint.pop(key, None)
    planner_from = frozen_planner_source(checkpoint, run.get("init"), out)
    if planner_from is not None:
        checkpoint.pop("model_state")
        checkpoint[PLANNER_FROM] = planner_from
    save_checkpoint(out, checkpoint)
    manifest = {"checkpoint": out.name, "kind": checkpoint["kind"], "planner": checkpoint.get("planner", "veteranad"),
                "command": run["command"], "git_revision": run["git_revision"],
                **({"init": run["init"]} if "init" in run else {}),
                **({PLANNER_FROM: planner_from["path"]} if planner_from else {}), **record,
                "machine": run.get("machine") or machine or "not recorded by the run (pass --machine)",
                "bytes": out.stat().st_size, "sha256": file_digest(out)}
    manifest_path(out).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("checkpoint", type=Path, help="a pretrain or ppo checkpoint (its run's files beside it)")
    parser.add_argument("--out", type=Path, help="where to write the released checkpoint (default: in place)")
    parser.add_argument("--run-json", type=Path, help="the run's run.json (default: beside the checkpoint)")
    parser.add_argument("--metrics", type=Path, help="a pretrain run's metrics.json (default: beside it)")
    parser.add_argument("--history", type=Path, help="a ppo run's history.json (default: beside it)")
    parser.add_argument("--machine", help="where the run trained, when its run.json does not say (runs before "
                        "issue 16 did not record it)")
    args = parser.parse_args(argv)
    run_dir = args.checkpoint.parent
    try:
        manifest = release(args.checkpoint, args.out or args.checkpoint, args.run_json or run_dir / "run.json",
                           args.metrics or run_dir / "metrics.json", args.history or run_dir / "history.json",
                           args.machine)
    except CheckpointError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except MissingRun as missing:
        print(f"error: {missing} does not exist: the release reads the run's run.json, and its history.json (ppo) or "
              f"metrics.json (pretrain); pass --run-json / --history / --metrics where they lie elsewhere",
              file=sys.stderr)
        return 2
    print(json.dumps(manifest, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
