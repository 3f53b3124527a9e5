"""rl_veteranad.common.files: a write either lands whole or leaves the previous file as it was, and a write the
system refuses is one WriteError naming the path and the cause (a real file-size limit, and a full disk)."""

from __future__ import annotations

import errno
import subprocess
import sys
import textwrap

import pytest
import torch

from rl_veteranad.common import files
from rl_veteranad.common.checkpoint import load_checkpoint, save_checkpoint
from rl_veteranad.common.files import WriteError, replacing, write_atomic


def test_a_write_lands_whole_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "report.md"
    write_atomic(path, "old")
    write_atomic(path, "new")
    assert path.read_text() == "new"
    assert [p.name for p in tmp_path.iterdir()] == ["report.md"]


def refused_by_a_file_size_limit(write: str) -> subprocess.CompletedProcess:
    """Run ``write`` (Python code) in a child process whose files may not grow past 4 KB (RLIMIT_FSIZE: the
    kernel refuses the write with EFBIG, as Python ignores SIGXFSZ); a child, so pytest's own files are free.
    The child exits with the WriteError's message."""
    child = textwrap.dedent("""
        import resource, sys, torch
        from rl_veteranad.common.checkpoint import save_checkpoint
        from rl_veteranad.common.files import WriteError, write_atomic
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
        try:
            {write}
        except WriteError as error:
            sys.exit(str(error))
    """).format(write=write)
    return subprocess.run([sys.executable, "-c", child], capture_output=True, text=True)


def test_a_file_size_limit_refuses_the_write_and_the_previous_file_stays(tmp_path):
    path = tmp_path / "metrics.json"
    path.write_text("previous")
    done = refused_by_a_file_size_limit(f"write_atomic({str(path)!r}, 'x' * 100_000)")
    assert done.returncode == 1
    assert done.stderr.startswith(f"cannot write {path}: File too large (EFBIG); the previous metrics.json, if "
                                  f"any, is intact. Free disk space or make {tmp_path} writable"), done.stderr
    assert path.read_text() == "previous"
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]  # the cut temporary was removed


def test_a_checkpoint_refused_inside_torch_save_is_the_same_write_error(tmp_path):
    # torch.save's zip writer reports the refused write as a RuntimeError ("unexpected pos") raised while
    # handling the OSError: measured by a by-hand pretraining run under `ulimit -f`
    path = tmp_path / "last.pt"
    previous = {"kind": "pretrain", "model_config": {}, "model_state": {"w": torch.ones(3)}, "anchors": torch.zeros(1)}
    save_checkpoint(path, previous)
    done = refused_by_a_file_size_limit(
        f"save_checkpoint({str(path)!r}, {{'kind': 'pretrain', 'model_config': {{}}, 'anchors': torch.zeros(1), "
        f"'model_state': {{'w': torch.zeros(100_000)}}}})")
    assert done.returncode == 1
    assert done.stderr.startswith(f"cannot write {path}: File too large (EFBIG); the previous last.pt"), done.stderr
    assert torch.equal(load_checkpoint(path)["model_state"]["w"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["last.pt"]


def test_a_shard_refused_inside_torchs_memory_mapping_is_the_same_write_error(tmp_path):
    # tensordict's memmap fails in torch's C++ ("unable to resize file <...> to the right size: File too large
    # (27)", a RuntimeError without an OSError behind it): measured by a by-hand collection under `ulimit -f`
    shard = tmp_path / "train-merge-0000000-0000003"
    done = refused_by_a_file_size_limit(
        "from rl_veteranad.data.shards import write_shard\n"
        f"    write_shard({str(shard)!r}, {{'images': torch.zeros(100_000, 8, dtype=torch.uint8)}}, {{}})")
    assert done.returncode == 1
    assert done.stderr.startswith(f"cannot write {shard}: File too large (EFBIG)"), done.stderr
    assert list(tmp_path.iterdir()) == []  # no half-written shard


def test_a_full_disk_while_writing_a_directory_keeps_the_old_one(tmp_path, monkeypatch):
    shard = tmp_path / "shard_0001"
    with replacing(shard) as temporary:
        temporary.mkdir()
        (temporary / "frames.memmap").write_text("old")
    assert (shard / "frames.memmap").read_text() == "old"

    def full_disk(source, target):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(files.os, "replace", full_disk)
    with pytest.raises(WriteError, match=rf"cannot write {shard}: No space left on device \(ENOSPC\)"):
        with replacing(shard) as temporary:
            temporary.mkdir()
            (temporary / "frames.memmap").write_text("new")
    assert (shard / "frames.memmap").read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["shard_0001"]


def test_an_error_that_is_not_a_write_passes_unchanged_and_cleans_up(tmp_path):
    with pytest.raises(ValueError, match="not a write"):
        with replacing(tmp_path / "plot.png") as temporary:
            temporary.write_bytes(b"half")
            raise ValueError("not a write")
    assert list(tmp_path.iterdir()) == []
