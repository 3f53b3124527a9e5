"""Checkpoints: data, never code.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts,
written atomically (``common.files.replacing``: a crash or a refused write
leaves the previous file intact, and the latter is one WriteError) and read
with ``torch.load(weights_only=True)``, which refuses anything that would run
code.  Every read error is one message that names the file and what to do.

A released ppo checkpoint whose planner stayed frozen (``optim.train=heads``) may keep its heads only: instead of
``model_state`` it names, in ``planner_from``, the checkpoint the planner is bit for bit (its path relative to the
checkpoint's folder and its SHA-256; benchmarks/release_checkpoint.py writes it).  ``load_checkpoint`` reads the
planner from there, so every reader sees a whole checkpoint; the shipped ppo rows share one imitation planner
instead of carrying 2 MB copies of it.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch

from rl_veteranad.common.config import ABSENT, differences
from rl_veteranad.common.files import file_digest, replacing

FORMAT_VERSION = 1
REQUIRED_KEYS = ("format_version", "kind", "model_config", "model_state", "anchors")
PLANNER_FROM = "planner_from"  # a heads-only checkpoint: {"path": relative to its folder, "sha256": hex}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message says why and how to fix it."""


def save_checkpoint(path: str | Path, checkpoint: dict[str, Any]) -> None:
    """Write ``checkpoint`` (which must hold REQUIRED_KEYS but format_version, a heads-only one ``planner_from``
    for ``model_state``) to ``path`` atomically."""
    path = Path(path)
    checkpoint = {"format_version": FORMAT_VERSION, **checkpoint}
    provided = {*checkpoint, "model_state"} if PLANNER_FROM in checkpoint else set(checkpoint)
    missing = [k for k in REQUIRED_KEYS if k not in provided]
    if missing:
        raise CheckpointError(f"refusing to write a checkpoint without {missing}")
    with replacing(path) as temporary, open(temporary, "wb") as f:
        torch.save(checkpoint, f)
        f.flush()
        os.fsync(f.fileno())


def load_checkpoint(path: str | Path, kind: str | None = None) -> dict[str, Any]:
    """Read a checkpoint, refusing a missing, corrupt, foreign or wrong-kind file with one clear message."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; pass the path of a .pt file written by "
                              "rl_veteranad.train.pretrain or rl_veteranad.train.ppo (e.g. runs/pretrain/best.pt)")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as error:
        raise CheckpointError(f"checkpoint {path} cannot be read ({type(error).__name__}: {str(error)[:200]}); "
                              "it is truncated, corrupt or not a checkpoint of this project: use another file "
                              "or retrain") from error
    if isinstance(checkpoint, dict) and PLANNER_FROM in checkpoint:
        checkpoint = with_frozen_planner(path, checkpoint)
    lacking = [k for k in REQUIRED_KEYS if not isinstance(checkpoint, dict) or k not in checkpoint]
    if lacking:
        raise CheckpointError(f"{path} is not a rl-veteranad checkpoint (it lacks {lacking})")
    if checkpoint["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {checkpoint['format_version']}, this code "
                              f"reads version {FORMAT_VERSION}; retrain or use the matching code revision")
    if kind is not None and checkpoint["kind"] != kind:
        raise CheckpointError(f"checkpoint {path} is a '{checkpoint['kind']}' checkpoint, expected '{kind}'")
    return checkpoint


def with_frozen_planner(path: Path, checkpoint: dict[str, Any]) -> dict[str, Any]:
    """A heads-only checkpoint made whole: the model_state of the checkpoint its ``planner_from`` names, refused
    where that file is missing or changed since the release (which checked its planner, config and anchors)."""
    source = checkpoint[PLANNER_FROM]
    if not (isinstance(source, dict) and all(isinstance(source.get(k), str) for k in ("path", "sha256"))):
        raise CheckpointError(f"checkpoint {path}: its planner_from ({str(source)[:100]}) is not "
                              "{'path': ..., 'sha256': ...}; release it again from its run")
    planner_path = path.parent / source["path"]
    if not planner_path.is_file():
        raise CheckpointError(f"checkpoint {path} keeps its heads only: its frozen planner is read from "
                              f"{planner_path} (planner_from), which does not exist; keep the checkpoint in the "
                              "results/ tree it was released into, or release it again from its run")
    if file_digest(planner_path) != source["sha256"]:
        raise CheckpointError(f"checkpoint {path} keeps its heads only, and {planner_path}, where its frozen planner "
                              "is read from, is not the file it was released against (its SHA-256 differs); "
                              "restore that file from git or release the checkpoint again from its run")
    planner = load_checkpoint(planner_path)
    whole = {key: value for key, value in checkpoint.items() if key != PLANNER_FROM}
    return {**whole, "model_state": planner["model_state"]}


def check_matches(checkpoint: dict[str, Any], model_config: dict, anchors: torch.Tensor, where: str) -> None:
    """Refuse a checkpoint whose model config or anchors differ from the run's, naming the difference."""
    differing = [_difference(*d) for d in differences(checkpoint["model_config"], model_config)]
    if differing:
        raise CheckpointError(f"{where} was trained with another model config: " + "; ".join(differing[:6])
                              + " (pass the checkpoint's config, or start from scratch)")
    saved = checkpoint["anchors"]
    if tuple(saved.shape) != tuple(anchors.shape) or not torch.equal(saved.float(), anchors.float()):
        raise CheckpointError(f"{where} was trained with other anchors (shape {tuple(saved.shape)} vs "
                              f"{tuple(anchors.shape)}, max difference "
                              f"{_max_difference(saved, anchors)}); use the anchors file it was trained with")


def _difference(path: str, saved: Any, run: Any) -> str:
    if saved is ABSENT or run is ABSENT:
        return f"{path} only in the {'run' if saved is ABSENT else 'checkpoint'}"
    return f"{path}: checkpoint {saved!r}, run {run!r}"


def _max_difference(a: torch.Tensor, b: torch.Tensor) -> str:
    if a.shape != b.shape:
        return "n/a"
    return f"{(a.float() - b.float()).abs().max().item():.3g}"
