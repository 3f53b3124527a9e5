"""Shards: written complete or not at all, verified (sizes, optionally checksums) before they are trusted."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from tensordict import TensorDict

from rl_veteranad.common.files import replacing
from rl_veteranad.data.layout import FORMAT_VERSION, MARKER, DatasetError


def _files(shard_dir: Path) -> dict[str, int]:
    return {
        str(p.relative_to(shard_dir)): p.stat().st_size
        for p in sorted(shard_dir.rglob("*")) if p.is_file() and p.name != MARKER
    }


def _checksum(path: Path) -> str:
    digest = hashlib.blake2b(digest_size=16)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def write_shard(shard_dir: str | Path, frames: dict[str, torch.Tensor], marker: dict) -> dict:
    """Write ``frames`` (key -> (N, ...) tensor) as a complete shard at ``shard_dir``; returns the marker.

    Written into a temporary directory beside it with the marker last, then renamed into place
    (``common.files.replacing``): ``shard_dir`` either does not exist or is complete; a write the disk refuses
    is one WriteError naming the shard.
    """
    shard_dir = Path(shard_dir)
    count = {int(v.shape[0]) for v in frames.values()}
    if len(count) != 1:
        raise ValueError(f"all frame tensors need the same length, got {sorted(count)}")
    n = count.pop()
    with replacing(shard_dir) as tmp:
        TensorDict({k: torch.as_tensor(v) for k, v in frames.items()}, batch_size=[n]).memmap(tmp)
        files = _files(tmp)
        marker = {
            **marker,
            "format_version": FORMAT_VERSION,
            "frames": n,
            "keys": {k: {"shape": list(v.shape[1:]), "dtype": str(v.dtype)} for k, v in frames.items()},
            "files": files,
            "checksums": {name: _checksum(tmp / name) for name in files},
        }
        (tmp / MARKER).write_text(json.dumps(marker, indent=1, sort_keys=True))
    return marker


def verify_shard(shard_dir: str | Path, record: dict | None = None, checksums: bool = False) -> dict:
    """The shard's marker if the shard is complete (and matches its manifest ``record``), else DatasetError.

    Checks: the directory and its marker exist and parse; every file the marker lists is there with its
    size (``checksums``: and its content hash); the frame count agrees with the manifest and tensordict's
    metadata.
    """
    shard_dir = Path(shard_dir)
    name = shard_dir.name
    if not shard_dir.is_dir():
        raise DatasetError(f"shard {name} is missing ({shard_dir} does not exist)")
    try:
        marker = json.loads((shard_dir / MARKER).read_text())
        files, frames = marker["files"], int(marker["frames"])
    except (OSError, ValueError, KeyError, TypeError) as error:
        raise DatasetError(f"shard {name} is incomplete: its completion marker {MARKER} is missing or invalid "
                           f"({type(error).__name__}: {error})") from error
    present = _files(shard_dir)
    for rel, size in files.items():
        if rel not in present:
            raise DatasetError(f"shard {name} is truncated: file {rel} is missing")
        if present[rel] != size:
            raise DatasetError(f"shard {name} is truncated: file {rel} has {present[rel]} bytes, {size} were written")
    if record is not None:
        for key in ("frames", "seeds", "scenario", "split"):
            if record.get(key) != marker.get(key):
                raise DatasetError(f"shard {name}: the manifest says {key}={record.get(key)!r}, the shard's "
                                   f"marker says {marker.get(key)!r}")
    try:
        meta = json.loads((shard_dir / "meta.json").read_text())
        if meta["shape"][:1] != [frames]:
            raise DatasetError(f"shard {name}: tensordict metadata holds {meta['shape'][:1]} frames, the marker {frames}")
    except (OSError, ValueError, KeyError) as error:
        raise DatasetError(f"shard {name}: tensordict metadata unreadable ({error})") from error
    if checksums:
        for rel, digest in marker["checksums"].items():
            if _checksum(shard_dir / rel) != digest:
                raise DatasetError(f"shard {name} is corrupt: the content of {rel} changed since it was written")
    return marker


def load_shard(shard_dir: str | Path, record: dict | None = None, checksums: bool = False) -> TensorDict:
    """A verified shard's frames as a memory-mapped TensorDict (batch size = frames)."""
    verify_shard(shard_dir, record, checksums)
    return TensorDict.load_memmap(shard_dir)
