"""Files every stage writes: atomic writes that fail with one clear error, and the git revision, the machine and
the file digests a run or a release records.

Every file a run writes goes to a temporary name beside its place and is renamed over it once complete
(``os.replace``), so an interrupted or failed write leaves the previous file or the new one, never half.  A write
the system refuses (no space, no permission, a read-only disk, a file-size limit) is one ``WriteError`` naming
the path and the cause; the commands turn it into ``error: ...`` and exit ``WRITE_FAILED`` (74, sysexits'
EX_IOERR).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import os
import platform
import re
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parents[2]
WRITE_FAILED = 74


class WriteError(OSError):
    """A file that could not be written; the message names it, the cause and the way on."""


def write_failure(path: Path, error: OSError) -> WriteError:
    """``error`` (writing ``path`` or its temporary) as one WriteError that names ``path`` and the cause."""
    if isinstance(error, WriteError):
        return error
    code = f" ({errno.errorcode[error.errno]})" if error.errno in errno.errorcode else ""
    return WriteError(f"cannot write {path}: {error.strerror or error}{code}; the previous {path.name}, if any, is "
                      f"intact. Free disk space or make {path.parent} writable, then run the command again "
                      "(--resume continues a training run from its last.pt)")


# torch's own file errors (a memory-mapped tensor that cannot grow): "unable to resize file <path> to the right
# size: File too large (27)", a RuntimeError with the system's message and errno at its end
TORCH_FILE_ERROR = re.compile(r"file <(?P<path>[^>]*)>.*: (?P<strerror>[^:()]+) \((?P<errno>\d+)\)$")


def os_error_behind(error: BaseException) -> OSError | None:
    """The OSError ``error`` is, was raised from, or reports (both measured with a file-size limit): torch.save
    re-raises a refused write of its zip writer as a RuntimeError ("unexpected pos ...") while handling the
    OSError, and tensordict's memory-mapped files fail in torch's C++ with TORCH_FILE_ERROR's message."""
    seen = 0
    while error is not None and seen < 8:
        if isinstance(error, OSError):
            return error
        reported = TORCH_FILE_ERROR.search(str(error)) if isinstance(error, RuntimeError) else None
        if reported:
            return OSError(int(reported["errno"]), reported["strerror"], reported["path"])
        error, seen = error.__cause__ or error.__context__, seen + 1
    return None


@contextlib.contextmanager
def replacing(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix, so writers that go by it still do) to write the new file
    or directory into; once the block ends it replaces ``path``.  On any failure the temporary is removed, and
    an OSError (or an error raised while handling one) becomes a WriteError naming ``path``."""
    path = Path(path)
    temporary = path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        yield temporary
        if path.is_dir() and temporary.is_dir():  # os.replace moves a directory only onto nothing or an empty one
            previous = path.with_name(f".{path.stem}.{os.getpid()}.old.tmp")
            os.replace(path, previous)
            try:
                os.replace(temporary, path)
            except OSError:
                os.replace(previous, path)
                raise
            shutil.rmtree(previous, ignore_errors=True)
        else:
            os.replace(temporary, path)
    except Exception as error:
        refused = os_error_behind(error)
        if refused is None:
            raise
        raise write_failure(path, refused) from error
    finally:
        if temporary.is_dir():
            shutil.rmtree(temporary, ignore_errors=True)
        else:
            temporary.unlink(missing_ok=True)


_held: dict[Path, int] = {}  # this process's locks on run directories, held until it exits


def try_lock(directory: Path) -> int | None:
    """An exclusive flock on ``directory`` itself (its file descriptor: no lock file is left in it), held while
    the returned descriptor stays open; None when another descriptor, in this process or another, holds it.  The
    kernel releases it when the process ends, however it ends, so a killed run leaves no stale lock."""
    descriptor = os.open(directory, os.O_RDONLY | os.O_DIRECTORY)
    try:
        fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(descriptor)
        return None
    return descriptor


def hold_for_this_process(directory: Path) -> bool:
    """Lock the existing ``directory`` (``try_lock``) until this process exits; True if this process holds it (now
    or already: a command run twice in one process, as the tests do, takes it once); False if another process
    does."""
    key = directory.resolve()
    if key not in _held:
        descriptor = try_lock(directory)
        if descriptor is None:
            return False
        _held[key] = descriptor
    return True


def write_atomic(path: str | Path, text: str) -> None:
    """``text`` as the whole of ``path``, atomically (see ``replacing``)."""
    with replacing(path) as temporary:
        temporary.write_text(text)


def git_revision() -> str:
    """The repository's HEAD commit, or "unknown" outside a git checkout."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=REPO_ROOT).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def file_digest(path: Path) -> str:
    """The SHA-256 of a file's bytes, as hex."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def machine_description() -> dict[str, str | int | None]:
    """What a run's timings depend on: the platform, the CPUs this process may use, torch, the CUDA device; and
    the SIMD kernels torch picked (``cpu_capability``), which its numbers may depend on too: kernels of another
    width round differently, a near-tie of the argmax mode can flip, and a closed loop drives on from there
    (measured: the same checkpoint on the same val seeds scored 0.684 on an earlier host, whose capability was
    not recorded, and 0.689 on an AVX512 one)."""
    return {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpus": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "python": platform.python_version(), "torch": torch.__version__,
            "cuda_device": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None}


def run_name(labels: list[str]) -> str:
    """A run directory name from labels: joined by '-vs-', safe as one directory name."""
    return re.sub(r"[^A-Za-z0-9._-]+", "_", "-vs-".join(labels)).strip("._") or "run"
