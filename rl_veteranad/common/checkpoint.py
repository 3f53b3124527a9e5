"""Checkpoints: data, never code.

A checkpoint is a plain dict of tensors, numbers, strings, lists and dicts,
written atomically (``common.files.replacing``: a crash or a refused write
leaves the previous file intact, and the latter is one WriteError) and read
with ``torch.load(weights_only=True)``, which refuses anything that would run
code.  Every read error is one message that names the file and what to do.
"""

from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any

import torch

from rl_veteranad.common.config import ABSENT, differences
from rl_veteranad.common.files import replacing

FORMAT_VERSION = 1
REQUIRED_KEYS = ("format_version", "kind", "model_config", "model_state", "anchors")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used; the message says why and how to fix it."""


def save_checkpoint(path: str | Path, checkpoint: dict[str, Any]) -> None:
    """Write ``checkpoint`` (which must hold REQUIRED_KEYS but format_version) to ``path`` atomically."""
    path = Path(path)
    checkpoint = {"format_version": FORMAT_VERSION, **checkpoint}
    missing = [k for k in REQUIRED_KEYS if k not in checkpoint]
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
    lacking = [k for k in REQUIRED_KEYS if not isinstance(checkpoint, dict) or k not in checkpoint]
    if lacking:
        raise CheckpointError(f"{path} is not a rl-veteranad checkpoint (it lacks {lacking})")
    if checkpoint["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {checkpoint['format_version']}, this code "
                              f"reads version {FORMAT_VERSION}; retrain or use the matching code revision")
    if kind is not None and checkpoint["kind"] != kind:
        raise CheckpointError(f"checkpoint {path} is a '{checkpoint['kind']}' checkpoint, expected '{kind}'")
    return checkpoint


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
